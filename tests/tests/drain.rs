//! Drain and health: on shutdown (what SIGTERM triggers) health turns NOT_SERVING first, new
//! episodes get UNAVAILABLE, the open episodes are answered through the drain delay, every
//! step in flight finishes, and the server exits within the bound; with a load running.
//! Health also follows the compute threads: NOT_SERVING while none can take a batch (stuck or
//! dead, injected through the test hook), SERVING again once one can.

mod common;

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{world_and_episodes, TestServer};
use tonic::Code;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vln_api::{EndEpisodeRequest, StartEpisodeRequest, StepRequest};
use vln_client::rpc::{self, with_episode_header, Client, Transport};
use vln_client::sim::Walker;

const SERVING: i32 = 1;
const NOT_SERVING: i32 = 2;

/// One call of the load and how it ended.
#[derive(Debug, Clone)]
struct Call {
    method: &'static str,
    sent: Instant,
    code: Code,
    /// True for a status the server sent (false: made on the client from a broken connection).
    from_server: bool,
    message: String,
}

fn outcome(method: &'static str, sent: Instant, r: &Result<(), tonic::Status>) -> Call {
    match r {
        Ok(()) => Call {
            method,
            sent,
            code: Code::Ok,
            from_server: true,
            message: String::new(),
        },
        Err(s) => Call {
            method,
            sent,
            code: s.code(),
            from_server: std::error::Error::source(s).is_none(),
            message: s.message().to_string(),
        },
    }
}

/// Unary episodes, one after the other, until a call fails (or `until`); every call recorded.
async fn unary_worker(
    mut client: Client,
    worker: usize,
    calls: Arc<Mutex<Vec<Call>>>,
    until: Instant,
) {
    let (world, episodes) = world_and_episodes();
    let mut k = 0;
    while Instant::now() < until {
        let ep = &episodes[(worker + k) % episodes.len()];
        let id = format!("drain-{worker}-{k}");
        k += 1;
        let sent = Instant::now();
        let r = client
            .start_episode(with_episode_header(
                StartEpisodeRequest {
                    episode_id: id.clone(),
                    instruction: ep.instruction.clone(),
                    ..Default::default()
                },
                &id,
            ))
            .await
            .map(|_| ());
        let failed = r.is_err();
        calls
            .lock()
            .unwrap()
            .push(outcome("StartEpisode", sent, &r));
        if failed {
            return;
        }
        let mut walker = Walker::start(&world, ep).unwrap();
        for number in 1..=15u32 {
            let request = StepRequest {
                episode_id: id.clone(),
                observation: Some(walker.observation().unwrap()),
                return_attention: false,
                step: number,
            };
            let sent = Instant::now();
            let r = client.step(with_episode_header(request, &id)).await;
            let action = r
                .as_ref()
                .map(|r| r.get_ref().action as usize)
                .map_err(|_| ());
            calls
                .lock()
                .unwrap()
                .push(outcome("Step", sent, &r.map(|_| ())));
            match action {
                Ok(a) if !walker.apply(a).unwrap() => {}
                Ok(_) => break,
                Err(_) => return,
            }
        }
        let sent = Instant::now();
        let r = client
            .end_episode(EndEpisodeRequest {
                episode_id: id.clone(),
            })
            .await
            .map(|_| ());
        let failed = r.is_err();
        calls.lock().unwrap().push(outcome("EndEpisode", sent, &r));
        if failed {
            return;
        }
    }
}

/// Episode streams (no retries), one after the other, until one fails (or `until`).
async fn stream_worker(
    mut client: Client,
    worker: usize,
    results: Arc<Mutex<Vec<Call>>>,
    until: Instant,
) {
    let (world, episodes) = world_and_episodes();
    let options = rpc::RunOptions {
        max_steps: 15,
        transport: Transport::Stream,
        return_attention: false,
        ignore_stop: false,
        retry: rpc::RetryPolicy::none(),
    };
    let mut k = 0;
    while Instant::now() < until {
        let ep = &episodes[(worker + k) % episodes.len()];
        k += 1;
        let sent = Instant::now();
        let r = rpc::run_episode_with(&mut client, &world, ep, "", &options).await;
        let call = match &r {
            Ok(_) => outcome("Episode", sent, &Ok(())),
            Err(vln_client::ClientError::Rpc { code, message, .. }) => Call {
                method: "Episode",
                sent,
                code: *code,
                from_server: true,
                message: message.clone(),
            },
            Err(e) => Call {
                method: "Episode",
                sent,
                code: Code::Unknown,
                from_server: false,
                message: e.to_string(),
            },
        };
        results.lock().unwrap().push(call);
        if r.is_err() {
            return;
        }
    }
}

async fn health_watch(url: &str) -> tonic::Streaming<tonic_health::pb::HealthCheckResponse> {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap();
    HealthClient::new(channel)
        .watch(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
}

async fn next_status(
    watch: &mut tonic::Streaming<tonic_health::pb::HealthCheckResponse>,
    what: &str,
) -> i32 {
    tokio::time::timeout(Duration::from_secs(10), watch.message())
        .await
        .unwrap_or_else(|_| panic!("no health update ({what}) within 10 s"))
        .unwrap()
        .unwrap()
        .status
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shutdown_drains_a_running_load() {
    let drain_delay = Duration::from_millis(1500);
    let grace = Duration::from_secs(20);
    let config = vln_server::ServerConfig {
        drain_delay: drain_delay.as_secs_f64(),
        shutdown_grace: grace.as_secs_f64(),
        // Steps wait a little for batch mates, so several are queued at any moment.
        max_queue_delay_us: 20_000,
        ..common::config()
    };
    let mut server = TestServer::start(config).await;
    let mut watch = health_watch(&server.url).await;
    assert_eq!(next_status(&mut watch, "initial").await, SERVING);

    let calls = Arc::new(Mutex::new(Vec::new()));
    let until = Instant::now() + Duration::from_secs(60);
    let mut workers = Vec::new();
    for w in 0..6 {
        let client = server.client().await;
        let calls = calls.clone();
        workers.push(if w < 4 {
            tokio::spawn(unary_worker(client, w, calls, until))
        } else {
            tokio::spawn(stream_worker(client, w, calls, until))
        });
    }
    // Let the load run, then begin the shutdown (what SIGTERM does).
    tokio::time::sleep(Duration::from_millis(600)).await;
    let signalled = Instant::now();
    server.shutdown();
    assert_eq!(
        next_status(&mut watch, "after the signal").await,
        NOT_SERVING,
        "health turns NOT_SERVING first"
    );
    // A new episode is refused by the server itself while the open ones go on.
    let mut late = server.client().await;
    let s = late
        .start_episode(StartEpisodeRequest {
            instruction: "walk to the door".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::Unavailable, "{s:?}");
    assert!(s.message().contains("shutting down"), "{}", s.message());

    let running = server.server.take().unwrap();
    tokio::time::timeout(grace + Duration::from_secs(5), running.wait())
        .await
        .expect("the server exits within the bound")
        .expect("the server exits cleanly");
    let exited = signalled.elapsed();
    assert!(
        exited >= drain_delay,
        "the drain delay was kept: {exited:?}"
    );
    assert!(
        exited < grace,
        "exit took {exited:?}, the bound is {grace:?}"
    );
    for w in workers {
        tokio::time::timeout(Duration::from_secs(30), w)
            .await
            .expect("a load worker ends")
            .unwrap();
    }

    let calls = calls.lock().unwrap().clone();
    let before = |c: &Call| c.sent < signalled;
    // Everything sent before the signal was answered: in-flight steps finished. A start whose
    // language pass was running at the signal is refused by the server (UNAVAILABLE, so the
    // client starts it elsewhere) rather than opened on a replica that is going away; an
    // Episode stream ends with UNAVAILABLE after its current step once the listener closes.
    for c in calls.iter().filter(|c| before(c)) {
        let refused = matches!(c.method, "StartEpisode" | "Episode")
            && c.code == Code::Unavailable
            && c.from_server
            && c.message.contains("shutting down");
        assert!(
            c.code == Code::Ok || refused,
            "sent before the signal and not answered: {c:?}"
        );
    }
    // The open episodes were answered through the drain delay (with a margin for the moment
    // the listener closes).
    let open_until = signalled + drain_delay - Duration::from_millis(300);
    let during: Vec<&Call> = calls
        .iter()
        .filter(|c| c.method == "Step" && !before(c) && c.sent < open_until)
        .collect();
    assert!(!during.is_empty(), "steps were sent during the drain delay");
    for c in &during {
        assert_eq!(
            c.code,
            Code::Ok,
            "a step of an open episode during the delay: {c:?}"
        );
    }
    // After the signal the server answers OK or UNAVAILABLE, nothing else; a call refused
    // by the closed listener is a client-side UNAVAILABLE (or a reset stream).
    for c in calls.iter().filter(|c| !before(c)) {
        if c.from_server {
            assert!(
                matches!(c.code, Code::Ok | Code::Unavailable),
                "after the signal: {c:?}"
            );
        } else {
            assert!(
                c.sent >= open_until,
                "a connection broke during the delay: {c:?}"
            );
        }
    }
    let refused = calls
        .iter()
        .filter(|c| c.method == "StartEpisode" && c.code == Code::Unavailable && c.from_server)
        .count();
    let steps_ok = calls
        .iter()
        .filter(|c| c.method == "Step" && c.code == Code::Ok)
        .count();
    assert!(steps_ok > 20, "the load ran: {steps_ok} steps");
    eprintln!(
        "drain: {} calls, {steps_ok} steps answered, {refused} new episodes refused, exit {:.2} s after the signal",
        calls.len(),
        exited.as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn health_follows_the_compute_threads() {
    let config = vln_server::ServerConfig {
        health_check_interval: 0.2,
        compute_stall_timeout: 0.4,
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let faults = server.server.as_ref().unwrap().compute_faults.clone();
    let mut watch = health_watch(&server.url).await;
    assert_eq!(next_status(&mut watch, "initial").await, SERVING);
    let (world, episodes) = world_and_episodes();
    let mut client = server.client().await;
    let id = client
        .start_episode(StartEpisodeRequest {
            instruction: episodes[0].instruction.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .episode_id;
    let observation = Walker::start(&world, &episodes[0])
        .unwrap()
        .observation()
        .unwrap();
    let step = |number: u32| StepRequest {
        episode_id: id.clone(),
        observation: Some(observation.clone()),
        return_attention: false,
        step: number,
    };

    // A model call that does not return: NOT_SERVING past the stall timeout, SERVING after.
    faults.stall.store(true, Ordering::SeqCst);
    let stuck = {
        let mut c = client.clone();
        let req = step(1);
        tokio::spawn(async move { c.step(req).await })
    };
    assert_eq!(next_status(&mut watch, "stuck").await, NOT_SERVING);
    faults.stall.store(false, Ordering::SeqCst);
    assert_eq!(
        stuck
            .await
            .unwrap()
            .expect("the stuck step finishes")
            .into_inner()
            .step,
        1
    );
    assert_eq!(next_status(&mut watch, "unstuck").await, SERVING);

    // A compute thread that dies: its step is UNAVAILABLE (retryable: it was not taken),
    // health NOT_SERVING, the thread is started again, SERVING, and the retry is answered.
    faults.crash.store(1, Ordering::SeqCst);
    let s = client.step(step(2)).await.unwrap_err();
    assert_eq!(s.code(), Code::Unavailable, "{s:?}");
    assert_eq!(next_status(&mut watch, "dead").await, NOT_SERVING);
    assert_eq!(next_status(&mut watch, "revived").await, SERVING);
    let r = client
        .step(step(2))
        .await
        .expect("the revived thread answers")
        .into_inner();
    assert_eq!(r.step, 2);
    server.stop().await;
}
