//! The `record_frames` target: see `vigil_fuzz::record_frames`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| vigil_fuzz::record_frames(data));
