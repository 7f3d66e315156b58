//! File formats: parsing mocap (BVH, ASF/AMC) into [`crate::core::skeleton::Motion`], the
//! session's own CSV and JSON forms, and the vendor recordings of real sensors (x-io, Xsens) and
//! optical systems (C3D, TRC) into [`recording`]'s types. Parsers report the file and line (and,
//! for frames, the frame index) of the first problem.

pub mod asf_amc;
pub mod assemble;
pub mod bvh;
pub mod c3d;
pub mod csv;
pub mod import;
pub mod json;
pub mod plan;
pub mod recording;
pub mod track;
pub mod trc;
pub mod xio;
pub mod xsens;
