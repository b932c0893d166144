//! Evaluation, rollouts, PPO, determinism and checkpoint errors on the small world.

mod common;

use std::collections::{BTreeMap, BTreeSet};

use common::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use vln_model::{Mode, ModelConfig, StateUpdate};
use vln_train::checkpoint::load_checkpoint;
use vln_train::data::{DataSource, Dataset, EpisodeData};
use vln_train::eval::evaluate;
use vln_train::rollout::{rollout, Driver, RolloutOptions};
use vln_train::trainer::{prepare, train, Init};
use vln_train::{TrainError, TrainMode};

fn batch(data: &Dataset, n: usize) -> Vec<&EpisodeData> {
    data.splits["train"].iter().take(n).collect()
}

#[test]
fn eval_numbers_equal_scoring_its_submission_file() {
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 3).unwrap();
    let ev = evaluate(&prepared.trainable.frozen, data, "val_unseen", 16, 15, 0).unwrap();
    assert_eq!(ev.summary.episodes, data.splits["val_unseen"].len());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("traj.json");
    vln_env::write_submission(&path, &ev.trajectories).unwrap();
    let subs = vln_env::read_submission(&path).unwrap();
    let episodes: Vec<vln_env::Episode> = data.splits["val_unseen"]
        .iter()
        .map(|e| e.episode.clone())
        .collect();
    let (summary, scores) =
        vln_env::score_submission(&episodes, &data.connectivity, &subs).unwrap();
    for (a, b) in [
        (summary.tl, ev.summary.tl),
        (summary.ne, ev.summary.ne),
        (summary.osr, ev.summary.osr),
        (summary.sr, ev.summary.sr),
        (summary.spl, ev.summary.spl),
        (summary.ndtw, ev.summary.ndtw),
        (summary.sdtw, ev.summary.sdtw),
    ] {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
    assert_eq!(scores.len(), ev.scores.len());
    // The standard errors: SR's from its binomial form, SPL's from the submission's own scores.
    let n = ev.summary.episodes as f64;
    let p = summary.sr;
    let sr_se = (p * (1.0 - p) / (n - 1.0)).sqrt();
    assert!((ev.standard_error.sr - sr_se).abs() < 1e-9, "{sr_se}");
    let spl: Vec<f64> = scores.iter().map(|(_, s)| s.spl).collect();
    let var = spl.iter().map(|x| (x - summary.spl).powi(2)).sum::<f64>() / (n - 1.0);
    assert!((ev.standard_error.spl - (var / n).sqrt()).abs() < 1e-9);
}

#[test]
fn teacher_forcing_walks_the_shortest_path_and_stops_at_the_goal() {
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 1).unwrap();
    let b = batch(data, 8);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let opts = RolloutOptions {
        max_steps: 15,
        feature_dropout: 0.0,
        env_dropout: 0.0,
        env_shift: 0.0,
        mode: Mode::INFERENCE,
    };
    let ro = rollout(
        &prepared.trainable.frozen,
        data,
        &b,
        Driver::Teacher,
        opts,
        &mut rng,
    )
    .unwrap();
    for (agent, ep) in ro.agents.iter().zip(&b) {
        let g = data.graph(ep).unwrap();
        assert!(agent.stopped);
        assert_eq!(agent.at, ep.goal());
        assert_eq!(agent.path, g.shortest_path(ep.start(), ep.goal()).unwrap());
        // One action per hop plus STOP.
        assert_eq!(
            ro.actions[b.iter().position(|e| std::ptr::eq(*e, *ep)).unwrap()].len(),
            agent.path.len()
        );
    }
    assert_eq!(ro.success_rate(data, &b).unwrap(), 1.0);
}

#[test]
fn replaying_sampled_actions_reproduces_the_walk_and_the_logits() {
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 2).unwrap();
    let t = &prepared.trainable;
    let b = batch(data, 6);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let opts = RolloutOptions {
        max_steps: 8,
        feature_dropout: 0.0,
        env_dropout: 0.0,
        env_shift: 0.0,
        mode: Mode::INFERENCE,
    };
    let sampled = rollout(&t.frozen, data, &b, Driver::Sample, opts, &mut rng).unwrap();
    let replay_opts = RolloutOptions {
        mode: Mode::TRAIN_NO_DROPOUT,
        ..opts
    };
    let replayed = rollout(
        &t.model,
        data,
        &b,
        Driver::Replay(&sampled.actions),
        replay_opts,
        &mut rng,
    )
    .unwrap();
    assert_eq!(sampled.actions, replayed.actions);
    for (a, r) in sampled.agents.iter().zip(&replayed.agents) {
        assert_eq!(a.path, r.path);
    }
    // Fused (inference) and differentiable kernels agree on the probabilities.
    for (s, r) in sampled.steps.iter().zip(&replayed.steps) {
        let p = candle_nn::ops::softmax_last_dim(&s.logits)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let q = candle_nn::ops::softmax_last_dim(&r.logits)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (x, y) in p.iter().flatten().zip(q.iter().flatten()) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }
}

#[test]
fn training_is_deterministic_given_the_seed() {
    let data = small_world();
    let run = |seed: u64| {
        let dir = tempfile::tempdir().unwrap();
        let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), seed).unwrap();
        let mut cfg = quick_config(3);
        cfg.seed = seed;
        cfg.eval_episodes = 8;
        train(prepared, data, &cfg, &run_options(dir.path(), 1)).unwrap();
        let ck = load_checkpoint(&dir.path().join("run").join("last"), None).unwrap();
        let mut names: Vec<&String> = ck.tensors.keys().collect();
        names.sort();
        names
            .into_iter()
            .map(|n| {
                ck.tensors[n]
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect::<Vec<_>>()
    };
    let a = run(11);
    let b = run(11);
    let c = run(12);
    assert_eq!(a, b, "same seed, different weights");
    assert_ne!(a, c, "different seeds, same weights");
}

#[test]
fn ppo_and_a2c_updates_run_and_keep_the_loss_finite() {
    let data = small_world();
    for (mode, algorithm) in [
        (TrainMode::IlRl, vln_train::Algorithm::Ppo),
        (TrainMode::Rl, vln_train::Algorithm::A2c),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Direct), 4).unwrap();
        let mut cfg = quick_config(4);
        cfg.mode = mode;
        cfg.algorithm = algorithm;
        cfg.batch_size = 8;
        cfg.eval_episodes = 8;
        let report = train(prepared, data, &cfg, &run_options(dir.path(), 2)).unwrap();
        assert!(report.last_loss.is_finite());
        let points = vln_train::curves::read_jsonl(&dir.path().join("run/curves.jsonl")).unwrap();
        assert!(points.iter().all(|p| p.rl_loss.is_some_and(f64::is_finite)));
        assert_eq!(points[0].il_loss.is_some(), mode == TrainMode::IlRl);
    }
}

#[test]
fn resume_continues_and_rejects_another_configuration() {
    let data = small_world();
    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 9).unwrap();
    let mut cfg = quick_config(2);
    cfg.eval_episodes = 8;
    let opts = run_options(dir.path(), 1);
    train(prepared, data, &cfg, &opts).unwrap();
    let last = opts.run_dir.join("last");
    // Continue to 4 iterations from the saved state.
    let resumed = prepare(
        &Init::Resume(last.clone(), None),
        &ModelConfig::default(),
        9,
    )
    .unwrap();
    assert_eq!(resumed.state.as_ref().unwrap().iteration, 2);
    cfg.iterations = 4;
    let report = train(resumed, data, &cfg, &opts).unwrap();
    assert_eq!(report.iterations, 4);
    // Another configuration is refused, naming the field.
    let mut other = tiny_model(StateUpdate::Gru);
    other.hidden_size = 48;
    let err = match prepare(&Init::Resume(last, Some(other)), &ModelConfig::default(), 9) {
        Err(e) => e,
        Ok(_) => panic!("a checkpoint of another configuration was accepted"),
    };
    assert!(matches!(err, TrainError::Checkpoint { .. }), "{err}");
    assert!(err.to_string().contains("hidden_size"), "{err}");
    // A folder without a checkpoint names the missing file.
    let err = match prepare(
        &Init::Resume(dir.path().join("nothing"), None),
        &ModelConfig::default(),
        9,
    ) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("an empty folder was accepted"),
    };
    assert!(err.contains("config.json is missing"), "{err}");
}

#[test]
fn wrong_feature_size_and_missing_data_are_clear_errors() {
    let data = small_world();
    let prepared = prepare(
        &Init::Random,
        &ModelConfig {
            visual_feature_size: 2048,
            ..tiny_model(StateUpdate::Gru)
        },
        1,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let err = train(
        prepared,
        data,
        &quick_config(1),
        &run_options(dir.path(), 1),
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("64 floats") && msg.contains("2048"), "{msg}");

    let tok = vln_train::data::default_tokenizer(80).unwrap();
    let err = Dataset::load(
        &DataSource::R2r {
            dir: dir.path().to_path_buf(),
            features: dir.path().join("missing.store"),
        },
        &tok,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("missing.store") && err.contains("not found"),
        "{err}"
    );
}

#[test]
fn the_data_share_keeps_whole_paths() {
    let data = small_world();
    let train = &data.splits["train"];
    let keep = vln_train::data::subset_by_path(train, 0.1, 0);
    let paths: BTreeSet<i64> = keep.iter().map(|&i| train[i].episode.path_id).collect();
    let all: BTreeMap<i64, usize> = train.iter().fold(BTreeMap::new(), |mut m, e| {
        *m.entry(e.episode.path_id).or_insert(0) += 1;
        m
    });
    assert_eq!(paths.len(), (all.len() as f64 * 0.1).ceil() as usize);
    let kept_eps: usize = paths.iter().map(|p| all[p]).sum();
    assert_eq!(kept_eps, keep.len());
}

#[test]
fn the_frozen_view_sees_every_optimiser_update() {
    use candle_nn::Optimizer;
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 21).unwrap();
    let t = &prepared.trainable;
    let b = batch(data, 4);
    let opts = RolloutOptions {
        max_steps: 4,
        feature_dropout: 0.0,
        env_dropout: 0.0,
        env_shift: 0.0,
        mode: Mode::TRAIN_NO_DROPOUT,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let ro = rollout(&t.model, data, &b, Driver::Teacher, opts, &mut rng).unwrap();
    let (loss, _) = vln_train::imitation::il_loss(&ro).unwrap();
    let mut opt = candle_nn::AdamW::new_lr(t.vars().unwrap(), 0.05).unwrap();
    opt.step(&loss.backward().unwrap()).unwrap();
    let logits = |m: &vln_model::GrvlnBert, mode: Mode| {
        let o = RolloutOptions { mode, ..opts };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let r = rollout(m, data, &b, Driver::Teacher, o, &mut rng).unwrap();
        candle_nn::ops::softmax_last_dim(&r.steps[0].logits)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    };
    let before = logits(&prepared.trainable.model, Mode::TRAIN_NO_DROPOUT);
    let frozen = logits(&prepared.trainable.frozen, Mode::INFERENCE);
    for (x, y) in before.iter().flatten().zip(frozen.iter().flatten()) {
        assert!((x - y).abs() < 1e-4, "frozen view is stale: {x} vs {y}");
    }
}

#[test]
fn resume_continues_bit_for_bit_with_the_optimizer_state() {
    let data = small_world();
    let weights = |dir: &std::path::Path| {
        let t = candle_core::safetensors::load(
            dir.join("run/last/model.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let mut names: Vec<_> = t.keys().cloned().collect();
        names.sort();
        names
            .iter()
            .map(|n| t[n].flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect::<Vec<_>>()
    };
    // Six iterations with a 3-iteration warm-up, so the schedule's horizon matters.
    let mut cfg = quick_config(6);
    cfg.eval_every = 0;
    cfg.eval_episodes = 4;
    // Uninterrupted: 6 iterations.
    let straight = tempfile::tempdir().unwrap();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 5).unwrap();
    train(prepared, data, &cfg, &run_options(straight.path(), 1)).unwrap();
    // Stopped after iteration 4 (same schedule), then resumed from last/ (weights, trainer
    // state, AdamW state) to the end.
    let split = tempfile::tempdir().unwrap();
    let mut opts = run_options(split.path(), 1);
    opts.stop_after = Some(4);
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 5).unwrap();
    let report = train(prepared, data, &cfg, &opts).unwrap();
    assert_eq!(report.iterations, 4);
    let last = opts.run_dir.join("last");
    assert!(last.join(vln_train::adamw::OPTIMIZER_STATE_FILE).is_file());
    let fresh = tempfile::tempdir().unwrap();
    let fresh_last = fresh.path().join("run/last");
    std::fs::create_dir_all(&fresh_last).unwrap();
    for f in std::fs::read_dir(&last).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), fresh_last.join(f.file_name())).unwrap();
    }
    let resumed = prepare(&Init::Resume(last, None), &ModelConfig::default(), 5).unwrap();
    assert!(resumed.optimizer_state.is_some());
    opts.stop_after = None;
    train(resumed, data, &cfg, &opts).unwrap();
    assert_eq!(weights(split.path()), weights(straight.path()));
    // The same resume with the moments reset lands elsewhere.
    let mut fresh_opts = run_options(fresh.path(), 1);
    fresh_opts.fresh_optimizer = true;
    let resumed = prepare(&Init::Resume(fresh_last, None), &ModelConfig::default(), 5).unwrap();
    train(resumed, data, &cfg, &fresh_opts).unwrap();
    assert_ne!(weights(fresh.path()), weights(straight.path()));
}

#[test]
fn environment_dropout_is_seeded_and_changes_what_the_model_sees() {
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 5).unwrap();
    let b = batch(data, 4);
    // The logits of every step of a teacher walk with the given augmentation.
    let walk = |env_dropout: f64, env_shift: f64, seed: u64| {
        let opts = RolloutOptions {
            max_steps: 4,
            feature_dropout: 0.0,
            env_dropout,
            env_shift,
            mode: Mode::INFERENCE,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = rollout(
            &prepared.trainable.frozen,
            data,
            &b,
            Driver::Teacher,
            opts,
            &mut rng,
        )
        .unwrap();
        r.steps
            .iter()
            .map(|s| s.logits.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect::<Vec<_>>()
    };
    let clean = walk(0.0, 0.0, 1);
    let dropped = walk(0.5, 0.0, 1);
    assert_eq!(dropped, walk(0.5, 0.0, 1), "same seed, same masks");
    assert_ne!(dropped[0], clean[0], "the mask reaches the candidates");
    assert_ne!(
        dropped[0],
        walk(0.5, 0.0, 2)[0],
        "another seed, other masks"
    );
    // Without environment dropout the generator is not touched: the seed does not matter.
    assert_eq!(clean, walk(0.0, 0.0, 2));
    let shifted = walk(0.0, 0.3, 1);
    assert_eq!(shifted, walk(0.0, 0.3, 1), "same seed, same shift");
    assert_ne!(shifted[0], clean[0], "the shift reaches the candidates");
    assert_ne!(
        shifted[0],
        walk(0.0, 0.3, 2)[0],
        "another seed, another shift"
    );
}
