//! File formats: parsing mocap (BVH, ASF/AMC) into [`crate::core::skeleton::Motion`], and the
//! session's own CSV and JSON forms. Parsers report the line (and, for frames, the frame index) of
//! the first problem.

pub mod asf_amc;
pub mod bvh;
pub mod csv;
pub mod json;
