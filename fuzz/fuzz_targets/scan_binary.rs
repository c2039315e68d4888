//! The binary scan-batch decoder on arbitrary bytes (see `lidarspace::api::decode::fuzz_scan_binary`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::decode::fuzz_scan_binary(data));
