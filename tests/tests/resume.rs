//! The stateless fallback and the degraded mode: resume tokens carry an episode to another
//! server; tampered tokens, tokens of another model and servers without a secret are refused
//! with a clear code; a session store that cannot be reached changes no answer.

mod common;

use common::{world_and_episodes, TestServer};
use tonic::Code;
use vln_api::episode_request::Message as In;
use vln_api::episode_response::Message as Out;
use vln_api::{EpisodeRequest, Observation, StartEpisodeRequest, StepRequest};
use vln_client::rpc::Client;
use vln_server::record::SessionRecord;
use vln_server::resume::ResumeSigner;
use vln_server::ServerConfig;
use vln_test_support::first_candidate_walk;
use vln_test_support::max_abs_diff;
use vln_test_support::rpc::{step, text_request};

const SECRET: &str = "test-secret-0123456789abcdef";

fn with_secret(secret: &str) -> ServerConfig {
    ServerConfig {
        resume_secret: Some(secret.into()),
        ..common::config()
    }
}

/// Six observations along the first candidate of each viewpoint (independent of the model).
fn walk() -> (String, Vec<Observation>) {
    let (world, episodes) = world_and_episodes();
    let ep = &episodes[1];
    let obs = first_candidate_walk(&world, ep, 6);
    assert!(obs.len() >= 4, "the walk is long enough");
    (ep.instruction.clone(), obs)
}

async fn start(
    client: &mut Client,
    req: StartEpisodeRequest,
) -> Result<vln_api::StartEpisodeResponse, tonic::Status> {
    client.start_episode(req).await.map(|r| r.into_inner())
}

fn token(resume_token: Vec<u8>) -> StartEpisodeRequest {
    StartEpisodeRequest {
        resume_token,
        ..Default::default()
    }
}

/// The reference: every step's probabilities of an uninterrupted run.
async fn uninterrupted(
    client: &mut Client,
    instruction: &str,
    obs: &[Observation],
) -> Vec<Vec<f32>> {
    start(client, text_request(instruction, "reference"))
        .await
        .unwrap();
    let mut out = Vec::new();
    for o in obs {
        out.push(step(client, "reference", o).await.unwrap().probabilities);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_resume_token_continues_the_episode_on_another_server() {
    let a = TestServer::start(with_secret(SECRET)).await;
    let b = TestServer::start(with_secret(SECRET)).await;
    let (mut ca, mut cb) = (a.client().await, b.client().await);
    let (instruction, obs) = walk();
    let expected = uninterrupted(&mut ca, &instruction, &obs).await;

    // Two steps on A, then A is gone (shut down) and the episode goes on on B (unary).
    let started = start(&mut ca, text_request(&instruction, "travels"))
        .await
        .unwrap();
    assert!(!started.resume_token.is_empty());
    let mut last = Vec::new();
    for (t, o) in obs.iter().take(2).enumerate() {
        let r = step(&mut ca, "travels", o).await.unwrap();
        assert!(max_abs_diff(&r.probabilities, &expected[t]) <= 1e-5);
        last = r.resume_token;
    }
    a.stop().await;
    let resumed = start(&mut cb, token(last.clone())).await.unwrap();
    assert_eq!(resumed.episode_id, "travels");
    assert_eq!(resumed.resumed_steps, 2);
    assert_eq!(resumed.token_ids, started.token_ids);
    for (t, o) in obs.iter().enumerate().skip(2) {
        let r = step(&mut cb, "travels", o).await.unwrap();
        assert_eq!(r.step as usize, t + 1);
        let d = max_abs_diff(&r.probabilities, &expected[t]);
        assert!(d <= 1e-5, "step {}: {d}", t + 1);
    }
    // The same token again, now that the episode is open on B: refused as a duplicate.
    let s = start(&mut cb, token(last.clone())).await.unwrap_err();
    assert_eq!(s.code(), Code::AlreadyExists);

    // Over the Episode stream: the first message resumes from the same token.
    let c = TestServer::start(with_secret(SECRET)).await;
    let mut cc = c.client().await;
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tx.send(EpisodeRequest {
        message: Some(In::Start(token(last))),
    })
    .await
    .unwrap();
    let mut inbound = cc
        .episode(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    match inbound.message().await.unwrap() {
        Some(vln_api::EpisodeResponse {
            message: Some(Out::Started(s)),
        }) => assert_eq!(s.resumed_steps, 2),
        other => panic!("expected `started`, got {other:?}"),
    }
    tx.send(EpisodeRequest {
        message: Some(In::Step(StepRequest {
            observation: Some(obs[2].clone()),
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    match inbound.message().await.unwrap() {
        Some(vln_api::EpisodeResponse {
            message: Some(Out::Step(r)),
        }) => {
            assert_eq!(r.step, 3);
            assert!(max_abs_diff(&r.probabilities, &expected[2]) <= 1e-5);
        }
        other => panic!("expected a step, got {other:?}"),
    }
    drop(tx);
    b.stop().await;
    c.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_tokens_are_refused_with_a_clear_code() {
    let server = TestServer::start(with_secret(SECRET)).await;
    let mut client = server.client().await;
    let (instruction, obs) = walk();
    start(&mut client, text_request(&instruction, "src"))
        .await
        .unwrap();
    let good = step(&mut client, "src", &obs[0])
        .await
        .unwrap()
        .resume_token;

    // One flipped bit in the state.
    let mut tampered = good.clone();
    let at = tampered.len() - 40;
    tampered[at] ^= 0x01;
    let s = start(&mut client, token(tampered)).await.unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(
        s.message()
            .starts_with("resume_token: integrity check failed"),
        "{}",
        s.message()
    );

    // Signed with another secret.
    let other = TestServer::start(with_secret("another-secret-0123456789")).await;
    let s = start(&mut other.client().await, token(good.clone()))
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(
        s.message().contains("another --resume-secret"),
        "{}",
        s.message()
    );
    other.stop().await;

    // A genuine token of another model (another weights checksum).
    let (record, _) = ResumeSigner::new(SECRET.as_bytes()).verify(&good).unwrap();
    let foreign = SessionRecord {
        model_checksum: "0".repeat(64),
        episode_id: "foreign".into(),
        ..record
    };
    let s = start(
        &mut client,
        token(ResumeSigner::new(SECRET.as_bytes()).sign(&foreign)),
    )
    .await
    .unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    assert!(
        s.message().contains("weights checksum 0000"),
        "{}",
        s.message()
    );

    // Not a token at all; a token plus an instruction; a token for another id.
    let s = start(&mut client, token(b"not a token".to_vec()))
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    let s = start(
        &mut client,
        StartEpisodeRequest {
            instruction: "go".into(),
            resume_token: good.clone(),
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s
        .message()
        .contains("leave instruction and token_ids empty"));
    let s = start(
        &mut client,
        StartEpisodeRequest {
            episode_id: "someone-else".into(),
            resume_token: good.clone(),
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().contains("\"src\""), "{}", s.message());

    // A server without a secret issues no tokens and takes none.
    let plain = TestServer::start(common::config()).await;
    let mut cp = plain.client().await;
    let s = start(&mut cp, token(good)).await.unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    assert!(s.message().contains("--resume-secret"), "{}", s.message());
    start(&mut cp, text_request(&instruction, "plain"))
        .await
        .unwrap();
    assert!(step(&mut cp, "plain", &obs[0])
        .await
        .unwrap()
        .resume_token
        .is_empty());
    let info = vln_client::rpc::model_info(&mut cp).await.unwrap();
    assert!(!info.resume_tokens);
    assert_eq!(info.session_store, "memory");

    // The source episode was never disturbed by any of this.
    assert_eq!(step(&mut client, "src", &obs[1]).await.unwrap().step, 2);
    plain.stop().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_unreachable_session_store_changes_no_answer() {
    // Nothing listens on port 1: every store call fails at once.
    let degraded = TestServer::start(ServerConfig {
        session_store: Some("redis://127.0.0.1:1".into()),
        session_store_timeout_ms: 100,
        ..common::config()
    })
    .await;
    let plain = TestServer::start(common::config()).await;
    let (mut cd, mut cp) = (degraded.client().await, plain.client().await);
    let info = vln_client::rpc::model_info(&mut cd).await.unwrap();
    assert_eq!(info.session_store, "redis://127.0.0.1:1");
    let (instruction, obs) = walk();
    let expected = uninterrupted(&mut cp, &instruction, &obs).await;
    start(&mut cd, text_request(&instruction, "degraded"))
        .await
        .unwrap();
    for (t, o) in obs.iter().enumerate() {
        let r = step(&mut cd, "degraded", o).await.unwrap();
        assert_eq!(r.step as usize, t + 1);
        assert!(max_abs_diff(&r.probabilities, &expected[t]) <= 1e-6);
    }
    // An episode this replica does not hold is UNAVAILABLE, not NOT_FOUND: the store that
    // may hold it could not be asked (the message says so), and a client retries.
    let s = step(&mut cd, "unknown", &obs[0]).await.unwrap_err();
    assert_eq!(s.code(), Code::Unavailable, "{s:?}");
    assert!(s.message().contains("\"unknown\""), "{}", s.message());
    assert!(s.message().contains("session store"), "{}", s.message());
    degraded.stop().await;
    plain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_token_of_an_episode_at_its_step_limit_is_refused() {
    let limited = || ServerConfig {
        max_steps: 2,
        ..with_secret(SECRET)
    };
    let a = TestServer::start(limited()).await;
    let b = TestServer::start(limited()).await;
    let (mut ca, mut cb) = (a.client().await, b.client().await);
    let (instruction, obs) = walk();
    start(&mut ca, text_request(&instruction, "full"))
        .await
        .unwrap();
    let mut last = Vec::new();
    for o in obs.iter().take(2) {
        last = step(&mut ca, "full", o).await.unwrap().resume_token;
    }
    let s = start(&mut cb, token(last)).await.unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
    assert!(s.message().contains("limit of 2 steps"), "{}", s.message());
    // No session was taken for it on B.
    let info = vln_client::rpc::model_info(&mut cb).await.unwrap();
    assert_eq!(info.active_sessions, 0);
    a.stop().await;
    b.stop().await;
}
