//! Prometheus metrics, served on their own port (`--metrics-listen`, `GET /metrics`) by
//! `metrics-exporter-prometheus`'s HTTP listener.
//!
//! | name | kind | labels |
//! |---|---|---|
//! | `vln_requests_total` | counter | `method`, `code` |
//! | `vln_request_duration_seconds` | histogram | `method` |
//! | `vln_sessions_active` | gauge | |
//! | `vln_session_memory_bytes` | gauge | |
//! | `vln_session_memory_budget_bytes` | gauge | |
//! | `vln_sessions_started_total` | counter | |
//! | `vln_sessions_ended_total` | counter | `reason` (ended, stream_closed, idle_ttl, max_lifetime, shutdown) |
//! | `vln_episode_steps` | histogram | |
//! | `vln_batch_size` | histogram | |
//! | `vln_queue_wait_seconds` | histogram | |
//! | `vln_compute_seconds` | histogram | |
//! | `vln_session_store_errors_total` | counter | `op` (create, put, step, load, delete, ping) |
//! | `vln_sessions_restored_total` | counter | `source` (store, token) |
//! | `vln_session_store_conflicts_total` | counter | |
//! | `vln_steps_replayed_total` | counter | |
//! | `vln_unauthenticated_total` | counter | `reason` (missing, malformed, wrong_key) |
//! | `vln_compute_threads_alive` | gauge | |
//! | `vln_compute_serving` | gauge (0/1) | |
//! | `vln_model_info` | gauge (1) | `compute_path`, `precision`, `trained` |

use std::net::SocketAddr;
use std::sync::{Arc, Once, RwLock};
use std::time::Duration;

use metrics::{counter, gauge, histogram, Counter, Gauge, Histogram, Key, KeyName, Metadata};
use metrics::{Recorder, SharedString, Unit};
use metrics_exporter_prometheus::{
    BuildError, ExporterFuture, Matcher, PrometheusBuilder, PrometheusRecorder,
};

const LATENCY_BUCKETS: &[f64] = &[
    0.000_05, 0.000_1, 0.000_25, 0.000_5, 0.001, 0.002_5, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5,
    1.0, 2.5, 5.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];
const STEP_BUCKETS: &[f64] = &[0.0, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0];

/// The Prometheus recorder that the process-wide recorder forwards to.
static TARGET: RwLock<Option<Arc<PrometheusRecorder>>> = RwLock::new(None);
static INSTALL: Once = Once::new();

/// The process-wide recorder. The `metrics` macros reach one global recorder for the whole
/// process, while each exporter listener serves the registry it was built with; forwarding
/// lets every server started in the process (tests start many) export live metrics: the one
/// that exported last receives them.
struct Forward;

impl Forward {
    fn target() -> Option<Arc<PrometheusRecorder>> {
        TARGET.read().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

impl Recorder for Forward {
    fn describe_counter(&self, key: KeyName, unit: Option<Unit>, description: SharedString) {
        if let Some(r) = Self::target() {
            r.describe_counter(key, unit, description);
        }
    }
    fn describe_gauge(&self, key: KeyName, unit: Option<Unit>, description: SharedString) {
        if let Some(r) = Self::target() {
            r.describe_gauge(key, unit, description);
        }
    }
    fn describe_histogram(&self, key: KeyName, unit: Option<Unit>, description: SharedString) {
        if let Some(r) = Self::target() {
            r.describe_histogram(key, unit, description);
        }
    }
    fn register_counter(&self, key: &Key, metadata: &Metadata<'_>) -> Counter {
        Self::target().map_or_else(Counter::noop, |r| r.register_counter(key, metadata))
    }
    fn register_gauge(&self, key: &Key, metadata: &Metadata<'_>) -> Gauge {
        Self::target().map_or_else(Gauge::noop, |r| r.register_gauge(key, metadata))
    }
    fn register_histogram(&self, key: &Key, metadata: &Metadata<'_>) -> Histogram {
        Self::target().map_or_else(Histogram::noop, |r| r.register_histogram(key, metadata))
    }
}

/// Why metrics could not be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The address could not be bound.
    #[error(transparent)]
    Bind(#[from] std::io::Error),
    /// The exporter could not be built.
    #[error(transparent)]
    Build(#[from] BuildError),
}

/// One server's metrics listener (`metrics-exporter-prometheus`'s own HTTP listener).
pub struct Exporter {
    /// The bound address (the real port when port 0 was asked for).
    pub addr: SocketAddr,
    /// Serves `GET /metrics` (any path but `/health`) in the Prometheus text format; run it
    /// until shutdown. Must be polled on the runtime it was built on.
    pub serve: ExporterFuture,
}

/// Builds the Prometheus recorder and its HTTP listener on `addr`, and routes the process's
/// metrics to it. Call it inside a tokio runtime.
pub fn export(addr: SocketAddr) -> Result<Exporter, ExportError> {
    // The exporter binds the address itself and does not report the port it got: pick a
    // free port first when 0 was asked for (the listener binds it right after).
    let addr = if addr.port() == 0 {
        std::net::TcpListener::bind(addr)?.local_addr()?
    } else {
        // Fail with the real I/O error (the exporter's is a string).
        drop(std::net::TcpListener::bind(addr)?);
        addr
    };
    let (recorder, serve) = PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), LATENCY_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full("vln_batch_size".into()), BATCH_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full("vln_episode_steps".into()), STEP_BUCKETS)?
        .build()?;
    *TARGET.write().unwrap_or_else(|p| p.into_inner()) = Some(Arc::new(recorder));
    INSTALL.call_once(|| {
        if metrics::set_global_recorder(Forward).is_err() {
            tracing::warn!(
                "another metrics recorder was installed first: the metrics endpoint stays empty"
            );
        }
    });
    describe();
    Ok(Exporter { addr, serve })
}

fn describe() {
    metrics::describe_counter!(
        "vln_requests_total",
        "RPCs answered, by method and gRPC code"
    );
    metrics::describe_histogram!("vln_request_duration_seconds", "RPC latency, by method");
    metrics::describe_gauge!(
        "vln_model_info",
        "Always 1; labels name the model's dense-layer kernel, requested precision and training state"
    );
    metrics::describe_gauge!("vln_sessions_active", "Open episode sessions");
    metrics::describe_gauge!("vln_session_memory_bytes", "Memory held by open sessions");
    metrics::describe_gauge!(
        "vln_session_memory_budget_bytes",
        "Most memory the open sessions may hold together (--max-session-memory)"
    );
    metrics::describe_counter!("vln_sessions_started_total", "Episodes started");
    metrics::describe_counter!("vln_sessions_ended_total", "Episodes ended, by reason");
    metrics::describe_histogram!("vln_episode_steps", "Steps per ended episode");
    metrics::describe_histogram!("vln_batch_size", "Steps per batched model call");
    metrics::describe_histogram!("vln_queue_wait_seconds", "Time a step waited for its batch");
    metrics::describe_histogram!("vln_compute_seconds", "Time of one batched model call");
    metrics::describe_counter!(
        "vln_session_store_errors_total",
        "Session-store calls that failed or timed out (served from memory instead), by op"
    );
    metrics::describe_counter!(
        "vln_sessions_restored_total",
        "Sessions rebuilt on this replica from the session store or a resume token"
    );
    metrics::describe_counter!(
        "vln_unauthenticated_total",
        "Navigator calls refused for their API key (--api-key), by reason"
    );
    metrics::describe_gauge!("vln_compute_threads_alive", "Compute threads running");
    metrics::describe_gauge!(
        "vln_compute_serving",
        "1 while a compute thread can take a batch (none dead or stalled past --compute-stall-timeout), else 0"
    );
    metrics::describe_counter!(
        "vln_steps_replayed_total",
        "Retried steps (StepRequest.step = the last answered step) answered with their recorded reply"
    );
    metrics::describe_counter!(
        "vln_session_store_conflicts_total",
        "Steps whose local session was stale (another replica had advanced the episode)"
    );
}

/// Counts one answered RPC.
pub fn request(method: &'static str, code: &'static str, elapsed: Duration) {
    counter!("vln_requests_total", "method" => method, "code" => code).increment(1);
    histogram!("vln_request_duration_seconds", "method" => method).record(elapsed.as_secs_f64());
}

/// The session memory budget (set once at start-up).
pub fn session_memory_budget(bytes: usize) {
    gauge!("vln_session_memory_budget_bytes").set(bytes as f64);
}

/// A session opened.
pub fn session_started(active: usize, memory_bytes: usize) {
    counter!("vln_sessions_started_total").increment(1);
    gauge!("vln_sessions_active").set(active as f64);
    gauge!("vln_session_memory_bytes").set(memory_bytes as f64);
}

/// The memory the open sessions hold changed (a step kept a reply of another size).
pub fn session_memory(memory_bytes: usize) {
    gauge!("vln_session_memory_bytes").set(memory_bytes as f64);
}

/// A session closed.
pub fn session_ended(reason: &'static str, steps: u32, active: usize, memory_bytes: usize) {
    counter!("vln_sessions_ended_total", "reason" => reason).increment(1);
    histogram!("vln_episode_steps").record(f64::from(steps));
    gauge!("vln_sessions_active").set(active as f64);
    gauge!("vln_session_memory_bytes").set(memory_bytes as f64);
}

/// One batched call of this many steps.
pub fn batch_size(n: usize) {
    histogram!("vln_batch_size").record(n as f64);
}

/// One language call over this many instructions (episodes that started together).
pub fn language_batch_size(n: usize) {
    histogram!("vln_language_batch_size").record(n as f64);
}

/// How long a step waited in the queue.
pub fn queue_wait(d: Duration) {
    histogram!("vln_queue_wait_seconds").record(d.as_secs_f64());
}

/// How long a batched model call took.
pub fn compute_time(d: Duration) {
    histogram!("vln_compute_seconds").record(d.as_secs_f64());
}

/// A session-store call failed (the request was served from memory).
pub fn session_store_error(op: &'static str) {
    counter!("vln_session_store_errors_total", "op" => op).increment(1);
}

/// A session was rebuilt here from `source` (`store` or `token`).
pub fn session_restored(source: &'static str) {
    counter!("vln_sessions_restored_total", "source" => source).increment(1);
}

/// A retried step was answered with its recorded reply.
pub fn step_replayed() {
    counter!("vln_steps_replayed_total").increment(1);
}

/// The compute threads running, and whether one can take a batch (the health watcher).
pub fn compute_health(alive: usize, serving: bool) {
    gauge!("vln_compute_threads_alive").set(alive as f64);
    gauge!("vln_compute_serving").set(if serving { 1.0 } else { 0.0 });
}

/// A navigator call refused for its API key (`missing`, `malformed`, `wrong_key`).
pub fn unauthenticated(reason: &'static str) {
    counter!("vln_unauthenticated_total", "reason" => reason).increment(1);
}

/// A local session was found stale at a step write.
pub fn session_store_conflict() {
    counter!("vln_session_store_conflicts_total").increment(1);
}

/// Publishes the loaded model's kernel and precision as labels of `vln_model_info` (always 1).
pub fn model_info(compute_path: &str, precision: &str, trained: bool) {
    gauge!(
        "vln_model_info",
        "compute_path" => compute_path.to_string(),
        "precision" => precision.to_string(),
        "trained" => trained.to_string()
    )
    .set(1.0);
}
