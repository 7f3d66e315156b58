//! Shared checks of the fuzz targets: what a parsed value must survive without panicking.
//!
//! Each target feeds arbitrary bytes to one reader; where it succeeds, the result goes through
//! the steps an upload takes next (session validation, and for mocap the virtual sensors).

use posetrack::core::sensors::{VirtualSensorSpec, synthesize};
use posetrack::core::session::CaptureSession;
use posetrack::core::skeleton::Motion;
use std::path::PathBuf;

/// The shared data directory: `$POSETRACK_DATA`, else `../shared/data` beside the repository.
pub fn data_dir() -> PathBuf {
    match std::env::var_os("POSETRACK_DATA") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
    }
}

/// A session a reader accepted: validation, and the derived quantities the service stores.
pub fn check_session(s: &CaptureSession) {
    // The readers validate already; a second call must agree.
    s.validate().expect("a session a reader returned validates");
    let _ = s.validate_for_training();
    assert!(s.duration().is_finite(), "duration of a valid session");
    assert!(
        s.distance_travelled().is_finite(),
        "distance of a valid session"
    );
    for i in 0..s.frames.len() {
        let _ = s.heading(i);
    }
}

/// A motion a mocap reader accepted: the virtual sensors with the default spec and, where that
/// works, the session checks.
pub fn check_motion(m: &Motion) {
    if let Ok(s) = synthesize(m, &VirtualSensorSpec::default(), "fuzz")
        && s.validate().is_ok()
    {
        check_session(&s);
    }
}

/// The text of the input, or `None` when it is not UTF-8 (the readers take `&str`).
pub fn text(data: &[u8]) -> Option<&str> {
    std::str::from_utf8(data).ok()
}
