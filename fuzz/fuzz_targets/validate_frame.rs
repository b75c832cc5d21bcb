//! The `validate_frame` target: see `vigil_fuzz::validate_frame`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| vigil_fuzz::validate_frame(data));
