//! The optional external session store (Redis, `--session-store redis://...`): every session
//! is mirrored there as a [`SessionRecord`] keyed by episode id, with the idle TTL as expiry,
//! so that any replica can rebuild a session it does not hold (after a replica was lost, or
//! a proxy sent the episode elsewhere).
//!
//! Keys are hashes `<prefix>episode:<id>` with fields `steps` (decimal) and `record` (the
//! encoded record); an ended episode leaves a tombstone (field `ended`) for one idle TTL, so a
//! replica still holding a copy learns that it ended instead of bringing it back. Writes are
//! small Lua scripts so that they are atomic:
//! - start: only when the key does not exist or is a tombstone (a client-chosen id in use
//!   elsewhere is refused);
//! - step: unless the store is ahead of the step count this step started from, so a replica
//!   holding a stale copy finds out instead of overwriting newer progress; never over a
//!   tombstone. A store that is behind (it missed writes during an outage) or lost the key
//!   (expired, or the store lost its data) is written afresh.
//!
//! Every call is bounded by `--session-store-timeout-ms`. Errors never fail a request by
//! themselves: the caller logs a warning, counts `vln_session_store_errors_total{op}` and
//! carries on with the in-memory session.

use std::time::Duration;

use redis::aio::{ConnectionManager, ConnectionManagerConfig};

use crate::record::SessionRecord;

const START_SCRIPT: &str = r"
if redis.call('EXISTS', KEYS[1]) == 1 and redis.call('HEXISTS', KEYS[1], 'ended') == 0 then
  return 0
end
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], 'steps', ARGV[1], 'record', ARGV[2])
redis.call('PEXPIRE', KEYS[1], ARGV[3])
return 1
";

const END_SCRIPT: &str = r"
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], 'ended', '1')
redis.call('PEXPIRE', KEYS[1], ARGV[1])
return 1
";

const STEP_SCRIPT: &str = r"
if redis.call('HEXISTS', KEYS[1], 'ended') == 1 then return -2 end
local cur = redis.call('HGET', KEYS[1], 'steps')
if cur and tonumber(cur) > tonumber(ARGV[1]) then return tonumber(cur) end
redis.call('HSET', KEYS[1], 'steps', ARGV[2], 'record', ARGV[3])
redis.call('PEXPIRE', KEYS[1], ARGV[4])
return -1
";

/// Why a store call failed (the store is unreachable, slow, or answered nonsense).
#[derive(Debug, Clone, thiserror::Error)]
pub enum StoreError {
    /// Redis answered with an error or the connection failed.
    #[error("session store {op}: {message}")]
    Redis {
        /// The operation.
        op: &'static str,
        /// The cause.
        message: String,
    },
    /// No answer within the timeout.
    #[error("session store {op}: no answer within {timeout_ms} ms")]
    Timeout {
        /// The operation.
        op: &'static str,
        /// The timeout.
        timeout_ms: u128,
    },
    /// A stored record could not be decoded.
    #[error("session store {op}: stored record for {key}: {message}")]
    Corrupt {
        /// The operation.
        op: &'static str,
        /// The key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

impl StoreError {
    /// The operation, as a metrics label.
    pub fn op(&self) -> &'static str {
        match self {
            Self::Redis { op, .. } | Self::Timeout { op, .. } | Self::Corrupt { op, .. } => op,
        }
    }
}

/// The outcome of a conditional step write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepWrite {
    /// Stored.
    Written,
    /// Not stored: the store already holds this many steps (the local copy is stale).
    Conflict {
        /// Steps in the store.
        stored_steps: u32,
    },
    /// Not stored: the episode was ended (on another replica).
    Ended,
}

/// A Redis-backed mirror of the sessions.
#[derive(Clone)]
pub struct RemoteStore {
    conn: ConnectionManager,
    prefix: String,
    ttl: Duration,
    timeout: Duration,
    url: String,
}

impl std::fmt::Debug for RemoteStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteStore")
            .field("url", &self.url)
            .field("prefix", &self.prefix)
            .finish()
    }
}

/// `redis://user:secret@host` -> `redis://user:***@host`, for logs.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s + 3 => {
            let creds = &url[s + 3..at];
            match creds.find(':') {
                Some(c) => format!("{}{}:***{}", &url[..s + 3], &creds[..c], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

impl RemoteStore {
    /// A store at `url` (e.g. `redis://127.0.0.1:6379/0`). Connects lazily: an unreachable
    /// server is not an error here, only on use (and the server degrades to memory).
    pub fn open(url: &str, prefix: &str, ttl: Duration, timeout: Duration) -> Result<Self, String> {
        let client = redis::Client::open(url)
            .map_err(|e| format!("--session-store: {:?} is not a Redis URL: {e}", redact(url)))?;
        let config = ConnectionManagerConfig::new()
            .set_connection_timeout(Some(timeout))
            .set_response_timeout(Some(timeout))
            .set_number_of_retries(1)
            .set_min_delay(Duration::from_millis(50))
            .set_max_delay(Duration::from_millis(500));
        let conn = ConnectionManager::new_lazy_with_config(client, config)
            .map_err(|e| format!("--session-store {}: {e}", redact(url)))?;
        Ok(Self {
            conn,
            prefix: prefix.to_string(),
            ttl,
            timeout,
            url: redact(url),
        })
    }

    /// The URL, with any password hidden.
    pub fn url(&self) -> &str {
        &self.url
    }

    fn key(&self, episode_id: &str) -> String {
        format!("{}episode:{episode_id}", self.prefix)
    }

    fn ttl_ms(&self) -> u64 {
        (self.ttl.as_millis() as u64).max(1)
    }

    async fn run<T: redis::FromRedisValue>(
        &self,
        op: &'static str,
        cmd: redis::Cmd,
    ) -> Result<T, StoreError> {
        let mut conn = self.conn.clone();
        match tokio::time::timeout(self.timeout, cmd.query_async::<T>(&mut conn)).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(e)) => Err(StoreError::Redis {
                op,
                message: e.to_string(),
            }),
            Err(_) => Err(StoreError::Timeout {
                op,
                timeout_ms: self.timeout.as_millis(),
            }),
        }
    }

    /// Checks that the store answers (PING).
    pub async fn ping(&self) -> Result<(), StoreError> {
        self.run::<String>("ping", redis::cmd("PING"))
            .await
            .map(|_| ())
    }

    /// Stores a new episode. `Ok(false)`: the id is already in the store.
    pub async fn create(&self, record: &SessionRecord) -> Result<bool, StoreError> {
        let mut cmd = redis::cmd("EVAL");
        cmd.arg(START_SCRIPT)
            .arg(1)
            .arg(self.key(&record.episode_id))
            .arg(record.steps)
            .arg(record.encode())
            .arg(self.ttl_ms());
        self.run::<i64>("create", cmd).await.map(|v| v == 1)
    }

    /// Stores a record whatever is there (a resumed episode: the client says where it is).
    pub async fn put(&self, record: &SessionRecord) -> Result<(), StoreError> {
        let key = self.key(&record.episode_id);
        let mut pipe = redis::pipe();
        pipe.atomic()
            .cmd("HSET")
            .arg(&key)
            .arg("steps")
            .arg(record.steps)
            .arg("record")
            .arg(record.encode())
            .ignore()
            .cmd("PEXPIRE")
            .arg(&key)
            .arg(self.ttl_ms())
            .ignore();
        let mut conn = self.conn.clone();
        match tokio::time::timeout(self.timeout, pipe.query_async::<()>(&mut conn)).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(StoreError::Redis {
                op: "put",
                message: e.to_string(),
            }),
            Err(_) => Err(StoreError::Timeout {
                op: "put",
                timeout_ms: self.timeout.as_millis(),
            }),
        }
    }

    /// Stores the state after a step that started from `previous_steps` steps, unless the
    /// store already holds more steps (then nothing is written) or a tombstone.
    pub async fn step(
        &self,
        previous_steps: u32,
        record: &SessionRecord,
    ) -> Result<StepWrite, StoreError> {
        let mut cmd = redis::cmd("EVAL");
        cmd.arg(STEP_SCRIPT)
            .arg(1)
            .arg(self.key(&record.episode_id))
            .arg(previous_steps)
            .arg(record.steps)
            .arg(record.encode())
            .arg(self.ttl_ms());
        let v = self.run::<i64>("step", cmd).await?;
        Ok(if v == -2 {
            StepWrite::Ended
        } else if v < 0 {
            StepWrite::Written
        } else {
            StepWrite::Conflict {
                stored_steps: u32::try_from(v).unwrap_or(u32::MAX),
            }
        })
    }

    /// The stored record of an episode; `None` when there is none or it ended.
    pub async fn load(&self, episode_id: &str) -> Result<Option<SessionRecord>, StoreError> {
        let key = self.key(episode_id);
        let mut cmd = redis::cmd("HGET");
        cmd.arg(&key).arg("record");
        let bytes: Option<Vec<u8>> = self.run("load", cmd).await?;
        bytes
            .map(|b| {
                SessionRecord::decode(&b).map_err(|e| StoreError::Corrupt {
                    op: "load",
                    key: key.clone(),
                    message: e.to_string(),
                })
            })
            .transpose()
    }

    /// Forgets an episode (it ended), leaving a tombstone for one idle TTL.
    pub async fn delete(&self, episode_id: &str) -> Result<(), StoreError> {
        let mut cmd = redis::cmd("EVAL");
        cmd.arg(END_SCRIPT)
            .arg(1)
            .arg(self.key(episode_id))
            .arg(self.ttl_ms());
        self.run::<i64>("delete", cmd).await.map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_hidden_in_logs() {
        assert_eq!(
            redact("redis://user:hunter2@redis:6379/0"),
            "redis://user:***@redis:6379/0"
        );
        assert_eq!(redact("redis://127.0.0.1:6379"), "redis://127.0.0.1:6379");
        assert_eq!(redact("redis://:pw@h"), "redis://:***@h");
    }

    #[test]
    fn a_bad_url_is_named() {
        let err = RemoteStore::open(
            "http://nope",
            "vln:",
            Duration::from_secs(1),
            Duration::from_millis(10),
        )
        .unwrap_err();
        assert!(err.starts_with("--session-store"), "{err}");
    }
}
