//! `--threads N`: a batch split over N data-parallel workers gives the batch's loss and
//! gradient (up to float rounding), runs stay reproducible bit for bit for a given N, and the
//! evaluation is the same for any N.

mod common;

use common::*;
use vln_model::StateUpdate;
use vln_train::checkpoint::load_checkpoint;
use vln_train::curves::read_jsonl;
use vln_train::eval::{evaluate_on, EvalOptions};
use vln_train::parallel::Workers;
use vln_train::trainer::{prepare, train, Init};
use vln_train::{Feedback, TrainConfig, TrainMode};

struct Run {
    weights: Vec<Vec<f32>>,
    loss: Vec<f64>,
    grad_norm: Vec<f64>,
}

fn run(cfg: &TrainConfig) -> Run {
    let data = small_world();
    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 21).unwrap();
    train(prepared, data, cfg, &run_options(dir.path(), 1)).unwrap();
    let ck = load_checkpoint(&dir.path().join("run").join("last"), None).unwrap();
    let mut names: Vec<&String> = ck.tensors.keys().collect();
    names.sort();
    let points = read_jsonl(&dir.path().join("run").join("curves.jsonl")).unwrap();
    Run {
        weights: names
            .into_iter()
            .map(|n| {
                ck.tensors[n]
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect(),
        loss: points.iter().map(|p| p.loss).collect(),
        grad_norm: points.iter().filter_map(|p| p.grad_norm).collect(),
    }
}

#[test]
fn two_workers_give_the_batchs_loss_and_gradient_norm() {
    // Teacher forcing without dropout draws no random numbers, so one thread and two walk the
    // same episodes with the same weights at the first iteration.
    let cfg = TrainConfig {
        il_feedback: Feedback::Teacher,
        feature_dropout: 0.0,
        batch_size: 12,
        eval_episodes: 4,
        ..quick_config(2)
    };
    let one = run(&cfg);
    let two = run(&TrainConfig {
        threads: 2,
        ..cfg.clone()
    });
    let three = run(&TrainConfig {
        threads: 3,
        ..cfg.clone()
    });
    for other in [&two, &three] {
        let (a, b) = (one.loss[0], other.loss[0]);
        assert!((a - b).abs() < 1e-5 * a.abs(), "loss {a} vs {b}");
        let (a, b) = (one.grad_norm[0], other.grad_norm[0]);
        assert!((a - b).abs() < 1e-4 * a.abs(), "gradient norm {a} vs {b}");
        // ... and the same first update, up to rounding
        let max_diff = one
            .weights
            .iter()
            .flatten()
            .zip(other.weights.iter().flatten())
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(max_diff < 1e-2, "weights differ by {max_diff}");
    }
}

#[test]
fn runs_on_two_workers_are_reproducible_bit_for_bit() {
    // Mixed feedback (sampling), feature dropout and PPO: every random stream is in play.
    for mode in [TrainMode::Il, TrainMode::IlRl] {
        let cfg = TrainConfig {
            mode,
            threads: 2,
            batch_size: 8,
            eval_episodes: 4,
            ..quick_config(3)
        };
        let a = run(&cfg);
        let b = run(&cfg);
        assert_eq!(
            a.weights, b.weights,
            "{mode:?}: two runs with 2 threads differ"
        );
        assert_eq!(a.loss, b.loss);
        assert!(a.loss.iter().all(|l| l.is_finite()));
        let c = run(&TrainConfig {
            seed: 1,
            ..cfg.clone()
        });
        assert_ne!(a.weights, c.weights, "{mode:?}: the seed changed nothing");
    }
}

#[test]
fn evaluation_on_workers_equals_one_thread() {
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 4).unwrap();
    let model = &prepared.trainable.frozen;
    let opts = EvalOptions::new(16, 15, 0);
    let one = evaluate_on(model, data, "val_unseen", &opts, None).unwrap();
    let workers = Workers::new(2).unwrap();
    let two = evaluate_on(model, data, "val_unseen", &opts, Some(&workers)).unwrap();
    assert_eq!(one.trajectories, two.trajectories);
    assert_eq!(
        serde_json::to_string(&one.summary).unwrap(),
        serde_json::to_string(&two.summary).unwrap()
    );
}

#[test]
fn more_workers_than_episodes_still_train() {
    for mode in [TrainMode::Il, TrainMode::Rl] {
        let cfg = TrainConfig {
            mode,
            threads: 4,
            batch_size: 3,
            eval_episodes: 2,
            ..quick_config(2)
        };
        let r = run(&cfg);
        assert!(r.loss.iter().all(|l| l.is_finite()), "{mode:?}");
        assert_eq!(r.loss.len(), 2);
    }
}

#[test]
fn shifted_or_dropped_evaluation_is_seeded_and_the_same_on_workers() {
    let data = small_world();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 4).unwrap();
    let model = &prepared.trainable.frozen;
    let plain = evaluate_on(
        model,
        data,
        "val_unseen",
        &EvalOptions::new(16, 15, 0),
        None,
    )
    .unwrap();
    let shifted = |seed: u64, workers: Option<&Workers>| {
        let opts = EvalOptions {
            env_shift: 2.0,
            seed,
            ..EvalOptions::new(16, 15, 0)
        };
        evaluate_on(model, data, "val_unseen", &opts, workers).unwrap()
    };
    let workers = Workers::new(2).unwrap();
    let a = shifted(3, None);
    assert_eq!(a.trajectories, shifted(3, Some(&workers)).trajectories);
    assert_ne!(
        a.trajectories, plain.trajectories,
        "the shift changed no walk"
    );
    assert_ne!(
        a.trajectories,
        shifted(4, None).trajectories,
        "the seed changed nothing"
    );
}
