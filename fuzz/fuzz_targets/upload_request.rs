#![no_main]
//! Fuzz target `upload_request`: its property is `objloc_e2e::upload_request` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("upload_request", data));
