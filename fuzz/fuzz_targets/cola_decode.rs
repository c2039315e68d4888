//! The SICK CoLa-A/B stream decoder on arbitrary bytes (see `lidarspace_gateway::cola::fuzz_cola_decode`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace_gateway::cola::fuzz_cola_decode(data));
