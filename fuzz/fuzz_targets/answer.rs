#![no_main]
//! Fuzz target `answer`: its property is `objloc_e2e::answer` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("answer", data));
