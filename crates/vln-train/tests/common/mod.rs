//! Shared set-up of the trainer's tests: the small benchmark world and a tiny model.
#![allow(dead_code)]

use std::path::Path;
use std::sync::OnceLock;

use vln_model::{ModelConfig, StateUpdate};
use vln_train::data::{default_tokenizer, DataSource, Dataset};
use vln_train::trainer::RunOptions;
use vln_train::TrainConfig;

/// A tiny model for the small world (D = 64).
pub fn tiny_model(state_update: StateUpdate) -> ModelConfig {
    ModelConfig {
        hidden_size: 32,
        num_attention_heads: 2,
        num_hidden_layers: 2,
        intermediate_size: 64,
        visual_feature_size: 64,
        critic_hidden_size: 32,
        state_update,
        ..ModelConfig::default()
    }
}

/// The two-stream version of [`tiny_model`]: 2 language and 2 cross-modal layers.
pub fn tiny_two_stream_model(state_update: StateUpdate) -> ModelConfig {
    ModelConfig {
        architecture: vln_model::Architecture::TwoStream,
        num_cross_layers: 2,
        ..tiny_model(state_update)
    }
}

/// The small benchmark world, loaded once per test binary.
pub fn small_world() -> &'static Dataset {
    static DATA: OnceLock<Dataset> = OnceLock::new();
    DATA.get_or_init(|| {
        let tok = default_tokenizer(80).expect("bundled vocabulary");
        Dataset::load(
            &DataSource::Benchmark {
                small: true,
                dir: None,
            },
            &tok,
        )
        .expect("small benchmark world")
    })
}

/// The small benchmark world with its augmented training file `train_aug`, loaded once.
pub fn small_world_with_aug() -> &'static Dataset {
    static DATA: OnceLock<Dataset> = OnceLock::new();
    DATA.get_or_init(|| {
        let tok = default_tokenizer(80).expect("bundled vocabulary");
        Dataset::load_with_files(
            &DataSource::Benchmark {
                small: true,
                dir: None,
            },
            &tok,
            &["train".to_string(), "train_aug".to_string()],
        )
        .expect("small benchmark world with train_aug")
    })
}

/// A short imitation run.
pub fn quick_config(iterations: usize) -> TrainConfig {
    TrainConfig {
        iterations,
        batch_size: 16,
        learning_rate: 2e-3,
        warmup: 3,
        eval_every: 0,
        eval_episodes: 0,
        feature_dropout: 0.1,
        ..TrainConfig::default()
    }
}

/// Run options writing under `dir`.
pub fn run_options(dir: &Path, log_every: usize) -> RunOptions {
    RunOptions {
        out: dir.join("model"),
        run_dir: dir.join("run"),
        precision: vln_model::StoragePrecision::F16,
        progress: false,
        log_every,
        name: "test".into(),
        eval_batch_size: 64,
        stop_after: None,
        fresh_optimizer: false,
    }
}
