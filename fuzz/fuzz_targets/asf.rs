//! ASF reader on arbitrary text; an accepted skeleton also reads a two-frame rest-pose AMC.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posetrack::formats::asf_amc::{AsfOptions, parse_amc, parse_asf};

fuzz_target!(|data: &[u8]| {
    let Some(text) = posetrack_fuzz::text(data) else {
        return;
    };
    let opts = AsfOptions::default();
    if let Ok(asf) = parse_asf(text, &opts) {
        let _ = asf.skeleton().rest_positions();
        // Two frames of zeros for every dof: exercises the conversion of every bone.
        let mut amc = String::from(":FULLY-SPECIFIED\n:DEGREES\n");
        for frame in 1..=2 {
            amc.push_str(&format!("{frame}\n"));
            if !asf.root().order.is_empty() {
                amc.push_str("root");
                amc.push_str(&" 0".repeat(asf.root().order.len()));
                amc.push('\n');
            }
            for b in asf.bones() {
                if !b.dof.is_empty() && !b.name.contains(char::is_whitespace) {
                    amc.push_str(&b.name);
                    amc.push_str(&" 0".repeat(b.dof.len()));
                    amc.push('\n');
                }
            }
        }
        if let Ok(m) = parse_amc(&amc, &asf, &opts) {
            posetrack_fuzz::check_motion(&m);
        }
    }
});
