//! Failover with Redis and two real `vln-server` processes: episodes start on replica A, A is
//! killed (SIGKILL, no drain) mid-episode, and the episodes go on on replica B, which rebuilds
//! each session from the store. The remaining steps' probabilities must equal those of an
//! uninterrupted run (<= 1e-5) and no episode may be lost.
//!
//! Needs a Redis server: set `VLN_TEST_REDIS_URL` (e.g. `redis://127.0.0.1:6379`); `.ci/run`
//! starts one. Without it the tests are `#[ignore]`d with the reason (`build.rs`), and FAIL
//! under CI (`CI` set).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tonic::Code;
use vln_api::{Observation, StartEpisodeRequest, StepRequest};
use vln_client::rpc;
use vln_env::Episode;
use vln_test_support::rpc::{end, send_step as numbered_step, start_text as start, step};
use vln_test_support::{first_candidate_walk, max_abs_diff, val_seen};

/// Steps taken on replica A before it is killed.
const STEPS_BEFORE_KILL: usize = 3;
/// Steps per episode in all.
const STEPS: usize = 7;
/// Episodes run at the same time.
const EPISODES: usize = 4;

mod common;

use common::{redis_url, replay_killing, replay_world, Replica};

/// `STEPS` observations per episode, walking to the first candidate each time (so the walk
/// does not depend on the model).
fn observations(dim: usize) -> Vec<(Episode, Vec<Observation>)> {
    let (world, episodes) = val_seen(dim);
    episodes
        .into_iter()
        .step_by(131)
        .take(EPISODES)
        .map(|ep| {
            let obs = first_candidate_walk(&world, &ep, STEPS);
            (ep, obs)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[cfg_attr(
    not(vln_test_redis),
    ignore = "needs Redis: start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 (.ci/run does both)"
)]
async fn episodes_survive_a_killed_replica_through_redis() {
    let Some(redis) = redis_url("episodes_survive_a_killed_replica_through_redis") else {
        return;
    };
    let run = format!(
        "vln-test-{}-{}:",
        std::process::id(),
        vln_server::record::now_unix_ms()
    );
    let mut a = Replica::spawn(&redis, &run);
    let b = Replica::spawn(&redis, &run);
    let mut ca = rpc::connect(&a.url).await.expect("connect A");
    let mut cb = rpc::connect(&b.url).await.expect("connect B");
    let dim = rpc::model_info(&mut ca).await.expect("info").feature_size as usize;
    let info_b = rpc::model_info(&mut cb).await.expect("info");
    assert!(
        info_b.session_store.starts_with("redis://"),
        "{}",
        info_b.session_store
    );
    let work = observations(dim);
    assert!(work.iter().all(|(_, o)| o.len() > STEPS_BEFORE_KILL + 1));

    // Uninterrupted reference runs (on B, which stays up).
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
        assert_eq!(
            end(&mut cb, &id).await.expect("end ref") as usize,
            obs.len()
        );
        reference.push(probs);
    }

    // The same episodes, begun on A.
    for (k, (ep, obs)) in work.iter().enumerate() {
        let id = format!("moved-{k}");
        start(&mut ca, &id, &ep.instruction)
            .await
            .expect("start on A");
        for (t, o) in obs.iter().take(STEPS_BEFORE_KILL).enumerate() {
            let r = step(&mut ca, &id, o).await.expect("step on A");
            assert_eq!(r.step as usize, t + 1);
            let d = max_abs_diff(&r.probabilities, &reference[k][t]);
            assert!(d <= 1e-5, "episode {k} step {} on A: {d}", t + 1);
        }
    }
    // A client-chosen id in use on A is refused on B as well.
    let s = start(&mut cb, "moved-0", &work[0].0.instruction)
        .await
        .expect_err("duplicate across replicas");
    assert_eq!(s.code(), Code::AlreadyExists);

    // A store that fell behind (as after an outage: it missed step 2) is brought up to date by
    // the replica that holds the newer copy, which keeps answering from it.
    let store = redis::Client::open(redis.as_str()).expect("redis url");
    let mut conn = store
        .get_multiplexed_async_connection()
        .await
        .expect("redis connects");
    let key = format!("{run}episode:behind");
    start(&mut cb, "behind", &work[0].0.instruction)
        .await
        .expect("start behind");
    step(&mut cb, "behind", &work[0].1[0])
        .await
        .expect("step 1");
    let after_one: Vec<u8> = redis::cmd("HGET")
        .arg(&key)
        .arg("record")
        .query_async(&mut conn)
        .await
        .expect("HGET");
    step(&mut cb, "behind", &work[0].1[1])
        .await
        .expect("step 2");
    let () = redis::cmd("HSET")
        .arg(&key)
        .arg("steps")
        .arg(1)
        .arg("record")
        .arg(after_one)
        .query_async(&mut conn)
        .await
        .expect("HSET");
    let r = step(&mut cb, "behind", &work[0].1[2])
        .await
        .expect("step 3");
    assert_eq!(r.step, 3);
    assert!(max_abs_diff(&r.probabilities, &reference[0][2]) <= 1e-5);
    let stored: u32 = redis::cmd("HGET")
        .arg(&key)
        .arg("steps")
        .query_async(&mut conn)
        .await
        .expect("HGET");
    assert_eq!(stored, 3);
    end(&mut cb, "behind").await.expect("end behind");

    // An episode that bounces between live replicas (a proxy lost its affinity): A's copy is
    // stale when the episode comes back, the store says so, and A rebuilds before answering.
    let (ep, obs) = &work[0];
    start(&mut ca, "bounce", &ep.instruction)
        .await
        .expect("start bounce");
    for (t, on_a) in [true, false, false, true].into_iter().enumerate() {
        let client = if on_a { &mut ca } else { &mut cb };
        let r = step(client, "bounce", &obs[t]).await.expect("bounce step");
        assert_eq!(r.step as usize, t + 1, "bounce step number");
        let d = max_abs_diff(&r.probabilities, &reference[0][t]);
        assert!(d <= 1e-5, "bounce step {}: {d}", t + 1);
    }
    assert_eq!(end(&mut ca, "bounce").await.expect("end bounce"), 4);
    // B still holds a copy from step 3; the store's tombstone tells it the episode ended.
    let s = step(&mut cb, "bounce", &obs[4])
        .await
        .expect_err("ended elsewhere");
    assert_eq!(s.code(), Code::NotFound);
    assert!(
        s.message().contains("ended on another replica"),
        "{}",
        s.message()
    );

    a.kill();
    assert!(
        rpc::model_info(&mut ca).await.is_err(),
        "A should be gone after the kill"
    );

    // Every episode goes on on B, concurrently, as if nothing happened.
    let tasks: Vec<_> = work
        .iter()
        .enumerate()
        .map(|(k, (_, obs))| {
            let mut cb = cb.clone();
            let obs = obs.clone();
            let expected = reference[k].clone();
            tokio::spawn(async move {
                let id = format!("moved-{k}");
                for (t, o) in obs.iter().enumerate().skip(STEPS_BEFORE_KILL) {
                    let r = step(&mut cb, &id, o)
                        .await
                        .expect("step on B after the kill");
                    assert_eq!(r.step as usize, t + 1, "episode {k}: step number continues");
                    let d = max_abs_diff(&r.probabilities, &expected[t]);
                    assert!(d <= 1e-5, "episode {k} step {} on B: {d}", t + 1);
                }
                assert_eq!(
                    end(&mut cb, &id).await.expect("end on B") as usize,
                    obs.len()
                );
                // Ended means gone, here and in the store.
                let s = step(&mut cb, &id, &obs[0]).await.expect_err("ended");
                assert_eq!(s.code(), Code::NotFound);
            })
        })
        .collect();
    for t in tasks {
        t.await.expect("episode task");
    }
    let info = rpc::model_info(&mut cb).await.expect("info");
    assert_eq!(info.active_sessions, 0, "no episode left open on B");

    // Nothing of this run is left in Redis but tombstones of ended episodes.
    let keys: Vec<String> = redis::cmd("KEYS")
        .arg(format!("{run}*"))
        .query_async(&mut conn)
        .await
        .expect("KEYS");
    assert_eq!(keys.len(), 2 * EPISODES + 2, "{keys:?}");
    for key in &keys {
        let fields: Vec<String> = redis::cmd("HKEYS")
            .arg(key)
            .query_async(&mut conn)
            .await
            .expect("HKEYS");
        assert_eq!(fields, ["ended"], "{key} still holds a session");
    }
}

/// A loopback TCP forwarder standing in for a balancer: each new connection goes to the first
/// backend that accepts it, so once a replica is dead its clients' next connection reaches the
/// next one (the connections through the dead one break, as behind a real balancer).
struct Forwarder {
    addr: SocketAddr,
    backends: Arc<std::sync::Mutex<Vec<SocketAddr>>>,
    connections: Arc<std::sync::Mutex<Vec<tokio::task::JoinHandle<()>>>>,
    task: tokio::task::JoinHandle<()>,
    /// A process to SIGKILL when the next request body passes ([`Forwarder::kill_at_next_request`]).
    armed: Arc<std::sync::Mutex<Option<u32>>>,
}

/// Client-to-server reads of at least this many bytes carry a request's message (a Step's
/// observation); HTTP/2's own frames (pings, window updates, settings) are far smaller.
const REQUEST_BYTES: usize = 1024;

/// Copies client-to-server bytes; when a process is armed and a read carries a request, kills it
/// first and drops the read, so that request is surely in flight on the replica that dies.
async fn forward_requests(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    armed: Arc<std::sync::Mutex<Option<u32>>>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let n = match from.read(&mut buf).await {
            Ok(0) | Err(_) => return,
            Ok(n) => n,
        };
        let victim = if n >= REQUEST_BYTES {
            armed.lock().expect("armed").take()
        } else {
            None
        };
        if let Some(pid) = victim {
            let killed = std::process::Command::new("kill")
                .args(["-9", &pid.to_string()])
                .status()
                .expect("run kill");
            assert!(killed.success(), "kill -9 {pid}");
            return; // the request goes nowhere; both halves close
        }
        if to.write_all(&buf[..n]).await.is_err() {
            return;
        }
    }
}

impl Forwarder {
    async fn start(backends: Vec<SocketAddr>) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind the forwarder");
        let addr = listener.local_addr().expect("forwarder address");
        let backends = Arc::new(std::sync::Mutex::new(backends));
        let shared = backends.clone();
        let connections = Arc::new(std::sync::Mutex::new(Vec::new()));
        let handles = connections.clone();
        let armed = Arc::new(std::sync::Mutex::new(None));
        let arm = armed.clone();
        // Runs until the test drops the forwarder (the task is aborted then).
        let task = tokio::spawn(async move {
            while let Ok((inbound, _)) = listener.accept().await {
                let list = shared.lock().expect("backends").clone();
                let arm = arm.clone();
                let handle = tokio::spawn(async move {
                    for backend in list {
                        if let Ok(out) = tokio::net::TcpStream::connect(backend).await {
                            let _ = out.set_nodelay(true);
                            let _ = inbound.set_nodelay(true);
                            let (from_client, mut to_client) = inbound.into_split();
                            let (mut from_server, to_server) = out.into_split();
                            // Whichever direction ends first ends the connection.
                            tokio::select! {
                                () = forward_requests(from_client, to_server, arm) => {}
                                _ = tokio::io::copy(&mut from_server, &mut to_client) => {}
                            }
                            return;
                        }
                    }
                });
                handles.lock().expect("connections").push(handle);
            }
        });
        Self {
            addr,
            backends,
            connections,
            task,
            armed,
        }
    }

    /// SIGKILLs process `pid` when the next request passes through, before it reaches the
    /// replica: the kill then always breaks a call in flight (killed at an arbitrary moment,
    /// a fast replica can be between calls of every episode, and a unary client then just
    /// reconnects).
    fn kill_at_next_request(&self, pid: u32) {
        *self.armed.lock().expect("armed") = Some(pid);
    }

    /// Cuts every connection through the forwarder (both sides see them reset).
    fn cut(&self) {
        for c in self.connections.lock().expect("connections").drain(..) {
            c.abort();
        }
    }

    fn route_to(&self, backends: Vec<SocketAddr>) {
        *self.backends.lock().expect("backends") = backends;
    }
}

impl Drop for Forwarder {
    fn drop(&mut self) {
        self.task.abort();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[cfg_attr(
    not(vln_test_redis),
    ignore = "needs Redis: start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 (.ci/run does both)"
)]
async fn replay_rides_through_a_killed_replica_with_the_metrics_of_an_uninterrupted_run() {
    let Some(redis) =
        redis_url("replay_rides_through_a_killed_replica_with_the_metrics_of_an_uninterrupted_run")
    else {
        return;
    };
    let run = format!(
        "vln-test-ride-{}-{}:",
        std::process::id(),
        vln_server::record::now_unix_ms()
    );
    let secret = ["--resume-secret", "failover-test-secret-0123456789"];
    let mut a = Replica::spawn_with(&redis, &run, &secret);
    let mut b = Replica::spawn_with(&redis, &run, &secret);
    let mut ca = rpc::connect(&a.url).await.expect("connect A");
    let mut cb = rpc::connect(&b.url).await.expect("connect B");
    let dim = rpc::model_info(&mut ca).await.expect("info").feature_size as usize;

    // A reply lost after the store write: B answers the retry from the record, as A did.
    let work = observations(dim);
    let (ep, obs) = &work[1];
    start(&mut ca, "lost-reply", &ep.instruction)
        .await
        .expect("start");
    let numbered = |number: u32, o: &Observation| StepRequest {
        episode_id: "lost-reply".into(),
        observation: Some(o.clone()),
        return_attention: false,
        step: number,
    };
    numbered_step(&mut ca, numbered(1, &obs[0]))
        .await
        .expect("step 1");
    let lost = numbered_step(&mut ca, numbered(2, &obs[1]))
        .await
        .expect("step 2");
    let mut again = numbered_step(&mut cb, numbered(2, &obs[1]))
        .await
        .expect("the retry on B");
    again.resume_token.clone_from(&lost.resume_token);
    assert_eq!(again, lost, "B sends the recorded reply of step 2");
    let third = numbered_step(&mut cb, numbered(3, &obs[2]))
        .await
        .expect("step 3");
    assert_eq!(third.step, 3, "the retry did not advance the episode");
    let s = numbered_step(&mut cb, numbered(5, &obs[3]))
        .await
        .expect_err("a step out of order");
    assert_eq!(s.code(), Code::FailedPrecondition);
    end(&mut cb, "lost-reply").await.expect("end");

    // The client rides through a SIGKILLed replica behind a balancer, unary then stream.
    let proxy = Forwarder::start(vec![a.addr, b.addr]).await;
    let client = rpc::connect(&format!("http://{}", proxy.addr))
        .await
        .expect("connect through the forwarder");
    let (world, episodes) = replay_world(dim, 16);
    let options = |transport| rpc::RunOptions {
        max_steps: 15,
        transport,
        return_attention: false,
        ignore_stop: false,
        retry: rpc::RetryPolicy {
            retries: 20,
            initial_backoff: Duration::from_millis(20),
            max_backoff: Duration::from_millis(500),
        },
    };
    let hidden = indicatif::ProgressBar::hidden();
    // Eight episodes at once. The forwarder kills the replica as a request passes through it
    // (held back, so it is in flight on the replica that dies): killed at an arbitrary moment,
    // a fast replica can have answered every episode's call, all eight clients between calls,
    // and a unary client then reconnects without an error to retry.
    let concurrency = 8;
    for transport in [rpc::Transport::Unary, rpc::Transport::Stream] {
        let opts = options(transport);
        let reference = vln_client::replay::replay_with(
            &client,
            &world,
            &episodes,
            concurrency,
            &opts,
            &hidden,
        )
        .await
        .expect("uninterrupted replay");
        assert_eq!(reference.retries, 0, "{transport:?}: nothing to retry");
        let victim = if transport == rpc::Transport::Unary {
            &mut a
        } else {
            &mut b
        };
        let pid = victim.child.id();
        let outcome = replay_killing(&client, &world, &episodes, concurrency, &opts, &mut || {
            proxy.kill_at_next_request(pid)
        })
        .await;
        assert!(
            proxy.armed.lock().expect("armed").is_none(),
            "{transport:?}: the replica was killed"
        );
        victim.child.wait().expect("reap the killed replica");
        assert!(outcome.retries > 0, "{transport:?}: the kill broke calls");
        assert_eq!(outcome.summary, reference.summary, "{transport:?}: metrics");
        assert_eq!(
            outcome.entries, reference.entries,
            "{transport:?}: trajectories"
        );
        assert_eq!(
            outcome.steps, reference.steps,
            "{transport:?}: every step taken once"
        );
        if transport == rpc::Transport::Unary {
            // A is gone: B serves alone, and C joins for the stream round.
            let c = Replica::spawn_with(&redis, &run, &secret);
            proxy.route_to(vec![b.addr, c.addr]);
            a = c;
        }
    }
    let mut alive = rpc::connect(&a.url)
        .await
        .expect("connect the last replica");
    let info = rpc::model_info(&mut alive).await.expect("info");
    assert_eq!(info.active_sessions, 0, "every episode ended");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[cfg_attr(
    not(vln_test_redis),
    ignore = "needs Redis: start redis-server and set VLN_TEST_REDIS_URL=redis://127.0.0.1:6379 (.ci/run does both)"
)]
async fn a_broken_stream_leaves_its_episode_resumable_elsewhere() {
    use vln_api::episode_request::Message as In;
    use vln_api::episode_response::Message as Out;
    let Some(redis) = redis_url("a_broken_stream_leaves_its_episode_resumable_elsewhere") else {
        return;
    };
    let run = format!(
        "vln-test-broken-{}-{}:",
        std::process::id(),
        vln_server::record::now_unix_ms()
    );
    let secret = ["--resume-secret", "broken-stream-secret-0123456789"];
    let a = Replica::spawn_with(&redis, &run, &secret);
    let b = Replica::spawn_with(&redis, &run, &secret);
    let mut ca = rpc::connect(&a.url).await.expect("connect A");
    let mut cb = rpc::connect(&b.url).await.expect("connect B");
    let dim = rpc::model_info(&mut ca).await.expect("info").feature_size as usize;
    let work = observations(dim);
    let (ep, obs) = &work[2];

    // Two steps over a stream on A (through a forwarder), then the connection breaks, as when a
    // proxy or the network goes away.
    let proxy = Forwarder::start(vec![a.addr]).await;
    let mut cs = rpc::connect(&format!("http://{}", proxy.addr))
        .await
        .expect("connect through the forwarder");
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let msg = |m| vln_api::EpisodeRequest { message: Some(m) };
    tx.send(msg(In::Start(StartEpisodeRequest {
        instruction: ep.instruction.clone(),
        ..Default::default()
    })))
    .await
    .expect("queue start");
    let mut replies = cs
        .episode(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("open the stream")
        .into_inner();
    let id = match replies.message().await.expect("started").expect("a reply") {
        vln_api::EpisodeResponse {
            message: Some(Out::Started(s)),
        } => s.episode_id,
        other => panic!("expected started, got {other:?}"),
    };
    let mut token = Vec::new();
    for (t, o) in obs.iter().take(2).enumerate() {
        tx.send(msg(In::Step(StepRequest {
            observation: Some(o.clone()),
            step: t as u32 + 1,
            ..Default::default()
        })))
        .await
        .expect("queue a step");
        match replies
            .message()
            .await
            .expect("a step reply")
            .expect("a reply")
        {
            vln_api::EpisodeResponse {
                message: Some(Out::Step(r)),
            } => token = r.resume_token,
            other => panic!("expected a step reply, got {other:?}"),
        }
    }
    proxy.cut();
    // A notices and ends its session.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while rpc::model_info(&mut ca)
        .await
        .expect("info")
        .active_sessions
        > 0
    {
        assert!(
            std::time::Instant::now() < deadline,
            "A still holds the broken stream's session"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    drop((tx, replies));
    // The episode resumes on B from the last token and goes on: not "ended on another replica".
    let resumed = cb
        .start_episode(StartEpisodeRequest {
            resume_token: token,
            ..Default::default()
        })
        .await
        .expect("resume on B")
        .into_inner();
    assert_eq!(
        (resumed.episode_id.as_str(), resumed.resumed_steps),
        (id.as_str(), 2)
    );
    let r = numbered_step(
        &mut cb,
        StepRequest {
            episode_id: id.clone(),
            observation: Some(obs[2].clone()),
            return_attention: false,
            step: 3,
        },
    )
    .await
    .expect("step 3 on B after the broken stream");
    assert_eq!(r.step, 3);
    end(&mut cb, &id).await.expect("end on B");
}
