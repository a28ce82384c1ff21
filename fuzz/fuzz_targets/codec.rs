#![no_main]
//! Fuzz target `codec`: its property is `objloc_e2e::codec` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("codec", data));
