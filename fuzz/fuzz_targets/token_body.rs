//! `POST /api/v1/tokens` bodies on arbitrary bytes (see `lidarspace::api::tokens::fuzz_token_body`).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lidarspace::api::tokens::fuzz_token_body(data));
