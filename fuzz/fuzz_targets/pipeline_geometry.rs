//! The pipeline's geometry on arbitrary floats (see `lidarspace_core::fuzzing::pipeline_geometry`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace_core::fuzzing::pipeline_geometry(data));
