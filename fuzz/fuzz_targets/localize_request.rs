#![no_main]
//! Fuzz target `localize_request`: its property is `objloc_e2e::localize_request` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("localize_request", data));
