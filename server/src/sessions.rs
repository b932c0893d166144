//! Per-episode sessions: the encoded instruction, the recurrent state s_t and the step count,
//! with the limits (capacity, idle TTL, lifetime, steps) and a reaper that evicts idle and
//! expired sessions.
//!
//! A session has at most one step in flight: [`SessionStore::checkout`] marks it busy and
//! returns a [`Checkout`] guard; [`Checkout::commit`] stores the new state and counts the
//! step, and dropping the guard without committing (an error, a cancelled call) leaves the
//! session exactly as it was. The store never calls the model.
//!
//! A session also keeps the encoded reply of its last answered step, so that a retry of that
//! step ([`SessionStore::checkout_step`] with the step's number) gets the same reply again
//! instead of advancing the episode a second time.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use rand::Rng;

use crate::error::{Gone, Result, ServiceError};
use crate::metrics;

/// Longest client-chosen episode id, bytes.
pub const MAX_EPISODE_ID_BYTES: usize = 128;

/// How many recently ended episodes are remembered to explain a NOT_FOUND.
const RECENTLY_ENDED: usize = 4096;

/// Session limits.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Most concurrent sessions; more StartEpisode calls get RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Most bytes the open sessions (and those being started) may hold together; a session
    /// that would pass it gets RESOURCE_EXHAUSTED.
    pub max_memory_bytes: usize,
    /// A session unused for longer is evicted.
    pub idle_ttl: Duration,
    /// A session older than this is evicted.
    pub max_lifetime: Duration,
    /// Most steps per episode; the next step gets FAILED_PRECONDITION.
    pub max_steps: u32,
}

/// Why a session ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndReason {
    /// EndEpisode was called.
    Ended,
    /// The Episode stream that owned it closed.
    StreamClosed,
    /// Unused for longer than the idle TTL.
    Idle,
    /// Older than the maximum lifetime.
    Lifetime,
    /// The server shut down.
    Shutdown,
    /// The local copy was stale (another replica advanced the episode) and was dropped.
    Stale,
}

impl EndReason {
    /// Stable label for logs and metrics.
    pub fn label(self) -> &'static str {
        match self {
            Self::Ended => "ended",
            Self::StreamClosed => "stream_closed",
            Self::Idle => "idle_ttl",
            Self::Lifetime => "max_lifetime",
            Self::Shutdown => "shutdown",
            Self::Stale => "stale",
        }
    }

    /// What a NOT_FOUND says of an episode that ended this way.
    fn gone(self) -> Gone {
        match self {
            Self::Ended | Self::StreamClosed => Gone::Ended,
            Self::Idle | Self::Lifetime | Self::Shutdown | Self::Stale => Gone::Evicted,
        }
    }

    fn explain(self) -> &'static str {
        match self {
            Self::Ended => "it was ended",
            Self::StreamClosed => "its stream closed",
            Self::Idle => "it was evicted after the idle TTL",
            Self::Lifetime => "it was evicted after the maximum lifetime",
            Self::Shutdown => "the server is shutting down",
            Self::Stale => "another replica advanced it",
        }
    }
}

struct Entry<I> {
    instruction: Arc<I>,
    state: Vec<f32>,
    steps: u32,
    created: Instant,
    created_unix_ms: u64,
    last_used: Instant,
    in_flight: bool,
    memory_bytes: usize,
    /// The encoded reply of step `steps` (empty before the first step).
    last_reply: Arc<[u8]>,
    /// Distinguishes this session from an earlier one with the same id, so a step still in
    /// flight when its episode ended never writes into a later session of that id.
    generation: u64,
}

struct Inner<I> {
    entries: HashMap<String, Entry<I>>,
    next_generation: u64,
    ended: HashMap<String, EndReason>,
    ended_order: VecDeque<String>,
    memory_bytes: usize,
    /// Bytes and sessions held by reservations (sessions being started).
    reserved_bytes: usize,
    reserved_sessions: usize,
}

impl<I> Inner<I> {
    fn remember_end(&mut self, id: String, reason: EndReason) {
        if self.ended.insert(id.clone(), reason).is_none() {
            self.ended_order.push_back(id);
        }
        while self.ended_order.len() > RECENTLY_ENDED {
            if let Some(old) = self.ended_order.pop_front() {
                self.ended.remove(&old);
            }
        }
    }

    fn not_found(&self, id: &str) -> ServiceError {
        let (reason, gone) = match self.ended.get(id) {
            Some(r) => (r.explain().to_string(), r.gone()),
            None => (
                "no such episode was started (or it ended long ago)".to_string(),
                Gone::Unknown,
            ),
        };
        ServiceError::EpisodeNotFound {
            episode_id: id.to_string(),
            reason,
            gone,
        }
    }
}

/// The store of open sessions. `I` is the model's encoded instruction.
pub struct SessionStore<I> {
    inner: Mutex<Inner<I>>,
    limits: Limits,
    closing: AtomicBool,
    active: Arc<AtomicUsize>,
}

/// Room for one session being started: counts against both limits from
/// [`SessionStore::reserve`] until [`SessionStore::open`] turns it into the session, or until it
/// is dropped (the start failed), which gives the room back.
pub struct Reservation<I> {
    store: Arc<SessionStore<I>>,
    bytes: usize,
    held: bool,
}

impl<I> Reservation<I> {
    /// The bytes reserved.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

impl<I> Drop for Reservation<I> {
    fn drop(&mut self) {
        if self.held {
            let mut inner = self.store.lock();
            inner.reserved_bytes -= self.bytes;
            inner.reserved_sessions -= 1;
        }
    }
}

/// What a step needs from its session, plus the right to update it.
pub struct Checkout<I> {
    store: Arc<SessionStore<I>>,
    episode_id: String,
    instruction: Arc<I>,
    state: Vec<f32>,
    step: u32,
    created_unix_ms: u64,
    generation: u64,
    done: bool,
}

impl<I> Checkout<I> {
    /// The episode id.
    pub fn episode_id(&self) -> &str {
        &self.episode_id
    }
    /// The encoded instruction.
    pub fn instruction(&self) -> &Arc<I> {
        &self.instruction
    }
    /// The current state s_t.
    pub fn state(&self) -> &[f32] {
        &self.state
    }
    /// The number this step will have once committed (from 1).
    pub fn step(&self) -> u32 {
        self.step
    }
    /// When the episode started, Unix milliseconds.
    pub fn created_unix_ms(&self) -> u64 {
        self.created_unix_ms
    }
    /// Stores s_{t+1}, counts the step and frees the session for the next one.
    pub fn commit(self, new_state: Vec<f32>) {
        self.commit_with_reply(new_state, Arc::from(Vec::new()));
    }

    /// Like [`Checkout::commit`], keeping `reply` (the encoded reply of this step) for a retry
    /// of the step; its bytes count as the session's memory.
    pub fn commit_with_reply(mut self, new_state: Vec<f32>, reply: Arc<[u8]>) {
        self.done = true;
        let mut inner = self.store.lock();
        let inner = &mut *inner;
        if let Some(entry) = inner
            .entries
            .get_mut(&self.episode_id)
            .filter(|e| e.generation == self.generation)
        {
            let (old, new) = (entry.last_reply.len(), reply.len());
            entry.memory_bytes = entry.memory_bytes + new - old;
            inner.memory_bytes = inner.memory_bytes + new - old;
            entry.state = new_state;
            entry.steps = self.step;
            entry.last_reply = reply;
            entry.in_flight = false;
            entry.last_used = Instant::now();
            if new != old {
                metrics::session_memory(inner.memory_bytes);
            }
        }
    }
}

impl<I> Drop for Checkout<I> {
    fn drop(&mut self) {
        if !self.done {
            let mut inner = self.store.lock();
            if let Some(entry) = inner
                .entries
                .get_mut(&self.episode_id)
                .filter(|e| e.generation == self.generation)
            {
                entry.in_flight = false;
            }
        }
    }
}

/// Where a continued episode stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Resumed {
    /// Steps already taken.
    pub steps: u32,
    /// When the episode started, Unix milliseconds.
    pub created_unix_ms: u64,
    /// The encoded reply of step `steps`, when known (empty otherwise).
    pub last_reply: Vec<u8>,
}

impl Resumed {
    /// A new episode, started now.
    pub fn new_episode() -> Self {
        Self {
            steps: 0,
            created_unix_ms: crate::record::now_unix_ms(),
            last_reply: Vec::new(),
        }
    }
}

/// What a step with a step number gets from its session.
pub enum StepSlot<I> {
    /// Take the step: the session is checked out for it.
    Run(Checkout<I>),
    /// The step is the last answered one (a retry): its recorded reply, to send again.
    Replay(Arc<[u8]>),
}

/// A session's summary, for EndEpisode and logs.
#[derive(Debug, Clone, PartialEq)]
pub struct Ended {
    /// Steps taken.
    pub steps: u32,
    /// How long it lived.
    pub age: Duration,
}

impl<I> SessionStore<I> {
    /// An empty store with these limits.
    pub fn new(limits: Limits) -> Self {
        Self {
            inner: Mutex::new(Inner {
                entries: HashMap::new(),
                next_generation: 0,
                ended: HashMap::new(),
                ended_order: VecDeque::new(),
                memory_bytes: 0,
                reserved_bytes: 0,
                reserved_sessions: 0,
            }),
            limits,
            closing: AtomicBool::new(false),
            active: Arc::new(AtomicUsize::new(0)),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner<I>> {
        // A panic while holding the lock cannot leave the map inconsistent (every update is
        // a single insert/remove/field write), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The limits.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// A shared counter of open sessions (the batcher reads it to know when every episode
    /// has a step queued).
    pub fn active_counter(&self) -> Arc<AtomicUsize> {
        self.active.clone()
    }

    /// Open sessions.
    pub fn len(&self) -> usize {
        self.lock().entries.len()
    }

    /// True when no session is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Memory held by the open sessions, bytes.
    pub fn memory_bytes(&self) -> usize {
        self.lock().memory_bytes
    }

    /// Refuse new episodes from now on (shutdown).
    pub fn close(&self) {
        self.closing.store(true, Ordering::SeqCst);
    }

    /// True once [`SessionStore::close`] was called.
    pub fn is_closing(&self) -> bool {
        self.closing.load(Ordering::SeqCst)
    }

    /// Bytes a session holds besides its instruction and its state: its slot in the session
    /// map (the id's `String` and the entry, stored inline) and the id's text.
    pub fn bookkeeping_bytes(episode_id: &str) -> usize {
        Self::bookkeeping_bytes_for_id_len(episode_id.len())
    }

    fn bookkeeping_bytes_for_id_len(id_len: usize) -> usize {
        std::mem::size_of::<(String, Entry<I>)>() + 1 + id_len
    }

    /// Checks, before the request is tokenized, that a new episode with this client-chosen id
    /// (or none) could be admitted: not closing, a valid and unused id, a free session slot.
    /// The memory budget is checked by [`SessionStore::reserve`], once the size is known.
    pub fn admit(&self, episode_id: Option<&str>) -> Result<()> {
        if self.is_closing() {
            return Err(ServiceError::Unavailable(
                "the server is shutting down and accepts no new episodes; retry on another replica"
                    .into(),
            ));
        }
        if let Some(id) = episode_id {
            validate_episode_id(id)?;
        }
        let inner = self.lock();
        if let Some(id) = episode_id {
            if inner.entries.contains_key(id) {
                return Err(ServiceError::EpisodeExists {
                    episode_id: id.to_string(),
                });
            }
        }
        if inner.entries.len() + inner.reserved_sessions >= self.limits.max_sessions
            && self.expired(&inner, Instant::now()).is_empty()
        {
            return Err(capacity_error(self.limits.max_sessions));
        }
        Ok(())
    }

    /// Reserves room for a new session whose instruction and state will hold `bytes` (the
    /// store adds its bookkeeping, for a server-assigned id when `episode_id` is `None`), with
    /// this client-chosen id (or none), before the (costly) instruction encoding. Refuses when closing, for a bad
    /// or duplicate id, or when either limit would be passed (after evicting the sessions past
    /// their idle TTL or lifetime, if that makes enough room).
    pub fn reserve(
        self: &Arc<Self>,
        episode_id: Option<&str>,
        bytes: usize,
    ) -> Result<Reservation<I>> {
        self.admit(episode_id)?;
        let bytes = bytes
            + Self::bookkeeping_bytes_for_id_len(episode_id.map_or(NEW_EPISODE_ID_BYTES, str::len));
        let mut inner = self.lock();
        if let Some(id) = episode_id {
            if inner.entries.contains_key(id) {
                return Err(ServiceError::EpisodeExists {
                    episode_id: id.to_string(),
                });
            }
        }
        self.make_room(&mut inner, bytes)?;
        inner.reserved_bytes += bytes;
        inner.reserved_sessions += 1;
        Ok(Reservation {
            store: self.clone(),
            bytes,
            held: true,
        })
    }

    /// Checks that one more session of `bytes` fits both limits, next to the open sessions and
    /// the reservations; when it does not, evicts the sessions past their idle TTL or lifetime
    /// if (and only if) that makes enough room. A refusal changes nothing.
    fn make_room(&self, inner: &mut Inner<I>, bytes: usize) -> Result<()> {
        let fits = |inner: &Inner<I>, freed_sessions: usize, freed_bytes: usize| {
            let sessions = inner.entries.len() + inner.reserved_sessions - freed_sessions;
            let used = inner.memory_bytes + inner.reserved_bytes - freed_bytes;
            (
                sessions < self.limits.max_sessions,
                used.saturating_add(bytes) <= self.limits.max_memory_bytes,
            )
        };
        let (count_ok, memory_ok) = fits(inner, 0, 0);
        if count_ok && memory_ok {
            return Ok(());
        }
        let expired = self.expired(inner, Instant::now());
        let freed_bytes: usize = expired
            .iter()
            .filter_map(|(id, _)| inner.entries.get(id))
            .map(|e| e.memory_bytes)
            .sum();
        if fits(inner, expired.len(), freed_bytes) == (true, true) {
            for (id, reason) in expired {
                if let Some(entry) = inner.entries.remove(&id) {
                    let ended = self.finish(inner, &id, entry, reason);
                    tracing::info!(
                        episode_id = %id,
                        reason = reason.label(),
                        steps = ended.steps,
                        age_s = ended.age.as_secs_f64(),
                        "session evicted early to make room for a new episode"
                    );
                }
            }
            return Ok(());
        }
        if !count_ok {
            return Err(capacity_error(self.limits.max_sessions));
        }
        Err(memory_error(
            bytes,
            inner.memory_bytes,
            inner.entries.len(),
            inner.reserved_bytes,
            inner.reserved_sessions,
            self.limits.max_memory_bytes,
        ))
    }

    /// Opens a session; assigns an id when `episode_id` is `None` (tests and tools: the
    /// service reserves first and calls [`SessionStore::open`]). Returns the id.
    pub fn insert(
        self: &Arc<Self>,
        episode_id: Option<String>,
        instruction: Arc<I>,
        initial_state: Vec<f32>,
        memory_bytes: usize,
    ) -> Result<String> {
        let bytes = memory_bytes + initial_state.capacity() * std::mem::size_of::<f32>();
        let reservation = self.reserve(episode_id.as_deref(), bytes)?;
        self.open(
            reservation,
            episode_id,
            instruction,
            initial_state,
            memory_bytes,
            Resumed::new_episode(),
        )
    }

    /// Opens a session in the room `reservation` holds; `memory_bytes` is what its instruction
    /// holds (the state and the bookkeeping are added here). For an episode continued from
    /// elsewhere (the session store or a resume token), `state` is s_t after `resumed.steps`
    /// steps. Returns the id. Should the session turn out larger than reserved, the difference
    /// must fit the budget too.
    pub fn open(
        &self,
        reservation: Reservation<I>,
        episode_id: Option<String>,
        instruction: Arc<I>,
        initial_state: Vec<f32>,
        memory_bytes: usize,
        resumed: Resumed,
    ) -> Result<String> {
        let mut reservation = reservation;
        debug_assert!(std::ptr::eq(Arc::as_ptr(&reservation.store), self));
        if self.is_closing() {
            return Err(ServiceError::Unavailable(
                "the server is shutting down and accepts no new episodes; retry on another replica"
                    .into(),
            ));
        }
        let mut inner = self.lock();
        let id = match episode_id {
            Some(id) => {
                validate_episode_id(&id)?;
                if inner.entries.contains_key(&id) {
                    return Err(ServiceError::EpisodeExists { episode_id: id });
                }
                id
            }
            None => loop {
                let id = new_episode_id();
                if !inner.entries.contains_key(&id) {
                    break id;
                }
            },
        };
        let last_reply: Arc<[u8]> = Arc::from(resumed.last_reply);
        let memory_bytes = memory_bytes
            + initial_state.capacity() * std::mem::size_of::<f32>()
            + Self::bookkeeping_bytes(&id)
            + last_reply.len();
        // The reservation becomes the session: give its room back and take the real size.
        inner.reserved_bytes -= reservation.bytes;
        inner.reserved_sessions -= 1;
        reservation.held = false;
        self.make_room(&mut inner, memory_bytes)?;
        let now = Instant::now();
        let age = Duration::from_millis(
            crate::record::now_unix_ms().saturating_sub(resumed.created_unix_ms),
        );
        let created = now.checked_sub(age).unwrap_or(now);
        inner.ended.remove(&id);
        inner.memory_bytes += memory_bytes;
        let generation = inner.next_generation;
        inner.next_generation += 1;
        inner.entries.insert(
            id.clone(),
            Entry {
                instruction,
                state: initial_state,
                steps: resumed.steps,
                created,
                created_unix_ms: resumed.created_unix_ms,
                last_used: now,
                in_flight: false,
                memory_bytes,
                last_reply,
                generation,
            },
        );
        let n = inner.entries.len();
        self.active.store(n, Ordering::SeqCst);
        metrics::session_started(n, inner.memory_bytes);
        Ok(id)
    }

    /// Marks the session busy for one step and hands out what the step needs.
    pub fn checkout(self: &Arc<Self>, episode_id: &str) -> Result<Checkout<I>> {
        match self.checkout_step(episode_id, 0)? {
            StepSlot::Run(c) => Ok(c),
            StepSlot::Replay(_) => unreachable!("step 0 is never a retry"),
        }
    }

    /// Like [`SessionStore::checkout`] for a step that says which number it is (`step`, from
    /// 1; 0 = unchecked): the next step is checked out; the last answered step (a retry
    /// after a lost reply) gets its recorded reply, and the session is left as it is; any
    /// other number is FAILED_PRECONDITION naming both numbers.
    pub fn checkout_step(self: &Arc<Self>, episode_id: &str, step: u32) -> Result<StepSlot<I>> {
        let mut inner = self.lock();
        let Some(entry) = inner.entries.get_mut(episode_id) else {
            return Err(inner.not_found(episode_id));
        };
        let answered = entry.steps;
        if step != 0 && step != answered + 1 {
            if step == answered && !entry.last_reply.is_empty() {
                entry.last_used = Instant::now();
                return Ok(StepSlot::Replay(entry.last_reply.clone()));
            }
            let message = if step == answered {
                format!(
                    "step {step} was already answered, but its reply is not kept here (the \
                     session came from a record written before replies were kept); send step \
                     {} to go on",
                    answered + 1
                )
            } else {
                format!(
                    "step {step} does not follow: {answered} steps have been answered, so \
                     expected step {} (the next one){}",
                    answered + 1,
                    if answered > 0 {
                        format!(" or {answered} (a retry of the last one)")
                    } else {
                        String::new()
                    }
                )
            };
            return Err(ServiceError::FailedPrecondition {
                episode_id: episode_id.to_string(),
                message,
            });
        }
        if entry.in_flight {
            return Err(ServiceError::FailedPrecondition {
                episode_id: episode_id.to_string(),
                message: "its previous step is still running; send one step at a time and wait \
                          for each reply"
                    .into(),
            });
        }
        if entry.steps >= self.limits.max_steps {
            return Err(ServiceError::FailedPrecondition {
                episode_id: episode_id.to_string(),
                message: format!(
                    "reached the limit of {} steps per episode; end it and start a new one",
                    self.limits.max_steps
                ),
            });
        }
        entry.in_flight = true;
        entry.last_used = Instant::now();
        Ok(StepSlot::Run(Checkout {
            store: self.clone(),
            episode_id: episode_id.to_string(),
            instruction: entry.instruction.clone(),
            state: entry.state.clone(),
            step: entry.steps + 1,
            created_unix_ms: entry.created_unix_ms,
            generation: entry.generation,
            done: false,
        }))
    }

    /// Why this replica ended the episode recently, if it did.
    pub fn recently_ended(&self, episode_id: &str) -> Option<EndReason> {
        self.lock().ended.get(episode_id).copied()
    }

    /// True when the episode is open here.
    pub fn contains(&self, episode_id: &str) -> bool {
        self.lock().entries.contains_key(episode_id)
    }

    /// Drops a stale local copy (another replica advanced the episode); unlike
    /// [`SessionStore::end`] it is not remembered as ended, so it can be rebuilt.
    pub fn discard(&self, episode_id: &str) {
        let mut inner = self.lock();
        if let Some(entry) = inner.entries.remove(episode_id) {
            self.finish(&mut inner, episode_id, entry, EndReason::Stale);
            inner.ended.remove(episode_id);
        }
    }

    /// Closes a session (a step in flight still completes, its result is discarded).
    pub fn end(&self, episode_id: &str, reason: EndReason) -> Result<Ended> {
        let mut inner = self.lock();
        let Some(entry) = inner.entries.remove(episode_id) else {
            return Err(inner.not_found(episode_id));
        };
        Ok(self.finish(&mut inner, episode_id, entry, reason))
    }

    fn finish(&self, inner: &mut Inner<I>, id: &str, entry: Entry<I>, reason: EndReason) -> Ended {
        inner.memory_bytes -= entry.memory_bytes;
        inner.remember_end(id.to_string(), reason);
        let n = inner.entries.len();
        self.active.store(n, Ordering::SeqCst);
        metrics::session_ended(reason.label(), entry.steps, n, inner.memory_bytes);
        Ended {
            steps: entry.steps,
            age: entry.created.elapsed(),
        }
    }

    /// Evicts the sessions that are idle past the TTL or older than the lifetime, as of
    /// `now`; a session with a step in flight is left for the next pass.
    pub fn reap(&self, now: Instant) -> Vec<(String, EndReason, Ended)> {
        let mut inner = self.lock();
        let expired = self.expired(&inner, now);
        let mut out = Vec::with_capacity(expired.len());
        for (id, reason) in expired {
            if let Some(entry) = inner.entries.remove(&id) {
                let ended = self.finish(&mut inner, &id, entry, reason);
                out.push((id, reason, ended));
            }
        }
        out
    }

    /// The sessions idle past the TTL or older than the lifetime as of `now`, without a step
    /// in flight.
    fn expired(&self, inner: &Inner<I>, now: Instant) -> Vec<(String, EndReason)> {
        inner
            .entries
            .iter()
            .filter(|(_, e)| !e.in_flight)
            .filter_map(|(id, e)| {
                if now.saturating_duration_since(e.created) > self.limits.max_lifetime {
                    Some((id.clone(), EndReason::Lifetime))
                } else if now.saturating_duration_since(e.last_used) > self.limits.idle_ttl {
                    Some((id.clone(), EndReason::Idle))
                } else {
                    None
                }
            })
            .collect()
    }

    /// Ends every session (at shutdown, after the in-flight steps finished).
    pub fn clear(&self, reason: EndReason) -> usize {
        let mut inner = self.lock();
        let ids: Vec<String> = inner.entries.keys().cloned().collect();
        for id in &ids {
            if let Some(entry) = inner.entries.remove(id) {
                self.finish(&mut inner, id, entry, reason);
            }
        }
        ids.len()
    }
}

/// Runs [`SessionStore::reap`] every `interval` until `stop` turns true, logging and
/// counting each eviction.
pub async fn run_reaper<I: Send + Sync + 'static>(
    store: Arc<SessionStore<I>>,
    interval: Duration,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            _ = stop.changed() => {}
        }
        if *stop.borrow() {
            return;
        }
        for (id, reason, ended) in store.reap(Instant::now()) {
            tracing::info!(
                episode_id = %id,
                reason = reason.label(),
                steps = ended.steps,
                age_s = ended.age.as_secs_f64(),
                "session evicted"
            );
        }
    }
}

fn memory_error(
    need: usize,
    held: usize,
    open: usize,
    reserved: usize,
    starting: usize,
    budget: usize,
) -> ServiceError {
    let iec = |b: usize| bytesize::ByteSize(b as u64).display().iec().to_string();
    let starting = if starting > 0 {
        format!(" and {reserved} bytes by {starting} being started")
    } else {
        String::new()
    };
    let advice = if need > budget {
        "this one episode is larger than the whole budget: shorten the instruction or raise \
         --max-session-memory"
    } else {
        "end finished episodes, retry later, or raise --max-session-memory"
    };
    ServiceError::ResourceExhausted(format!(
        "session memory budget reached: the new session needs {need} bytes ({}), and {} of the \
         {budget} bytes ({}) that --max-session-memory allows are in use ({held} bytes held by \
         {open} open sessions{starting}); {advice}",
        iec(need),
        held + reserved,
        iec(budget),
    ))
}

fn capacity_error(max: usize) -> ServiceError {
    ServiceError::ResourceExhausted(format!(
        "session capacity reached: {max} episodes are open (--max-sessions); end finished \
         episodes or retry later"
    ))
}

/// Checks a client-chosen episode id: 1 to 128 printable ASCII characters, no spaces.
pub fn validate_episode_id(id: &str) -> Result<()> {
    if id.is_empty() || id.len() > MAX_EPISODE_ID_BYTES {
        return Err(ServiceError::invalid(
            "episode_id",
            format!(
                "expected 1 to {MAX_EPISODE_ID_BYTES} bytes, got {}",
                id.len()
            ),
        ));
    }
    if let Some(c) = id.chars().find(|c| !c.is_ascii_graphic()) {
        return Err(ServiceError::invalid(
            "episode_id",
            format!("expected printable ASCII without spaces, found {c:?}"),
        ));
    }
    Ok(())
}

/// Length of a server-assigned episode id.
const NEW_EPISODE_ID_BYTES: usize = 35;

/// A fresh server-assigned episode id (`ep-` and 32 hex digits).
pub fn new_episode_id() -> String {
    let v: u128 = rand::rng().random();
    format!("ep-{v:032x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            max_sessions: 2,
            max_memory_bytes: usize::MAX,
            idle_ttl: Duration::from_secs(10),
            max_lifetime: Duration::from_secs(100),
            max_steps: 3,
        }
    }

    fn store() -> Arc<SessionStore<&'static str>> {
        Arc::new(SessionStore::new(limits()))
    }

    #[test]
    fn assigns_ids_and_rejects_duplicates() {
        let s = store();
        let a = s.insert(None, Arc::new("x"), vec![0.0; 4], 100).unwrap();
        assert!(a.starts_with("ep-"));
        s.insert(Some("mine".into()), Arc::new("x"), vec![0.0; 4], 100)
            .unwrap();
        let err = s
            .insert(Some("mine".into()), Arc::new("x"), vec![0.0; 4], 100)
            .unwrap_err();
        assert!(matches!(err, ServiceError::EpisodeExists { .. }), "{err:?}");
        let book = |id: &str| SessionStore::<&'static str>::bookkeeping_bytes(id);
        assert_eq!(s.memory_bytes(), 2 * (100 + 16) + book(&a) + book("mine"));
    }

    #[test]
    fn capacity_is_enforced_and_freed_by_end() {
        let s = store();
        s.insert(Some("a".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        s.insert(Some("b".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        let err = s
            .insert(Some("c".into()), Arc::new("x"), vec![], 0)
            .unwrap_err();
        assert!(matches!(err, ServiceError::ResourceExhausted(_)), "{err:?}");
        assert!(matches!(
            s.reserve(None, 0),
            Err(ServiceError::ResourceExhausted(_))
        ));
        s.end("a", EndReason::Ended).unwrap();
        s.insert(Some("c".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        assert_eq!(s.active_counter().load(Ordering::SeqCst), 2);
    }

    #[test]
    fn one_step_in_flight_and_rollback_on_drop() {
        let s = store();
        s.insert(Some("a".into()), Arc::new("x"), vec![1.0, 2.0], 0)
            .unwrap();
        let c = s.checkout("a").unwrap();
        assert_eq!(c.step(), 1);
        let err = s.checkout("a").err().unwrap();
        assert!(
            matches!(err, ServiceError::FailedPrecondition { .. }),
            "{err:?}"
        );
        drop(c); // failed step: nothing changes
        let c = s.checkout("a").unwrap();
        assert_eq!(c.step(), 1);
        assert_eq!(c.state(), &[1.0, 2.0]);
        c.commit(vec![3.0, 4.0]);
        let c = s.checkout("a").unwrap();
        assert_eq!(c.step(), 2);
        assert_eq!(c.state(), &[3.0, 4.0]);
    }

    #[test]
    fn a_step_of_an_ended_episode_never_touches_a_new_session_with_its_id() {
        let s = store();
        s.insert(Some("a".into()), Arc::new("x"), vec![1.0], 0)
            .unwrap();
        let stale = s.checkout("a").unwrap();
        assert!(s.checkout("a").is_err(), "in flight");
        s.end("a", EndReason::Ended).unwrap();
        s.insert(Some("a".into()), Arc::new("y"), vec![7.0], 0)
            .unwrap();
        let fresh = s.checkout("a").unwrap();
        // The old step finishes after the new session's step started: it changes nothing.
        stale.commit(vec![9.0]);
        assert!(
            s.checkout("a").is_err(),
            "the new session's step is still in flight"
        );
        fresh.commit(vec![8.0]);
        let c = s.checkout("a").unwrap();
        assert_eq!((c.step(), c.state()), (2, &[8.0][..]));
        drop(c);
        // Nor does an old step that fails (drop) free a newer session's in-flight step.
        let stale = {
            s.end("a", EndReason::Ended).unwrap();
            s.insert(Some("a".into()), Arc::new("z"), vec![0.0], 0)
                .unwrap();
            s.checkout("a").unwrap()
        };
        s.end("a", EndReason::Ended).unwrap();
        s.insert(Some("a".into()), Arc::new("w"), vec![0.0], 0)
            .unwrap();
        let fresh = s.checkout("a").unwrap();
        drop(stale);
        assert!(
            s.checkout("a").is_err(),
            "still in flight after the stale drop"
        );
        drop(fresh);
    }

    #[test]
    fn step_limit_gives_failed_precondition() {
        let s = store();
        s.insert(Some("a".into()), Arc::new("x"), vec![0.0], 0)
            .unwrap();
        for _ in 0..3 {
            s.checkout("a").unwrap().commit(vec![0.0]);
        }
        let err = s.checkout("a").err().unwrap();
        assert!(err.to_string().contains("limit of 3 steps"), "{err}");
        assert_eq!(s.end("a", EndReason::Ended).unwrap().steps, 3);
    }

    #[test]
    fn a_retried_step_gets_the_recorded_reply_and_leaves_the_session_as_it_is() {
        let s = store();
        s.insert(Some("a".into()), Arc::new("x"), vec![0.0], 0)
            .unwrap();
        let run = |step| match s.checkout_step("a", step) {
            Ok(StepSlot::Run(c)) => c,
            Ok(StepSlot::Replay(_)) => panic!("step {step}: a replay, expected a run"),
            Err(e) => panic!("step {step}: {e}"),
        };
        // Before any step there is nothing to retry: step 0 and 1 run, others are refused.
        let err = s.checkout_step("a", 2).err().unwrap();
        assert!(
            matches!(err, ServiceError::FailedPrecondition { .. }),
            "{err:?}"
        );
        assert!(
            err.to_string()
                .contains("step 2 does not follow: 0 steps have been answered, so expected step 1"),
            "{err}"
        );
        let before = s.memory_bytes();
        run(1).commit_with_reply(vec![1.0], Arc::from(b"reply-1".to_vec()));
        assert_eq!(
            s.memory_bytes(),
            before + 7,
            "the kept reply counts as memory"
        );
        // A retry of step 1: the same bytes, and nothing advances (the next is still 2).
        for _ in 0..2 {
            let Ok(StepSlot::Replay(r)) = s.checkout_step("a", 1) else {
                panic!("expected a replay");
            };
            assert_eq!(&r[..], b"reply-1");
        }
        let c = run(2);
        assert_eq!((c.step(), c.state()), (2, &[1.0][..]));
        // While step 2 is in flight a retry of step 1 still answers; another step 2 is busy.
        assert!(matches!(s.checkout_step("a", 1), Ok(StepSlot::Replay(_))));
        assert!(s
            .checkout_step("a", 2)
            .err()
            .unwrap()
            .to_string()
            .contains("still running"));
        c.commit_with_reply(vec![2.0], Arc::from(b"r2".to_vec()));
        assert_eq!(s.memory_bytes(), before + 2);
        // Both numbers are named: the one sent and the one expected.
        let err = s.checkout_step("a", 7).err().unwrap().to_string();
        assert!(err.contains("step 7 does not follow: 2 steps have been answered, so expected step 3 (the next one) or 2 (a retry of the last one)"), "{err}");
        let err = s.checkout_step("a", 1).err().unwrap().to_string();
        assert!(err.contains("step 1 does not follow"), "{err}");
        // Step 3 is the limit (max_steps 3); a retry of it still answers after the limit.
        run(3).commit_with_reply(vec![3.0], Arc::from(b"r3".to_vec()));
        assert!(matches!(s.checkout_step("a", 3), Ok(StepSlot::Replay(_))));
        assert!(s
            .checkout_step("a", 0)
            .err()
            .unwrap()
            .to_string()
            .contains("limit of 3 steps"));
        // A session resumed from a record without a reply says why it cannot replay.
        s.open(
            s.reserve(Some("old"), 0).unwrap(),
            Some("old".into()),
            Arc::new("x"),
            vec![0.0],
            0,
            Resumed {
                steps: 2,
                created_unix_ms: crate::record::now_unix_ms(),
                last_reply: Vec::new(),
            },
        )
        .unwrap();
        let err = s.checkout_step("old", 2).err().unwrap().to_string();
        assert!(
            err.contains("step 2 was already answered, but its reply is not kept here"),
            "{err}"
        );
    }

    #[test]
    fn a_missing_episode_says_whether_it_ended_was_evicted_or_is_unknown() {
        let s = store();
        s.insert(Some("done".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        s.insert(Some("idle".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        s.end("done", EndReason::Ended).unwrap();
        s.reap(Instant::now() + Duration::from_secs(11));
        for (id, expected) in [
            ("done", Gone::Ended),
            ("idle", Gone::Evicted),
            ("never", Gone::Unknown),
        ] {
            match s.checkout(id).err() {
                Some(ServiceError::EpisodeNotFound { gone, .. }) => {
                    assert_eq!(gone, expected, "{id}")
                }
                other => panic!("{id}: {other:?}"),
            }
        }
    }

    #[test]
    fn reaper_evicts_idle_and_old_but_not_busy() {
        let s = store();
        s.insert(Some("idle".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        s.insert(Some("busy".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        let busy = s.checkout("busy").unwrap();
        let later = Instant::now() + Duration::from_secs(11);
        let evicted = s.reap(later);
        assert_eq!(evicted.len(), 1);
        assert_eq!(evicted[0].0, "idle");
        assert_eq!(evicted[0].1, EndReason::Idle);
        let err = s.checkout("idle").err().unwrap();
        assert!(err.to_string().contains("idle TTL"), "{err}");
        drop(busy);
        let evicted = s.reap(Instant::now() + Duration::from_secs(101));
        assert_eq!(evicted[0].1, EndReason::Lifetime);
        assert!(s.is_empty());
    }

    #[test]
    fn a_continued_episode_keeps_its_step_count_and_age() {
        let s = store();
        let created = crate::record::now_unix_ms() - 50_000;
        s.open(
            s.reserve(Some("moved"), 0).unwrap(),
            Some("moved".into()),
            Arc::new("x"),
            vec![7.0],
            0,
            Resumed {
                steps: 2,
                created_unix_ms: created,
                last_reply: Vec::new(),
            },
        )
        .unwrap();
        let c = s.checkout("moved").unwrap();
        assert_eq!(c.step(), 3);
        assert_eq!(c.state(), &[7.0]);
        assert_eq!(c.created_unix_ms(), created);
        drop(c);
        // 50 s old with a 100 s lifetime: 51 s from now it is past its lifetime.
        let evicted = s.reap(Instant::now() + Duration::from_secs(51));
        assert_eq!(evicted[0].1, EndReason::Lifetime);
        // A stale copy is dropped without being remembered as ended.
        s.insert(Some("old".into()), Arc::new("x"), vec![], 0)
            .unwrap();
        s.discard("old");
        assert!(!s.contains("old"));
        assert_eq!(s.recently_ended("old"), None);
        assert_eq!(s.recently_ended("moved"), Some(EndReason::Lifetime));
    }

    #[test]
    fn closing_refuses_new_episodes() {
        let s = store();
        s.close();
        let err = s.insert(None, Arc::new("x"), vec![], 0).unwrap_err();
        assert!(matches!(err, ServiceError::Unavailable(_)), "{err:?}");
    }

    #[test]
    fn episode_ids_are_checked() {
        assert!(validate_episode_id("4242_0").is_ok());
        assert!(validate_episode_id("").is_err());
        assert!(validate_episode_id("has space").is_err());
        assert!(validate_episode_id(&"x".repeat(129)).is_err());
    }

    fn budget_store(
        max_memory_bytes: usize,
        idle_ttl: Duration,
    ) -> Arc<SessionStore<&'static str>> {
        Arc::new(SessionStore::new(Limits {
            max_sessions: 100,
            max_memory_bytes,
            idle_ttl,
            ..limits()
        }))
    }

    /// The bytes one session of id `id` with a 4-float state and a 1000-byte instruction holds.
    fn session_bytes(id: &str) -> usize {
        1000 + 16 + SessionStore::<&'static str>::bookkeeping_bytes(id)
    }

    #[test]
    fn the_memory_budget_refuses_a_session_that_would_pass_it_and_changes_nothing() {
        let budget = 3 * session_bytes("a") + 10;
        let s = budget_store(budget, Duration::from_secs(10));
        for id in ["a", "b", "c"] {
            s.insert(Some(id.into()), Arc::new("x"), vec![0.0; 4], 1000)
                .unwrap();
        }
        let before = (s.len(), s.memory_bytes());
        assert_eq!(before.1, 3 * session_bytes("a"));
        let err = s
            .insert(Some("d".into()), Arc::new("x"), vec![0.0; 4], 1000)
            .unwrap_err();
        let ServiceError::ResourceExhausted(message) = &err else {
            panic!("expected RESOURCE_EXHAUSTED, got {err:?}");
        };
        // The message gives the budget and the current use.
        assert!(
            message.contains(&format!("of the {budget} bytes")),
            "{message}"
        );
        assert!(
            message.contains(&format!("{} bytes held by 3 open sessions", before.1)),
            "{message}"
        );
        assert!(message.contains("--max-session-memory"), "{message}");
        assert_eq!((s.len(), s.memory_bytes()), before);
        // The existing sessions still step; ending one makes room.
        s.checkout("a").unwrap().commit(vec![1.0; 4]);
        s.end("b", EndReason::Ended).unwrap();
        s.insert(Some("d".into()), Arc::new("x"), vec![0.0; 4], 1000)
            .unwrap();
        // A session larger than the whole budget says so.
        let err = s.reserve(Some("e"), budget).err().unwrap();
        assert!(
            err.to_string().contains("larger than the whole budget"),
            "{err}"
        );
    }

    #[test]
    fn reservations_count_until_opened_or_dropped() {
        let s = budget_store(2500, Duration::from_secs(10));
        let book = SessionStore::<&'static str>::bookkeeping_bytes;
        let r1 = s.reserve(Some("a"), 1000).unwrap();
        assert_eq!(r1.bytes(), 1000 + book("a"));
        let r2 = s.reserve(Some("b"), 1000).unwrap();
        // Two encodings in flight hold 2000 bytes: a third does not fit.
        let err = s.reserve(Some("c"), 1000).err().unwrap();
        assert!(err.to_string().contains("being started"), "{err}");
        drop(r2); // the start failed: its room comes back
        let r3 = s.reserve(Some("c"), 1000).unwrap();
        s.open(
            r1,
            Some("a".into()),
            Arc::new("x"),
            vec![],
            900,
            Resumed::new_episode(),
        )
        .unwrap();
        // Larger than reserved: the difference must fit too.
        let err = s
            .open(
                r3,
                Some("c".into()),
                Arc::new("x"),
                vec![],
                2000,
                Resumed::new_episode(),
            )
            .unwrap_err();
        assert!(matches!(err, ServiceError::ResourceExhausted(_)), "{err:?}");
        assert_eq!(s.len(), 1);
        assert_eq!(s.memory_bytes(), 900 + book("a"));
        // Nothing is left reserved: the rest of the budget is free.
        let rest = 2500 - s.memory_bytes() - book("z");
        drop(s.reserve(Some("z"), rest).unwrap());
        assert!(s.reserve(Some("z"), rest + 1).is_err());
        // Without an id, the bookkeeping of a server-assigned one is reserved.
        let r = s.reserve(None, 10).unwrap();
        assert_eq!(r.bytes(), 10 + book(&new_episode_id()));
    }

    #[test]
    fn a_start_that_fails_after_reserving_gives_its_room_back() {
        let s = budget_store(10_000, Duration::from_secs(10));
        // Two starts with the same id reserve; the second to open finds the id taken.
        let first = s.reserve(Some("a"), 1000).unwrap();
        let second = s.reserve(Some("a"), 1000).unwrap();
        let resumed = Resumed::new_episode;
        s.open(
            first,
            Some("a".into()),
            Arc::new("x"),
            vec![],
            1000,
            resumed(),
        )
        .unwrap();
        let err = s
            .open(
                second,
                Some("a".into()),
                Arc::new("y"),
                vec![],
                1000,
                resumed(),
            )
            .unwrap_err();
        assert!(matches!(err, ServiceError::EpisodeExists { .. }), "{err:?}");
        // Its reservation is gone: all but the open session's bytes can be reserved again.
        let free = 10_000 - s.memory_bytes() - SessionStore::<&'static str>::bookkeeping_bytes("b");
        drop(s.reserve(Some("b"), free).unwrap());
        // And a closing store refuses at open too, giving the room back.
        let r = s.reserve(Some("c"), 1000).unwrap();
        s.close();
        let err = s
            .open(r, Some("c".into()), Arc::new("z"), vec![], 1000, resumed())
            .unwrap_err();
        assert!(matches!(err, ServiceError::Unavailable(_)), "{err:?}");
        assert_eq!(s.len(), 1);
    }

    #[test]
    fn sessions_past_their_idle_ttl_are_evicted_first_when_that_makes_room() {
        let ttl = Duration::from_millis(50);
        let s = budget_store(2 * session_bytes("a"), ttl);
        s.insert(Some("a".into()), Arc::new("x"), vec![0.0; 4], 1000)
            .unwrap();
        s.insert(Some("b".into()), Arc::new("x"), vec![0.0; 4], 1000)
            .unwrap();
        // Both live: refused, and nothing is evicted.
        assert!(s.reserve(Some("c"), 1000).is_err());
        assert_eq!(s.len(), 2);
        std::thread::sleep(ttl * 2);
        // "a" has a step in flight: never evicted; "b" is idle past the TTL and goes.
        let busy = s.checkout("a").unwrap();
        s.insert(Some("c".into()), Arc::new("x"), vec![0.0; 4], 1000)
            .unwrap();
        assert!(s.contains("a") && s.contains("c") && !s.contains("b"));
        assert_eq!(s.recently_ended("b"), Some(EndReason::Idle));
        drop(busy);
        // When evicting the expired ones would not make enough room, nothing is evicted.
        std::thread::sleep(ttl * 2);
        assert!(s.reserve(None, 3 * session_bytes("a")).is_err());
        assert_eq!(s.len(), 2);
    }
}
