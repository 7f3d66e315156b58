//! The session CSV reader on arbitrary text, then the session checks on what it accepts.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posetrack::formats::csv::session_from_csv;

fuzz_target!(|data: &[u8]| {
    let Some(text) = posetrack_fuzz::text(data) else {
        return;
    };
    if let Ok(s) = session_from_csv(text) {
        posetrack_fuzz::check_session(&s);
    }
});
