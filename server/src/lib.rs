//! `vln-server` as a library: the gRPC navigation service (`vln.v1.Navigator`) with
//! per-episode sessions, cross-session dynamic batching on dedicated compute threads,
//! grpc.health.v1, server reflection (v1 and v1alpha), Prometheus metrics on their own port
//! and graceful shutdown.
//!
//! ```no_run
//! # async fn run() -> Result<(), vln_server::ServerError> {
//! let config = vln_server::ServerConfig { listen: "127.0.0.1:0".parse().unwrap(), ..Default::default() };
//! let server = vln_server::start(config, vln_server::shutdown::signal()).await?;
//! println!("serving on {}", server.addr);
//! server.wait().await
//! # }
//! ```

pub mod auth;
pub mod backend;
pub mod batcher;
pub mod config;
pub mod error;
pub mod failover;
pub mod features;
pub mod fuzzing;
pub mod health;
pub mod memory;
pub mod metrics;
pub mod record;
pub mod remote;
pub mod resume;
pub mod service;
pub mod sessions;
pub mod shutdown;
pub mod size_limit;
pub mod status;
pub mod step;
pub mod tls;
pub mod validate;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use tokio::sync::watch;
use tonic::transport::server::TcpIncoming;

pub use backend::Backend;
pub use config::{LogFormat, ServerConfig};
pub use error::ServiceError;

use service::{NavigatorService, Shared};
use sessions::{EndReason, SessionStore};
use vln_api::navigator_server::NavigatorServer;

/// Why the server could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// A flag has an unusable value.
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    /// The model could not be loaded.
    #[error("{0}")]
    Model(String),
    /// An address could not be bound.
    #[error("binding {what} on {addr}: {source}")]
    Bind {
        /// gRPC or metrics.
        what: &'static str,
        /// The address.
        addr: SocketAddr,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The compute threads could not be started.
    #[error("starting the compute threads: {0}")]
    Threads(#[source] std::io::Error),
    /// Metrics could not be set up.
    #[error("metrics: {0}")]
    Metrics(String),
    /// The session store URL is unusable.
    #[error("{0}")]
    Store(String),
    /// The feature store of `--features` cannot serve this model.
    #[error("{0}")]
    Features(String),
    /// Reflection could not be set up.
    #[error("reflection: {0}")]
    Reflection(String),
    /// The TLS certificate and key do not make a usable server identity.
    #[error("--tls-cert/--tls-key/--tls-client-ca: {0}")]
    Tls(String),
    /// The transport failed while serving.
    #[error("serving gRPC: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The server task panicked or was cancelled.
    #[error("server task: {0}")]
    Task(String),
}

/// A server running in the background.
pub struct RunningServer {
    /// The bound gRPC address (the real port when `--listen` asked for port 0).
    pub addr: SocketAddr,
    /// The bound metrics address, when enabled.
    pub metrics_addr: Option<SocketAddr>,
    /// The loaded model.
    pub backend: Arc<Backend>,
    /// Fault injection into the compute threads (a test hook).
    pub compute_faults: Arc<batcher::ComputeFaults>,
    task: tokio::task::JoinHandle<Result<(), ServerError>>,
}

impl RunningServer {
    /// Waits until the server has shut down.
    pub async fn wait(self) -> Result<(), ServerError> {
        self.task
            .await
            .map_err(|e| ServerError::Task(e.to_string()))?
    }
}

/// An error and its causes, `: `-separated.
fn display_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

/// Loads the model named by the configuration (the bundled one by default).
pub fn load_backend(config: &ServerConfig) -> Result<Arc<Backend>, ServerError> {
    let dir = config
        .model
        .clone()
        .unwrap_or_else(backend::bundled_model_dir);
    Backend::load_with_options(&dir, &config.model_options())
        .map(Arc::new)
        .map_err(ServerError::Model)
}

/// Loads the model, binds, and serves until `shutdown` resolves; then shuts down gracefully.
pub async fn serve(
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    start(config, shutdown).await?.wait().await
}

/// Like [`serve`], but returns once the server listens.
pub async fn start(
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<RunningServer, ServerError> {
    let backend = load_backend(&config)?;
    start_with_backend(config, backend, shutdown).await
}

fn model_info(
    backend: &Backend,
    config: &ServerConfig,
    limits: &sessions::Limits,
) -> vln_api::ModelInfo {
    let d = backend.description();
    vln_api::ModelInfo {
        name: d.name.clone(),
        version: if d.trained {
            d.version.clone()
        } else {
            format!("{} (UNTRAINED)", d.version)
        },
        trained: d.trained,
        checksum: d.checksum.clone(),
        feature_size: d.feature_size as u32,
        views: validate::VIEWS as u32,
        hidden_size: d.hidden_size as u32,
        num_layers: d.num_layers as u32,
        num_heads: d.num_heads as u32,
        max_tokens: d.max_tokens as u32,
        vocab_size: d.vocab_size as u32,
        state_update: d.state_update.clone(),
        config_json: d.config_json.clone(),
        limits: Some(vln_api::ServerLimits {
            max_sessions: config.max_sessions as u32,
            max_steps: config.max_steps,
            idle_ttl_seconds: config.idle_ttl,
            max_lifetime_seconds: config.max_lifetime,
            max_batch_size: config.max_batch_size as u32,
            max_queue_delay_micros: config.max_queue_delay_us,
            max_message_bytes: config.max_message_bytes as u64,
            max_session_memory_bytes: limits.max_memory_bytes as u64,
        }),
        active_sessions: 0,
        session_memory_bytes: 0,
        session_store: config
            .session_store
            .as_deref()
            .map_or_else(|| "memory".to_string(), remote::redact),
        resume_tokens: config
            .resume_secret
            .as_deref()
            .is_some_and(|s| !s.is_empty()),
        precision: d.precision.clone(),
        compute_path: d.compute_path.clone(),
        architecture: d.architecture.clone(),
        serves_viewpoint_features: config.features.is_some(),
    }
}

/// Like [`start`], with an already loaded model (tests share one between servers).
pub async fn start_with_backend(
    config: ServerConfig,
    backend: Arc<Backend>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<RunningServer, ServerError> {
    let memory_limit = memory::MemoryLimit::detect();
    let limits = config.limits(&memory_limit)?;
    let batch = config.batch()?;
    let reap_interval = config.reap_interval()?;
    let grace = config.shutdown_grace()?;
    let drain_delay = config.drain_delay()?;
    let (health_interval, stall_timeout) = config.compute_health()?;
    let metrics_addr = config.metrics_addr()?;
    let signer = config.resume_secret()?.map(resume::ResumeSigner::new);
    let store_timeout = config.session_store_timeout()?;
    let tls = config.tls()?;
    let features = match &config.features {
        None => None,
        Some(path) => {
            let dim = backend.description().feature_size;
            let store =
                features::ViewpointFeatures::open(path, dim).map_err(ServerError::Features)?;
            tracing::info!(
                path = %path.display(),
                viewpoints = store.len(),
                "feature store: observations by reference are served"
            );
            Some(Arc::new(store))
        }
    };

    let d = backend.description();
    tracing::info!(
        model = %d.name, version = %d.version, trained = d.trained, checksum = %d.checksum, compute_path = %d.compute_path, architecture = %d.architecture,
        dir = %d.dir.display(), feature_size = d.feature_size, hidden_size = d.hidden_size,
        layers = d.num_layers, state_update = %d.state_update, "model loaded"
    );
    if !d.trained {
        tracing::warn!(
            "THE MODEL IS UNTRAINED (metadata.trained = false): its answers are random; train one \
             and pass --model DIR"
        );
    }
    tracing::info!(
        max_sessions = limits.max_sessions,
        idle_ttl_s = limits.idle_ttl.as_secs_f64(),
        max_lifetime_s = limits.max_lifetime.as_secs_f64(),
        max_steps = limits.max_steps,
        max_batch_size = batch.max_batch_size,
        max_queue_delay_us = batch.max_queue_delay.as_micros() as u64,
        compute_threads = batch.threads,
        max_message_bytes = config.max_message_bytes,
        "limits"
    );
    let iec = |b: u64| bytesize::ByteSize(b).display().iec().to_string();
    let per_session = backend.session_bytes_for(d.max_tokens) as u64;
    tracing::info!(
        max_session_memory = %iec(limits.max_memory_bytes as u64),
        max_session_memory_bytes = limits.max_memory_bytes,
        requested = %config.max_session_memory,
        process_memory_limit = %memory_limit.bytes.map_or_else(|| "unknown".to_string(), iec),
        process_memory_limit_source = %memory_limit.source,
        instruction_bytes_at_3_tokens = d.instruction_bytes.at_three_tokens,
        instruction_bytes_per_token = d.instruction_bytes.per_token,
        sessions_of_max_tokens_that_fit = limits.max_memory_bytes as u64 / per_session.max(1),
        "session memory budget"
    );
    if (limits.max_memory_bytes as u64) < per_session {
        tracing::warn!(
            max_session_memory = %iec(limits.max_memory_bytes as u64),
            session_of_max_tokens = %iec(per_session),
            max_tokens = d.max_tokens,
            "--max-session-memory is smaller than one session with an instruction of the longest \
             length: such episodes will all be refused"
        );
    }
    if let Some(limit) = memory_limit.bytes {
        if limits.max_memory_bytes as u64 > limit {
            tracing::warn!(
                max_session_memory = %iec(limits.max_memory_bytes as u64),
                process_memory_limit = %iec(limit),
                source = %memory_limit.source,
                "--max-session-memory is above the memory this process may use: sessions can \
                 run it out of memory before the budget refuses one"
            );
        }
    }

    let remote = match config
        .session_store
        .as_deref()
        .filter(|u| !u.trim().is_empty())
    {
        None => None,
        Some(url) => {
            let store = remote::RemoteStore::open(
                url.trim(),
                &config.session_store_prefix,
                limits.idle_ttl,
                store_timeout,
            )
            .map_err(ServerError::Store)?;
            match store.ping().await {
                Ok(()) => tracing::info!(url = %store.url(), "session store connected"),
                Err(e) => {
                    metrics::session_store_error(e.op());
                    tracing::warn!(
                        url = %store.url(), error = %e,
                        "session store unreachable at startup: serving from memory until it answers"
                    );
                }
            }
            Some(store)
        }
    };
    tracing::info!(
        session_store = remote.as_ref().map_or("memory", |r| r.url()),
        resume_tokens = signer.is_some(),
        "episode failover"
    );

    let (stop_tx, stop_rx) = watch::channel(false);
    let (draining_tx, draining_rx) = watch::channel(false);
    let sessions = Arc::new(SessionStore::new(limits));
    let engine = batcher::Batcher::start(backend.clone(), batch, sessions.active_counter())
        .map_err(ServerError::Threads)?;
    let compute_faults = engine.faults();
    let watched = engine.clone();
    let failover = failover::Failover::new(
        backend.clone(),
        sessions.clone(),
        engine.clone(),
        remote,
        signer,
    );
    let shared = Arc::new(Shared {
        backend: backend.clone(),
        sessions: sessions.clone(),
        engine,
        info: model_info(&backend, &config, sessions.limits()),
        stop: stop_rx.clone(),
        failover,
        features,
    });

    // Metrics, on their own port.
    let mut bound_metrics = None;
    if let Some(addr) = metrics_addr {
        let exporter = metrics::export(addr).map_err(|e| match e {
            metrics::ExportError::Bind(source) => ServerError::Bind {
                what: "metrics",
                addr,
                source,
            },
            other => ServerError::Metrics(other.to_string()),
        })?;
        metrics::model_info(&d.compute_path, &d.precision, d.trained);
        metrics::session_memory_budget(sessions.limits().max_memory_bytes);
        let local = exporter.addr;
        tracing::info!(addr = %local, "metrics on http://{local}/metrics");
        bound_metrics = Some(local);
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            tokio::select! {
                served = exporter.serve => {
                    if let Err(e) = served {
                        tracing::error!(error = ?e, "the metrics listener failed");
                    }
                }
                () = service::stopped(&mut stop) => {}
            }
        });
    }

    // Health and reflection.
    let health = health::Health::new(stop_rx.clone());
    let health_service = health.service();
    tokio::spawn(health::watch_compute(
        health.clone(),
        watched,
        health_interval,
        stall_timeout,
        stop_rx.clone(),
    ));
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(vln_api::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServerError::Reflection(e.to_string()))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(vln_api::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .map_err(|e| ServerError::Reflection(e.to_string()))?;

    let navigator = NavigatorServer::new(NavigatorService::new(shared))
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes.max(16 * 1024 * 1024));

    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .map_err(|source| ServerError::Bind {
            what: "gRPC",
            addr: config.listen,
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| ServerError::Bind {
        what: "gRPC",
        addr: config.listen,
        source,
    })?;
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    tracing::info!(
        %addr,
        tls = tls.is_some(),
        mutual_tls = config.tls_client_ca.is_some(),
        api_key = config.api_key.is_some(),
        "serving vln.v1.Navigator (health, reflection v1 + v1alpha)"
    );

    // Reaper.
    tokio::spawn(sessions::run_reaper(
        sessions.clone(),
        reap_interval,
        stop_rx.clone(),
    ));

    // Shutdown: health NOT_SERVING first, refuse new episodes, answer the open episodes for
    // the drain delay, then tell streams and tonic (in-flight steps finish).
    {
        let health = health.clone();
        let sessions = sessions.clone();
        tokio::spawn(async move {
            shutdown.await;
            health.drain().await;
            sessions.close();
            let _ = draining_tx.send(true);
            tracing::info!(
                open_sessions = sessions.len(),
                drain_delay_s = drain_delay.as_secs_f64(),
                grace_s = grace.as_secs_f64(),
                "draining: health NOT_SERVING, new episodes refused (UNAVAILABLE); open \
                 episodes are answered for the drain delay"
            );
            if !drain_delay.is_zero() {
                tokio::time::sleep(drain_delay).await;
            }
            tracing::info!(
                open_sessions = sessions.len(),
                "closing the listener: finishing in-flight steps, ending open streams"
            );
            let _ = stop_tx.send(true);
        });
    }

    let mut builder = tonic::transport::Server::builder().tcp_nodelay(true);
    if let Some(tls) = tls {
        builder = builder
            .tls_config(tls)
            .map_err(|e| ServerError::Tls(display_chain(&e)))?;
    }
    let router = builder
        .layer(size_limit::SizeLimitLayer)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    // Only the navigator needs the API key: health and reflection stay open for probes.
    let router = match config.api_key.clone() {
        Some(key) => router.add_service(tonic::service::interceptor::InterceptedService::new(
            navigator,
            auth::RequireApiKey::new(key),
        )),
        None => router.add_service(navigator),
    };
    let task = tokio::spawn(async move {
        let mut stop_for_tonic = stop_rx.clone();
        let mut stop_for_grace = draining_rx;
        let serving = router.serve_with_incoming_shutdown(incoming, async move {
            service::stopped(&mut stop_for_tonic).await;
        });
        let result = tokio::select! {
            r = serving => r.map_err(ServerError::from),
            _ = async {
                service::stopped(&mut stop_for_grace).await;
                tokio::time::sleep(grace).await;
            } => {
                tracing::warn!(grace_s = grace.as_secs_f64(), "shutdown grace period over; exiting with requests in flight");
                Ok(())
            }
        };
        let closed = sessions.clear(EndReason::Shutdown);
        tracing::info!(closed_sessions = closed, "server stopped");
        result
    });
    Ok(RunningServer {
        addr,
        metrics_addr: bound_metrics,
        backend,
        compute_faults,
        task,
    })
}
