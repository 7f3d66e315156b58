//! ASF reader, then two AMC frames against the skeleton (see `posetrack_fuzz::asf`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::asf(data));
