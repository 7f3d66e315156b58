//! AMC reader on arbitrary text against a fixed real skeleton (CMU subject 16's ASF from the
//! shared data, parsed once), then the virtual sensors on what it accepts.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posetrack::formats::asf_amc::{AsfOptions, AsfSkeleton, parse_amc, parse_asf};
use std::sync::LazyLock;

static SKELETON: LazyLock<AsfSkeleton> = LazyLock::new(|| {
    let path = posetrack_fuzz::data_dir().join("cmu/subject16_original/16.asf");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (set POSETRACK_DATA)", path.display()));
    parse_asf(&text, &AsfOptions::default()).expect("the CMU skeleton parses")
});

fuzz_target!(|data: &[u8]| {
    let Some(text) = posetrack_fuzz::text(data) else {
        return;
    };
    if let Ok(m) = parse_amc(text, &SKELETON, &AsfOptions::default()) {
        posetrack_fuzz::check_motion(&m);
    }
});
