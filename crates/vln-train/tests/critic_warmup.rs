//! `--critic-warmup N`: the first N iterations of an RL run train the critic alone. Every
//! other weight leaves them exactly as it entered; the critic's do not; and the warm-up changes
//! nothing once it is over but where the schedule starts.

mod common;

use std::collections::BTreeMap;

use common::*;
use vln_model::{StateUpdate, StoragePrecision};
use vln_train::checkpoint::load_checkpoint;
use vln_train::trainer::{prepare, train, Init, RunOptions};
use vln_train::{TrainConfig, TrainMode};

const SEED: u64 = 8;

fn values(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// The weights of `last/` after `stop_after` iterations of `cfg`.
fn weights_after(cfg: &TrainConfig, stop_after: usize) -> BTreeMap<String, Vec<f32>> {
    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), SEED).unwrap();
    let opts = RunOptions {
        stop_after: Some(stop_after),
        ..run_options(dir.path(), 0)
    };
    train(prepared, small_world(), cfg, &opts).unwrap();
    let ck = load_checkpoint(&dir.path().join("run").join("last"), None).unwrap();
    ck.tensors
        .iter()
        .map(|(n, t)| (n.clone(), values(t)))
        .collect()
}

fn initial_weights() -> BTreeMap<String, Vec<f32>> {
    vln_model::weights::random_tensors(&tiny_model(StateUpdate::Gru), SEED, StoragePrecision::F32)
        .unwrap()
        .iter()
        .map(|(n, t)| (n.clone(), values(t)))
        .collect()
}

fn warmup_config(threads: usize) -> TrainConfig {
    TrainConfig {
        mode: TrainMode::IlRl,
        critic_warmup: 2,
        critic_lr: 1e-2,
        threads,
        batch_size: 8,
        eval_episodes: 4,
        ..quick_config(4)
    }
}

#[test]
fn warmup_iterations_move_the_critic_alone() {
    let init = initial_weights();
    for threads in [1, 2] {
        let warmed = weights_after(&warmup_config(threads), 2);
        assert_eq!(warmed.len(), init.len());
        let mut critic_moved = 0;
        for (name, w) in &warmed {
            if name.starts_with("critic.") {
                critic_moved += usize::from(w != &init[name]);
            } else {
                assert_eq!(
                    w, &init[name],
                    "{threads} thread(s): {name} changed during the critic warm-up"
                );
            }
        }
        assert!(
            critic_moved >= 2,
            "{threads} thread(s): the critic did not learn"
        );
        // Without the warm-up the same two iterations move the policy.
        let plain = weights_after(
            &TrainConfig {
                critic_warmup: 0,
                ..warmup_config(threads)
            },
            2,
        );
        let policy_moved = plain
            .iter()
            .filter(|(n, w)| !n.starts_with("critic.") && *w != &init[n.as_str()])
            .count();
        assert!(
            policy_moved > 10,
            "{threads} thread(s): {policy_moved} moved"
        );
    }
}

#[test]
fn the_schedule_starts_after_the_warmup_at_the_critic_rate() {
    let base = TrainConfig {
        iterations: 110,
        warmup: 10,
        learning_rate: 1e-4,
        ..TrainConfig::default()
    };
    let warm = TrainConfig {
        mode: TrainMode::IlRl,
        iterations: 140,
        critic_warmup: 30,
        critic_lr: 3e-3,
        ..base.clone()
    };
    assert_eq!(warm.learning_rate_at(0), 3e-3);
    assert_eq!(warm.learning_rate_at(29), 3e-3);
    for it in [0, 5, 9, 10, 60, 109] {
        assert_eq!(
            warm.learning_rate_at(it + 30),
            base.learning_rate_at(it),
            "{it}"
        );
    }
    // 0: the schedule's peak
    let peak = TrainConfig {
        critic_lr: 0.0,
        ..warm.clone()
    };
    assert_eq!(peak.learning_rate_at(3), 1e-4);
    // imitation has no critic to warm up; the warm-up must leave iterations to the policy
    let e = TrainConfig {
        mode: TrainMode::Il,
        ..warm.clone()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("critic-warmup"), "{e}");
    let e = TrainConfig {
        critic_warmup: 140,
        ..warm
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("critic-warmup") && e.contains("140"), "{e}");
}
