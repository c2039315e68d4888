//! `PUT .../sensors/{sensor_id}` bodies on arbitrary bytes (see `lidarspace::api::rooms::fuzz_sensor_body`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::rooms::fuzz_sensor_body(data));
