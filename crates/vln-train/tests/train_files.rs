//! `--train-files train,train_aug` with `--aug-ratio`: every batch mixes the main training file
//! and the augmented one in the stated proportion, each walked in its own seeded epochs, and a
//! single training file trains exactly as before augmented files existed.

mod common;

use std::collections::{BTreeMap, HashSet};

use common::*;
use vln_model::StateUpdate;
use vln_train::checkpoint::load_checkpoint;
use vln_train::data::subset_by_path;
use vln_train::trainer::{batch_indices, prepare, train, Init, TrainingPools};
use vln_train::TrainConfig;

fn files(names: &[&str]) -> Vec<String> {
    names.iter().map(|s| s.to_string()).collect()
}

#[test]
fn each_batch_takes_the_aug_ratio_from_the_augmented_file_in_epochs() {
    let data = small_world_with_aug();
    let aug_ids: HashSet<&str> = data.splits["train_aug"]
        .iter()
        .map(|e| e.episode.instr_id.as_str())
        .collect();
    let train_ids: HashSet<&str> = data.splits["train"]
        .iter()
        .map(|e| e.episode.instr_id.as_str())
        .collect();
    assert_eq!(aug_ids.len(), 900, "the small world's augmented episodes");
    for (ratio, want_aug) in [(0.5, 4), (0.25, 2), (1.0, 8), (0.0, 0)] {
        let cfg = TrainConfig {
            batch_size: 8,
            train_files: files(&["train", "train_aug"]),
            aug_ratio: ratio,
            ..TrainConfig::default()
        };
        let pools = TrainingPools::new(data, &cfg).unwrap();
        assert_eq!(pools.split(), (8 - want_aug, want_aug));
        let mut seen: BTreeMap<&str, usize> = BTreeMap::new();
        let first_epoch = 900usize.checked_div(want_aug).unwrap_or(10);
        for it in 0..first_epoch {
            let batch = pools.batch(cfg.seed, it);
            assert_eq!(batch.len(), 8);
            let (main, aug) = batch.split_at(8 - want_aug);
            assert!(main
                .iter()
                .all(|e| train_ids.contains(e.episode.instr_id.as_str())));
            assert!(aug
                .iter()
                .all(|e| aug_ids.contains(e.episode.instr_id.as_str())));
            for e in aug {
                *seen.entry(e.episode.instr_id.as_str()).or_default() += 1;
            }
        }
        if want_aug > 0 {
            // (most of) one epoch of the augmented pool: no augmented episode twice
            assert_eq!(seen.len(), first_epoch * want_aug, "ratio {ratio}");
            assert!(seen.len() > 890);
            assert!(seen.values().all(|&n| n == 1));
        }
    }
    // A single training file: the batches are the old ones, exactly.
    let cfg = TrainConfig {
        batch_size: 16,
        train_fraction: 0.5,
        seed: 3,
        ..TrainConfig::default()
    };
    let pools = TrainingPools::new(data, &cfg).unwrap();
    let train = &data.splits["train"];
    let pool = subset_by_path(train, 0.5, 3);
    for it in [0, 1, 7, 40] {
        let old: Vec<&str> = batch_indices(&pool, 16, 3, it)
            .into_iter()
            .map(|i| train[i].episode.instr_id.as_str())
            .collect();
        let new: Vec<&str> = pools
            .batch(3, it)
            .into_iter()
            .map(|e| e.episode.instr_id.as_str())
            .collect();
        assert_eq!(old, new, "iteration {it}");
    }
    // a named file that is not there is a clear error
    let cfg = TrainConfig {
        train_files: files(&["train", "train_more"]),
        ..TrainConfig::default()
    };
    let e = TrainingPools::new(data, &cfg).err().unwrap().to_string();
    assert!(e.contains("train_more"), "{e}");
}

fn trained_weights(cfg: &TrainConfig) -> Vec<Vec<f32>> {
    let data = small_world_with_aug();
    let dir = tempfile::tempdir().unwrap();
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 5).unwrap();
    train(prepared, data, cfg, &run_options(dir.path(), 0)).unwrap();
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
        .collect()
}

#[test]
fn aug_ratio_zero_trains_like_the_training_file_alone_and_a_half_does_not() {
    let base = TrainConfig {
        batch_size: 8,
        eval_episodes: 4,
        ..quick_config(3)
    };
    let alone = trained_weights(&base);
    let zero = trained_weights(&TrainConfig {
        train_files: files(&["train", "train_aug"]),
        aug_ratio: 0.0,
        ..base.clone()
    });
    let half = trained_weights(&TrainConfig {
        train_files: files(&["train", "train_aug"]),
        aug_ratio: 0.5,
        ..base.clone()
    });
    assert_eq!(alone, zero, "aug ratio 0 changed the run");
    assert_ne!(alone, half, "the augmented episodes changed nothing");
}
