//! Gateway WebSocket messages, samples through a real tracker (see `posetrack_fuzz::gateway_message`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| posetrack_fuzz::gateway_message(data));
