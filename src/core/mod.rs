//! The numeric core: pure computation on in-memory values, no I/O, no global state.

pub mod math;
pub mod rng;
pub mod session;
pub mod skeleton;
pub mod baseline;
pub mod metrics;
