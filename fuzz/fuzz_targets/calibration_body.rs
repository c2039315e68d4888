//! `POST .../calibrations` bodies on arbitrary bytes (see `lidarspace::api::calibrations::fuzz_calibration_body`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::calibrations::fuzz_calibration_body(data));
