//! The session JSON reader on arbitrary text, then the session checks on what it accepts.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posetrack::formats::json::session_from_json;

fuzz_target!(|data: &[u8]| {
    let Some(text) = posetrack_fuzz::text(data) else {
        return;
    };
    if let Ok(s) = session_from_json(text) {
        posetrack_fuzz::check_session(&s);
    }
});
