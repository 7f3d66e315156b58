//! Operator WebSocket messages (see `posetrack_fuzz::operator_message`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::operator_message(data));
