//! The session CSV reader (see `posetrack_fuzz::session_csv`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::session_csv(data));
