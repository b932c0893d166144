//! `--init-language`: the language stream starts from all-MiniLM-L6-v2 (fetched by
//! `scripts/fetch-minilm.sh` into `.cache/all-MiniLM-L6-v2`, or `$VLN_MINILM_DIR`). Without the
//! files the test FAILS under CI (`CI` set) and is skipped elsewhere with a `SKIPPED` line in
//! the test output (`tests/support/outside_part.rs`).

mod common;

use std::path::PathBuf;

use common::*;
use vln_model::StateUpdate;
use vln_train::data::{DataSource, Dataset};
use vln_train::trainer::{prepare, train, Init};

include!("../../../tests/support/outside_part.rs");

fn minilm_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("VLN_MINILM_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| vln_env::benchmark::cache_dir().join("all-MiniLM-L6-v2"));
    dir.join("model.safetensors").is_file().then_some(dir)
}

#[test]
fn language_stream_starts_from_minilm_and_trains() {
    let Some(dir) = minilm_dir() else {
        outside_part_missing(
            "language_stream_starts_from_minilm_and_trains",
            "all-MiniLM-L6-v2",
            "run ./scripts/fetch-minilm.sh (or set VLN_MINILM_DIR)",
        );
        return;
    };
    let prepared = prepare(
        &Init::Language(dir.clone()),
        &tiny_model(StateUpdate::Gru),
        0,
    )
    .unwrap();
    let cfg = &prepared.trainable.config;
    assert_eq!(
        (
            cfg.hidden_size,
            cfg.num_hidden_layers,
            cfg.num_attention_heads
        ),
        (384, 6, 12)
    );
    // The visual side keeps the run's settings.
    assert_eq!(cfg.visual_feature_size, 64);
    // Word embeddings are MiniLM's, bit for bit.
    let src = vln_model::hf::load_language_tensors(&dir, &candle_core::Device::Cpu).unwrap();
    let ours = prepared.trainable.tensors().unwrap();
    let name = "embeddings.word_embeddings.weight";
    let a = ours[name]
        .narrow(0, 1000, 2)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let b = src[name]
        .narrow(0, 1000, 2)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    assert_eq!(a, b);
    // Two iterations run with MiniLM's own tokenizer.
    let data = Dataset::load(
        &DataSource::Benchmark {
            small: true,
            dir: None,
        },
        &prepared.trainable.tokenizer,
    )
    .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let mut tc = quick_config(2);
    tc.batch_size = 4;
    tc.eval_episodes = 4;
    let report = train(prepared, &data, &tc, &run_options(tmp.path(), 1)).unwrap();
    assert!(report.last_loss.is_finite());
    let meta = vln_model::Navigator::load(&tmp.path().join("model"))
        .unwrap()
        .metadata()
        .clone();
    assert!(meta.extra["initialisation"]
        .as_str()
        .unwrap()
        .contains("all-MiniLM-L6-v2"));
}
