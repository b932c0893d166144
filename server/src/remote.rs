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
//! Every call is bounded by `--session-store-timeout-ms`, retries included. A connection that
//! broke (Redis restarted, a proxy reset it) is re-made and the call sent again: reads
//! ([`RemoteStore::load`]) and ends ([`RemoteStore::delete`]) keep trying until the timeout is
//! spent, since a request waits on their answer; writes try once more on the re-made connection
//! and then give up, since the in-memory session stands without them. A write sent again after
//! its answer was lost finds its own record already there and takes it as written.
//!
//! Write errors never fail a request: the caller logs a warning, counts
//! `vln_session_store_errors_total{op}` and carries on with the in-memory session. A read error
//! (and a failed end of an episode that only the store holds) is the caller's to report:
//! UNAVAILABLE, since the store could not be asked, which is not "not there".

use std::future::Future;
use std::time::Duration;

use redis::aio::{ConnectionManager, ConnectionManagerConfig};
use redis::{RedisError, RetryMethod};
use tokio::time::Instant;

use crate::record::SessionRecord;

// ARGV[4] = '1' on a retry: the record already there may be this call's own first try.
const START_SCRIPT: &str = r"
if redis.call('EXISTS', KEYS[1]) == 1 and redis.call('HEXISTS', KEYS[1], 'ended') == 0 then
  if ARGV[4] == '1' and redis.call('HGET', KEYS[1], 'record') == ARGV[2] then return 1 end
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

// ARGV[5] = '1' on a retry: the record already there may be this call's own first try.
const STEP_SCRIPT: &str = r"
if redis.call('HEXISTS', KEYS[1], 'ended') == 1 then return -2 end
local cur = redis.call('HGET', KEYS[1], 'steps')
if cur and tonumber(cur) > tonumber(ARGV[1]) then
  if ARGV[5] == '1' and cur == ARGV[2] and redis.call('HGET', KEYS[1], 'record') == ARGV[3] then
    return -1
  end
  return tonumber(cur)
end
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

    /// True when the store could not be asked (no connection, no answer in time); false when
    /// it answered with something unusable ([`StoreError::Corrupt`]), which asking again does
    /// not change.
    pub fn is_unreachable(&self) -> bool {
        !matches!(self, Self::Corrupt { .. })
    }
}

/// How long a call keeps trying when the connection fails; either way within the timeout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Patience {
    /// One more try on the re-made connection (writes: the in-memory session stands anyway,
    /// and a step should not wait out a whole outage).
    Reconnect,
    /// Tries until the timeout is spent (a request waits on the answer).
    UntilTimeout,
}

impl Patience {
    /// True when a call that failed `failed` times may try again (time permitting).
    fn allows(self, failed: u32) -> bool {
        match self {
            Self::Reconnect => failed < 2,
            Self::UntilTimeout => true,
        }
    }
}

/// True for an error that a fresh connection, or a moment's wait, may cure.
fn worth_retrying(e: &RedisError) -> bool {
    e.is_io_error()
        || matches!(
            e.retry_method(),
            RetryMethod::Reconnect | RetryMethod::RetryImmediately | RetryMethod::WaitAndRetry
        )
}

/// The pause after failed try `attempt` (1, 2, ...): none after the first, whose failure
/// started a reconnect that the next try waits on; then 20 ms doubling to 160 ms, so that an
/// error that starts no reconnect does not spin.
fn pause(attempt: u32) -> Duration {
    match attempt {
        0 | 1 => Duration::ZERO,
        n => Duration::from_millis(10 << (n - 1).min(4)),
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

    /// Sends `request` (its argument: true on a retry) until it is answered, the error is not
    /// one a retry cures, `patience` is used up or the timeout is spent.
    async fn call<T, F, Fut>(
        &self,
        op: &'static str,
        patience: Patience,
        mut request: F,
    ) -> Result<T, StoreError>
    where
        F: FnMut(ConnectionManager, bool) -> Fut,
        Fut: Future<Output = redis::RedisResult<T>>,
    {
        let deadline = Instant::now() + self.timeout;
        let timed_out = || StoreError::Timeout {
            op,
            timeout_ms: self.timeout.as_millis(),
        };
        let mut attempt = 0;
        loop {
            let sent = tokio::time::timeout_at(deadline, request(self.conn.clone(), attempt > 0));
            let e = match sent.await {
                Ok(Ok(v)) => return Ok(v),
                Ok(Err(e)) => e,
                Err(_) => return Err(timed_out()),
            };
            attempt += 1;
            let wake = Instant::now() + pause(attempt);
            if !worth_retrying(&e) || !patience.allows(attempt) || wake >= deadline {
                return Err(StoreError::Redis {
                    op,
                    message: e.to_string(),
                });
            }
            tracing::debug!(op, attempt, error = %e, "session store call failed; trying again");
            tokio::time::sleep_until(wake).await;
        }
    }

    /// A single command through [`Self::call`]; `cmd` builds it (its argument: true on a
    /// retry).
    async fn command<T: redis::FromRedisValue>(
        &self,
        op: &'static str,
        patience: Patience,
        cmd: impl Fn(bool) -> redis::Cmd,
    ) -> Result<T, StoreError> {
        self.call(op, patience, |mut conn, retry| {
            let cmd = cmd(retry);
            async move { cmd.query_async::<T>(&mut conn).await }
        })
        .await
    }

    /// Checks that the store answers (PING).
    pub async fn ping(&self) -> Result<(), StoreError> {
        self.command::<String>("ping", Patience::Reconnect, |_| redis::cmd("PING"))
            .await
            .map(|_| ())
    }

    /// Stores a new episode. `Ok(false)`: the id is already in the store.
    pub async fn create(&self, record: &SessionRecord) -> Result<bool, StoreError> {
        let (key, encoded) = (self.key(&record.episode_id), record.encode());
        let build = |retry: bool| {
            let mut cmd = redis::cmd("EVAL");
            cmd.arg(START_SCRIPT)
                .arg(1)
                .arg(&key)
                .arg(record.steps)
                .arg(&encoded)
                .arg(self.ttl_ms())
                .arg(if retry { "1" } else { "0" });
            cmd
        };
        self.command::<i64>("create", Patience::Reconnect, build)
            .await
            .map(|v| v == 1)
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
        // The same write again is harmless: no retry flag needed.
        self.call("put", Patience::Reconnect, |mut conn, _| {
            let pipe = pipe.clone();
            async move { pipe.query_async::<()>(&mut conn).await }
        })
        .await
    }

    /// Stores the state after a step that started from `previous_steps` steps, unless the
    /// store already holds more steps (then nothing is written) or a tombstone.
    pub async fn step(
        &self,
        previous_steps: u32,
        record: &SessionRecord,
    ) -> Result<StepWrite, StoreError> {
        let (key, encoded) = (self.key(&record.episode_id), record.encode());
        let build = |retry: bool| {
            let mut cmd = redis::cmd("EVAL");
            cmd.arg(STEP_SCRIPT)
                .arg(1)
                .arg(&key)
                .arg(previous_steps)
                .arg(record.steps)
                .arg(&encoded)
                .arg(self.ttl_ms())
                .arg(if retry { "1" } else { "0" });
            cmd
        };
        let v = self
            .command::<i64>("step", Patience::Reconnect, build)
            .await?;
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

    /// The stored record of an episode; `None` when the store answered that there is none or
    /// it ended. Tries until the timeout is spent: an error means the store could not be asked.
    pub async fn load(&self, episode_id: &str) -> Result<Option<SessionRecord>, StoreError> {
        let key = self.key(episode_id);
        let build = |_| {
            let mut cmd = redis::cmd("HGET");
            cmd.arg(&key).arg("record");
            cmd
        };
        let bytes: Option<Vec<u8>> = self.command("load", Patience::UntilTimeout, build).await?;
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

    /// Forgets an episode (it ended), leaving a tombstone for one idle TTL. Tries until the
    /// timeout is spent (an end is idempotent, and a missed one lets the episode come back).
    pub async fn delete(&self, episode_id: &str) -> Result<(), StoreError> {
        let key = self.key(episode_id);
        let build = |_| {
            let mut cmd = redis::cmd("EVAL");
            cmd.arg(END_SCRIPT).arg(1).arg(&key).arg(self.ttl_ms());
            cmd
        };
        self.command::<i64>("delete", Patience::UntilTimeout, build)
            .await
            .map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(steps: u32, state: f32) -> SessionRecord {
        SessionRecord {
            model_checksum: "m".into(),
            episode_id: "e".into(),
            steps,
            created_unix_ms: 1,
            token_ids: vec![101, 102],
            state: vec![state; 4],
            last_reply: Vec::new(),
        }
    }

    /// Runs one of the scripts on a test Redis.
    fn eval(conn: &mut redis::Connection, script: &str, key: &str, args: &[Vec<u8>]) -> i64 {
        let mut cmd = redis::cmd("EVAL");
        cmd.arg(script).arg(1).arg(key);
        for a in args {
            cmd.arg(a.as_slice());
        }
        cmd.query(conn).expect("EVAL")
    }

    /// A write sent again after its answer was lost (the connection broke) finds its own
    /// record and counts as written; anyone else's record still refuses it.
    #[test]
    #[cfg_attr(
        not(vln_test_redis),
        ignore = "needs Redis: start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 (.ci/run does both)"
    )]
    fn a_retried_write_that_had_landed_counts_as_written() {
        let url =
            std::env::var("VLN_TEST_REDIS_URL").unwrap_or_else(|_| "redis://127.0.0.1:6379".into());
        let mut conn = redis::Client::open(url)
            .and_then(|c| c.get_connection())
            .expect("the test Redis answers");
        let key = format!("vln-unit-{}:episode:e", std::process::id());
        let ttl = b"60000".to_vec();
        let (first, other) = (record(0, 0.0).encode(), record(0, 1.0).encode());
        let start = |conn: &mut redis::Connection, rec: &[u8], retry: &str| {
            let args = [b"0".to_vec(), rec.to_vec(), ttl.clone(), retry.into()];
            eval(conn, START_SCRIPT, &key, &args)
        };
        assert_eq!(start(&mut conn, &first, "0"), 1, "created");
        assert_eq!(
            start(&mut conn, &first, "0"),
            0,
            "a second start is refused"
        );
        assert_eq!(start(&mut conn, &first, "1"), 1, "its own retry is not");
        assert_eq!(start(&mut conn, &other, "1"), 0, "another record is");

        let (step1, other1) = (record(1, 2.0).encode(), record(1, 3.0).encode());
        let step = |conn: &mut redis::Connection, rec: &[u8], retry: &str| {
            let args = [
                b"0".to_vec(),
                b"1".to_vec(),
                rec.to_vec(),
                ttl.clone(),
                retry.into(),
            ];
            eval(conn, STEP_SCRIPT, &key, &args)
        };
        assert_eq!(step(&mut conn, &step1, "0"), -1, "written");
        assert_eq!(
            step(&mut conn, &step1, "0"),
            1,
            "the same step again conflicts"
        );
        assert_eq!(step(&mut conn, &step1, "1"), -1, "its own retry is written");
        assert_eq!(
            step(&mut conn, &other1, "1"),
            1,
            "another replica's step conflicts"
        );
        let _: () = redis::cmd("DEL").arg(&key).query(&mut conn).expect("DEL");
    }

    #[test]
    fn retries_back_off_from_an_immediate_first_retry() {
        let pauses: Vec<u64> = (1..=7).map(|n| pause(n).as_millis() as u64).collect();
        assert_eq!(pauses, [0, 20, 40, 80, 160, 160, 160]);
    }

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
