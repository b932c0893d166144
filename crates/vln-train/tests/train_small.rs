//! The CI training run: a tiny model on the small world learns (the loss falls, SR rises well
//! above the random walk) and the checkpoint it writes loads in `Navigator` and answers a step.

mod common;

use common::*;
use vln_env::benchmark::{run_baseline, Baseline};
use vln_env::candidates;
use vln_model::{CandidateInput, Navigator, StateUpdate, StepInput};
use vln_train::trainer::{prepare, train, Init};

#[test]
fn tiny_run_learns_and_writes_a_checkpoint_the_server_loads() {
    let data = small_world();
    let dir = tempfile::tempdir().unwrap();
    let cfg = quick_config(40);
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 7).unwrap();
    let opts = run_options(dir.path(), 10);
    let report = train(prepared, data, &cfg, &opts).unwrap();

    assert_eq!(report.iterations, 40);
    assert!(
        report.last_loss < report.first_loss - 0.05,
        "loss did not fall: {} -> {}",
        report.first_loss,
        report.last_loss
    );
    for split in ["val_seen", "val_unseen"] {
        let ev = report
            .best_evaluations
            .iter()
            .find(|e| e.split == split)
            .unwrap();
        let episodes: Vec<vln_env::Episode> = data.splits[split]
            .iter()
            .map(|e| e.episode.clone())
            .collect();
        let random = run_baseline(Baseline::RandomWalk, &episodes, &data.connectivity, 0).unwrap();
        assert!(
            ev.summary.sr > random.sr + 0.05 && ev.summary.sr > 2.0 * random.sr,
            "{split}: SR {} is not above the random walk's {}",
            ev.summary.sr,
            random.sr
        );
    }

    // The checkpoint is a model directory: it loads and answers a step.
    let nav = Navigator::load(&opts.out).unwrap();
    assert!(nav.metadata().trained);
    assert_eq!(nav.metadata().extra["step"], 40);
    assert!(nav.metadata().extra["metrics"]["val_unseen"]["sr"].is_number());
    // The revision the trainer was built from: this checkout's HEAD when git is there.
    let head = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let revision = nav.metadata().extra["git_revision"].as_str().unwrap();
    match head {
        Some(head) => assert!(
            revision == head || revision == format!("{head}-modified"),
            "metadata revision {revision}, HEAD {head}"
        ),
        None => assert_eq!(revision, "unknown"),
    }
    let ep = &data.splits["val_unseen"][0];
    let graph = data.graph(ep).unwrap();
    let cands = candidates(graph, ep.start(), ep.episode.heading);
    let pano = data
        .features
        .view_features(&ep.episode.scan, &graph.viewpoint(ep.start()).id)
        .unwrap();
    let inputs: Vec<CandidateInput> = cands
        .iter()
        .map(|c| CandidateInput {
            feature: &pano[c.view_index * 64..(c.view_index + 1) * 64],
            heading: c.heading as f32,
            elevation: c.elevation as f32,
        })
        .collect();
    let cache = nav.encode_instruction(&ep.tokens).unwrap();
    let state = cache.initial_state();
    let out = nav
        .step(&[StepInput {
            instruction: &cache,
            state: &state,
            heading: ep.episode.heading as f32,
            elevation: 0.0,
            candidates: &inputs,
        }])
        .unwrap();
    assert_eq!(out[0].probabilities.len(), cands.len() + 1);
    let sum: f32 = out[0].probabilities.iter().sum();
    assert!((sum - 1.0).abs() < 1e-4, "probabilities sum to {sum}");

    // Curves were written.
    for f in ["curves.jsonl", "curves.csv", "curves.png"] {
        assert!(opts.run_dir.join(f).is_file(), "{f} missing");
    }
}

/// The two-stream (PREVALENT) backbone trains by imitation and PPO on the same pipeline, and
/// its checkpoint loads as a two-stream model.
#[test]
fn tiny_two_stream_run_learns_and_ppo_runs() {
    let data = small_world();
    let dir = tempfile::tempdir().unwrap();
    let cfg = quick_config(40);
    let prepared = prepare(&Init::Random, &tiny_two_stream_model(StateUpdate::Gru), 7).unwrap();
    let opts = run_options(dir.path(), 10);
    let report = train(prepared, data, &cfg, &opts).unwrap();
    assert!(
        report.last_loss < report.first_loss - 0.05,
        "loss did not fall: {} -> {}",
        report.first_loss,
        report.last_loss
    );
    let nav = Navigator::load(&opts.out).unwrap();
    assert_eq!(
        nav.config().architecture,
        vln_model::Architecture::TwoStream
    );
    assert_eq!(nav.model().cross_layers().len(), 2);

    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(
        &Init::Random,
        &tiny_two_stream_model(StateUpdate::Direct),
        4,
    )
    .unwrap();
    let mut cfg = quick_config(4);
    cfg.mode = vln_train::TrainMode::IlRl;
    cfg.batch_size = 8;
    cfg.eval_episodes = 8;
    let report = train(prepared, data, &cfg, &run_options(dir.path(), 2)).unwrap();
    assert!(report.last_loss.is_finite());
}
