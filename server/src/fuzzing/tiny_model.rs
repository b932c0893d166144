//! A tiny random model for the request-path fuzz target: the bundled BERT vocabulary,
//! 8-dimensional view features (an observation is 36 x 8 floats, small enough for a fuzzer
//! to mutate), 2 layers of hidden size 32, at most 20 tokens (so truncation is reached).

use std::sync::Arc;

use vln_model::weights::{random_tensors, save_model_dir, StoragePrecision};
use vln_model::{InstructionTokenizer, ModelConfig, ModelMetadata, Navigator, StateUpdate};

use crate::backend::Backend;

/// The feature size of the tiny model.
pub const FEATURE_SIZE: usize = 8;

/// Writes the tiny model to a temporary directory, loads it and removes the directory.
pub fn load() -> Arc<Backend> {
    let cfg = ModelConfig {
        hidden_size: 32,
        num_attention_heads: 4,
        num_hidden_layers: 2,
        intermediate_size: 64,
        vocab_size: 30522,
        max_position_embeddings: 40,
        visual_feature_size: FEATURE_SIZE,
        angle_feature_size: 8,
        max_instruction_tokens: 20,
        state_update: StateUpdate::Gru,
        critic_hidden_size: 16,
        ..ModelConfig::default()
    };
    let dir = std::env::temp_dir().join(format!("vln-fuzz-model-{}", std::process::id()));
    let bundled = Navigator::bundled_dir().join("tokenizer.json");
    let tokenizer = InstructionTokenizer::from_file(&bundled, cfg.max_instruction_tokens)
        .unwrap_or_else(|e| panic!("the bundled tokenizer: {e}"));
    let meta = ModelMetadata {
        name: "fuzz-tiny".into(),
        version: "0".into(),
        trained: false,
        extra: Default::default(),
    };
    let tensors = random_tensors(&cfg, 11, StoragePrecision::F32)
        .unwrap_or_else(|e| panic!("tiny model weights: {e}"));
    save_model_dir(
        &dir,
        &cfg,
        &tokenizer,
        &meta,
        &tensors,
        StoragePrecision::F32,
    )
    .unwrap_or_else(|e| panic!("writing the tiny model to {}: {e}", dir.display()));
    let backend = Backend::load_with_precision(&dir, "f32")
        .unwrap_or_else(|e| panic!("loading the tiny model: {e}"));
    let _ = std::fs::remove_dir_all(&dir);
    Arc::new(backend)
}
