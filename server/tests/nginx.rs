//! nginx (Debian's, `hash $http_x_episode_id consistent`, `grpc_pass`) in front of three real
//! `vln-server` replicas sharing Redis, with the shipped `deploy/nginx/nginx.conf` (its
//! addresses replaced by ephemeral loopback ports): `vln-client replay` (the library call the
//! CLI makes, with the CLI's default retries) over unary calls carrying `x-episode-id` and
//! over Episode streams, 48 episodes 16 at a time; one replica is SIGKILLed after three episodes,
//! and every episode still finishes with exactly the trajectories and metrics of an
//! uninterrupted run.
//!
//! Needs nginx and Redis (`.ci/run` installs both); without them the test is `#[ignore]`d with
//! the reason (`build.rs`) and FAILS under CI.

mod common;

use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{nginx_binary, redis_url, replay_killing, replay_world, Replica};
use vln_client::rpc;

/// nginx running the shipped configuration, killed when dropped.
struct Nginx {
    child: Child,
    addr: SocketAddr,
    _prefix: tempfile::TempDir,
}

impl Nginx {
    fn start(binary: &std::path::Path, replicas: &[SocketAddr]) -> Self {
        let conf = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/nginx/nginx.conf"),
        )
        .expect("deploy/nginx/nginx.conf");
        let listen = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
            l.local_addr().expect("address")
        };
        let mut conf = conf.replace("127.0.0.1:8080", &listen.to_string());
        for (shipped, real) in ["127.0.0.1:50061", "127.0.0.1:50062", "127.0.0.1:50063"]
            .iter()
            .zip(replicas)
        {
            assert!(conf.contains(shipped), "the shipped config lists {shipped}");
            conf = conf.replace(shipped, &real.to_string());
        }
        let prefix = tempfile::tempdir().expect("nginx prefix");
        std::fs::create_dir_all(prefix.path().join("logs")).expect("logs");
        std::fs::create_dir_all(prefix.path().join("tmp")).expect("tmp");
        std::fs::write(prefix.path().join("nginx.conf"), conf).expect("write nginx.conf");
        let child = Command::new(binary)
            .arg("-p")
            .arg(prefix.path())
            // One process (no master to outlive a kill, no orphaned workers).
            .args(["-c", "nginx.conf", "-e", "stderr"])
            .args(["-g", "daemon off; master_process off;"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("nginx starts");
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(listen).is_err() {
            assert!(
                Instant::now() < deadline,
                "nginx does not listen on {listen}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Self {
            child,
            addr: listen,
            _prefix: prefix,
        }
    }
}

impl Drop for Nginx {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The replica with the most open sessions (asked directly, not through nginx).
async fn busiest(replicas: &[Replica]) -> (usize, u32) {
    let mut open = Vec::new();
    for r in replicas {
        let mut c = rpc::connect(&r.url).await.expect("connect a replica");
        open.push(rpc::model_info(&mut c).await.expect("info").active_sessions);
    }
    eprintln!("open sessions per replica: {open:?}");
    let k = (0..open.len()).max_by_key(|&k| open[k]).unwrap_or(0);
    (k, open[k])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[cfg_attr(
    not(all(vln_test_redis, vln_test_nginx)),
    ignore = "needs nginx and Redis: apt-get install nginx redis-server, start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 (.ci/run does all)"
)]
async fn nginx_in_front_of_three_replicas_rides_through_a_sigkill() {
    const TEST: &str = "nginx_in_front_of_three_replicas_rides_through_a_sigkill";
    let Some(redis) = redis_url(TEST) else {
        return;
    };
    let Some(nginx) = nginx_binary(TEST) else {
        return;
    };
    let run = format!(
        "vln-test-nginx-{}-{}:",
        std::process::id(),
        vln_server::record::now_unix_ms()
    );
    let secret = ["--resume-secret", "nginx-test-secret-0123456789abcdef"];
    let mut replicas: Vec<Replica> = (0..3)
        .map(|_| Replica::spawn_with(&redis, &run, &secret))
        .collect();
    let addrs: Vec<SocketAddr> = replicas.iter().map(|r| r.addr).collect();
    let proxy = Nginx::start(&nginx, &addrs);
    let url = format!("http://{}", proxy.addr);
    let mut client = rpc::connect(&url).await.expect("connect through nginx");
    let dim = rpc::model_info(&mut client)
        .await
        .expect("GetModelInfo through nginx")
        .feature_size as usize;
    let (world, episodes) = replay_world(dim, 48);
    let options = |transport| rpc::RunOptions {
        max_steps: 15,
        transport,
        return_attention: false,
        ignore_stop: false,
        // The CLI's defaults (`--retries 8 --retry-backoff-ms 100`).
        retry: rpc::RetryPolicy::default(),
    };
    let hidden = indicatif::ProgressBar::hidden();
    for transport in [rpc::Transport::Unary, rpc::Transport::Stream] {
        let opts = options(transport);
        let reference =
            vln_client::replay::replay_with(&client, &world, &episodes, 16, &opts, &hidden)
                .await
                .expect("an uninterrupted replay through nginx");
        assert_eq!(reference.retries, 0, "{transport:?}: nothing to retry");
        // Kill the replica holding the most episodes of the run, after three episodes.
        let mut killed = None;
        let outcome = {
            let replicas = &mut replicas;
            let killed = &mut killed;
            let mut kill = || {
                let (k, open) = tokio::task::block_in_place(|| {
                    tokio::runtime::Handle::current().block_on(busiest(replicas))
                });
                assert!(open > 0, "the killed replica holds open episodes");
                replicas[k].kill();
                *killed = Some(k);
            };
            replay_killing(&client, &world, &episodes, 16, &opts, &mut kill).await
        };
        let k = killed.expect("a replica was killed");
        eprintln!(
            "{transport:?}: replica {k} killed; {} calls retried, {} steps",
            outcome.retries, outcome.steps
        );
        // (Retries may be 0: a call that nginx could not connect to the dead replica is
        // passed to the next one by nginx itself.)
        assert_eq!(outcome.summary, reference.summary, "{transport:?}: metrics");
        assert_eq!(
            outcome.entries, reference.entries,
            "{transport:?}: trajectories"
        );
        assert_eq!(
            outcome.steps, reference.steps,
            "{transport:?}: every step once"
        );
        // The killed replica comes back on its port (nginx's upstream list is fixed).
        let listen = replicas[k].addr.to_string();
        let mut extra = secret.to_vec();
        extra.extend(["--listen", listen.as_str()]);
        replicas[k] = Replica::spawn_with(&redis, &run, &extra);
        assert_eq!(replicas[k].addr, addrs[k]);
    }
    // Every episode ended: no session is left open on any replica.
    for r in &replicas {
        let mut c = rpc::connect(&r.url).await.expect("connect a replica");
        let info = rpc::model_info(&mut c).await.expect("info");
        assert_eq!(info.active_sessions, 0, "{}", r.url);
    }
}
