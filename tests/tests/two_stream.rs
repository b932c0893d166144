//! The server serves a two-stream (PREVALENT) model directory end to end: `GetModelInfo` says
//! so, and replaying episodes against it walks exactly the trajectories an offline greedy
//! evaluation with the model in-process walks, with the same metrics.

mod common;

use std::sync::Arc;
use std::time::Duration;

use common::{config, world_and_episodes};
use tokio::sync::oneshot;
use vln_client::rpc::{self, Transport};
use vln_client::sim::{Walker, World};
use vln_env::{Episode, TrajectoryEntry};
use vln_model::weights::{random_tensors, save_model_dir, StoragePrecision};
use vln_model::{
    Architecture, CandidateInput, InstructionTokenizer, ModelConfig, ModelMetadata, Navigator,
    StateUpdate, StepInput,
};

const MAX_STEPS: usize = 12;

/// A small two-stream model with random weights and the bundled vocabulary.
fn two_stream_dir(dir: &std::path::Path) {
    let cfg = ModelConfig {
        architecture: Architecture::TwoStream,
        hidden_size: 64,
        num_attention_heads: 4,
        num_hidden_layers: 2,
        num_cross_layers: 2,
        intermediate_size: 128,
        state_update: StateUpdate::Gru,
        ..ModelConfig::default()
    };
    let vocab = vln_env::repo_data_dir().join("r2r/bert-base-uncased-vocab.txt.gz");
    let tok = InstructionTokenizer::from_vocab(&vocab, cfg.max_instruction_tokens).unwrap();
    let meta = ModelMetadata {
        name: "two-stream-test".into(),
        version: "0".into(),
        trained: false,
        extra: Default::default(),
    };
    let tensors = random_tensors(&cfg, 5, StoragePrecision::F32).unwrap();
    save_model_dir(dir, &cfg, &tok, &meta, &tensors, StoragePrecision::F32).unwrap();
}

/// Offline greedy evaluation: the navigator in-process, stepping one episode at a time.
fn offline(nav: &Navigator, world: &World, episode: &Episode) -> TrajectoryEntry {
    let ids = nav.tokenizer().encode(&episode.instruction).unwrap().ids;
    let cache = nav.encode_instruction(&ids).unwrap();
    let mut state = cache.initial_state();
    let mut walker = Walker::start(world, episode).unwrap();
    let d = nav.config().visual_feature_size;
    for _ in 0..MAX_STEPS {
        let obs = walker.observation().unwrap();
        let cands: Vec<CandidateInput<'_>> = obs
            .candidates
            .iter()
            .map(|c| CandidateInput {
                feature: &obs.features[c.view_index as usize * d..(c.view_index as usize + 1) * d],
                heading: c.heading,
                elevation: c.elevation,
            })
            .collect();
        let out = nav
            .step(&[StepInput {
                instruction: &cache,
                state: &state,
                heading: obs.heading,
                elevation: obs.elevation,
                candidates: &cands,
            }])
            .unwrap()
            .remove(0);
        let action = out
            .probabilities
            .iter()
            .enumerate()
            .fold((0, f32::NEG_INFINITY), |best, (i, &p)| {
                if p > best.1 {
                    (i, p)
                } else {
                    best
                }
            })
            .0;
        state = out.state;
        if walker.apply(action).unwrap() {
            break;
        }
    }
    walker.entry(&episode.instr_id)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_two_stream_model_serves_and_replays_like_offline_evaluation() {
    let dir = tempfile::tempdir().unwrap();
    two_stream_dir(dir.path());
    let backend = Arc::new(vln_server::Backend::load_with_precision(dir.path(), "f32").unwrap());
    let (tx, rx) = oneshot::channel::<()>();
    let server = vln_server::start_with_backend(config(), backend, async move {
        let _ = rx.await;
    })
    .await
    .unwrap();
    let url = format!("http://{}", server.addr);
    let mut client = rpc::connect(&url).await.unwrap();
    let info = client
        .get_model_info(vln_api::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.architecture, "two-stream");
    assert!(
        info.config_json.contains("two-stream"),
        "{}",
        info.config_json
    );

    let (world, episodes) = world_and_episodes();
    let episodes = &episodes[..6];
    let outcome = vln_client::replay::replay(
        &client,
        &world,
        episodes,
        3,
        MAX_STEPS,
        Transport::Unary,
        &indicatif::ProgressBar::hidden(),
    )
    .await
    .unwrap();
    let nav = Navigator::load(dir.path()).unwrap();
    let mut walked = 0;
    for (ep, served) in episodes.iter().zip(&outcome.entries) {
        let want = offline(&nav, &world, ep);
        let ids =
            |e: &TrajectoryEntry| e.trajectory.iter().map(|t| t.0.clone()).collect::<Vec<_>>();
        assert_eq!(
            ids(served),
            ids(&want),
            "{}: replay and offline walks differ",
            ep.instr_id
        );
        walked += usize::from(want.trajectory.len() > 1);
    }
    assert!(
        walked > 0,
        "no episode moved: the comparison would be vacuous"
    );
    let (offline_summary, _) = vln_env::score_submission(
        episodes,
        &world.connectivity,
        &episodes
            .iter()
            .map(|e| offline(&nav, &world, e))
            .collect::<Vec<_>>(),
    )
    .unwrap();
    assert!((outcome.summary.spl - offline_summary.spl).abs() < 1e-9);
    assert!((outcome.summary.tl - offline_summary.tl).abs() < 1e-9);
    let _ = tx.send(());
    tokio::time::timeout(Duration::from_secs(30), server.wait())
        .await
        .unwrap()
        .unwrap();
}
