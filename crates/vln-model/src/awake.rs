//! Keeps the pool's other workers awake and stealing through a call whose parallel regions
//! come one after another with short serial pieces between them (the split language pass).
//!
//! A rayon worker with nothing to do sleeps after a few microseconds of spinning, and waking it
//! costs a futex and, in a virtual machine, a wake-up of an idle virtual CPU. On the 2-core
//! development machine (`throughput --wake`): after 1 ms idle the other worker took a queued
//! task within 2 ms in 33 of 40 tries (median 29 us), after 5 ms in 12 of 40 (median 1.3 ms).
//! In a batch-1 language pass it took the second half of only about 25% of the layers' half
//! pairs (each 0.2 ms), so most layers ran both halves on one thread. [`KeepAwake`] queues one
//! spinning task per other worker at the start of the call; a worker that takes it runs
//! [`rayon::yield_now`] in a loop until the call ends, taking the call's tasks the moment they
//! are queued. Measured (8 interleaved rounds, one window): the pass's median fell from 1.86
//! to 1.60 ms; a worker that has slept for milliseconds still arrives too late for the pass,
//! which is what bounds it here. Nothing is computed differently: which thread runs a task
//! never changes its result.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The longest a helper spins (a bound, so that a helper taken up by some unrelated wait can
/// never hold its thread for long; the calls this serves take 1-2 ms on the default model).
const MAX_SPIN: Duration = Duration::from_millis(20);

/// While alive, the current pool's other workers spin, taking queued work. Dropping it lets
/// them go.
#[must_use = "the helpers stop when this is dropped"]
pub(crate) struct KeepAwake {
    done: Arc<AtomicBool>,
}

impl KeepAwake {
    /// Starts the helpers; `None` outside a rayon worker or on a one-thread pool.
    pub(crate) fn start() -> Option<Self> {
        let owner = rayon::current_thread_index()?;
        let helpers = rayon::current_num_threads().saturating_sub(1);
        if helpers == 0 {
            return None;
        }
        let done = Arc::new(AtomicBool::new(false));
        for _ in 0..helpers {
            let done = done.clone();
            rayon::spawn(move || {
                // The caller itself may pop a helper while it waits: it has work of its own.
                if rayon::current_thread_index() == Some(owner) {
                    return;
                }
                #[cfg(test)]
                tests::RUNNING.fetch_add(1, Ordering::SeqCst);
                let deadline = Instant::now() + MAX_SPIN;
                while !done.load(Ordering::Acquire) && Instant::now() < deadline {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
                #[cfg(test)]
                tests::RUNNING.fetch_sub(1, Ordering::SeqCst);
            });
        }
        Some(Self { done })
    }
}

impl Drop for KeepAwake {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    /// Helpers spinning now.
    pub(super) static RUNNING: AtomicUsize = AtomicUsize::new(0);

    /// Waits (at most 10 s: a loaded machine may take long to schedule the other worker) until
    /// `f` holds.
    fn eventually(f: impl Fn() -> bool) -> bool {
        let end = Instant::now() + Duration::from_secs(10);
        while !f() {
            if Instant::now() > end {
                return false;
            }
            std::thread::yield_now();
        }
        true
    }

    #[test]
    fn a_helper_spins_on_the_other_worker_takes_queued_tasks_and_stops_when_dropped() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            let me = rayon::current_thread_index();
            let awake = KeepAwake::start().expect("a two-thread pool");
            assert!(
                eventually(|| RUNNING.load(Ordering::SeqCst) == 1),
                "no helper ran"
            );
            // The first half waits for the second to start: only the helper can take it.
            for _ in 0..20 {
                let started = AtomicBool::new(false);
                let (seen, by) = rayon::join(
                    || eventually(|| started.load(Ordering::SeqCst)),
                    || {
                        started.store(true, Ordering::SeqCst);
                        rayon::current_thread_index()
                    },
                );
                assert!(seen && by != me);
            }
            drop(awake);
            assert!(
                eventually(|| RUNNING.load(Ordering::SeqCst) == 0),
                "the helper kept on"
            );
        });
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert!(one.install(KeepAwake::start).is_none());
        assert!(KeepAwake::start().is_none(), "outside a pool");
    }
}
