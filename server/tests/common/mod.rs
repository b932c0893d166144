//! Helpers of the tests that run real `vln-server` processes: replicas, a replay world, a
//! replay that kills a replica mid-run, and the outside-part checks (the helpers every test
//! shares are in `vln-test-support`).

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use vln_client::rpc::{self, Client};
use vln_client::sim::World;
use vln_env::Episode;

include!("../../../tests/support/outside_part.rs");

/// The nginx binary: `VLN_TEST_NGINX`, else `nginx` on PATH or in /usr/sbin.
pub fn nginx_binary(test: &str) -> Option<std::path::PathBuf> {
    let found = std::env::var_os("VLN_TEST_NGINX")
        .map(std::path::PathBuf::from)
        .or_else(|| {
            let path = std::env::var_os("PATH").unwrap_or_default();
            std::env::split_paths(&path)
                .chain([std::path::PathBuf::from("/usr/sbin")])
                .map(|dir| dir.join("nginx"))
                .find(|p| p.is_file())
        });
    if found.is_none() {
        outside_part_missing(
            test,
            "nginx",
            "apt-get install nginx (Debian's 1.22 or later; .ci/run installs it)",
        );
    }
    found
}

pub fn redis_url(test: &str) -> Option<String> {
    match std::env::var("VLN_TEST_REDIS_URL") {
        Ok(u) if !u.trim().is_empty() => Some(u),
        _ => {
            outside_part_missing(
                test,
                "a Redis server (VLN_TEST_REDIS_URL)",
                "start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 \
                 (.ci/run does both)",
            );
            None
        }
    }
}

/// A `vln-server` child process, killed when dropped.
pub struct Replica {
    pub child: Child,
    pub url: String,
    pub addr: SocketAddr,
}

impl Replica {
    pub fn spawn(redis: &str, prefix: &str) -> Self {
        Self::spawn_with(redis, prefix, &[])
    }

    pub fn spawn_with(redis: &str, prefix: &str, extra: &[&str]) -> Self {
        // An ephemeral port unless `extra` names one.
        let listen: &[&str] = if extra.contains(&"--listen") {
            &[]
        } else {
            &["--listen", "127.0.0.1:0"]
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_vln-server"))
            .args(listen)
            .args(["--metrics-listen", "off"])
            .args(["--log-format", "json", "--session-store", redis])
            .args(["--session-store-prefix", prefix])
            .args(["--session-store-timeout-ms", "2000"])
            .args(extra)
            .env_remove("VLN_RESUME_SECRET")
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("vln-server starts");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = mpsc::channel::<SocketAddr>();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
                    continue;
                };
                let fields = &v["fields"];
                if fields["message"]
                    .as_str()
                    .is_some_and(|m| m.starts_with("serving vln.v1.Navigator"))
                {
                    if let Some(addr) = fields["addr"].as_str().and_then(|a| a.parse().ok()) {
                        let _ = tx.send(addr);
                    }
                }
                if fields["message"]
                    .as_str()
                    .is_some_and(|m| m.starts_with("session store unreachable"))
                {
                    eprintln!("replica log: {line}");
                }
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(120))
            .expect("the replica logs its address");
        Self {
            child,
            url: format!("http://{addr}"),
            addr,
        }
    }

    /// SIGKILL: the process dies at once, nothing is drained or flushed.
    pub fn kill(&mut self) {
        self.child.kill().expect("kill the replica");
        self.child.wait().expect("reap the replica");
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Real val_seen episodes over their graphs, with hashed features.
pub fn replay_world(dim: usize, count: usize) -> (World, Vec<Episode>) {
    let (world, episodes) = vln_test_support::val_seen(dim);
    (
        world,
        episodes.into_iter().step_by(53).take(count).collect(),
    )
}

/// Replays `episodes` (`concurrency` at a time) and calls `kill` (which SIGKILLs a replica) once three
/// episodes are done.
pub async fn replay_killing(
    client: &Client,
    world: &World,
    episodes: &[Episode],
    concurrency: usize,
    options: &rpc::RunOptions,
    kill: &mut dyn FnMut(),
) -> vln_client::replay::ReplayOutcome {
    let progress = indicatif::ProgressBar::hidden();
    progress.set_length(episodes.len() as u64);
    let run =
        vln_client::replay::replay_with(client, world, episodes, concurrency, options, &progress);
    tokio::pin!(run);
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    let mut killed = false;
    let outcome = loop {
        tokio::select! {
            out = &mut run => break out.expect("the replay rides through the lost replica"),
            () = tokio::time::sleep(Duration::from_millis(5)) => {
                if !killed && progress.position() >= 3 {
                    kill();
                    killed = true;
                }
                assert!(std::time::Instant::now() < deadline, "the replay takes too long");
            }
        }
    };
    assert!(killed, "the replay finished before the replica was killed");
    outcome
}
