//! The bodies of the fuzz targets of `fuzz/` (cargo-fuzz, nightly), as plain functions, so
//! that the committed corpora replay on stable as ordinary tests (`tests/fuzz_corpus.rs`).
//! Each function takes the fuzzer's bytes and panics only on a bug: a request that got
//! INTERNAL, a session that changed although its request was refused, a session left open,
//! a record that does not decode to what was encoded.

mod requests;
mod tiny_model;

pub use requests::{op, request_path, seed_inputs};

use crate::record::SessionRecord;

/// A small record with every field set (tiny state values included): the codec tests' and
/// the fuzz corpus's example.
pub fn sample_record() -> SessionRecord {
    SessionRecord {
        model_checksum: "ab12".into(),
        episode_id: "ep-1".into(),
        steps: 3,
        created_unix_ms: 1_700_000_000_123,
        token_ids: vec![101, 2000, 102],
        state: vec![0.5, -1.25, f32::MIN_POSITIVE],
        last_reply: vec![8, 3],
    }
}

/// The session-record codec on arbitrary bytes: decoding never panics, and whatever decodes
/// encodes to bytes that decode to the same record (bit for bit), whose encoding is stable.
pub fn record_codec(data: &[u8]) {
    let Ok(record) = SessionRecord::decode(data) else {
        return;
    };
    let bytes = record.encode();
    let again = match SessionRecord::decode(&bytes) {
        Ok(r) => r,
        Err(e) => panic!("a decoded record's encoding does not decode: {e}"),
    };
    let bits = |r: &SessionRecord| r.state.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&record), bits(&again), "state changed in a round trip");
    assert_eq!(
        SessionRecord {
            state: Vec::new(),
            ..record
        },
        SessionRecord {
            state: Vec::new(),
            ..again.clone()
        },
        "record changed in a round trip"
    );
    assert_eq!(again.encode(), bytes, "encoding is not stable");
}
