//! `POST /api/v1/rooms` bodies on arbitrary bytes (see `lidarspace::api::rooms::fuzz_room_body`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::rooms::fuzz_room_body(data));
