//! Shared fixtures: one loaded model per test binary, servers on ephemeral ports, a few real
//! R2R val_seen episodes over their real graphs with the shared hashed features
//! (`vln-test-support`).

#![allow(dead_code)]

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tokio::sync::oneshot;
use vln_client::rpc::{self, Client};
use vln_client::sim::World;
use vln_env::{Connectivity, Episode};
use vln_server::{Backend, RunningServer, ServerConfig};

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
        let (world, episodes) = vln_test_support::val_seen(backend().description().feature_size);
        (world, episodes.into_iter().step_by(97).take(8).collect())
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

/// Connectivity for tests that need the graphs directly.
pub fn connectivity() -> Arc<Connectivity> {
    world_and_episodes().0.connectivity
}
