//! The numeric core: pure computation on in-memory values, no I/O, no global state.
//!
//! The pipeline: [`session`] (the data) → [`features`] (posture vectors) → [`model`] (training:
//! [`pca`], [`kmeans`], [`lstsq`]) → [`tracker`] (live positions) → [`eval`] (against [`baseline`],
//! measured by [`metrics`]). [`sensors`] simulates devices from mocap ([`skeleton`]); [`sync`] puts
//! real devices' own clocks onto one grid.

pub mod ahrs;
pub mod alerts;
pub mod baseline;
pub mod calibration;
pub mod contact;
pub mod eval;
pub mod features;
pub mod hybrid;
pub mod kmeans;
pub mod lstsq;
pub mod math;
pub mod metrics;
pub mod model;
pub mod nn;
pub mod pca;
pub mod posture;
pub mod rng;
pub mod sensors;
pub mod session;
pub mod skeleton;
pub mod sync;
pub mod tracker;
pub mod zones;
pub mod zupt;
