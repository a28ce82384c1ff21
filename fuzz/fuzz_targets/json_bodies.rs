#![no_main]
//! Fuzz target `json_bodies`: its property is `objloc_e2e::json_bodies` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("json_bodies", data));
