//! `POST /api/v1/live-tickets` bodies on arbitrary bytes (see `lidarspace::api::live::fuzz_ticket_body`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::live::fuzz_ticket_body(data));
