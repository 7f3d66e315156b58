//! The session JSON reader (see `posetrack_fuzz::session_json`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::session_json(data));
