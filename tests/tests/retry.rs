//! Safe retries (`StepRequest.step`): a step sent again with the number of the last answered
//! step gets that step's recorded reply, byte for byte, and the episode does not advance; any
//! other number but the next is FAILED_PRECONDITION naming both; the recorded reply travels
//! in the resume token, so a retry is answered on another server too.

mod common;

use common::{world_and_episodes, TestServer};
use tonic::Code;
use vln_api::episode_request::Message as In;
use vln_api::episode_response::Message as Out;
use vln_api::{EpisodeRequest, Observation, StartEpisodeRequest, StepRequest, StepResponse};
use vln_client::rpc::Client;
use vln_server::ServerConfig;
use vln_test_support::first_candidate_walk;
use vln_test_support::max_abs_diff;
use vln_test_support::rpc::{send_step, step_request, text_request};

const SECRET: &str = "retry-secret-0123456789abcdef";

/// Five observations along the first candidate of each viewpoint (independent of the model).
fn walk() -> (String, Vec<Observation>) {
    let (world, episodes) = world_and_episodes();
    let ep = &episodes[2];
    let obs = first_candidate_walk(&world, ep, 5);
    assert!(obs.len() >= 4, "the walk is long enough");
    (ep.instruction.clone(), obs)
}

async fn start(client: &mut Client, req: StartEpisodeRequest) -> vln_api::StartEpisodeResponse {
    client.start_episode(req).await.unwrap().into_inner()
}

async fn step(
    client: &mut Client,
    id: &str,
    number: u32,
    obs: &Observation,
) -> Result<StepResponse, tonic::Status> {
    // With attention, so that a replayed reply is compared on every field.
    let req = StepRequest {
        return_attention: true,
        ..step_request(id, number, obs)
    };
    send_step(client, req).await
}

/// Every step's reply of an uninterrupted, unchecked run.
async fn reference(
    client: &mut Client,
    instruction: &str,
    obs: &[Observation],
) -> Vec<StepResponse> {
    start(client, text_request(instruction, "reference")).await;
    let mut out = Vec::new();
    for o in obs {
        out.push(step(client, "reference", 0, o).await.unwrap());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_retried_step_gets_the_same_reply_and_does_not_advance_the_episode() {
    let server = TestServer::start(common::config()).await;
    let mut client = server.client().await;
    let (instruction, obs) = walk();
    let expected = reference(&mut client, &instruction, &obs).await;

    start(&mut client, text_request(&instruction, "retried")).await;
    let first = step(&mut client, "retried", 1, &obs[0]).await.unwrap();
    let second = step(&mut client, "retried", 2, &obs[1]).await.unwrap();
    assert_eq!(second.step, 2);
    // A retry of step 2 (the reply was lost): the same reply, whatever observation it carries.
    for o in [&obs[1], &obs[3]] {
        let again = step(&mut client, "retried", 2, o).await.unwrap();
        assert_eq!(again, second, "a retry returns the recorded reply");
    }
    // Wrong numbers: FAILED_PRECONDITION naming both, and the session is untouched.
    for (sent, expect) in [
        (4, "step 4 does not follow: 2 steps have been answered, so expected step 3 (the next one) or 2 (a retry of the last one)"),
        (1, "step 1 does not follow: 2 steps have been answered"),
    ] {
        let s = step(&mut client, "retried", sent, &obs[2]).await.unwrap_err();
        assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
        assert!(s.message().contains(expect), "{}", s.message());
    }
    // The episode goes on from step 2 as if nothing had been retried.
    for (t, o) in obs.iter().enumerate().skip(2) {
        let r = step(&mut client, "retried", t as u32 + 1, o).await.unwrap();
        assert_eq!(r.step as usize, t + 1);
        let d = max_abs_diff(&r.probabilities, &expected[t].probabilities);
        assert!(d <= 1e-5, "step {}: {d}", t + 1);
    }
    assert!(max_abs_diff(&first.probabilities, &expected[0].probabilities) <= 1e-5);
    // Unchecked steps (0) still work, and EndEpisode counts each step once.
    let ended = client
        .end_episode(vln_api::EndEpisodeRequest {
            episode_id: "retried".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ended.steps as usize, obs.len());
    // A step number before any step: nothing to retry.
    start(&mut client, text_request(&instruction, "fresh")).await;
    let s = step(&mut client, "fresh", 2, &obs[0]).await.unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    assert!(
        s.message()
            .contains("0 steps have been answered, so expected step 1"),
        "{}",
        s.message()
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_retry_over_the_stream_gets_the_same_reply() {
    let server = TestServer::start(common::config()).await;
    let mut client = server.client().await;
    let (instruction, obs) = walk();
    let msg = |number: u32, o: &Observation| EpisodeRequest {
        message: Some(In::Step(StepRequest {
            observation: Some(o.clone()),
            step: number,
            ..Default::default()
        })),
    };
    let requests = vec![
        EpisodeRequest {
            message: Some(In::Start(text_request(&instruction, ""))),
        },
        msg(1, &obs[0]),
        msg(1, &obs[0]),
        msg(2, &obs[1]),
    ];
    let mut replies = client
        .episode(tokio_stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    let mut steps = Vec::new();
    while let Some(r) = replies.message().await.unwrap() {
        if let Some(Out::Step(s)) = r.message {
            steps.push(s);
        }
    }
    assert_eq!(steps.len(), 3);
    assert_eq!(steps[0], steps[1]);
    assert_eq!(steps[2].step, 2);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_resume_token_carries_the_last_reply_to_another_server() {
    let with_secret = || ServerConfig {
        resume_secret: Some(SECRET.into()),
        ..common::config()
    };
    let a = TestServer::start(with_secret()).await;
    let b = TestServer::start(with_secret()).await;
    let (mut ca, mut cb) = (a.client().await, b.client().await);
    let (instruction, obs) = walk();
    let expected = reference(&mut ca, &instruction, &obs).await;

    start(&mut ca, text_request(&instruction, "carried")).await;
    step(&mut ca, "carried", 1, &obs[0]).await.unwrap();
    let on_a = step(&mut ca, "carried", 2, &obs[1]).await.unwrap();
    a.stop().await;
    // B continues from step 2's token; the client did not see step 2's reply and retries it.
    let resumed = start(
        &mut cb,
        StartEpisodeRequest {
            resume_token: on_a.resume_token.clone(),
            ..Default::default()
        },
    )
    .await;
    assert_eq!(resumed.resumed_steps, 2);
    let mut again = step(&mut cb, "carried", 2, &obs[1]).await.unwrap();
    assert!(
        !again.resume_token.is_empty(),
        "the replayed reply carries a token"
    );
    // Everything but the token (signed again, at another time) is the lost reply.
    again.resume_token.clone_from(&on_a.resume_token);
    assert_eq!(again, on_a);
    let r = step(&mut cb, "carried", 3, &obs[2]).await.unwrap();
    assert_eq!(r.step, 3);
    assert!(max_abs_diff(&r.probabilities, &expected[2].probabilities) <= 1e-5);
    b.stop().await;
}
