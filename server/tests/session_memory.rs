//! The session accounting against the allocator: the bytes the session store counts for a
//! session (what `--max-session-memory` is checked against and `GetModelInfo` reports) must be
//! the bytes the session keeps allocated. A counting global allocator measures the live heap
//! bytes before and after opening sessions the way the service does (reserve, encode, open);
//! the growth must equal the accounted bytes within 1%.
//!
//! One test in its own binary: the allocator counts every thread of the process.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use vln_server::backend::{bundled_model_dir, Backend, Instruction};
use vln_server::batcher::StepBackend;
use vln_server::sessions::{EndReason, Limits, Resumed, SessionStore};

struct Counting;

static LIVE: AtomicIsize = AtomicIsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; only a counter is added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size() as isize, Ordering::SeqCst);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size() as isize, Ordering::SeqCst);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size() as isize, Ordering::SeqCst);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_add(new_size as isize - layout.size() as isize, Ordering::SeqCst);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn live() -> isize {
    LIVE.load(Ordering::SeqCst)
}

#[test]
fn the_bytes_counted_per_session_are_the_bytes_it_holds() {
    let backend = Backend::load_with_precision(&bundled_model_dir(), "f32").expect("bundled model");
    let d = backend.description().clone();
    let probe = backend.tokenize("go").expect("tokenize");
    let (cls, sep) = (probe.ids[0], probe.ids[probe.ids.len() - 1]);
    let words = d.vocab_size as u32 - 1;
    let store = Arc::new(SessionStore::<Instruction>::new(Limits {
        max_sessions: 10_000,
        max_memory_bytes: usize::MAX,
        idle_ttl: Duration::from_secs(3600),
        max_lifetime: Duration::from_secs(3600),
        max_steps: 100,
    }));
    // Sessions of every length from 3 tokens to the longest, as the service opens them.
    let lengths: Vec<usize> = (0..96).map(|s| 3 + (s * 13) % (d.max_tokens - 2)).collect();
    let open = |s: usize, tokens: usize| -> String {
        let mut ids = vec![cls];
        ids.extend((0..tokens - 2).map(|i| 1 + ((s * 31 + i * 7) as u32) % words));
        ids.push(sep);
        let id = format!("session-{s:05}");
        let reservation = store
            .reserve(Some(&id), backend.session_bytes_for(tokens))
            .expect("reserve");
        let encoded = backend.encode(&ids).expect("encode");
        store
            .open(
                reservation,
                Some(id),
                encoded.instruction,
                encoded.initial_state,
                encoded.memory_bytes,
                Resumed::new_episode(),
            )
            .expect("open")
    };
    // Warm-up at the longest length (scratch buffers, thread pools); the session map keeps the
    // capacity it grows to here, so the slots the store counts per session (about 130 bytes
    // each) are not allocated again below: the growth is that much under the count.
    for s in 0..lengths.len() {
        open(100_000 + s, d.max_tokens);
    }
    store.clear(EndReason::Shutdown);
    let (live0, counted0) = (live(), store.memory_bytes());
    assert_eq!(counted0, 0);
    for (s, &tokens) in lengths.iter().enumerate() {
        open(s, tokens);
    }
    let grown = live() - live0;
    let counted = store.memory_bytes() as isize;
    let n = lengths.len() as isize;
    eprintln!(
        "{n} sessions: live heap grew by {grown} bytes, accounted {counted} ({} per session; \
         unaccounted {} bytes per session)",
        counted / n,
        (grown - counted) / n
    );
    let off = (grown - counted).abs() as f64 / counted as f64;
    assert!(
        off < 0.01,
        "the live heap grew by {grown} bytes for {n} sessions, the store counts {counted} \
         ({:.2}% apart)",
        off * 100.0
    );
    // And ending them gives it all back.
    store.clear(EndReason::Shutdown);
    assert_eq!(store.memory_bytes(), 0);
    let left = live() - live0;
    assert!(
        left.unsigned_abs() < counted as usize / 100,
        "{left} bytes still allocated after ending every session"
    );
}
