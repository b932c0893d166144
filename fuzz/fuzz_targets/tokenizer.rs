//! Fuzz target `tokenizer`: the body is `vln_model::fuzzing::tokenizer` (also replayed on stable by the crate's
//! `tests/fuzz_corpus.rs`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| vln_model::fuzzing::tokenizer(data));
