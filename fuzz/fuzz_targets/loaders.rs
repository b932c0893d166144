//! Fuzz target `loaders`: the body is `vln_env::fuzzing::loaders` (also replayed on stable by the crate's
//! `tests/fuzz_corpus.rs`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| vln_env::fuzzing::loaders(data));
