//! The portable form of a session: everything another replica needs to rebuild it (the model
//! checksum, the episode id, the step count, when it was created, the instruction's token ids
//! and the recurrent state s_t), plus the reply of the last answered step, so that a retry of
//! that step is answered on any replica exactly as it was the first time (`StepRequest.step`).
//! The Redis session store keeps it as is; a resume token is this record signed (`resume.rs`).
//!
//! Binary layout, little endian: `b"VLNS"`, version `2u8`, checksum (`u16` length + UTF-8),
//! episode id (`u16` length + UTF-8), steps `u32`, created `u64` (Unix milliseconds), token
//! ids (`u32` count + `u32` each), state (`u32` count + `f32` each), last reply (`u32` length +
//! the protobuf `StepResponse` of step `steps`, its `resume_token` empty; length 0 before the
//! first step). Version 1 (written before the last reply was kept) ends after the state and
//! still decodes, with no last reply.

use std::time::{SystemTime, UNIX_EPOCH};

/// Magic bytes of an encoded record.
pub const MAGIC: &[u8; 4] = b"VLNS";
/// Layout version.
pub const VERSION: u8 = 2;
/// The first layout version (no last reply), still read.
pub const VERSION_1: u8 = 1;

/// Most token ids or state floats a record may carry (a sanity bound against garbage).
const MAX_ITEMS: u32 = 1 << 20;

/// One session, portable between replicas.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRecord {
    /// sha256 (hex) of the weights that produced the state.
    pub model_checksum: String,
    /// The episode id.
    pub episode_id: String,
    /// Steps taken so far (the next step is `steps + 1`).
    pub steps: u32,
    /// When the episode started, Unix milliseconds (the lifetime limit counts from here).
    pub created_unix_ms: u64,
    /// The instruction's token ids, `[CLS]` first and `[SEP]` last.
    pub token_ids: Vec<u32>,
    /// The recurrent state s_t after `steps` steps.
    pub state: Vec<f32>,
    /// The encoded `StepResponse` of step `steps` (its `resume_token` empty); empty before the
    /// first step or when the record came from a version-1 writer.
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
    #[error("not a session record (expected magic {expected:?} version {version}, got {got:?})")]
    Format {
        /// Expected magic.
        expected: &'static str,
        /// Expected version.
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
    /// Bytes are left after the record.
    #[error("{0} unexpected bytes after the record")]
    Trailing(usize),
}

/// Milliseconds since the Unix epoch, now.
pub fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl SessionRecord {
    /// The encoded bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(
            32 + self.model_checksum.len()
                + self.episode_id.len()
                + 4 * (self.token_ids.len() + self.state.len())
                + self.last_reply.len(),
        );
        out.extend_from_slice(MAGIC);
        out.push(VERSION);
        put_str(&mut out, &self.model_checksum);
        put_str(&mut out, &self.episode_id);
        out.extend_from_slice(&self.steps.to_le_bytes());
        out.extend_from_slice(&self.created_unix_ms.to_le_bytes());
        out.extend_from_slice(&(self.token_ids.len() as u32).to_le_bytes());
        for id in &self.token_ids {
            out.extend_from_slice(&id.to_le_bytes());
        }
        out.extend_from_slice(&(self.state.len() as u32).to_le_bytes());
        for x in &self.state {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out.extend_from_slice(&(self.last_reply.len() as u32).to_le_bytes());
        out.extend_from_slice(&self.last_reply);
        out
    }

    /// Decodes bytes made by [`SessionRecord::encode`]; every byte must be used.
    pub fn decode(bytes: &[u8]) -> Result<Self, RecordError> {
        let mut r = Reader { bytes, at: 0 };
        let magic = r.take(MAGIC.len() + 1, "magic")?;
        let version = magic[4];
        if &magic[..4] != MAGIC || !(version == VERSION || version == VERSION_1) {
            return Err(RecordError::Format {
                expected: "VLNS",
                version: VERSION,
                got: magic.to_vec(),
            });
        }
        let model_checksum = r.string("model checksum")?;
        let episode_id = r.string("episode id")?;
        let steps = r.u32("steps")?;
        let created_unix_ms = u64::from_le_bytes(r.array::<8>("created")?);
        let n = r.count("token ids")?;
        let token_ids = (0..n)
            .map(|_| r.u32("token id"))
            .collect::<Result<_, _>>()?;
        let n = r.count("state")?;
        let state = (0..n)
            .map(|_| r.u32("state").map(f32::from_bits))
            .collect::<Result<_, _>>()?;
        let last_reply = if version == VERSION_1 {
            Vec::new()
        } else {
            let n = r.count("last reply")? as usize;
            r.take(n, "last reply")?.to_vec()
        };
        if r.at != bytes.len() {
            return Err(RecordError::Trailing(bytes.len() - r.at));
        }
        Ok(Self {
            model_checksum,
            episode_id,
            steps,
            created_unix_ms,
            token_ids,
            state,
            last_reply,
        })
    }
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    let b = &s.as_bytes()[..s.len().min(u16::MAX as usize)];
    out.extend_from_slice(&(b.len() as u16).to_le_bytes());
    out.extend_from_slice(b);
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], RecordError> {
        let left = self.bytes.len() - self.at;
        if left < n {
            return Err(RecordError::Truncated {
                what,
                at: self.at,
                expected: n,
                found: left,
            });
        }
        let s = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], RecordError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }

    fn u32(&mut self, what: &'static str) -> Result<u32, RecordError> {
        Ok(u32::from_le_bytes(self.array::<4>(what)?))
    }

    fn count(&mut self, what: &'static str) -> Result<u32, RecordError> {
        let n = self.u32(what)?;
        if n > MAX_ITEMS {
            return Err(RecordError::Field {
                what,
                message: format!("count {n} is larger than the maximum {MAX_ITEMS}"),
            });
        }
        Ok(n)
    }

    fn string(&mut self, what: &'static str) -> Result<String, RecordError> {
        let n = u16::from_le_bytes(self.array::<2>(what)?) as usize;
        let b = self.take(n, what)?;
        String::from_utf8(b.to_vec()).map_err(|_| RecordError::Field {
            what,
            message: "not UTF-8".into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record() -> SessionRecord {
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

    #[test]
    fn layout_is_the_documented_one_byte_for_byte() {
        let bytes = record().encode();
        let mut expected = b"VLNS\x02".to_vec();
        expected.extend_from_slice(&[4, 0]);
        expected.extend_from_slice(b"ab12");
        expected.extend_from_slice(&[4, 0]);
        expected.extend_from_slice(b"ep-1");
        expected.extend_from_slice(&[3, 0, 0, 0]);
        expected.extend_from_slice(&1_700_000_000_123u64.to_le_bytes());
        expected.extend_from_slice(&[3, 0, 0, 0, 101, 0, 0, 0, 0xd0, 0x07, 0, 0, 102, 0, 0, 0]);
        expected.extend_from_slice(&[3, 0, 0, 0]);
        expected.extend_from_slice(&[0, 0, 0, 0x3f, 0, 0, 0xa0, 0xbf, 0, 0, 0x80, 0]);
        expected.extend_from_slice(&[2, 0, 0, 0, 8, 3]);
        assert_eq!(bytes, expected);
        assert_eq!(SessionRecord::decode(&bytes).unwrap(), record());
    }

    #[test]
    fn a_version_1_record_decodes_without_a_last_reply() {
        let mut bytes = record().encode();
        bytes.truncate(bytes.len() - 6);
        bytes[4] = VERSION_1;
        let old = SessionRecord::decode(&bytes).unwrap();
        assert_eq!(old.last_reply, Vec::<u8>::new());
        assert_eq!(old.state, record().state);
        // A version-2 record without its last reply is cut short.
        bytes[4] = VERSION;
        let err = SessionRecord::decode(&bytes).unwrap_err();
        assert!(err.to_string().contains("last reply"), "{err}");
    }

    #[test]
    fn damaged_bytes_are_refused_with_the_place() {
        let bytes = record().encode();
        let err = SessionRecord::decode(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(err.to_string().contains("last reply"), "{err}");
        let mut extra = bytes.clone();
        extra.push(0);
        assert_eq!(
            SessionRecord::decode(&extra).unwrap_err(),
            RecordError::Trailing(1)
        );
        let mut wrong = bytes;
        wrong[0] = b'X';
        assert!(matches!(
            SessionRecord::decode(&wrong),
            Err(RecordError::Format { .. })
        ));
        assert!(SessionRecord::decode(&[]).is_err());
    }
}
