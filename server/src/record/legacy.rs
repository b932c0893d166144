//! The reader of the hand-written record layouts of versions 1 and 2, kept so that records
//! written before version 3 still load: Redis entries of replicas not yet upgraded (for one
//! idle TTL, or for as long as a rolling upgrade runs) and the resume tokens clients hold.
//! Nothing writes these layouts any more.
//!
//! Layout, little endian: `b"VLNS"`, version `1u8` or `2u8`, checksum (`u16` length + UTF-8),
//! episode id (`u16` length + UTF-8), steps `u32`, created `u64` (Unix milliseconds), token
//! ids (`u32` count + `u32` each), state (`u32` count + `f32` each), and in version 2 only the
//! last reply (`u32` length + bytes). Every byte must be used.

use super::{RecordError, SessionRecord, MAGIC, MAX_ITEMS, VERSION_1};

/// Decodes a version-1 or version-2 record (`bytes` starts with the magic and the version).
pub(super) fn decode(bytes: &[u8]) -> Result<SessionRecord, RecordError> {
    let mut r = Reader { bytes, at: 0 };
    let version = r.take(MAGIC.len() + 1, "magic")?[4];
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
    Ok(SessionRecord {
        model_checksum,
        episode_id,
        steps,
        created_unix_ms,
        token_ids,
        state,
        last_reply,
    })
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
        if n as usize > MAX_ITEMS {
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
