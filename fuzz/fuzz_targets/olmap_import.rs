#![no_main]
//! Fuzz target `olmap_import`: its property is `objloc_e2e::olmap_import` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("olmap_import", data));
