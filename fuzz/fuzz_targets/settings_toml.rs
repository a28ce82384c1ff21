#![no_main]
//! Fuzz target `settings_toml`: its property is `objloc_e2e::settings_toml` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("settings_toml", data));
