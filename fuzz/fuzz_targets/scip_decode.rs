//! The SCIP 2.0 stream decoder on arbitrary bytes (see `lidarspace_gateway::scip::fuzz_scip_decode`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace_gateway::scip::fuzz_scip_decode(data));
