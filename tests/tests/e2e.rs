//! End-to-end: the server in-process on an ephemeral port, the real client over gRPC.

mod common;

use std::time::Duration;

use common::{world_and_episodes, TestServer};
use tonic::Code;
use vln_api::{EndEpisodeRequest, Observation, StartEpisodeRequest, StepRequest};
use vln_client::rpc::{self, with_episode_header, Client, Transport};
use vln_test_support::max_abs_diff;

async fn start(client: &mut Client, id: &str, text: &str) -> Result<String, tonic::Status> {
    let req = StartEpisodeRequest {
        episode_id: id.into(),
        instruction: text.into(),
        token_ids: vec![],
        resume_token: Vec::new(),
    };
    client
        .start_episode(req)
        .await
        .map(|r| r.into_inner().episode_id)
}

fn first_observation() -> Observation {
    let (world, episodes) = world_and_episodes();
    vln_test_support::first_candidate_walk(&world, &episodes[0], 1).remove(0)
}

async fn step(
    client: &mut Client,
    id: &str,
    obs: Option<Observation>,
) -> Result<vln_api::StepResponse, tonic::Status> {
    let req = StepRequest {
        episode_id: id.into(),
        observation: obs,
        return_attention: true,
        step: 0,
    };
    client.step(req).await.map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_whole_episode_over_unary_calls_and_over_the_stream_agree() {
    let server = TestServer::start(common::config()).await;
    let mut client = server.client().await;
    let (world, episodes) = world_and_episodes();
    let ep = &episodes[0];
    let unary = rpc::run_episode(&mut client, &world, ep, "", 15, Transport::Unary, false)
        .await
        .unwrap();
    let stream = rpc::run_episode(&mut client, &world, ep, "", 15, Transport::Stream, false)
        .await
        .unwrap();
    assert!(!unary.steps.is_empty());
    assert_eq!(unary.entry, stream.entry);
    for (k, (a, b)) in unary.steps.iter().zip(&stream.steps).enumerate() {
        assert_eq!(a.step as usize, k + 1);
        assert_eq!(a.action, b.action);
        assert!(max_abs_diff(&a.probabilities, &b.probabilities) <= 1e-5);
        // Probabilities sum to one; per-view mass is everything but STOP.
        let total: f32 = a.probabilities.iter().sum();
        assert!((total - 1.0).abs() < 1e-4, "{total}");
        let stop = *a.probabilities.last().unwrap();
        let views: f32 = a.view_probabilities.iter().sum();
        assert_eq!(a.view_probabilities.len(), 36);
        assert!((views - (1.0 - stop)).abs() < 1e-4);
        assert_eq!(a.stop, a.action as usize == a.probabilities.len() - 1);
    }
    // Every session was closed (EndEpisode for unary, closing the stream for the stream).
    let info = rpc::model_info(&mut client).await.unwrap();
    assert_eq!(info.active_sessions, 0);
    assert_eq!(info.feature_size, 2048);
    assert_eq!(info.views, 36);
    // The precision flag defaults to auto and the kernel it resolved to is reported.
    assert_eq!(info.precision, "auto");
    let paths = [
        "amx-bf16",
        "avx512-bf16",
        "avx512-f32",
        "avx512-f16w",
        "candle-f32",
    ];
    assert!(
        paths.contains(&info.compute_path.as_str()),
        "{}",
        info.compute_path
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn replay_metrics_equal_offline_scoring_of_the_written_trajectories() {
    let server = TestServer::start(common::config()).await;
    let client = server.client().await;
    let (world, episodes) = world_and_episodes();
    let bar = indicatif_hidden();
    let outcome = vln_client::replay::replay(
        &client,
        &world,
        &episodes[..6],
        3,
        15,
        Transport::Unary,
        &bar,
    )
    .await
    .unwrap();
    assert_eq!(outcome.entries.len(), 6);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("submission.json");
    vln_env::write_submission(&path, &outcome.entries).unwrap();
    let read = vln_env::read_submission(&path).unwrap();
    let (offline, _) =
        vln_env::score_submission(&episodes[..6], &world.connectivity, &read).unwrap();
    assert_eq!(offline.episodes, 6);
    for (a, b) in [
        (outcome.summary.tl, offline.tl),
        (outcome.summary.ne, offline.ne),
        (outcome.summary.osr, offline.osr),
        (outcome.summary.sr, offline.sr),
        (outcome.summary.spl, offline.spl),
        (outcome.summary.ndtw, offline.ndtw),
        (outcome.summary.sdtw, offline.sdtw),
    ] {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
    server.stop().await;
}

fn indicatif_hidden() -> indicatif::ProgressBar {
    indicatif::ProgressBar::hidden()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_bad_input_gets_its_code_and_leaves_the_session_usable() {
    let server = TestServer::start(common::config()).await;
    let mut client = server.client().await;
    let (_, episodes) = world_and_episodes();
    let text = &episodes[0].instruction;
    let good = first_observation();

    start(&mut client, "dirty", text).await.unwrap();
    start(&mut client, "clean", text).await.unwrap();

    let expect = |r: Result<vln_api::StepResponse, tonic::Status>, code: Code, needle: &str| {
        let s = r.expect_err("must be rejected");
        assert_eq!(s.code(), code, "{}", s.message());
        assert!(
            s.message().contains(needle),
            "{:?} lacks {needle:?}",
            s.message()
        );
    };
    let mut bad = good.clone();
    bad.features.pop();
    expect(
        step(&mut client, "dirty", Some(bad)).await,
        Code::InvalidArgument,
        "observation.features",
    );
    let mut bad = good.clone();
    bad.features[5] = f32::NAN;
    expect(
        step(&mut client, "dirty", Some(bad)).await,
        Code::InvalidArgument,
        "observation.features[5]",
    );
    let mut bad = good.clone();
    bad.features[7] = f32::INFINITY;
    expect(
        step(&mut client, "dirty", Some(bad)).await,
        Code::InvalidArgument,
        "observation.features[7]",
    );
    let mut bad = good.clone();
    bad.heading = f32::NAN;
    expect(
        step(&mut client, "dirty", Some(bad)).await,
        Code::InvalidArgument,
        "observation.heading",
    );
    let mut bad = good.clone();
    bad.elevation = f32::INFINITY;
    expect(
        step(&mut client, "dirty", Some(bad)).await,
        Code::InvalidArgument,
        "observation.elevation",
    );
    let mut bad = good.clone();
    if let Some(c) = bad.candidates.first_mut() {
        c.view_index = 36;
        expect(
            step(&mut client, "dirty", Some(bad)).await,
            Code::InvalidArgument,
            "view_index",
        );
    }
    expect(
        step(&mut client, "dirty", None).await,
        Code::InvalidArgument,
        "observation",
    );
    expect(
        step(&mut client, "nobody", Some(good.clone())).await,
        Code::NotFound,
        "nobody",
    );
    // Header and body must agree.
    let req = StepRequest {
        episode_id: "dirty".into(),
        observation: Some(good.clone()),
        return_attention: false,
        step: 0,
    };
    let s = client
        .step(with_episode_header(req, "clean"))
        .await
        .expect_err("disagreeing ids");
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().contains("must agree"));
    // Oversized message (> 4 MiB).
    let mut huge = good.clone();
    huge.features = vec![0.0; 1_200_000];
    expect(
        step(&mut client, "dirty", Some(huge)).await,
        Code::ResourceExhausted,
        "max-message-bytes",
    );

    // Start errors.
    let s = start(&mut client, "dirty", text)
        .await
        .expect_err("duplicate");
    assert_eq!(s.code(), Code::AlreadyExists);
    let s = start(&mut client, "", "   ")
        .await
        .expect_err("empty instruction");
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().contains("instruction"), "{}", s.message());
    let s = start(&mut client, "", "")
        .await
        .expect_err("no instruction");
    assert_eq!(s.code(), Code::InvalidArgument);
    let req = StartEpisodeRequest {
        episode_id: String::new(),
        instruction: String::new(),
        token_ids: vec![101, 999_999, 102],
        resume_token: Vec::new(),
    };
    let s = client
        .start_episode(req)
        .await
        .expect_err("token outside the vocabulary");
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().contains("token_ids[1]"), "{}", s.message());

    // The rejected requests left "dirty" exactly as "clean": same first step.
    let a = step(&mut client, "dirty", Some(good.clone()))
        .await
        .unwrap();
    let b = step(&mut client, "clean", Some(good.clone()))
        .await
        .unwrap();
    assert_eq!(a.step, 1);
    assert_eq!(b.step, 1);
    assert!(max_abs_diff(&a.probabilities, &b.probabilities) <= 1e-6);
    assert_eq!(a.language_attention.len(), b.language_attention.len());
    assert!(!a.language_attention.is_empty());

    // Zero candidates is valid: STOP is the only choice.
    let mut none = good.clone();
    none.candidates.clear();
    let r = step(&mut client, "dirty", Some(none)).await.unwrap();
    assert_eq!(r.probabilities.len(), 1);
    assert_eq!(r.action, 0);
    assert!(r.stop);
    assert!((r.probabilities[0] - 1.0).abs() < 1e-6);

    // Body id may be left out when the header carries it.
    let req = StepRequest {
        episode_id: String::new(),
        observation: Some(good.clone()),
        return_attention: false,
        step: 0,
    };
    let r = client
        .step(with_episode_header(req, "clean"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.episode_id, "clean");
    assert_eq!(r.step, 2);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_second_step_while_one_is_in_flight_gets_failed_precondition() {
    // Two open episodes and a long queue delay: a lone step waits in the batcher.
    let config = vln_server::ServerConfig {
        max_queue_delay_us: 400_000,
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let mut client = server.client().await;
    let (_, episodes) = world_and_episodes();
    start(&mut client, "a", &episodes[0].instruction)
        .await
        .unwrap();
    start(&mut client, "other", &episodes[1].instruction)
        .await
        .unwrap();
    let obs = first_observation();
    let mut c1 = client.clone();
    let o1 = obs.clone();
    let first = tokio::spawn(async move { step(&mut c1, "a", Some(o1)).await });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let s = step(&mut client, "a", Some(obs.clone()))
        .await
        .expect_err("second step in flight");
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    let r = first.await.unwrap().unwrap();
    assert_eq!(r.step, 1);
    // Afterwards the episode goes on.
    assert_eq!(step(&mut client, "a", Some(obs)).await.unwrap().step, 2);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn idle_sessions_are_evicted_after_the_ttl() {
    let config = vln_server::ServerConfig {
        idle_ttl: 0.3,
        reap_interval: 0.05,
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let mut client = server.client().await;
    let (_, episodes) = world_and_episodes();
    start(&mut client, "sleepy", &episodes[0].instruction)
        .await
        .unwrap();
    start(&mut client, "busy", &episodes[0].instruction)
        .await
        .unwrap();
    let obs = first_observation();
    for _ in 0..4 {
        tokio::time::sleep(Duration::from_millis(150)).await;
        step(&mut client, "busy", Some(obs.clone())).await.unwrap();
    }
    let s = step(&mut client, "sleepy", Some(obs.clone()))
        .await
        .expect_err("evicted");
    assert_eq!(s.code(), Code::NotFound);
    assert!(s.message().contains("idle TTL"), "{}", s.message());
    assert_eq!(step(&mut client, "busy", Some(obs)).await.unwrap().step, 5);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn session_capacity_gives_resource_exhausted() {
    let config = vln_server::ServerConfig {
        max_sessions: 2,
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let mut client = server.client().await;
    let (_, episodes) = world_and_episodes();
    let text = &episodes[0].instruction;
    start(&mut client, "one", text).await.unwrap();
    start(&mut client, "two", text).await.unwrap();
    let s = start(&mut client, "three", text).await.expect_err("full");
    assert_eq!(s.code(), Code::ResourceExhausted);
    client
        .end_episode(EndEpisodeRequest {
            episode_id: "one".into(),
        })
        .await
        .unwrap();
    start(&mut client, "three", text).await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_episodes_equal_sequential_ones() {
    let config = vln_server::ServerConfig {
        max_queue_delay_us: 20_000,
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let client = server.client().await;
    let (world, episodes) = world_and_episodes();
    let run_all = |concurrency: usize| {
        let client = client.clone();
        let world = world.clone();
        let episodes = episodes.clone();
        async move {
            let mut handles = Vec::new();
            let sem = std::sync::Arc::new(tokio::sync::Semaphore::new(concurrency));
            for ep in episodes.clone() {
                let mut client = client.clone();
                let world = world.clone();
                let sem = sem.clone();
                handles.push(tokio::spawn(async move {
                    let _permit = sem.acquire_owned().await.unwrap();
                    rpc::run_episode(&mut client, &world, &ep, "", 15, Transport::Unary, false)
                        .await
                        .unwrap()
                }));
            }
            let mut out = Vec::new();
            for h in handles {
                out.push(h.await.unwrap());
            }
            out
        }
    };
    let sequential = run_all(1).await;
    let concurrent = run_all(episodes.len()).await;
    // On the packed kernels a step and its new state are the same bits in any batch, so the
    // walks agree exactly; candle's matmul (no AVX-512) blocks by size: to rounding.
    let bound = if vln_model::cpu_features::CpuFeatures::get().avx512f {
        0.0
    } else {
        1e-5
    };
    let mut compared = 0;
    for (s, c) in sequential.iter().zip(&concurrent) {
        for (a, b) in s.steps.iter().zip(&c.steps) {
            let d = max_abs_diff(&a.probabilities, &b.probabilities);
            assert!(d <= bound, "step {} differs by {d}", a.step);
            compared += 1;
            if a.action != b.action {
                break; // a near tie could send the walks apart; stop comparing there
            }
        }
    }
    assert!(compared >= episodes.len());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn health_and_reflection_answer() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    let server = TestServer::start(common::config()).await;
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(channel.clone());
    for service in ["", vln_api::SERVICE_NAME] {
        let r = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, 1, "{service:?} must be SERVING");
    }

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let mut reflection = ServerReflectionClient::new(channel.clone());
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("{reply:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&vln_api::SERVICE_NAME.to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );

    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient as AlphaClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest as AlphaRequest;
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest as AlphaReq;
    let mut alpha = AlphaClient::new(channel);
    let req = AlphaReq {
        host: String::new(),
        message_request: Some(AlphaRequest::FileContainingSymbol(
            vln_api::SERVICE_NAME.into(),
        )),
    };
    let mut replies = alpha
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    assert!(reply.message_response.is_some());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn graceful_shutdown_finishes_an_in_flight_step() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    let config = vln_server::ServerConfig {
        max_queue_delay_us: 500_000,
        ..common::config()
    };
    let mut server = TestServer::start(config).await;
    let mut client = server.client().await;
    let (_, episodes) = world_and_episodes();
    start(&mut client, "inflight", &episodes[0].instruction)
        .await
        .unwrap();
    start(&mut client, "idle", &episodes[1].instruction)
        .await
        .unwrap();
    let mut health = HealthClient::new(
        tonic::transport::Endpoint::from_shared(server.url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap(),
    );
    let mut watch = health
        .watch(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().status, 1);

    let obs = first_observation();
    let mut c = client.clone();
    let pending = tokio::spawn(async move { step(&mut c, "inflight", Some(obs)).await });
    tokio::time::sleep(Duration::from_millis(100)).await;
    server.shutdown();
    // Health turns NOT_SERVING (2).
    let update = tokio::time::timeout(Duration::from_secs(5), watch.message())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(update.status, 2);
    drop(watch);
    // The step that was in flight completes normally.
    let r = pending.await.unwrap().expect("in-flight step finishes");
    assert_eq!(r.step, 1);
    // New episodes are refused.
    if let Err(s) = start(&mut client, "late", &episodes[0].instruction).await {
        assert!(
            matches!(
                s.code(),
                Code::Unavailable | Code::Unknown | Code::Cancelled
            ),
            "{s:?}"
        );
    } else {
        panic!("a new episode was accepted during shutdown");
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn metrics_are_served_on_their_own_port() {
    let config = vln_server::ServerConfig {
        metrics_listen: "127.0.0.1:0".into(),
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let mut client = server.client().await;
    let (world, episodes) = world_and_episodes();
    rpc::run_episode(
        &mut client,
        &world,
        &episodes[2],
        "",
        3,
        Transport::Unary,
        false,
    )
    .await
    .unwrap();
    let addr = server.server.as_ref().unwrap().metrics_addr.unwrap();
    let body = vln_test_support::metrics::scrape(addr).await;
    assert!(body.starts_with("HTTP/1.1 200"), "{body}");
    for name in [
        "vln_requests_total",
        "vln_sessions_started_total",
        "vln_sessions_ended_total",
        "vln_batch_size",
        "vln_compute_seconds",
        "vln_queue_wait_seconds",
        "vln_episode_steps",
    ] {
        assert!(body.contains(name), "{name} missing from\n{body}");
    }
    assert!(body.contains("method=\"Step\""), "{body}");
    assert!(
        body.contains("vln_model_info{") && body.contains("compute_path=\""),
        "{body}"
    );
    server.stop().await;
}
