//! The session store (Redis, shared by the replicas) restarts mid-run and loses its data
//! (no persistence, as `.ci/run` and most caches run it). What the service promises then:
//!
//! - **No episode is lost while its replica stays up**: every replica keeps its sessions in
//!   memory, so steps during the outage and after it are answered as in an uninterrupted run
//!   (store errors are warnings and `vln_session_store_errors_total`, never a failed call), and
//!   new episodes start during the outage.
//! - **Failover works again from each episode's first step after the store is back**: that
//!   step writes the episode's record afresh, so if its replica is lost later, another replica
//!   rebuilds the episode and answers exactly as the lost one would have.
//! - **A store error is never NOT_FOUND**: a replica's connection to the old Redis is broken
//!   after the restart; the call that finds out re-makes it and sends the command again within
//!   `--session-store-timeout-ms`, so B's first store read after the restart is answered (or,
//!   if the store still cannot be asked, UNAVAILABLE naming the episode and the store error,
//!   and the client's retry of the same step number is answered, taken once). NOT_FOUND only
//!   when the store answered that the episode is not there; while the store is down, a replica
//!   asked for an episode it does not hold answers UNAVAILABLE (Step and EndEpisode). A write
//!   that fails is a warning, as during the outage.
//! - **The clear error**: an episode whose replica is lost after the restart but before the
//!   episode's next step has no record anywhere; another replica answers its steps NOT_FOUND,
//!   naming the episode. Ride through that with resume tokens (`--resume-secret`), which do
//!   not depend on the store.
//!
//! The test runs its own `redis-server` on a free port (so it can kill and restart it) and two
//! real `vln-server` replicas. It needs Redis like the other failover tests (`build.rs` marks
//! it ignored without `VLN_TEST_REDIS_URL` or `CI`; under CI a missing `redis-server` FAILS).

mod common;

include!("../../tests/support/outside_part.rs");

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tonic::Code;
use vln_client::rpc::{self, Client};
use vln_test_support::rpc::{end, send_step, start_text as start, step, step_request};
use vln_test_support::{first_candidate_walk, max_abs_diff, val_seen};

use common::Replica;

/// Steps per episode in all.
const STEPS: usize = 6;
/// Episodes run at the same time.
const EPISODES: usize = 3;

/// The `redis-server` binary: `VLN_TEST_REDIS_SERVER`, else on PATH or in /usr/bin.
fn redis_server_binary(test: &str) -> Option<PathBuf> {
    let found = std::env::var_os("VLN_TEST_REDIS_SERVER")
        .map(PathBuf::from)
        .or_else(|| {
            let path = std::env::var_os("PATH").unwrap_or_default();
            std::env::split_paths(&path)
                .chain([PathBuf::from("/usr/bin")])
                .map(|dir| dir.join("redis-server"))
                .find(|p| p.is_file())
        });
    if found.is_none() {
        outside_part_missing(
            test,
            "redis-server",
            "apt-get install redis-server (.ci/run installs it)",
        );
    }
    found
}

/// A `redis-server` child on one port, without persistence, killed when dropped.
struct OwnRedis {
    binary: PathBuf,
    port: u16,
    child: Option<Child>,
}

impl OwnRedis {
    fn start(binary: PathBuf) -> Self {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let mut r = Self {
            binary,
            port,
            child: None,
        };
        r.restart();
        r
    }

    fn url(&self) -> String {
        format!("redis://127.0.0.1:{}", self.port)
    }

    /// SIGKILL: the store is gone, with everything it held.
    fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts it (again, empty) on the same port and waits until it answers.
    fn restart(&mut self) {
        self.kill();
        let child = Command::new(&self.binary)
            .args(["--bind", "127.0.0.1", "--port", &self.port.to_string()])
            .args(["--save", "", "--appendonly", "no"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("redis-server starts");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(20);
        let client = redis::Client::open(self.url()).expect("redis url");
        loop {
            if let Ok(mut conn) = client.get_connection() {
                if redis::cmd("PING").query::<String>(&mut conn).is_ok() {
                    return;
                }
            }
            assert!(Instant::now() < deadline, "redis-server does not answer");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The steps stored for an episode (`None`: no record).
    fn stored_steps(&self, prefix: &str, id: &str) -> Option<u32> {
        let client = redis::Client::open(self.url()).expect("redis url");
        let mut conn = client.get_connection().expect("redis connects");
        redis::cmd("HGET")
            .arg(format!("{prefix}episode:{id}"))
            .arg("steps")
            .query::<Option<String>>(&mut conn)
            .expect("HGET")
            .and_then(|s| s.parse().ok())
    }
}

impl Drop for OwnRedis {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Waits until replica `client` writes to the store again after the restart (its connection
/// is re-established with a 50-500 ms backoff): a probe episode's record appears.
async fn wait_for_store(client: &mut Client, redis: &OwnRedis, prefix: &str) {
    let deadline = Instant::now() + Duration::from_secs(20);
    for k in 0.. {
        let id = format!("probe-{k}");
        start(client, &id, "walk to the door").await.expect("probe");
        let stored = redis.stored_steps(prefix, &id).is_some();
        end(client, &id).await.expect("end probe");
        if stored {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "the replica never wrote to the restarted store"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[cfg_attr(
    not(vln_test_redis),
    ignore = "needs Redis: start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 (.ci/run does both)"
)]
async fn a_redis_restart_mid_run_loses_no_episode_and_failover_resumes() {
    let test = "a_redis_restart_mid_run_loses_no_episode_and_failover_resumes";
    let Some(binary) = redis_server_binary(test) else {
        return;
    };
    let mut redis = OwnRedis::start(binary);
    let prefix = format!("vln-restart-{}:", std::process::id());
    let mut a = Replica::spawn(&redis.url(), &prefix);
    let b = Replica::spawn(&redis.url(), &prefix);
    let mut ca = rpc::connect(&a.url).await.expect("connect A");
    let mut cb = rpc::connect(&b.url).await.expect("connect B");
    let dim = rpc::model_info(&mut ca).await.expect("info").feature_size as usize;
    let (world, episodes) = val_seen(dim);
    let work: Vec<_> = episodes
        .into_iter()
        .step_by(97)
        .map(|ep| {
            let obs = first_candidate_walk(&world, &ep, STEPS);
            (ep, obs)
        })
        .filter(|(_, o)| o.len() == STEPS)
        .take(EPISODES)
        .collect();
    assert_eq!(work.len(), EPISODES, "not enough walks of {STEPS} steps");

    // Uninterrupted reference runs on B.
    let mut reference = Vec::new();
    for (k, (ep, obs)) in work.iter().enumerate() {
        let id = format!("ref-{k}");
        start(&mut cb, &id, &ep.instruction)
            .await
            .expect("start ref");
        let mut probs = Vec::new();
        for o in obs {
            probs.push(step(&mut cb, &id, o).await.expect("ref step").probabilities);
        }
        end(&mut cb, &id).await.expect("end ref");
        reference.push(probs);
    }
    let check = |k: usize, t: usize, p: &[f32], where_: &str| {
        let d = max_abs_diff(p, &reference[k][t]);
        assert!(d <= 1e-5, "episode {k} step {} {where_}: {d}", t + 1);
    };

    // Steps 1-2 on A with the store up; one more episode ("quiet") takes a step.
    for (k, (ep, obs)) in work.iter().enumerate() {
        let id = format!("run-{k}");
        start(&mut ca, &id, &ep.instruction)
            .await
            .expect("start on A");
        for (t, o) in obs.iter().take(2).enumerate() {
            let r = step(&mut ca, &id, o).await.expect("step on A");
            check(k, t, &r.probabilities, "before the outage");
        }
        assert_eq!(redis.stored_steps(&prefix, &id), Some(2));
    }
    start(&mut ca, "quiet", &work[0].0.instruction)
        .await
        .expect("start quiet");
    step(&mut ca, "quiet", &work[0].1[0])
        .await
        .expect("quiet step");

    // The store dies: step 3 is answered from memory, and a new episode starts.
    redis.kill();
    for (k, (_, obs)) in work.iter().enumerate() {
        let r = step(&mut ca, &format!("run-{k}"), &obs[2])
            .await
            .expect("a step during the outage is answered");
        check(k, 2, &r.probabilities, "during the outage");
    }
    start(&mut ca, "during", &work[1].0.instruction)
        .await
        .expect("an episode starts during the outage");
    let first = step(&mut ca, "during", &work[1].1[0])
        .await
        .expect("its step");
    check(
        1,
        0,
        &first.probabilities,
        "of an episode started during the outage",
    );

    // The store comes back empty. Once A reaches it again, each episode's next step (4)
    // writes its record afresh; "quiet" takes no step and stays without a record.
    redis.restart();
    assert_eq!(
        redis.stored_steps(&prefix, "run-0"),
        None,
        "the restart lost the data"
    );
    wait_for_store(&mut ca, &redis, &prefix).await;
    for (k, (_, obs)) in work.iter().enumerate() {
        let id = format!("run-{k}");
        let r = step(&mut ca, &id, &obs[3])
            .await
            .expect("step after the restart");
        check(k, 3, &r.probabilities, "after the restart");
        assert_eq!(
            redis.stored_steps(&prefix, &id),
            Some(4),
            "{id} stored afresh"
        );
    }
    let second = step(&mut ca, "during", &work[1].1[1])
        .await
        .expect("its step 2");
    check(
        1,
        1,
        &second.probabilities,
        "of an episode started during the outage",
    );
    assert_eq!(redis.stored_steps(&prefix, "quiet"), None);

    // A is lost: B rebuilds every episode that stepped since the restart and goes on exactly.
    // B has not used the store since the restart: its first read finds the broken connection,
    // re-makes it and is answered. Were the store still unreachable it would be UNAVAILABLE
    // (never NOT_FOUND) and the retry of the same step number answered; at most once here.
    a.kill();
    let mut unavailable = 0;
    for (k, (_, obs)) in work.iter().enumerate() {
        let id = format!("run-{k}");
        for (t, o) in obs.iter().enumerate().skip(4) {
            let number = t as u32 + 1;
            let request = step_request(&id, number, o);
            let r = match send_step(&mut cb, request.clone()).await {
                Ok(r) => r,
                Err(s) if s.code() == Code::Unavailable => {
                    assert!(
                        s.message().contains(&format!("{id:?}"))
                            && s.message().contains("session store"),
                        "UNAVAILABLE names the episode and the store error: {}",
                        s.message()
                    );
                    unavailable += 1;
                    send_step(&mut cb, request.clone())
                        .await
                        .expect("the retry on B is answered")
                }
                Err(s) => panic!(
                    "step {number} of {id} on B after failover (the episode is in the store, \
                     so never NOT_FOUND): {s:?}"
                ),
            };
            assert_eq!(r.step, number, "a retried step is taken once");
            check(k, t, &r.probabilities, "on B");
            if k == 0 && t == 4 {
                // The same step number again is the recorded reply, nothing advanced.
                let again = send_step(&mut cb, request).await.expect("a retry");
                assert_eq!(again.step, number);
                assert_eq!(again.probabilities, r.probabilities);
            }
        }
        assert_eq!(end(&mut cb, &id).await.expect("end on B") as usize, STEPS);
    }
    let third = step(&mut cb, "during", &work[1].1[2])
        .await
        .expect("during, on B");
    assert_eq!(third.step, 3);
    check(
        1,
        2,
        &third.probabilities,
        "of an episode started during the outage, on B",
    );

    // The documented loss: "quiet" had no record when A died.
    let lost = step(&mut cb, "quiet", &work[0].1[1])
        .await
        .expect_err("an episode without a record is gone with its replica");
    assert_eq!(lost.code(), Code::NotFound, "{lost:?}");
    assert!(lost.message().contains("quiet"), "{}", lost.message());
    assert!(
        !lost.message().contains("could not be asked"),
        "B reaches the store by now: {}",
        lost.message()
    );
    assert_eq!(
        unavailable, 0,
        "B's first read after the restart re-makes the connection and is answered"
    );

    // The store is down: B cannot know whether "quiet" exists elsewhere, so it says
    // UNAVAILABLE (retry), not NOT_FOUND, on Step and on EndEpisode, within the store timeout.
    redis.kill();
    let t = Instant::now();
    let down = step(&mut cb, "quiet", &work[0].1[1])
        .await
        .expect_err("no answer without the store");
    assert_eq!(down.code(), Code::Unavailable, "{down:?}");
    assert!(
        down.message().contains("\"quiet\"") && down.message().contains("session store load"),
        "{}",
        down.message()
    );
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "bounded by the store timeout (2 s): {:?}",
        t.elapsed()
    );
    let down = end(&mut cb, "quiet")
        .await
        .expect_err("no answer without the store");
    assert_eq!(down.code(), Code::Unavailable, "{down:?}");
    assert!(down.message().contains("\"quiet\""), "{}", down.message());
    // Episodes B holds are answered from memory all the same.
    let fourth = step(&mut cb, "during", &work[1].1[3])
        .await
        .expect("a held episode steps without the store");
    check(
        1,
        3,
        &fourth.probabilities,
        "of an episode held on B, store down",
    );
    // Back (empty): the store answers, and "quiet" is NOT_FOUND again.
    redis.restart();
    let lost = step(&mut cb, "quiet", &work[0].1[1])
        .await
        .expect_err("gone");
    assert_eq!(lost.code(), Code::NotFound, "{lost:?}");
}
