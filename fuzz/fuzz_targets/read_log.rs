//! The `read_log` target: see `vigil_fuzz::read_log`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| vigil_fuzz::read_log(data));
