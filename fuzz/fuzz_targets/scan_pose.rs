//! Scan batches carrying their own poses on arbitrary bytes (see `lidarspace::api::decode::fuzz_scan_pose`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::decode::fuzz_scan_pose(data));
