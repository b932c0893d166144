//! Server configuration: every flag has an environment variable and a `--help` text.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

use crate::batcher::BatchConfig;
use crate::memory::{MemoryBudget, MemoryLimit};
use crate::sessions::Limits;

/// Default gRPC address.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";
/// Default key prefix in the session store.
pub const DEFAULT_STORE_PREFIX: &str = "vln:";

/// Default metrics address.
pub const DEFAULT_METRICS_LISTEN: &str = "127.0.0.1:9464";

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Human,
    /// One JSON object per line.
    Json,
}

/// Arithmetic of the model's dense layers (`--precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    /// f32 everywhere.
    F32,
    /// bf16 products with f32 accumulation (f32 where the CPU has no bf16 unit).
    Bf16,
    /// bf16 where the CPU has a bf16 unit, f32 elsewhere.
    Auto,
}

impl PrecisionArg {
    /// The flag's value, as the model crate names it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::Auto => "auto",
        }
    }
}

/// A bf16 kernel to force (`--bf16-kernel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Bf16KernelArg {
    /// AMX tiles.
    Amx,
    /// AVX512-BF16 dot products.
    Avx512,
}

/// A CPU feature the kernels can be kept from using (`--disable-cpu-features`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CpuFeatureArg {
    /// AMX-BF16 tiles.
    #[value(name = "amx", alias = "amx_bf16", alias = "amx-bf16")]
    Amx,
    /// AVX512-BF16 (hides AMX too).
    #[value(name = "avx512bf16")]
    Avx512bf16,
    /// AVX-512 Foundation (hides all three: the plain candle kernels run).
    #[value(name = "avx512f")]
    Avx512f,
}

impl CpuFeatureArg {
    /// The name the model crate knows it by.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Amx => "amx",
            Self::Avx512bf16 => "avx512bf16",
            Self::Avx512f => "avx512f",
        }
    }
}

/// `vln-server`: serves a GRVLN-BERT navigation model over gRPC (package `vln.v1`).
#[derive(Debug, Clone, Parser)]
#[command(name = "vln-server", version, about, long_about = None)]
pub struct ServerConfig {
    /// Address of the gRPC service (plus health and reflection).
    #[arg(long, env = "VLN_LISTEN", default_value = DEFAULT_LISTEN)]
    pub listen: SocketAddr,

    /// Address of the Prometheus metrics endpoint (GET /metrics); `off` disables it.
    #[arg(long, env = "VLN_METRICS_LISTEN", default_value = DEFAULT_METRICS_LISTEN)]
    pub metrics_listen: String,

    /// Model directory (config.json, model.safetensors, tokenizer.json, metadata.json);
    /// default: the model bundled in the repository (models/default).
    #[arg(long, env = "VLN_MODEL")]
    pub model: Option<PathBuf>,

    /// Feature store (36 x D per viewpoint, as `vln-client features convert` or `vln-client
    /// benchmark generate` writes it) for observations by reference: a Step may then name its
    /// viewpoint (`Observation.viewpoint`) instead of sending the features. Unset: such steps
    /// get FAILED_PRECONDITION.
    #[arg(long, env = "VLN_FEATURES")]
    pub features: Option<PathBuf>,

    /// Arithmetic of the model's dense layers: `f32`; `bf16` (AMX tiles or AVX512-BF16 dot
    /// products, f32 accumulation; f32 where the CPU has neither); `auto` = bf16 where the CPU
    /// has a bf16 unit, f32 elsewhere. The chosen kernel is logged and shown by GetModelInfo.
    #[arg(long, env = "VLN_PRECISION", value_enum, default_value_t = PrecisionArg::Auto)]
    pub precision: PrecisionArg,

    /// Run the dense layers with plain candle matmuls instead of the packed AVX-512 kernels
    /// (to compare or to work around a kernel). `0`, `false`, `no`, `off` or empty turn it off.
    #[arg(long, env = "VLN_MODEL_PLAIN_MATMUL",
          value_parser = clap::builder::FalseyValueParser::new(), default_value_t = false,
          num_args = 0..=1, default_missing_value = "true")]
    pub plain_matmul: bool,

    /// Keep the packed f32 kernel's weights in f16 (half the weight bytes streamed per step;
    /// arithmetic stays f32). Used where the precision resolves to f32.
    #[arg(long, env = "VLN_MODEL_F16_WEIGHTS",
          value_parser = clap::builder::FalseyValueParser::new(), default_value_t = false,
          num_args = 0..=1, default_missing_value = "true")]
    pub f16_weights: bool,

    /// Force one bf16 kernel, `amx` or `avx512` (falling back where this CPU lacks it); default
    /// or empty: the best one.
    #[arg(long, env = "VLN_BF16_KERNEL", value_parser = Bf16KernelChoice::parse)]
    pub bf16_kernel: Option<Bf16KernelChoice>,

    /// Hide CPU features from the kernels, comma-separated `amx`, `avx512bf16`, `avx512f` (to
    /// run a smaller machine's fallback paths on this one): `avx512f` hides all three,
    /// `avx512bf16` hides AMX too. Empty: hide none.
    #[arg(long, env = "VLN_MODEL_DISABLE_CPU_FEATURES", value_parser = CpuFeatureList::parse)]
    pub disable_cpu_features: Option<CpuFeatureList>,

    /// Most concurrent episode sessions; more StartEpisode calls get RESOURCE_EXHAUSTED.
    #[arg(long, env = "VLN_MAX_SESSIONS", default_value_t = 4096)]
    pub max_sessions: usize,

    /// Most memory all open sessions together may hold (each keeps its instruction's keys and
    /// values for every layer): a StartEpisode or resume that would pass it gets
    /// RESOURCE_EXHAUSTED (after evicting sessions already past their idle TTL or lifetime, if
    /// that makes room). A size (`512MiB`, `4GiB`; `4GB` is 10^9 bytes; a plain number is
    /// bytes) or a share of the memory this process may use (`50%`): the tightest cgroup limit
    /// (v2 memory.max, v1 memory.limit_in_bytes), else the machine's MemTotal.
    #[arg(long, env = "VLN_MAX_SESSION_MEMORY", default_value = "50%")]
    pub max_session_memory: MemoryBudget,

    /// Seconds a session may stay unused before the reaper evicts it.
    #[arg(long, env = "VLN_IDLE_TTL", default_value_t = 300.0)]
    pub idle_ttl: f64,

    /// Seconds a session may live at all before the reaper evicts it.
    #[arg(long, env = "VLN_MAX_LIFETIME", default_value_t = 3600.0)]
    pub max_lifetime: f64,

    /// Most steps per episode; the next Step gets FAILED_PRECONDITION.
    #[arg(long, env = "VLN_MAX_STEPS", default_value_t = 100)]
    pub max_steps: u32,

    /// Seconds between two reaper passes.
    #[arg(long, env = "VLN_REAP_INTERVAL", default_value_t = 1.0)]
    pub reap_interval: f64,

    /// Most steps (of different episodes) per batched model call.
    #[arg(long, env = "VLN_MAX_BATCH_SIZE", default_value_t = 64)]
    pub max_batch_size: usize,

    /// Longest a step waits for other episodes' steps to join its batch, microseconds. A
    /// batch goes earlier when it is full or every open episode has a step in it.
    #[arg(long, env = "VLN_MAX_QUEUE_DELAY_US", default_value_t = 2000)]
    pub max_queue_delay_us: u64,

    /// Most steps waiting for the model; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "VLN_MAX_QUEUE", default_value_t = 8192)]
    pub max_queue: usize,

    /// Dedicated compute threads running batched model calls.
    #[arg(long, env = "VLN_COMPUTE_THREADS", default_value_t = 1)]
    pub compute_threads: usize,

    /// Largest accepted request message, bytes (one 36 x 2048 f32 observation is ~295 KB).
    #[arg(long, env = "VLN_MAX_MESSAGE_BYTES", default_value_t = 4 * 1024 * 1024)]
    pub max_message_bytes: usize,

    /// The bound on a shutdown: seconds from SIGTERM/Ctrl-C (the drain delay included) after
    /// which the process exits even with steps still in flight.
    #[arg(
        long,
        visible_alias = "drain-timeout",
        env = "VLN_SHUTDOWN_GRACE",
        default_value_t = 30.0
    )]
    pub shutdown_grace: f64,

    /// Seconds between SIGTERM and closing the listener: health is NOT_SERVING and new episodes
    /// get UNAVAILABLE at once, while the open episodes' steps are still answered, so probes
    /// and balancers move traffic before connections close. Then in-flight steps finish and
    /// open Episode streams end with UNAVAILABLE.
    #[arg(long, env = "VLN_DRAIN_DELAY", default_value_t = 0.0)]
    pub drain_delay: f64,

    /// Seconds between two checks of the compute threads (health NOT_SERVING while none can
    /// take a batch; a dead thread is started again).
    #[arg(long, env = "VLN_HEALTH_CHECK_INTERVAL", default_value_t = 1.0)]
    pub health_check_interval: f64,

    /// A compute thread in one batched call for longer than this many seconds counts as stuck
    /// (health NOT_SERVING while every thread is dead or stuck).
    #[arg(long, env = "VLN_COMPUTE_STALL_TIMEOUT", default_value_t = 60.0)]
    pub compute_stall_timeout: f64,

    /// Log format.
    #[arg(long, env = "VLN_LOG_FORMAT", value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,

    /// External session store, `redis://[:PASSWORD@]HOST[:PORT][/DB]`: every session is
    /// mirrored there (tokens at StartEpisode, s_t and the step count after every Step, with
    /// the idle TTL as expiry) so any replica can continue an episode whose replica was lost.
    /// Unset: sessions live in this process only. A store outage degrades to memory with a
    /// warning (metric `vln_session_store_errors_total`), never to wrong answers; a call for
    /// an episode this replica does not hold is then UNAVAILABLE (retry), not NOT_FOUND.
    #[arg(long, env = "VLN_SESSION_STORE")]
    pub session_store: Option<String>,

    /// Key prefix in the session store (to share one Redis between deployments).
    #[arg(long, env = "VLN_SESSION_STORE_PREFIX", default_value = DEFAULT_STORE_PREFIX)]
    pub session_store_prefix: String,

    /// Longest one session-store call may take, milliseconds, retries on a re-made connection
    /// included; slower calls count as an outage.
    #[arg(long, env = "VLN_SESSION_STORE_TIMEOUT_MS", default_value_t = 250)]
    pub session_store_timeout_ms: u64,

    /// TLS on the gRPC port: the server's certificate chain (PEM). Needs --tls-key.
    #[arg(long, env = "VLN_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,

    /// The private key of --tls-cert (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "VLN_TLS_KEY")]
    pub tls_key: Option<PathBuf>,

    /// Mutual TLS: clients must present a certificate signed by this CA (PEM). Needs
    /// --tls-cert and --tls-key.
    #[arg(long, env = "VLN_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,

    /// Require `authorization: Bearer <key>` on every vln.v1.Navigator call (else
    /// UNAUTHENTICATED); health and reflection stay open for probes. At least 16 printable
    /// characters; never shown in --help or logs.
    #[arg(long, env = "VLN_API_KEY", hide_env_values = true)]
    pub api_key: Option<crate::auth::ApiKey>,

    /// Secret that signs resume tokens (HMAC-SHA256). Set: every Step reply carries a
    /// `resume_token` that StartEpisode on any replica with the same secret and model accepts
    /// to continue the episode. Unset: no tokens are issued or accepted. Use 32+ random bytes.
    #[arg(long, env = "VLN_RESUME_SECRET", hide_env_values = true)]
    pub resume_secret: Option<String>,
}

impl Default for ServerConfig {
    /// The defaults of the command line, ignoring the environment.
    fn default() -> Self {
        Self {
            listen: DEFAULT_LISTEN.parse().expect("valid default address"),
            metrics_listen: DEFAULT_METRICS_LISTEN.into(),
            model: None,
            features: None,
            precision: PrecisionArg::Auto,
            plain_matmul: false,
            f16_weights: false,
            bf16_kernel: None,
            disable_cpu_features: None,
            max_sessions: 4096,
            max_session_memory: MemoryBudget::default(),
            idle_ttl: 300.0,
            max_lifetime: 3600.0,
            max_steps: 100,
            reap_interval: 1.0,
            max_batch_size: 64,
            max_queue_delay_us: 2000,
            max_queue: 8192,
            compute_threads: 1,
            max_message_bytes: 4 * 1024 * 1024,
            shutdown_grace: 30.0,
            drain_delay: 0.0,
            health_check_interval: 1.0,
            compute_stall_timeout: 60.0,
            log_format: LogFormat::Human,
            session_store: None,
            session_store_prefix: DEFAULT_STORE_PREFIX.into(),
            session_store_timeout_ms: 250,
            resume_secret: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            api_key: None,
        }
    }
}

/// A configuration value that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("--{flag}: {message}")]
pub struct ConfigError {
    /// The flag.
    pub flag: &'static str,
    /// What is wrong.
    pub message: String,
}

/// One value of a [`ValueEnum`] (any case); empty means unset, as the model crate's
/// environment variables always had it.
fn optional_enum<E: ValueEnum>(v: &str) -> Result<Option<E>, String> {
    let v = v.trim();
    if v.is_empty() {
        return Ok(None);
    }
    E::from_str(v, true).map(Some).map_err(|_| {
        let names: Vec<String> = E::value_variants()
            .iter()
            .filter_map(|e| e.to_possible_value().map(|p| p.get_name().to_string()))
            .collect();
        format!("expected one of {}, got {v:?}", names.join(", "))
    })
}

/// `--bf16-kernel`: a kernel, or none (an empty value).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bf16KernelChoice(pub Option<Bf16KernelArg>);

impl Bf16KernelChoice {
    fn parse(v: &str) -> Result<Self, String> {
        optional_enum(v).map(Self)
    }
}

/// `--disable-cpu-features`: comma-separated features (any case); empty hides none.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuFeatureList(pub Vec<CpuFeatureArg>);

impl CpuFeatureList {
    fn parse(v: &str) -> Result<Self, String> {
        v.split(',')
            .filter_map(|name| optional_enum(name).transpose())
            .collect::<Result<_, _>>()
            .map(Self)
    }
}

fn seconds(flag: &'static str, v: f64) -> Result<Duration, ConfigError> {
    Duration::try_from_secs_f64(v).map_err(|_| ConfigError {
        flag,
        message: format!("expected a non-negative number of seconds, got {v}"),
    })
}

impl ServerConfig {
    /// The options the model is loaded with.
    pub fn model_options(&self) -> crate::backend::ModelOptions {
        crate::backend::ModelOptions {
            precision: self.precision.as_str().to_string(),
            plain_matmul: self.plain_matmul,
            f16_weights: self.f16_weights,
            bf16_kernel: self.bf16_kernel.and_then(|c| c.0).map(|k| match k {
                Bf16KernelArg::Amx => "amx".to_string(),
                Bf16KernelArg::Avx512 => "avx512".to_string(),
            }),
            disable_cpu_features: self
                .disable_cpu_features
                .iter()
                .flat_map(|l| &l.0)
                .map(|f| f.as_str().to_string())
                .collect(),
        }
    }

    /// The metrics address, `None` when disabled (`off`, `none` or empty).
    pub fn metrics_addr(&self) -> Result<Option<SocketAddr>, ConfigError> {
        let v = self.metrics_listen.trim();
        if v.is_empty() || v.eq_ignore_ascii_case("off") || v.eq_ignore_ascii_case("none") {
            return Ok(None);
        }
        v.parse().map(Some).map_err(|e| ConfigError {
            flag: "metrics-listen",
            message: format!("expected HOST:PORT or `off`, got {v:?} ({e})"),
        })
    }

    /// The session memory budget in bytes, resolved against `limit` (the memory the process
    /// may use, [`MemoryLimit::detect`]).
    pub fn session_memory_budget(&self, limit: &MemoryLimit) -> Result<usize, ConfigError> {
        let bytes = self
            .max_session_memory
            .resolve(limit)
            .map_err(|message| ConfigError {
                flag: "max-session-memory",
                message,
            })?;
        Ok(usize::try_from(bytes).unwrap_or(usize::MAX))
    }

    /// The session limits, the memory budget resolved against `limit`.
    pub fn limits(&self, limit: &MemoryLimit) -> Result<Limits, ConfigError> {
        if self.max_sessions == 0 {
            return Err(ConfigError {
                flag: "max-sessions",
                message: "must be at least 1".into(),
            });
        }
        Ok(Limits {
            max_sessions: self.max_sessions,
            max_memory_bytes: self.session_memory_budget(limit)?,
            idle_ttl: seconds("idle-ttl", self.idle_ttl)?,
            max_lifetime: seconds("max-lifetime", self.max_lifetime)?,
            max_steps: self.max_steps,
        })
    }

    /// The batching settings.
    pub fn batch(&self) -> Result<BatchConfig, ConfigError> {
        if self.max_batch_size == 0 {
            return Err(ConfigError {
                flag: "max-batch-size",
                message: "must be at least 1".into(),
            });
        }
        if self.compute_threads == 0 {
            return Err(ConfigError {
                flag: "compute-threads",
                message: "must be at least 1".into(),
            });
        }
        Ok(BatchConfig {
            max_batch_size: self.max_batch_size,
            max_queue_delay: Duration::from_micros(self.max_queue_delay_us),
            threads: self.compute_threads,
            max_queue: self.max_queue.max(1),
        })
    }

    /// The reaper interval.
    pub fn reap_interval(&self) -> Result<Duration, ConfigError> {
        let d = seconds("reap-interval", self.reap_interval)?;
        if d.is_zero() {
            return Err(ConfigError {
                flag: "reap-interval",
                message: "must be positive".into(),
            });
        }
        Ok(d)
    }

    /// The resume-token secret, when set (empty counts as unset).
    pub fn resume_secret(&self) -> Result<Option<&[u8]>, ConfigError> {
        match self.resume_secret.as_deref() {
            None | Some("") => Ok(None),
            Some(s) if s.len() < 16 => Err(ConfigError {
                flag: "resume-secret",
                message: format!(
                    "expected at least 16 bytes (32 random bytes are advised), got {}",
                    s.len()
                ),
            }),
            Some(s) => Ok(Some(s.as_bytes())),
        }
    }

    /// The session-store call timeout.
    pub fn session_store_timeout(&self) -> Result<Duration, ConfigError> {
        if self.session_store_timeout_ms == 0 {
            return Err(ConfigError {
                flag: "session-store-timeout-ms",
                message: "must be at least 1".into(),
            });
        }
        Ok(Duration::from_millis(self.session_store_timeout_ms))
    }

    /// The TLS settings, `None` for plaintext.
    pub fn tls(&self) -> Result<Option<tonic::transport::ServerTlsConfig>, ConfigError> {
        crate::tls::server_config(
            self.tls_cert.as_deref(),
            self.tls_key.as_deref(),
            self.tls_client_ca.as_deref(),
        )
    }

    /// The shutdown grace period.
    pub fn shutdown_grace(&self) -> Result<Duration, ConfigError> {
        seconds("shutdown-grace", self.shutdown_grace)
    }

    /// The drain delay (at most the shutdown grace).
    pub fn drain_delay(&self) -> Result<Duration, ConfigError> {
        Ok(seconds("drain-delay", self.drain_delay)?.min(self.shutdown_grace()?))
    }

    /// The compute-thread health check interval and stall timeout.
    pub fn compute_health(&self) -> Result<(Duration, Duration), ConfigError> {
        let interval = seconds("health-check-interval", self.health_check_interval)?;
        if interval.is_zero() {
            return Err(ConfigError {
                flag: "health-check-interval",
                message: "must be positive".into(),
            });
        }
        Ok((
            interval,
            seconds("compute-stall-timeout", self.compute_stall_timeout)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_arguments_gives_the_documented_defaults() {
        let parsed = ServerConfig::try_parse_from(["vln-server"]).unwrap();
        let d = ServerConfig::default();
        // The environment may override; only compare when it does not.
        if std::env::vars().all(|(k, _)| !k.starts_with("VLN_")) {
            assert_eq!(parsed.listen, d.listen);
            assert_eq!(parsed.max_sessions, d.max_sessions);
            assert_eq!(parsed.max_queue_delay_us, d.max_queue_delay_us);
            assert_eq!(parsed.metrics_listen, d.metrics_listen);
        }
        assert_eq!(d.listen.to_string(), "127.0.0.1:50051");
    }

    #[test]
    fn metrics_can_be_disabled_and_bad_values_are_named() {
        let mut c = ServerConfig {
            metrics_listen: "off".into(),
            ..Default::default()
        };
        assert_eq!(c.metrics_addr().unwrap(), None);
        c.metrics_listen = "nope".into();
        assert!(c
            .metrics_addr()
            .unwrap_err()
            .to_string()
            .starts_with("--metrics-listen"));
        c.resume_secret = Some("short".into());
        assert!(c
            .resume_secret()
            .unwrap_err()
            .to_string()
            .starts_with("--resume-secret"));
        c.resume_secret = Some(String::new());
        assert_eq!(c.resume_secret().unwrap(), None);
        c.idle_ttl = -1.0;
        assert!(c
            .limits(&MemoryLimit::detect())
            .unwrap_err()
            .to_string()
            .starts_with("--idle-ttl"));
    }

    #[test]
    fn the_api_key_is_hidden_from_help_and_debug_and_tls_flags_come_in_pairs() {
        let key = "flag-key-0123456789abcdef";
        let parsed = ServerConfig::try_parse_from(["vln-server", "--api-key", key]).unwrap();
        assert_eq!(parsed.api_key.as_ref().map(|k| k.expose()), Some(key));
        assert!(!format!("{parsed:?}").contains(key));
        let help = <ServerConfig as clap::CommandFactory>::command()
            .render_long_help()
            .to_string();
        assert!(help.contains("--api-key"), "{help}");
        assert!(help.contains("--drain-timeout"), "{help}");
        let err = ServerConfig::try_parse_from(["vln-server", "--api-key", "short"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("at least 16"), "{err}");
        let only_cert = ServerConfig {
            tls_cert: Some("cert.pem".into()),
            ..Default::default()
        };
        assert!(only_cert
            .tls()
            .unwrap_err()
            .to_string()
            .starts_with("--tls-key: required"));
        let only_ca = ServerConfig {
            tls_client_ca: Some("ca.pem".into()),
            ..Default::default()
        };
        assert!(only_ca
            .tls()
            .unwrap_err()
            .to_string()
            .starts_with("--tls-client-ca: needs"));
        let missing = ServerConfig {
            tls_cert: Some("/nonexistent/cert.pem".into()),
            tls_key: Some("/nonexistent/key.pem".into()),
            ..Default::default()
        };
        let err = missing.tls().unwrap_err().to_string();
        assert!(
            err.starts_with("--tls-cert: reading /nonexistent/cert.pem"),
            "{err}"
        );
        assert!(ServerConfig::default().tls().unwrap().is_none());
    }

    #[test]
    fn the_model_knobs_are_flags_shown_in_help() {
        let help = <ServerConfig as clap::CommandFactory>::command()
            .render_long_help()
            .to_string();
        for flag in [
            "--precision",
            "--plain-matmul",
            "--f16-weights",
            "--bf16-kernel",
            "--disable-cpu-features",
        ] {
            assert!(help.contains(flag), "{flag} missing from\n{help}");
        }
        let parsed = ServerConfig::try_parse_from([
            "vln-server",
            "--precision",
            "bf16",
            "--plain-matmul",
            "--bf16-kernel",
            "AVX512",
            "--disable-cpu-features",
            "amx,avx512bf16",
        ])
        .unwrap();
        let o = parsed.model_options();
        assert_eq!(o.precision, "bf16");
        assert!(o.plain_matmul && !o.f16_weights);
        assert_eq!(o.bf16_kernel.as_deref(), Some("avx512"));
        assert_eq!(o.disable_cpu_features, ["amx", "avx512bf16"]);
        let parsed = ServerConfig::try_parse_from(["vln-server", "--plain-matmul", "0"]).unwrap();
        assert!(!parsed.plain_matmul);
        assert!(ServerConfig::try_parse_from(["vln-server", "--precision", "f16"]).is_err());
        assert_eq!(
            ServerConfig::default().model_options(),
            crate::backend::ModelOptions::default()
        );
    }

    #[test]
    fn the_session_memory_budget_is_a_size_or_a_share_of_the_limit() {
        use crate::memory::LimitSource;
        let limit = MemoryLimit {
            bytes: Some(16 << 30),
            source: LimitSource::MemTotal,
        };
        let parsed =
            ServerConfig::try_parse_from(["vln-server", "--max-session-memory", "512MiB"]).unwrap();
        assert_eq!(parsed.limits(&limit).unwrap().max_memory_bytes, 512 << 20);
        let parsed =
            ServerConfig::try_parse_from(["vln-server", "--max-session-memory", "25%"]).unwrap();
        assert_eq!(parsed.limits(&limit).unwrap().max_memory_bytes, 4 << 30);
        // The default is half of the limit.
        assert_eq!(
            ServerConfig::default()
                .limits(&limit)
                .unwrap()
                .max_memory_bytes,
            8 << 30
        );
        let err = ServerConfig::try_parse_from(["vln-server", "--max-session-memory", "lots"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("--max-session-memory"), "{err}");
        assert!(err.contains("expected a size such as `512MiB`"), "{err}");
        let unknown = MemoryLimit {
            bytes: None,
            source: LimitSource::Unknown,
        };
        let err = ServerConfig::default()
            .limits(&unknown)
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--max-session-memory: "), "{err}");
    }
}
