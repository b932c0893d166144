//! The compute engine, the only entrance to the model: cross-session dynamic batching of
//! steps, and the language passes of new and rebuilt sessions. Work is queued through a
//! channel, each item with a oneshot reply and the tracing span of the request that queued
//! it; dedicated compute threads (never the tokio reactor) collect batches and run ONE batched
//! model call per batch, or one language pass.
//!
//! A batch is dispatched as soon as one of these holds:
//! - it has `max_batch_size` steps;
//! - every open episode has a step in it or in a batch being computed (nobody else can send);
//! - `max_queue_delay` has passed since its first step was taken.
//!
//! So a lone episode never waits, and under load the steps of many episodes share a call.
//! Steps whose caller has gone (cancelled, timed out) are dropped before the call; two steps
//! of one episode never share a batch (the later one waits for the next batch). If a batched
//! call fails, its steps are retried one by one so only the faulty step gets the error.
//!
//! Language passes run between step batches; when both wait, the threads take a step batch
//! and the language passes in turn, so neither starves the other. The language passes waiting
//! at that moment (episodes that started together) go in ONE padded call, up to
//! `max_batch_size` of them; if that call fails, they are retried one by one so only the faulty
//! instruction gets the error.
//!
//! The compute threads are watched ([`Batcher::health`]): a model call that panics fails its
//! steps (INTERNAL) and the thread goes on; a thread that dies anyway is counted and can be
//! started again ([`Batcher::revive`]); a thread stuck in one batched call is seen by the time
//! its call has taken. The server's health watcher turns these into the gRPC health status.

use std::collections::{HashSet, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::error::{Result, ServiceError};
use crate::metrics;

pub use crate::step::{Encoded, Observation, StepJob, StepResult};

/// What the compute threads run: one batched model call, or one language pass.
pub trait StepBackend: Send + Sync + 'static {
    /// The encoded instruction kept per session.
    type Instruction: Send + Sync + 'static;
    /// Runs every job in ONE call; one result per job, in order.
    fn step_batch(&self, jobs: &[&StepJob<Self::Instruction>]) -> Result<Vec<StepResult>>;
    /// The language pass over checked token ids (`[CLS] .. [SEP]`).
    fn encode(&self, token_ids: &[u32]) -> Result<Encoded<Self::Instruction>>;
    /// The language passes of several instructions in ONE call; one result per instruction,
    /// in order. The default runs them one by one; a backend that can pad them into one
    /// batched pass overrides it.
    fn encode_batch(&self, batch: &[&[u32]]) -> Result<Vec<Encoded<Self::Instruction>>> {
        batch.iter().map(|ids| self.encode(ids)).collect()
    }
}

/// Batching settings.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchConfig {
    /// Most steps per model call.
    pub max_batch_size: usize,
    /// Longest the first step of a batch waits for others.
    pub max_queue_delay: Duration,
    /// Compute threads (each runs its own batches).
    pub threads: usize,
    /// Most steps waiting; more get RESOURCE_EXHAUSTED.
    pub max_queue: usize,
}

/// A queued step.
struct Pending<I> {
    job: StepJob<I>,
    reply: oneshot::Sender<Result<StepResult>>,
    enqueued: Instant,
    /// The span of the request that queued it, so the compute thread's lines join it.
    span: tracing::Span,
}

/// A queued language pass.
struct PendingEncode<I> {
    token_ids: Vec<u32>,
    reply: oneshot::Sender<Result<Encoded<I>>>,
    span: tracing::Span,
}

/// What goes through the queue.
enum Work<I> {
    Step(Pending<I>),
    Encode(PendingEncode<I>),
}

/// What a compute thread takes off the queue at once.
enum Unit<I> {
    Steps(Vec<Pending<I>>),
    Encodes(Vec<PendingEncode<I>>),
}

struct Queue<I> {
    rx: mpsc::Receiver<Work<I>>,
    deferred: VecDeque<Pending<I>>,
    /// Language passes that arrived while a batch was being collected.
    encodes: VecDeque<PendingEncode<I>>,
    /// True after a language pass: the next unit is a step batch if any step waits.
    steps_turn: bool,
}

struct Counters {
    queued: AtomicUsize,
    computing: AtomicUsize,
    /// Compute threads running their loop.
    alive: AtomicUsize,
    /// Per thread slot: when its current batched call started (ms since `epoch`, plus one),
    /// 0 when it is not in a call.
    busy_since: Vec<AtomicU64>,
    /// Per thread slot: true while a thread runs in it.
    occupied: Vec<AtomicBool>,
    epoch: Instant,
}

impl Counters {
    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64 + 1
    }
}

/// Faults a test can inject into the compute threads (a test hook; nothing sets them in
/// normal operation).
#[derive(Debug, Default)]
pub struct ComputeFaults {
    /// While true, a batched call waits before it runs (a stuck model call), at most 60 s.
    pub stall: AtomicBool,
    /// This many compute threads die (panic outside the model call) at their next batch.
    pub crash: AtomicUsize,
}

/// The compute threads' state, for the health watcher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ComputeHealth {
    /// Threads configured.
    pub threads: usize,
    /// Threads running.
    pub alive: usize,
    /// Running threads in a batched call for longer than the `stall` given to
    /// [`Batcher::health`].
    pub stalled: usize,
}

impl ComputeHealth {
    /// True when at least one thread can take a batch.
    pub fn serving(&self) -> bool {
        self.alive > self.stalled
    }
}

/// Starts a compute thread in a slot (kept so that a dead one can be started again).
type Spawner = dyn Fn(usize) -> std::io::Result<()> + Send + Sync;

/// The handle the service submits steps to. Cloning is cheap; the compute threads stop when
/// every handle is dropped.
pub struct Batcher<I> {
    tx: mpsc::Sender<Work<I>>,
    counters: Arc<Counters>,
    max_queue: usize,
    faults: Arc<ComputeFaults>,
    spawn: Arc<Spawner>,
}

impl<I> Clone for Batcher<I> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            counters: self.counters.clone(),
            max_queue: self.max_queue,
            faults: self.faults.clone(),
            spawn: self.spawn.clone(),
        }
    }
}

/// Marks a thread slot free (and the thread gone) when the thread ends, by return or panic.
struct Alive<'a> {
    counters: &'a Counters,
    slot: usize,
}

impl Drop for Alive<'_> {
    fn drop(&mut self) {
        self.counters.busy_since[self.slot].store(0, Ordering::SeqCst);
        self.counters.alive.fetch_sub(1, Ordering::SeqCst);
        self.counters.occupied[self.slot].store(false, Ordering::SeqCst);
        if std::thread::panicking() {
            tracing::error!(slot = self.slot, "a compute thread died");
        }
    }
}

impl<I: Send + Sync + 'static> Batcher<I> {
    /// Starts the compute threads over `backend`. `active_episodes` is the number of open
    /// sessions (see the module docs).
    pub fn start<B>(
        backend: Arc<B>,
        config: BatchConfig,
        active_episodes: Arc<AtomicUsize>,
    ) -> std::io::Result<Self>
    where
        B: StepBackend<Instruction = I>,
    {
        let (tx, rx) = mpsc::channel();
        let queue = Arc::new(Mutex::new(Queue {
            rx,
            deferred: VecDeque::new(),
            encodes: VecDeque::new(),
            steps_turn: false,
        }));
        let threads = config.threads.max(1);
        let max_queue = config.max_queue;
        let counters = Arc::new(Counters {
            queued: AtomicUsize::new(0),
            computing: AtomicUsize::new(0),
            alive: AtomicUsize::new(0),
            busy_since: (0..threads).map(|_| AtomicU64::new(0)).collect(),
            occupied: (0..threads).map(|_| AtomicBool::new(false)).collect(),
            epoch: Instant::now(),
        });
        let faults = Arc::new(ComputeFaults::default());
        let spawn: Arc<Spawner> = {
            let counters = counters.clone();
            let faults = faults.clone();
            Arc::new(move |slot: usize| {
                let (queue, backend, config) = (queue.clone(), backend.clone(), config.clone());
                let (mine, faults, active) =
                    (counters.clone(), faults.clone(), active_episodes.clone());
                counters.occupied[slot].store(true, Ordering::SeqCst);
                counters.alive.fetch_add(1, Ordering::SeqCst);
                let spawned = std::thread::Builder::new()
                    .name(format!("vln-compute-{slot}"))
                    .spawn(move || {
                        let _alive = Alive {
                            counters: &mine,
                            slot,
                        };
                        compute_loop(&*backend, &queue, &config, &mine, &active, &faults, slot)
                    });
                if let Err(e) = spawned {
                    // The closure never ran: undo what it would have undone.
                    counters.alive.fetch_sub(1, Ordering::SeqCst);
                    counters.occupied[slot].store(false, Ordering::SeqCst);
                    return Err(e);
                }
                Ok(())
            })
        };
        for slot in 0..threads {
            spawn(slot)?;
        }
        Ok(Self {
            tx,
            counters,
            max_queue,
            faults,
            spawn,
        })
    }

    /// The compute threads' state; a thread in one batched call for longer than `stall`
    /// counts as stalled.
    pub fn health(&self, stall: Duration) -> ComputeHealth {
        let c = &*self.counters;
        let now = c.now_ms();
        let stall_ms = stall.as_millis() as u64;
        let stalled = c
            .busy_since
            .iter()
            .map(|b| b.load(Ordering::SeqCst))
            .filter(|&since| since != 0 && now.saturating_sub(since) > stall_ms)
            .count();
        ComputeHealth {
            threads: c.busy_since.len(),
            alive: c.alive.load(Ordering::SeqCst),
            stalled,
        }
    }

    /// Starts a new thread in every slot whose thread died; returns how many were started.
    pub fn revive(&self) -> std::io::Result<usize> {
        let mut started = 0;
        for slot in 0..self.counters.occupied.len() {
            if !self.counters.occupied[slot].load(Ordering::SeqCst) {
                (self.spawn)(slot)?;
                started += 1;
            }
        }
        Ok(started)
    }

    /// The fault-injection switches (a test hook).
    pub fn faults(&self) -> Arc<ComputeFaults> {
        self.faults.clone()
    }

    /// Queues one step and waits for its answer.
    pub async fn run(&self, job: StepJob<I>) -> Result<StepResult> {
        // Check and count in one atomic step, so concurrent callers cannot overshoot the limit.
        let max = self.max_queue;
        if self
            .counters
            .queued
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |q| {
                (q < max).then_some(q + 1)
            })
            .is_err()
        {
            return Err(ServiceError::ResourceExhausted(format!(
                "the step queue is full ({max} steps waiting, --max-queue); retry later"
            )));
        }
        let (reply, rx) = oneshot::channel();
        let pending = Pending {
            job,
            reply,
            enqueued: Instant::now(),
            span: tracing::Span::current(),
        };
        if self.tx.send(Work::Step(pending)).is_err() {
            self.counters.queued.fetch_sub(1, Ordering::Relaxed);
            return Err(stopped());
        }
        rx.await.map_err(|_| stopped())?
    }

    /// Queues the language pass over checked `token_ids` and waits for it. Not held to
    /// `--max-queue`: the sessions' reservations already bound the passes in flight.
    pub async fn encode(&self, token_ids: Vec<u32>) -> Result<Encoded<I>> {
        let (reply, rx) = oneshot::channel();
        let pending = PendingEncode {
            token_ids,
            reply,
            span: tracing::Span::current(),
        };
        if self.tx.send(Work::Encode(pending)).is_err() {
            return Err(stopped());
        }
        rx.await.map_err(|_| stopped())?
    }
}

fn stopped() -> ServiceError {
    ServiceError::Unavailable("the compute backend has stopped".into())
}

fn compute_loop<B: StepBackend>(
    backend: &B,
    queue: &Mutex<Queue<B::Instruction>>,
    config: &BatchConfig,
    counters: &Counters,
    active: &AtomicUsize,
    faults: &ComputeFaults,
    slot: usize,
) {
    loop {
        let unit = {
            let mut q = queue.lock().unwrap_or_else(|p| p.into_inner());
            match collect(&mut q, config, counters, active) {
                Some(unit) => unit,
                None => return,
            }
        };
        if let Unit::Steps(batch) = &unit {
            counters.queued.fetch_sub(batch.len(), Ordering::Relaxed);
        }
        if faults
            .crash
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
            .is_ok()
        {
            // Test hook: the thread dies with its batch (the callers see UNAVAILABLE).
            panic!("compute thread {slot}: injected crash (test hook)");
        }
        let batch = match unit {
            Unit::Encodes(passes) => {
                // Skip the passes whose caller has gone.
                let passes: Vec<_> = passes
                    .into_iter()
                    .filter(|p| !p.reply.is_closed())
                    .collect();
                if passes.is_empty() {
                    continue;
                }
                counters.busy_since[slot].store(counters.now_ms(), Ordering::SeqCst);
                stall(faults);
                run_encodes(backend, passes);
                counters.busy_since[slot].store(0, Ordering::SeqCst);
                continue;
            }
            Unit::Steps(batch) => batch,
        };
        // Skip the steps whose caller has gone.
        let batch: Vec<Pending<B::Instruction>> =
            batch.into_iter().filter(|p| !p.reply.is_closed()).collect();
        if batch.is_empty() {
            continue;
        }
        counters.computing.fetch_add(batch.len(), Ordering::SeqCst);
        counters.busy_since[slot].store(counters.now_ms(), Ordering::SeqCst);
        stall(faults);
        run_batch(backend, batch, counters);
        counters.busy_since[slot].store(0, Ordering::SeqCst);
    }
}

/// Test hook: while `faults.stall` is set, a model call waits (a stuck call), at most 60 s.
fn stall(faults: &ComputeFaults) {
    let stall_until = Instant::now() + Duration::from_secs(60);
    while faults.stall.load(Ordering::SeqCst) && Instant::now() < stall_until {
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Runs a panicking model call as an INTERNAL error instead of a dead thread.
fn guarded<R>(what: &str, call: impl FnOnce() -> Result<R>) -> Result<R> {
    catch_unwind(AssertUnwindSafe(call)).unwrap_or_else(|panic| {
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic".into());
        tracing::error!(panic = %message, "the model panicked in {what}");
        Err(ServiceError::Internal(format!(
            "the model panicked: {message}"
        )))
    })
}

/// The waiting language passes in one batched call (one alone: the single pass); each
/// answer is sent in the span of the request that asked for it.
fn run_encodes<B: StepBackend>(backend: &B, passes: Vec<PendingEncode<B::Instruction>>) {
    let started = Instant::now();
    let span = tracing::debug_span!("language batch", passes = passes.len());
    for p in &passes {
        span.follows_from(&p.span);
    }
    let entered = span.enter();
    metrics::language_batch_size(passes.len());
    let single = |p: &PendingEncode<B::Instruction>| {
        guarded("a language pass", || backend.encode(&p.token_ids))
    };
    let results: Vec<Result<Encoded<B::Instruction>>> = match passes.as_slice() {
        [one] => vec![single(one)],
        _ => {
            let ids: Vec<&[u32]> = passes.iter().map(|p| p.token_ids.as_slice()).collect();
            match guarded("a batched language pass", || backend.encode_batch(&ids)) {
                Ok(all) if all.len() == passes.len() => all.into_iter().map(Ok).collect(),
                // A failed (or malformed) batched pass: one by one, so only the faulty
                // instruction gets its error.
                _ => passes.iter().map(single).collect(),
            }
        }
    };
    let compute = started.elapsed();
    drop(entered);
    let size = passes.len();
    for (p, encoded) in passes.into_iter().zip(results) {
        p.span.in_scope(|| {
            tracing::debug!(
                tokens = p.token_ids.len(),
                batch = size,
                compute_us = compute.as_micros() as u64,
                ok = encoded.is_ok(),
                "language pass"
            );
        });
        // The caller may have gone meanwhile; nothing to do then.
        let _ = p.reply.send(encoded);
    }
}

/// Takes the language passes waiting now (at most `max`): those set aside while a batch was
/// collected, then any already in the channel. A step met in the channel keeps its place at
/// the head of the next batch (with the deferred steps, which go first).
fn take_encodes<I>(q: &mut Queue<I>, max: usize) -> Vec<PendingEncode<I>> {
    let mut passes: Vec<PendingEncode<I>> = Vec::new();
    while passes.len() < max {
        match q.encodes.pop_front() {
            Some(e) => passes.push(e),
            None => break,
        }
    }
    while passes.len() < max {
        match q.rx.try_recv() {
            Ok(Work::Encode(e)) => passes.push(e),
            Ok(Work::Step(p)) => q.deferred.push_back(p),
            Err(_) => break,
        }
    }
    passes
}

/// One batched model call; a panic in the model fails the call (INTERNAL) instead of the
/// thread.
fn guarded_step<B: StepBackend>(
    backend: &B,
    jobs: &[&StepJob<B::Instruction>],
) -> Result<Vec<StepResult>> {
    guarded("a batched call", || backend.step_batch(jobs))
}

/// Takes the next unit off the queue: a language pass, or a batch of steps; `None` once every
/// sender is gone and the queue drained.
fn collect<I>(
    q: &mut Queue<I>,
    config: &BatchConfig,
    counters: &Counters,
    active: &AtomicUsize,
) -> Option<Unit<I>> {
    let max = config.max_batch_size.max(1);
    // Language passes that waited go first, unless some just ran.
    if !q.steps_turn && !q.encodes.is_empty() {
        q.steps_turn = true;
        return Some(Unit::Encodes(take_encodes(q, max)));
    }
    q.steps_turn = false;
    let mut batch: Vec<Pending<I>> = Vec::with_capacity(max);
    let mut episodes: HashSet<String> = HashSet::new();

    // Deferred steps first (their episode's previous step went in an earlier batch).
    let mut still_deferred = VecDeque::new();
    while let Some(p) = q.deferred.pop_front() {
        if batch.len() < max && episodes.insert(p.job.episode_id.clone()) {
            batch.push(p);
        } else {
            still_deferred.push_back(p);
        }
    }
    q.deferred = still_deferred;

    if batch.is_empty() {
        // With a language pass waiting, take a step only if one is queued already.
        let first = if q.encodes.is_empty() {
            q.rx.recv().ok()
        } else {
            q.rx.try_recv().ok()
        };
        match first {
            Some(Work::Step(p)) => {
                episodes.insert(p.job.episode_id.clone());
                batch.push(p);
            }
            Some(Work::Encode(e)) => q.encodes.push_back(e),
            None => {}
        }
        if batch.is_empty() {
            if q.encodes.is_empty() {
                // The channel is closed and drained: every sender has gone.
                return None;
            }
            q.steps_turn = true;
            return Some(Unit::Encodes(take_encodes(q, max)));
        }
    }
    let deadline = Instant::now() + config.max_queue_delay;
    while batch.len() < max {
        let next = match q.rx.try_recv() {
            Ok(w) => Some(w),
            Err(TryRecvError::Disconnected) => break,
            Err(TryRecvError::Empty) => {
                let everyone_in = batch.len() + counters.computing.load(Ordering::SeqCst)
                    >= active.load(Ordering::SeqCst);
                let now = Instant::now();
                if everyone_in || now >= deadline {
                    break;
                }
                match q.rx.recv_timeout(deadline - now) {
                    Ok(w) => Some(w),
                    Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
                }
            }
        };
        match next {
            Some(Work::Step(p)) => {
                if episodes.insert(p.job.episode_id.clone()) {
                    batch.push(p);
                } else {
                    q.deferred.push_back(p);
                }
            }
            // It waits for this batch to go (then it goes first).
            Some(Work::Encode(e)) => q.encodes.push_back(e),
            None => {}
        }
    }
    Some(Unit::Steps(batch))
}

fn run_batch<B: StepBackend>(
    backend: &B,
    batch: Vec<Pending<B::Instruction>>,
    counters: &Counters,
) {
    let started = Instant::now();
    // The batch's own lines (a panic, say) link to every request in it.
    let span = tracing::debug_span!("batch", steps = batch.len());
    for p in &batch {
        metrics::queue_wait(started.saturating_duration_since(p.enqueued));
        span.follows_from(&p.span);
    }
    let _entered = span.enter();
    metrics::batch_size(batch.len());
    let jobs: Vec<&StepJob<B::Instruction>> = batch.iter().map(|p| &p.job).collect();
    let outcome = guarded_step(backend, &jobs);
    let compute = started.elapsed();
    metrics::compute_time(compute);
    let results: Vec<Result<StepResult>> = match outcome {
        Ok(results) if results.len() == batch.len() => results.into_iter().map(Ok).collect(),
        Ok(results) => {
            let msg = format!(
                "the model returned {} results for {} steps",
                results.len(),
                batch.len()
            );
            batch
                .iter()
                .map(|_| Err(ServiceError::Internal(msg.clone())))
                .collect()
        }
        Err(e) if batch.len() == 1 => vec![Err(e)],
        Err(_) => jobs
            .iter()
            .map(|job| {
                guarded_step(backend, &[*job]).and_then(|mut r| {
                    r.pop().ok_or_else(|| {
                        ServiceError::Internal("the model returned no result".into())
                    })
                })
            })
            .collect(),
    };
    drop(jobs);
    counters.computing.fetch_sub(batch.len(), Ordering::SeqCst);
    let size = batch.len();
    for (p, result) in batch.into_iter().zip(results) {
        // In the request's own span, so its log lines join up across the queue.
        p.span.in_scope(|| {
            tracing::debug!(
                batch = size,
                queue_wait_us = started.saturating_duration_since(p.enqueued).as_micros() as u64,
                compute_us = compute.as_micros() as u64,
                ok = result.is_ok(),
                "step computed"
            );
        });
        // The caller may have gone meanwhile; nothing to do then.
        let _ = p.reply.send(result);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;

    /// A fake model: the result's state is the input state plus one; it records each batch's
    /// episode ids, and fails any batch containing an episode named "bad".
    struct Fake {
        batches: Mutex<Vec<Vec<String>>>,
        gate: AtomicBool,
    }

    impl StepBackend for Fake {
        type Instruction = ();
        fn step_batch(&self, jobs: &[&StepJob<()>]) -> Result<Vec<StepResult>> {
            while self.gate.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(1));
            }
            self.batches
                .lock()
                .unwrap()
                .push(jobs.iter().map(|j| j.episode_id.clone()).collect());
            if jobs.iter().any(|j| j.episode_id == "panic") {
                panic!("the fake model panics on episode \"panic\"");
            }
            if jobs.iter().any(|j| j.episode_id == "bad") {
                return Err(ServiceError::invalid("candidates[0].feature", "bad"));
            }
            Ok(jobs
                .iter()
                .map(|j| StepResult {
                    probabilities: vec![1.0],
                    state: j.state.iter().map(|x| x + 1.0).collect(),
                    language_attention: vec![],
                })
                .collect())
        }

        fn encode(&self, token_ids: &[u32]) -> Result<Encoded<()>> {
            self.batches.lock().unwrap().push(vec!["encode".into()]);
            if token_ids.is_empty() {
                panic!("the fake model panics on no tokens");
            }
            Ok(fake_encoded(token_ids))
        }

        /// Records one entry per call, with one "encode" per instruction; panics on an empty
        /// instruction like the single pass.
        fn encode_batch(&self, batch: &[&[u32]]) -> Result<Vec<Encoded<()>>> {
            self.batches
                .lock()
                .unwrap()
                .push(batch.iter().map(|_| "encode".to_string()).collect());
            if batch.iter().any(|ids| ids.is_empty()) {
                panic!("the fake model panics on no tokens");
            }
            Ok(batch.iter().map(|ids| fake_encoded(ids)).collect())
        }
    }

    fn fake_encoded(token_ids: &[u32]) -> Encoded<()> {
        Encoded {
            instruction: Arc::new(()),
            initial_state: token_ids.iter().map(|&t| t as f32).collect(),
            memory_bytes: token_ids.len(),
        }
    }

    fn job(id: &str, x: f32) -> StepJob<()> {
        StepJob {
            episode_id: id.into(),
            instruction: Arc::new(()),
            state: vec![x],
            observation: Arc::new(Observation::default()),
        }
    }

    fn setup(active: usize, delay_ms: u64) -> (Arc<Fake>, Batcher<()>) {
        let fake = Arc::new(Fake {
            batches: Mutex::new(vec![]),
            gate: AtomicBool::new(false),
        });
        let config = BatchConfig {
            max_batch_size: 4,
            max_queue_delay: Duration::from_millis(delay_ms),
            threads: 1,
            max_queue: 100,
        };
        let batcher =
            Batcher::start(fake.clone(), config, Arc::new(AtomicUsize::new(active))).unwrap();
        (fake, batcher)
    }

    /// Queues one step of episode `id` (state `x`) from its own task.
    fn spawn_step(
        b: &Batcher<()>,
        id: &str,
        x: f32,
    ) -> tokio::task::JoinHandle<Result<StepResult>> {
        let (b, id) = (b.clone(), id.to_string());
        tokio::spawn(async move { b.run(job(&id, x)).await })
    }

    /// Holds the fake model in a batch of one step of `id` (its gate shut), so what is queued
    /// next piles up; open the gate to let it go.
    async fn hold_a_batch(
        fake: &Fake,
        b: &Batcher<()>,
        id: &str,
    ) -> tokio::task::JoinHandle<Result<StepResult>> {
        fake.gate.store(true, Ordering::SeqCst);
        let held = spawn_step(b, id, 0.0);
        tokio::time::sleep(Duration::from_millis(20)).await;
        held
    }

    #[tokio::test]
    async fn answers_each_step_with_its_own_result() {
        let (_fake, b) = setup(1, 0);
        let r = b.run(job("a", 2.0)).await.unwrap();
        assert_eq!(r.state, vec![3.0]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_steps_share_a_batch_up_to_the_maximum() {
        // 6 open episodes: the first batch fills to 4, the other 2 follow after the delay.
        let (fake, b) = setup(6, 50);
        let handles: Vec<_> = (0..6)
            .map(|i| {
                let b = b.clone();
                tokio::spawn(async move { b.run(job(&format!("e{i}"), i as f32)).await })
            })
            .collect();
        for (i, h) in handles.into_iter().enumerate() {
            assert_eq!(h.await.unwrap().unwrap().state, vec![i as f32 + 1.0]);
        }
        let sizes: Vec<usize> = fake
            .batches
            .lock()
            .unwrap()
            .iter()
            .map(|b| b.len())
            .collect();
        assert_eq!(sizes.iter().sum::<usize>(), 6);
        assert!(sizes.iter().all(|&s| s <= 4), "{sizes:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn never_two_steps_of_one_episode_in_a_batch() {
        let (fake, b) = setup(8, 50);
        let first = hold_a_batch(&fake, &b, "z").await;
        let handles: Vec<_> = ["a", "a", "b", "a"]
            .iter()
            .map(|id| {
                let b = b.clone();
                let id = id.to_string();
                tokio::spawn(async move { b.run(job(&id, 0.0)).await })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(20)).await;
        fake.gate.store(false, Ordering::SeqCst);
        first.await.unwrap().unwrap();
        for h in handles {
            h.await.unwrap().unwrap();
        }
        for batch in fake.batches.lock().unwrap().iter() {
            let unique: HashSet<&String> = batch.iter().collect();
            assert_eq!(unique.len(), batch.len(), "duplicate episode in {batch:?}");
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_failing_step_does_not_fail_its_batch_mates() {
        let (fake, b) = setup(3, 200);
        let hold = hold_a_batch(&fake, &b, "hold").await;
        let good = spawn_step(&b, "good", 1.0);
        let bad = spawn_step(&b, "bad", 1.0);
        tokio::time::sleep(Duration::from_millis(20)).await;
        fake.gate.store(false, Ordering::SeqCst);
        hold.await.unwrap().unwrap();
        assert_eq!(good.await.unwrap().unwrap().state, vec![2.0]);
        assert!(matches!(
            bad.await.unwrap(),
            Err(ServiceError::InvalidArgument { .. })
        ));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_panicking_model_fails_its_step_and_the_thread_goes_on() {
        let (_fake, b) = setup(1, 0);
        let err = b.run(job("panic", 0.0)).await.unwrap_err();
        assert!(
            matches!(&err, ServiceError::Internal(m) if m.contains("the model panicked")),
            "{err:?}"
        );
        assert_eq!(b.run(job("after", 1.0)).await.unwrap().state, vec![2.0]);
        let h = b.health(Duration::from_secs(60));
        assert_eq!((h.threads, h.alive, h.stalled), (1, 1, 0));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_dead_thread_is_counted_and_revived() {
        let (_fake, b) = setup(1, 0);
        b.faults().crash.store(1, Ordering::SeqCst);
        let err = b.run(job("a", 0.0)).await.unwrap_err();
        assert!(matches!(err, ServiceError::Unavailable(_)), "{err:?}");
        // The thread is gone (its guard ran while it unwound).
        let mut health = b.health(Duration::from_secs(60));
        for _ in 0..1000 {
            if health.alive == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
            health = b.health(Duration::from_secs(60));
        }
        assert_eq!(health.alive, 0);
        assert!(!health.serving());
        assert_eq!(b.revive().unwrap(), 1);
        assert!(b.health(Duration::from_secs(60)).serving());
        assert_eq!(b.revive().unwrap(), 0, "nothing left to revive");
        assert_eq!(b.run(job("b", 1.0)).await.unwrap().state, vec![2.0]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_thread_stuck_in_a_call_counts_as_stalled_until_it_returns() {
        let (_fake, b) = setup(1, 0);
        b.faults().stall.store(true, Ordering::SeqCst);
        let stuck = spawn_step(&b, "a", 0.0);
        let mut health = b.health(Duration::ZERO);
        for _ in 0..1000 {
            if health.stalled == 1 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
            health = b.health(Duration::ZERO);
        }
        assert_eq!((health.alive, health.stalled), (1, 1));
        assert!(!health.serving());
        assert!(
            b.health(Duration::from_secs(60)).serving(),
            "not past a long timeout"
        );
        b.faults().stall.store(false, Ordering::SeqCst);
        assert_eq!(stuck.await.unwrap().unwrap().state, vec![1.0]);
        // The reply can arrive before the compute thread clears its in-call mark: wait for it
        // (bounded).
        let mut stalled = b.health(Duration::ZERO).stalled;
        for _ in 0..1000 {
            if stalled == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
            stalled = b.health(Duration::ZERO).stalled;
        }
        assert_eq!(stalled, 0);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn language_passes_run_on_the_compute_threads_between_batches() {
        let (fake, b) = setup(1, 0);
        let hold = hold_a_batch(&fake, &b, "hold").await;
        let encode = {
            let b = b.clone();
            tokio::spawn(async move { b.encode(vec![1, 2, 3]).await })
        };
        tokio::time::sleep(Duration::from_millis(10)).await;
        let step = spawn_step(&b, "next", 1.0);
        tokio::time::sleep(Duration::from_millis(20)).await;
        fake.gate.store(false, Ordering::SeqCst);
        hold.await.unwrap().unwrap();
        let encoded = encode.await.unwrap().unwrap();
        assert_eq!(encoded.initial_state, vec![1.0, 2.0, 3.0]);
        assert_eq!(step.await.unwrap().unwrap().state, vec![2.0]);
        let order: Vec<Vec<String>> = fake.batches.lock().unwrap().clone();
        let names: Vec<&str> = order.iter().map(|b| b[0].as_str()).collect();
        assert_eq!(
            names,
            ["hold", "encode", "next"],
            "in the order they were queued"
        );
        // A panicking language pass fails its call, and the thread goes on.
        let err = b.encode(vec![]).await.unwrap_err();
        assert!(
            matches!(&err, ServiceError::Internal(m) if m.contains("panicked")),
            "{err:?}"
        );
        assert_eq!(b.run(job("after", 1.0)).await.unwrap().state, vec![2.0]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn language_passes_that_wait_together_share_one_call() {
        let (fake, b) = setup(1, 0);
        let hold = hold_a_batch(&fake, &b, "hold").await;
        // Six passes wait (more than max_batch_size 4), the second one faulty, then a step.
        let mut passes = Vec::new();
        for i in 0..6u32 {
            let b = b.clone();
            let ids = if i == 1 { vec![] } else { vec![i, i + 10] };
            passes.push(tokio::spawn(async move { b.encode(ids).await }));
            // in this order in the queue
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
        let step = spawn_step(&b, "next", 1.0);
        tokio::time::sleep(Duration::from_millis(20)).await;
        fake.gate.store(false, Ordering::SeqCst);
        hold.await.unwrap().unwrap();
        let mut results = Vec::new();
        for p in passes {
            results.push(p.await.unwrap());
        }
        for (i, r) in results.iter().enumerate() {
            let i = i as u32;
            if i == 1 {
                assert!(
                    matches!(r, Err(ServiceError::Internal(m)) if m.contains("panicked")),
                    "{:?}",
                    r.as_ref().err()
                );
            } else {
                let state = &r
                    .as_ref()
                    .expect("a good instruction is encoded")
                    .initial_state;
                assert_eq!(state, &vec![i as f32, (i + 10) as f32], "pass {i}");
            }
        }
        assert_eq!(step.await.unwrap().unwrap().state, vec![2.0]);
        let calls: Vec<Vec<String>> = fake.batches.lock().unwrap().clone();
        let sizes: Vec<(String, usize)> = calls.iter().map(|c| (c[0].clone(), c.len())).collect();
        let e = |n| ("encode".to_string(), n);
        assert_eq!(
            sizes,
            [
                ("hold".to_string(), 1),
                // the first four in one call, which panics on the faulty one: retried one by one
                e(4),
                e(1),
                e(1),
                e(1),
                e(1),
                // the other two, then the step queued behind them
                e(2),
                ("next".to_string(), 1),
            ],
            "{calls:?}"
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn skips_steps_whose_caller_has_gone() {
        let (fake, b) = setup(3, 0);
        let hold = hold_a_batch(&fake, &b, "hold").await;
        let gone = spawn_step(&b, "gone", 0.0);
        tokio::time::sleep(Duration::from_millis(20)).await;
        gone.abort();
        let _ = gone.await;
        fake.gate.store(false, Ordering::SeqCst);
        hold.await.unwrap().unwrap();
        b.run(job("after", 0.0)).await.unwrap();
        let seen: Vec<String> = fake
            .batches
            .lock()
            .unwrap()
            .iter()
            .flatten()
            .cloned()
            .collect();
        assert!(!seen.contains(&"gone".to_string()), "{seen:?}");
    }
}
