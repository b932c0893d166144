//! Fuzz target `record_codec`: the body is `vln_server::fuzzing::record_codec` (also replayed on stable by the crate's
//! `tests/fuzz_corpus.rs`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| vln_server::fuzzing::record_codec(data));
