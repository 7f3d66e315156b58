//! The multipart upload path (see `posetrack_fuzz::upload_multipart`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::upload_multipart(data));
