//! CARMEN log parsing on arbitrary bytes (see `lidarspace_core::fuzzing::carmen_parse`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace_core::fuzzing::carmen_parse(data));
