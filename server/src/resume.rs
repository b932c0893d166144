//! Resume tokens: the stateless fallback when no session store is configured. Each Step reply
//! carries a [`SessionRecord`] signed with HMAC-SHA256 under the server secret
//! (`--resume-secret`); any replica holding the same secret and the same model accepts it in
//! StartEpisode (`resume_token`) and continues the episode exactly where it was.
//!
//! Layout: `b"VLNR"`, version `1u8`, issued `u64` (Unix milliseconds), the encoded record, then
//! the 32-byte HMAC-SHA256 of everything before it. The token is opaque to clients; it is
//! integrity-protected, not encrypted (it holds the state and the token ids, nothing secret).

use hmac::{Hmac, Mac};
use sha2::Sha256;

use crate::error::ServiceError;
use crate::record::{now_unix_ms, SessionRecord};

type HmacSha256 = Hmac<Sha256>;

/// Magic bytes of a resume token.
pub const MAGIC: &[u8; 4] = b"VLNR";
/// Token layout version.
pub const VERSION: u8 = 1;
/// Length of the HMAC-SHA256 tag.
pub const TAG_BYTES: usize = 32;
/// The field name used in error messages.
pub const FIELD: &str = "resume_token";

/// Signs and checks resume tokens with one server secret.
#[derive(Clone)]
pub struct ResumeSigner {
    mac: HmacSha256,
}

impl std::fmt::Debug for ResumeSigner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ResumeSigner(<secret>)")
    }
}

impl ResumeSigner {
    /// A signer for `secret` (any length; at least 32 random bytes are advised).
    pub fn new(secret: &[u8]) -> Self {
        // HMAC accepts keys of any length, so this cannot fail.
        let mac = HmacSha256::new_from_slice(secret).unwrap_or_else(|_| unreachable!());
        Self { mac }
    }

    /// The token for `record`, issued now.
    pub fn sign(&self, record: &SessionRecord) -> Vec<u8> {
        self.sign_at(record, now_unix_ms())
    }

    fn sign_at(&self, record: &SessionRecord, issued_unix_ms: u64) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.push(VERSION);
        out.extend_from_slice(&issued_unix_ms.to_le_bytes());
        out.extend_from_slice(&record.encode());
        let mut mac = self.mac.clone();
        mac.update(&out);
        out.extend_from_slice(&mac.finalize().into_bytes());
        out
    }

    /// Checks a token's integrity and returns its record and when it was issued. A token
    /// that was cut, altered, or signed with another secret is INVALID_ARGUMENT.
    pub fn verify(&self, token: &[u8]) -> Result<(SessionRecord, u64), ServiceError> {
        let head = MAGIC.len() + 1 + 8;
        if token.len() < head + TAG_BYTES {
            return Err(ServiceError::invalid(
                FIELD,
                format!(
                    "expected a resume token from a Step reply (at least {} bytes), got {} bytes",
                    head + TAG_BYTES,
                    token.len()
                ),
            ));
        }
        if &token[..4] != MAGIC || token[4] != VERSION {
            return Err(ServiceError::invalid(
                FIELD,
                format!(
                    "not a resume token of this service (expected magic \"VLNR\" version {VERSION})"
                ),
            ));
        }
        let (body, tag) = token.split_at(token.len() - TAG_BYTES);
        let mut mac = self.mac.clone();
        mac.update(body);
        mac.verify_slice(tag).map_err(|_| {
            ServiceError::invalid(
                FIELD,
                "integrity check failed: the token was altered, or signed with another \
                 --resume-secret",
            )
        })?;
        let mut issued = [0u8; 8];
        issued.copy_from_slice(&body[5..head]);
        let record = SessionRecord::decode(&body[head..])
            .map_err(|e| ServiceError::invalid(FIELD, e.to_string()))?;
        Ok((record, u64::from_le_bytes(issued)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record() -> SessionRecord {
        SessionRecord {
            model_checksum: "c0ffee".into(),
            episode_id: "ep-7".into(),
            steps: 2,
            created_unix_ms: 5,
            token_ids: vec![101, 7, 102],
            state: vec![1.0, 2.0],
            last_reply: vec![1, 2, 3],
        }
    }

    #[test]
    fn the_tag_is_hmac_sha256_of_the_body() {
        // Independent check: HMAC-SHA256 by its definition (RFC 2104) with plain SHA-256.
        use sha2::Digest;
        let secret = b"key";
        let token = ResumeSigner::new(secret).sign_at(&record(), 42);
        let (body, tag) = token.split_at(token.len() - TAG_BYTES);
        let mut k = [0u8; 64];
        k[..secret.len()].copy_from_slice(secret);
        let ipad: Vec<u8> = k.iter().map(|b| b ^ 0x36).collect();
        let opad: Vec<u8> = k.iter().map(|b| b ^ 0x5c).collect();
        let inner = Sha256::new()
            .chain_update(&ipad)
            .chain_update(body)
            .finalize();
        let outer = Sha256::new()
            .chain_update(&opad)
            .chain_update(inner)
            .finalize();
        assert_eq!(tag, outer.as_slice());
        assert_eq!(&body[..5], b"VLNR\x01");
        assert_eq!(&body[5..13], &42u64.to_le_bytes());
        assert_eq!(&body[13..], record().encode().as_slice());
    }

    #[test]
    fn round_trips_and_refuses_tampering_and_other_secrets() {
        let signer = ResumeSigner::new(b"secret-a");
        let token = signer.sign(&record());
        let (back, issued) = signer.verify(&token).unwrap();
        assert_eq!(back, record());
        assert!(issued > 0);
        // Flip one bit of the state.
        let mut bad = token.clone();
        let at = bad.len() - TAG_BYTES - 1;
        bad[at] ^= 1;
        let err = signer.verify(&bad).unwrap_err();
        assert!(err.to_string().contains("integrity check failed"), "{err}");
        // Another secret.
        let err = ResumeSigner::new(b"secret-b").verify(&token).unwrap_err();
        assert!(err.to_string().contains("another --resume-secret"), "{err}");
        // Garbage and truncation.
        assert!(signer
            .verify(b"hello")
            .unwrap_err()
            .to_string()
            .starts_with("resume_token:"));
        assert!(signer.verify(&token[..token.len() - 1]).is_err());
    }
}
