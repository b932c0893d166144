//! Shared fixtures: one loaded model per test binary, servers on ephemeral ports, a few real
//! R2R val_seen episodes over their real graphs, and deterministic synthetic features.

#![allow(dead_code)]

use std::borrow::Cow;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tokio::sync::oneshot;
use vln_client::rpc::{self, Client};
use vln_client::sim::World;
use vln_env::{Connectivity, EnvError, Episode, FeatureSource};
use vln_server::{Backend, RunningServer, ServerConfig};

/// Deterministic pseudo-random features per (scan, viewpoint), generated on demand.
pub struct HashFeatures {
    pub dim: usize,
}

impl FeatureSource for HashFeatures {
    fn dim(&self) -> usize {
        self.dim
    }
    fn view_features(&self, scan: &str, viewpoint: &str) -> Result<Cow<'_, [f32]>, EnvError> {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in scan.bytes().chain([b'/']).chain(viewpoint.bytes()) {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        let mut out = Vec::with_capacity(36 * self.dim);
        for _ in 0..36 * self.dim {
            h ^= h << 13;
            h ^= h >> 7;
            h ^= h << 17;
            out.push((h >> 40) as f32 / (1u64 << 24) as f32);
        }
        Ok(Cow::Owned(out))
    }
}

/// The bundled model, loaded once.
pub fn backend() -> Arc<Backend> {
    static B: OnceLock<Arc<Backend>> = OnceLock::new();
    B.get_or_init(|| {
        vln_server::load_backend(&ServerConfig::default()).expect("the bundled model loads")
    })
    .clone()
}

/// A few real val_seen episodes and a world over their scans.
pub fn world_and_episodes() -> (World, Vec<Episode>) {
    static W: OnceLock<(World, Vec<Episode>)> = OnceLock::new();
    W.get_or_init(|| {
        let data = vln_env::repo_data_dir().join("r2r");
        let text =
            vln_env::read_maybe_gz(&data.join("R2R_val_seen.json")).expect("val_seen is bundled");
        let all = vln_env::Connectivity::load_bundled().expect("bundled graphs load");
        let episodes =
            vln_env::parse_r2r("R2R_val_seen.json", &text, &all).expect("val_seen parses");
        let picked: Vec<Episode> = episodes.into_iter().step_by(97).take(8).collect();
        let dim = backend().description().feature_size;
        let world = World {
            connectivity: Arc::new(all),
            features: Arc::new(HashFeatures { dim }),
        };
        (world, picked)
    })
    .clone()
}

/// A test configuration: ephemeral port, metrics off.
pub fn config() -> ServerConfig {
    ServerConfig {
        listen: "127.0.0.1:0".parse().expect("address"),
        metrics_listen: "off".into(),
        ..ServerConfig::default()
    }
}

/// A running server plus the trigger of its graceful shutdown.
pub struct TestServer {
    pub server: Option<RunningServer>,
    pub url: String,
    stop: Option<oneshot::Sender<()>>,
}

impl TestServer {
    /// Starts a server with `config`.
    pub async fn start(config: ServerConfig) -> Self {
        let (tx, rx) = oneshot::channel::<()>();
        let server = vln_server::start_with_backend(config, backend(), async move {
            let _ = rx.await;
        })
        .await
        .expect("server starts");
        let url = format!("http://{}", server.addr);
        Self {
            server: Some(server),
            url,
            stop: Some(tx),
        }
    }

    /// A connected client.
    pub async fn client(&self) -> Client {
        rpc::connect(&self.url).await.expect("client connects")
    }

    /// Begins the graceful shutdown.
    pub fn shutdown(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }

    /// Shuts down and waits (bounded) for the server to exit.
    pub async fn stop(mut self) {
        self.shutdown();
        if let Some(s) = self.server.take() {
            tokio::time::timeout(Duration::from_secs(30), s.wait())
                .await
                .expect("server exits in time")
                .expect("server exits cleanly");
        }
    }
}

/// The largest absolute difference of two equally long slices.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Connectivity for tests that need the graphs directly.
pub fn connectivity() -> Arc<Connectivity> {
    world_and_episodes().0.connectivity
}
