//! BVH reader on arbitrary text, then the virtual sensors (see `posetrack_fuzz::bvh`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::bvh(data));
