#![no_main]
//! Fuzz target `dataset_readers`: its property is `objloc_e2e::dataset_readers` (tests/src/lib.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| objloc_e2e::run("dataset_readers", data));
