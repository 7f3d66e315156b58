//! BVH reader on arbitrary text, then the virtual sensors on what it accepts.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posetrack::formats::bvh::{BvhOptions, parse_bvh};

fuzz_target!(|data: &[u8]| {
    let Some(text) = posetrack_fuzz::text(data) else {
        return;
    };
    if let Ok(m) = parse_bvh(text, &BvhOptions::default()) {
        posetrack_fuzz::check_motion(&m);
    }
});
