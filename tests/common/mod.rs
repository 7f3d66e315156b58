//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod process;
pub mod schema;
pub mod server;

use std::path::PathBuf;

/// The shared data directory: `$POSETRACK_DATA`, else `../shared/data` beside the repository.
/// Tests that need the real recordings read them from here; they are never copied into the repo.
pub fn data_dir() -> PathBuf {
    match std::env::var_os("POSETRACK_DATA") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
    }
}

/// Path of a file under the data directory; panics with a clear message when it is missing, since
/// the data is part of the test environment (see README).
pub fn data_file(rel: &str) -> PathBuf {
    let p = data_dir().join(rel);
    assert!(
        p.exists(),
        "missing data file {} (set POSETRACK_DATA to the shared data directory)",
        p.display()
    );
    p
}

/// The 48 S16 locomotion trials (protocol L's training set) under a sensor preset and seed.
pub fn s16_sessions(
    noise: posetrack::core::sensors::NoisePreset,
    seed: u64,
) -> Vec<posetrack::core::session::CaptureSession> {
    use posetrack::protocols::{LoadOptions, S16_DIR, load_session, s16_locomotion};
    let data = data_dir();
    let opts = LoadOptions::with_noise(noise, seed);
    s16_locomotion()
        .iter()
        .map(|n| load_session(&data.join(S16_DIR).join(format!("{n}.bvh")), &opts).unwrap())
        .collect()
}
