//! Episodes that outlive their replica: mirroring sessions to the session store, rebuilding a
//! session this replica does not hold (from the store on a Step miss, or from a resume token
//! in StartEpisode), and issuing resume tokens.
//!
//! A rebuilt session is the lost one exactly: the instruction is re-encoded from its token ids
//! (the language pass is deterministic) and s_t is restored bit for bit, so the next step's
//! probabilities are those the lost replica would have given. A record from another model
//! (its weights checksum differs) is refused, never used.
//!
//! [`Failover`] owns all of it: the service holds one and calls it at the start of a Step
//! ([`Failover::checkout_or_restore`]) and at its end ([`Failover::commit`]); it never calls
//! back into the service.

use std::sync::Arc;

use prost::Message;
use vln_api::StepResponse;

use crate::backend::{Backend, Instruction};
use crate::batcher::Batcher;
use crate::error::{Gone, Result, ServiceError};
use crate::metrics;
use crate::record::{now_unix_ms, SessionRecord};
use crate::remote::{RemoteStore, StepWrite, StoreError};
use crate::resume::ResumeSigner;
use crate::sessions::{Checkout, EndReason, Resumed, SessionStore, StepSlot};

/// The outcome of committing a step ([`Failover::commit`]).
#[derive(Debug)]
pub enum Committed {
    /// Stored (and mirrored where configured): send this reply.
    Answered(StepResponse),
    /// The local session was stale (another replica advanced the episode) and was dropped:
    /// check the session out again ([`Failover::checkout_or_restore`]) and redo the step.
    Stale,
}

/// The outcome of mirroring a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mirrored {
    /// Stored (or no store, or the store is unreachable: the step stands on memory).
    Stored,
    /// The local copy was stale: another replica advanced the episode.
    Stale,
    /// The episode was ended on another replica.
    Ended,
}

/// Where a rebuilt session came from (a metrics label).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The Redis session store.
    Store,
    /// A resume token.
    Token,
}

impl Source {
    fn label(self) -> &'static str {
        match self {
            Self::Store => "store",
            Self::Token => "token",
        }
    }
}

fn store_warning(e: &StoreError, episode_id: &str) {
    metrics::session_store_error(e.op());
    tracing::warn!(
        episode_id,
        error = %e,
        "session store unavailable: serving from memory only (this episode cannot fail over \
         until the store answers again)"
    );
}

/// The error for a store call that a request depends on and that failed (after the retries in
/// [`RemoteStore`]): UNAVAILABLE when the store could not be asked, so the client retries;
/// FAILED_PRECONDITION when it answered with a record this replica cannot read. Never
/// NOT_FOUND, which says the store answered that the episode is not there.
fn refused_for_store(e: &StoreError, episode_id: &str) -> ServiceError {
    metrics::session_store_error(e.op());
    tracing::warn!(episode_id, error = %e, "session store call failed: the request is refused");
    if e.is_unreachable() {
        return ServiceError::StoreUnavailable {
            episode_id: episode_id.to_string(),
            cause: e.to_string(),
        };
    }
    ServiceError::Incompatible {
        field: "session store record".into(),
        message: format!(
            "episode {episode_id:?}: {e}; this replica cannot continue it from that record: \
             continue it on a replica that reads it, or start it again"
        ),
    }
}

/// Mirroring, rebuilding and resume tokens: everything that lets an episode outlive its
/// replica. Without a session store and resume secret it only passes steps through to the
/// sessions.
pub struct Failover {
    backend: Arc<Backend>,
    sessions: Arc<SessionStore<Instruction>>,
    engine: Batcher<Instruction>,
    remote: Option<RemoteStore>,
    signer: Option<ResumeSigner>,
}

impl Failover {
    /// Failover over these sessions: `engine` re-encodes rebuilt sessions' instructions;
    /// `remote` is the session store and `signer` the resume-token signer, when configured.
    pub fn new(
        backend: Arc<Backend>,
        sessions: Arc<SessionStore<Instruction>>,
        engine: Batcher<Instruction>,
        remote: Option<RemoteStore>,
        signer: Option<ResumeSigner>,
    ) -> Self {
        Self {
            backend,
            sessions,
            engine,
            remote,
            signer,
        }
    }

    /// True when a session store is configured (a step may then have to be redone).
    pub fn has_store(&self) -> bool {
        self.remote.is_some()
    }

    /// Stores a computed step: mirrors its record to the session store (before the reply is
    /// sent) and adds a resume token when configured, then checks the session back in with
    /// the new state and the reply kept for a retry. A step the store shows was taken
    /// elsewhere drops the local session ([`Committed::Stale`]); one whose episode was ended
    /// elsewhere is NOT_FOUND.
    pub async fn commit(
        &self,
        checkout: Checkout<Instruction>,
        state: Vec<f32>,
        mut reply: StepResponse,
    ) -> Result<Committed> {
        if self.remote.is_none() && self.signer.is_none() {
            checkout.commit_with_reply(state, reply.encode_to_vec().into());
            return Ok(Committed::Answered(reply));
        }
        let episode_id = checkout.episode_id().to_string();
        let record = self.record(
            &episode_id,
            checkout.step(),
            checkout.created_unix_ms(),
            checkout.instruction(),
            &state,
            reply.encode_to_vec(),
        );
        match self.mirror_step(checkout.step() - 1, &record).await {
            Mirrored::Stored => {
                reply.resume_token = self.resume_token(&record);
                checkout.commit_with_reply(state, reply.encode_to_vec().into());
                Ok(Committed::Answered(reply))
            }
            Mirrored::Ended => {
                drop(checkout);
                self.sessions.discard(&episode_id);
                Err(ServiceError::EpisodeNotFound {
                    episode_id,
                    reason: "it was ended on another replica".into(),
                    gone: Gone::Ended,
                })
            }
            Mirrored::Stale => {
                drop(checkout);
                self.sessions.discard(&episode_id);
                Ok(Committed::Stale)
            }
        }
    }

    /// The portable record of a session after `steps` steps with state `state`;
    /// `last_reply` is the encoded reply of step `steps` without its resume token (empty
    /// before the first step).
    pub fn record(
        &self,
        episode_id: &str,
        steps: u32,
        created_unix_ms: u64,
        instruction: &Instruction,
        state: &[f32],
        last_reply: Vec<u8>,
    ) -> SessionRecord {
        SessionRecord {
            model_checksum: self.backend.description().checksum.clone(),
            episode_id: episode_id.to_string(),
            steps,
            created_unix_ms,
            token_ids: instruction.token_ids().to_vec(),
            state: state.to_vec(),
            last_reply,
        }
    }

    /// The reply a rebuilt session keeps for a retry of its last step: the record's, with a
    /// resume token for the record when tokens are enabled (as the lost replica sent it). A
    /// reply that does not decode is dropped (a retry then says the reply is not kept).
    fn kept_reply(&self, record: &SessionRecord) -> Vec<u8> {
        if record.last_reply.is_empty() || self.signer.is_none() {
            return record.last_reply.clone();
        }
        match vln_api::StepResponse::decode(record.last_reply.as_slice()) {
            Ok(mut reply) => {
                reply.resume_token = self.resume_token(record);
                reply.encode_to_vec()
            }
            Err(e) => {
                tracing::warn!(
                    episode_id = %record.episode_id,
                    error = %e,
                    "the record's last reply does not decode; a retry of its step will be refused"
                );
                Vec::new()
            }
        }
    }

    /// A resume token for `record`, when resume tokens are enabled.
    pub fn resume_token(&self, record: &SessionRecord) -> Vec<u8> {
        self.signer
            .as_ref()
            .map(|s| s.sign(record))
            .unwrap_or_default()
    }

    /// Mirrors a new episode to the store. Refuses an id the store already holds.
    pub async fn mirror_start(&self, record: &SessionRecord) -> Result<()> {
        let Some(remote) = &self.remote else {
            return Ok(());
        };
        match remote.create(record).await {
            Ok(true) => Ok(()),
            Ok(false) => Err(ServiceError::EpisodeExists {
                episode_id: record.episode_id.clone(),
            }),
            Err(e) => {
                store_warning(&e, &record.episode_id);
                Ok(())
            }
        }
    }

    /// Mirrors a continued episode to the store, overwriting what is there.
    pub async fn mirror_put(&self, record: &SessionRecord) {
        if let Some(remote) = &self.remote {
            if let Err(e) = remote.put(record).await {
                store_warning(&e, &record.episode_id);
            }
        }
    }

    /// Mirrors a step (before its reply is sent). [`Mirrored::Stale`] when the store holds
    /// other progress than this replica (the step must be redone from the store),
    /// [`Mirrored::Ended`] when the episode was ended elsewhere.
    async fn mirror_step(&self, previous_steps: u32, record: &SessionRecord) -> Mirrored {
        let Some(remote) = &self.remote else {
            return Mirrored::Stored;
        };
        match remote.step(previous_steps, record).await {
            Ok(StepWrite::Written) => Mirrored::Stored,
            Ok(StepWrite::Ended) => Mirrored::Ended,
            Ok(StepWrite::Conflict { stored_steps }) => {
                metrics::session_store_conflict();
                tracing::warn!(
                    episode_id = %record.episode_id,
                    local_steps = previous_steps,
                    stored_steps,
                    "stale local session: another replica advanced this episode; rebuilding it \
                     from the session store"
                );
                Mirrored::Stale
            }
            Err(e) => {
                store_warning(&e, &record.episode_id);
                Mirrored::Stored
            }
        }
    }

    /// Forgets an ended episode in the store.
    pub async fn forget(&self, episode_id: &str) {
        if let Some(remote) = &self.remote {
            if let Err(e) = remote.delete(episode_id).await {
                store_warning(&e, episode_id);
            }
        }
    }

    /// Ends an episode that this replica does not hold but the store does (it moved here only
    /// to be ended). Returns its step count; the local NOT_FOUND when the store answered that
    /// it is not there; UNAVAILABLE when the store could not be asked, or could not record the
    /// end (the store is then the only copy, and an end it missed would let the episode go on).
    pub async fn end_remote(&self, episode_id: &str, not_found: ServiceError) -> Result<u32> {
        let Some(remote) = &self.remote else {
            return Err(not_found);
        };
        // Ended here (a retried EndEpisode whose reply was lost): the answer needs no store.
        if self.ended_here(episode_id) {
            return Err(not_found);
        }
        let record = match remote.load(episode_id).await {
            Ok(Some(record)) => record,
            Ok(None) => return Err(not_found),
            Err(e) => return Err(refused_for_store(&e, episode_id)),
        };
        remote
            .delete(episode_id)
            .await
            .map_err(|e| refused_for_store(&e, episode_id))?;
        Ok(record.steps)
    }

    /// True when this replica recently ended the episode on purpose (not evicted for memory
    /// or idleness), so the store need not be asked about it.
    fn ended_here(&self, episode_id: &str) -> bool {
        matches!(
            self.sessions.recently_ended(episode_id),
            Some(EndReason::Ended | EndReason::StreamClosed | EndReason::Lifetime)
        )
    }

    /// Checks that a record can continue here: same model, sane state and tokens, within
    /// its lifetime.
    fn check_record(&self, record: &SessionRecord, field: &str) -> Result<()> {
        let d = self.backend.description();
        if record.model_checksum != d.checksum {
            return Err(ServiceError::Incompatible {
                field: field.to_string(),
                message: format!(
                    "episode {:?} was run by the model with weights checksum {}, but this \
                     replica serves {}; continue it on a replica with that model, or start it \
                     again",
                    record.episode_id, record.model_checksum, d.checksum
                ),
            });
        }
        if record.state.len() != d.hidden_size || record.state.iter().any(|x| !x.is_finite()) {
            return Err(ServiceError::invalid(
                field,
                format!(
                    "expected a finite state of {} floats, got {}",
                    d.hidden_size,
                    record.state.len()
                ),
            ));
        }
        crate::sessions::validate_episode_id(&record.episode_id)?;
        let max_steps = self.sessions.limits().max_steps;
        if record.steps >= max_steps {
            // It could only ever answer FAILED_PRECONDITION: don't take a session for it.
            return Err(ServiceError::FailedPrecondition {
                episode_id: record.episode_id.clone(),
                message: format!(
                    "it has taken {} steps, the limit of {max_steps} steps per episode;                      start a new one",
                    record.steps
                ),
            });
        }
        self.backend
            .check_token_ids(&record.token_ids)
            .map_err(|e| ServiceError::invalid(field, e.to_string()))?;
        let age_ms = now_unix_ms().saturating_sub(record.created_unix_ms);
        if age_ms as f64 / 1e3 > self.sessions.limits().max_lifetime.as_secs_f64() {
            return Err(ServiceError::EpisodeNotFound {
                episode_id: record.episode_id.clone(),
                reason: format!(
                    "it started {:.0} s ago, past the maximum lifetime of {:.0} s",
                    age_ms as f64 / 1e3,
                    self.sessions.limits().max_lifetime.as_secs_f64()
                ),
                gone: Gone::Evicted,
            });
        }
        Ok(())
    }

    /// Rebuilds a session from its record: re-encodes the instruction, restores s_t.
    pub async fn restore(&self, record: SessionRecord, source: Source) -> Result<()> {
        let field = match source {
            Source::Store => "session store record",
            Source::Token => crate::resume::FIELD,
        };
        self.check_record(&record, field)?;
        // Room for the session, held while the instruction is re-encoded.
        let reservation = match self.sessions.reserve(
            Some(&record.episode_id),
            self.backend.session_bytes_for(record.token_ids.len()),
        ) {
            Ok(r) => r,
            // A concurrent call rebuilt it first: use that one.
            Err(ServiceError::EpisodeExists { .. }) if source == Source::Store => return Ok(()),
            Err(e) => return Err(e),
        };
        let encoded = self.engine.encode(record.token_ids.clone()).await?;
        let last_reply = self.kept_reply(&record);
        let opened = self.sessions.open(
            reservation,
            Some(record.episode_id.clone()),
            encoded.instruction,
            record.state,
            encoded.memory_bytes,
            Resumed {
                steps: record.steps,
                created_unix_ms: record.created_unix_ms,
                last_reply,
            },
        );
        match opened {
            Ok(_) => {}
            // A concurrent call rebuilt it first: use that one.
            Err(ServiceError::EpisodeExists { .. }) if source == Source::Store => {}
            Err(e) => return Err(e),
        }
        metrics::session_restored(source.label());
        tracing::info!(
            episode_id = %record.episode_id,
            steps = record.steps,
            source = source.label(),
            "session rebuilt on this replica"
        );
        Ok(())
    }

    /// Checks out a session for step number `step` (0: unchecked; see
    /// [`crate::sessions::SessionStore::checkout_step`]); on a miss, rebuilds it from the
    /// session store when there is one. NOT_FOUND only when the store answered that the
    /// episode is not there (or ended); UNAVAILABLE when it could not be asked, before
    /// anything was computed, so the client's retry of the same step number is safe.
    pub async fn checkout_or_restore(
        &self,
        episode_id: &str,
        step: u32,
    ) -> Result<StepSlot<Instruction>> {
        let not_found = match self.sessions.checkout_step(episode_id, step) {
            Ok(c) => return Ok(c),
            Err(e @ ServiceError::EpisodeNotFound { .. }) => e,
            Err(e) => return Err(e),
        };
        let Some(remote) = &self.remote else {
            return Err(not_found);
        };
        // Ended here on purpose: never bring it back.
        if self.ended_here(episode_id) {
            return Err(not_found);
        }
        match remote.load(episode_id).await {
            Ok(Some(record)) => {
                self.restore(record, Source::Store).await?;
                self.sessions.checkout_step(episode_id, step)
            }
            Ok(None) => Err(not_found),
            Err(e) => Err(refused_for_store(&e, episode_id)),
        }
    }

    /// Verifies a resume token: integrity first, then that it fits this replica.
    pub fn open_token(&self, token: &[u8]) -> Result<SessionRecord> {
        let Some(signer) = &self.signer else {
            return Err(ServiceError::Incompatible {
                field: crate::resume::FIELD.into(),
                message: "this server has no --resume-secret, so it accepts no resume tokens; \
                          configure the same secret on every replica"
                    .into(),
            });
        };
        let (record, _issued) = signer.verify(token)?;
        Ok(record)
    }
}
