//! AMC reader against CMU subject 16's skeleton (see `posetrack_fuzz::amc`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::amc(data));
