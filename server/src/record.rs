//! The portable form of a session: everything another replica needs to rebuild it (the model
//! checksum, the episode id, the step count, when it was created, the instruction's token ids
//! and the recurrent state s_t), plus the reply of the last answered step, so that a retry of
//! that step is answered on any replica exactly as it was the first time (`StepRequest.step`).
//! The Redis session store keeps it as is; a resume token is this record signed (`resume.rs`).
//!
//! Layout (version 3): `b"VLNS"`, version `3u8`, then [`SessionRecord`] as a protobuf message
//! (prost; the field numbers are in the struct below, `token_ids` and `state` packed, the last
//! reply the protobuf `StepResponse` of step `steps` with its `resume_token` empty, empty
//! before the first step). Fields this version does not know are skipped, so a later version
//! may add fields that older readers ignore. Versions 1 and 2 (a hand-written layout, see
//! [`legacy`]) still decode: records in Redis written by replicas not yet upgraded, and
//! resume tokens clients hold. A version-1 record has no last reply.

mod legacy;

use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

/// Magic bytes of an encoded record.
pub const MAGIC: &[u8; 4] = b"VLNS";
/// Layout version written: a protobuf message after the magic and the version.
pub const VERSION: u8 = 3;
/// The hand-written layout with the last reply, still read.
pub const VERSION_2: u8 = 2;
/// The first layout version (no last reply), still read.
pub const VERSION_1: u8 = 1;

/// Most token ids or state floats a record may carry (a sanity bound against garbage).
const MAX_ITEMS: usize = 1 << 20;

/// One session, portable between replicas; its protobuf form is the record's body.
#[derive(Clone, PartialEq, Message)]
pub struct SessionRecord {
    /// sha256 (hex) of the weights that produced the state.
    #[prost(string, tag = "1")]
    pub model_checksum: String,
    /// The episode id.
    #[prost(string, tag = "2")]
    pub episode_id: String,
    /// Steps taken so far (the next step is `steps + 1`).
    #[prost(uint32, tag = "3")]
    pub steps: u32,
    /// When the episode started, Unix milliseconds (the lifetime limit counts from here).
    #[prost(uint64, tag = "4")]
    pub created_unix_ms: u64,
    /// The instruction's token ids, `[CLS]` first and `[SEP]` last.
    #[prost(uint32, repeated, tag = "5")]
    pub token_ids: Vec<u32>,
    /// The recurrent state s_t after `steps` steps.
    #[prost(float, repeated, tag = "6")]
    pub state: Vec<f32>,
    /// The encoded `StepResponse` of step `steps` (its `resume_token` empty); empty before the
    /// first step or when the record came from a version-1 writer.
    #[prost(bytes = "vec", tag = "7")]
    pub last_reply: Vec<u8>,
}

/// Why bytes are not a record.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecordError {
    /// The bytes end early.
    #[error("truncated: expected {expected} more bytes at byte {at} ({what}), found {found}")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Offset.
        at: usize,
        /// Bytes needed.
        expected: usize,
        /// Bytes left.
        found: usize,
    },
    /// Wrong magic or version.
    #[error(
        "not a session record (expected magic {expected:?} version {VERSION_1} to {version}, \
         got {got:?})"
    )]
    Format {
        /// Expected magic.
        expected: &'static str,
        /// The newest version read.
        version: u8,
        /// The first bytes found.
        got: Vec<u8>,
    },
    /// A string is not UTF-8 or a count is absurd.
    #[error("{what}: {message}")]
    Field {
        /// The field.
        what: &'static str,
        /// What is wrong.
        message: String,
    },
    /// Bytes are left after a version-1 or version-2 record.
    #[error("{0} unexpected bytes after the record")]
    Trailing(usize),
    /// The body of a version-3 record is not the protobuf message.
    #[error("the record's protobuf body does not decode: {0}")]
    Protobuf(String),
}

/// Milliseconds since the Unix epoch, now.
pub fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl SessionRecord {
    /// The encoded bytes (the current version).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(MAGIC.len() + 1 + self.encoded_len());
        out.extend_from_slice(MAGIC);
        out.push(VERSION);
        // Writing into a Vec cannot run out of room.
        Message::encode(self, &mut out).unwrap_or_else(|_| unreachable!());
        out
    }

    /// Decodes bytes made by [`SessionRecord::encode`], or by a version-1 or version-2 writer.
    pub fn decode(bytes: &[u8]) -> Result<Self, RecordError> {
        let head = MAGIC.len() + 1;
        let version = bytes.get(MAGIC.len()).copied();
        if bytes.len() < head || &bytes[..MAGIC.len()] != MAGIC {
            return Err(RecordError::Format {
                expected: "VLNS",
                version: VERSION,
                got: bytes[..bytes.len().min(head)].to_vec(),
            });
        }
        let record = match version {
            Some(VERSION) => <Self as Message>::decode(&bytes[head..])
                .map_err(|e| RecordError::Protobuf(e.to_string()))?,
            Some(VERSION_1 | VERSION_2) => legacy::decode(bytes)?,
            _ => {
                return Err(RecordError::Format {
                    expected: "VLNS",
                    version: VERSION,
                    got: bytes[..head].to_vec(),
                })
            }
        };
        for (what, n) in [
            ("token ids", record.token_ids.len()),
            ("state", record.state.len()),
        ] {
            if n > MAX_ITEMS {
                return Err(RecordError::Field {
                    what,
                    message: format!("count {n} is larger than the maximum {MAX_ITEMS}"),
                });
            }
        }
        Ok(record)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record() -> SessionRecord {
        crate::fuzzing::sample_record()
    }

    /// `record()` in the version-2 layout, as a version-2 writer wrote it.
    fn version_2_bytes() -> Vec<u8> {
        let mut v2 = b"VLNS\x02".to_vec();
        v2.extend_from_slice(&[4, 0]);
        v2.extend_from_slice(b"ab12");
        v2.extend_from_slice(&[4, 0]);
        v2.extend_from_slice(b"ep-1");
        v2.extend_from_slice(&[3, 0, 0, 0]);
        v2.extend_from_slice(&1_700_000_000_123u64.to_le_bytes());
        v2.extend_from_slice(&[3, 0, 0, 0, 101, 0, 0, 0, 0xd0, 0x07, 0, 0, 102, 0, 0, 0]);
        v2.extend_from_slice(&[3, 0, 0, 0]);
        v2.extend_from_slice(&[0, 0, 0, 0x3f, 0, 0, 0xa0, 0xbf, 0, 0, 0x80, 0]);
        v2.extend_from_slice(&[2, 0, 0, 0, 8, 3]);
        v2
    }

    /// Bit-exact equality (NaN payloads and the sign of zero included).
    fn same(a: &SessionRecord, b: &SessionRecord) -> bool {
        let bits = |r: &SessionRecord| r.state.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        SessionRecord {
            state: Vec::new(),
            ..a.clone()
        } == SessionRecord {
            state: Vec::new(),
            ..b.clone()
        } && bits(a) == bits(b)
    }

    #[test]
    fn layout_is_the_documented_one_byte_for_byte() {
        let bytes = record().encode();
        let mut expected = b"VLNS\x03".to_vec();
        expected.extend_from_slice(&[0x0a, 4]);
        expected.extend_from_slice(b"ab12");
        expected.extend_from_slice(&[0x12, 4]);
        expected.extend_from_slice(b"ep-1");
        expected.extend_from_slice(&[0x18, 3, 0x20]);
        prost::encoding::encode_varint(1_700_000_000_123, &mut expected);
        expected.extend_from_slice(&[0x2a, 4, 101, 0xd0, 0x0f, 102]);
        expected.extend_from_slice(&[0x32, 12, 0, 0, 0, 0x3f, 0, 0, 0xa0, 0xbf, 0, 0, 0x80, 0]);
        expected.extend_from_slice(&[0x3a, 2, 8, 3]);
        assert_eq!(bytes, expected);
        assert_eq!(SessionRecord::decode(&bytes).unwrap(), record());
    }

    #[test]
    fn a_version_2_record_still_decodes() {
        assert_eq!(SessionRecord::decode(&version_2_bytes()).unwrap(), record());
        // And re-encodes as version 3 with the same content.
        let again = SessionRecord::decode(&version_2_bytes()).unwrap().encode();
        assert_eq!(again[4], VERSION);
        assert_eq!(SessionRecord::decode(&again).unwrap(), record());
    }

    #[test]
    fn a_version_1_record_decodes_without_a_last_reply() {
        let mut bytes = version_2_bytes();
        bytes.truncate(bytes.len() - 6);
        bytes[4] = VERSION_1;
        let old = SessionRecord::decode(&bytes).unwrap();
        assert_eq!(old.last_reply, Vec::<u8>::new());
        assert_eq!(old.state, record().state);
        // A version-2 record without its last reply is cut short.
        bytes[4] = VERSION_2;
        let err = SessionRecord::decode(&bytes).unwrap_err();
        assert!(err.to_string().contains("last reply"), "{err}");
    }

    #[test]
    fn damaged_bytes_are_refused_with_the_place() {
        let v2 = version_2_bytes();
        let err = SessionRecord::decode(&v2[..v2.len() - 1]).unwrap_err();
        assert!(err.to_string().contains("last reply"), "{err}");
        let mut extra = v2;
        extra.push(0);
        assert_eq!(
            SessionRecord::decode(&extra).unwrap_err(),
            RecordError::Trailing(1)
        );

        let bytes = record().encode();
        // Cut inside the last field.
        assert!(matches!(
            SessionRecord::decode(&bytes[..bytes.len() - 1]),
            Err(RecordError::Protobuf(_))
        ));
        // A zero byte is field number 0, which protobuf does not allow.
        let mut extra = bytes.clone();
        extra.push(0);
        assert!(matches!(
            SessionRecord::decode(&extra),
            Err(RecordError::Protobuf(_))
        ));
        let mut wrong = bytes.clone();
        wrong[0] = b'X';
        assert!(matches!(
            SessionRecord::decode(&wrong),
            Err(RecordError::Format { .. })
        ));
        let mut future = bytes;
        future[4] = VERSION + 1;
        let err = SessionRecord::decode(&future).unwrap_err();
        assert!(err.to_string().contains("version 1 to 3"), "{err}");
        assert!(SessionRecord::decode(&[]).is_err());
        assert!(SessionRecord::decode(b"VLNS").is_err());
    }

    #[test]
    fn records_round_trip_bit_for_bit() {
        let long_id = "e".repeat(70_000);
        let cases = [
            SessionRecord::default(),
            record(),
            SessionRecord {
                // The version-2 layout cut strings at 65,535 bytes; protobuf does not.
                episode_id: long_id.clone(),
                model_checksum: "é✓".into(),
                state: vec![f32::NAN, -0.0, f32::INFINITY, f32::NEG_INFINITY, 1e-45],
                token_ids: vec![0, u32::MAX, 101],
                steps: u32::MAX,
                created_unix_ms: u64::MAX,
                last_reply: vec![0; 1000],
            },
            SessionRecord {
                state: (0..768).map(|i| (i as f32).sin()).collect(),
                ..record()
            },
        ];
        for r in &cases {
            let back = SessionRecord::decode(&r.encode()).unwrap();
            assert!(same(r, &back), "{r:?}\n{back:?}");
        }
        assert_eq!(
            SessionRecord::decode(&cases[2].encode())
                .unwrap()
                .episode_id,
            long_id
        );
    }

    #[test]
    fn fields_a_later_version_adds_are_skipped() {
        let mut bytes = record().encode();
        // Field 15, varint 1; then field 16, length-delimited "x".
        bytes.extend_from_slice(&[0x78, 1, 0x82, 0x01, 1, b'x']);
        assert_eq!(SessionRecord::decode(&bytes).unwrap(), record());
    }
}
