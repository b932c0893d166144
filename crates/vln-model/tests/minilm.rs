//! The Hugging Face BERT initialisation reproduces all-MiniLM-L6-v2's own first-layer hidden
//! states, computed independently with numpy (`scripts/minilm_reference.py` ->
//! `tests/fixtures/minilm_layer0.json`).
//!
//! Needs the MiniLM files: `scripts/fetch-minilm.sh` puts them in `.cache/all-MiniLM-L6-v2`
//! (`VLN_MINILM_DIR` overrides). Without them the tests FAIL under CI (`CI` set) and are skipped
//! elsewhere with a `SKIPPED` line in the test output (`tests/support/outside_part.rs`).

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use serde::Deserialize;
use vln_model::{GrvlnBert, InstructionTokenizer, Mode, ModelConfig};

#[derive(Deserialize)]
struct Fixture {
    text: String,
    token_ids: Vec<u32>,
    embedding_output_row0: Vec<f32>,
    layer0_output: Vec<Vec<f32>>,
}

include!("../../../tests/support/outside_part.rs");

fn minilm_dir(test: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("VLN_MINILM_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.cache/all-MiniLM-L6-v2")
        });
    if dir.join("model.safetensors").exists() && dir.join("config.json").exists() {
        Some(dir)
    } else {
        outside_part_missing(
            test,
            &format!("all-MiniLM-L6-v2 in {}", dir.display()),
            "run ./scripts/fetch-minilm.sh (or set VLN_MINILM_DIR)",
        );
        None
    }
}

fn fixture() -> Fixture {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/minilm_layer0.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn hf_init_reproduces_minilm_first_layer() {
    let Some(dir) = minilm_dir("hf_init_reproduces_minilm_first_layer") else {
        return;
    };
    let fx = fixture();
    let cfg = vln_model::hf::language_config(&dir, &ModelConfig::default()).unwrap();
    assert_eq!(
        (
            cfg.hidden_size,
            cfg.num_hidden_layers,
            cfg.num_attention_heads
        ),
        (384, 6, 12)
    );
    // Random full model, then the language stream replaced by MiniLM's tensors.
    let mut tensors =
        vln_model::weights::random_tensors(&cfg, 0, vln_model::StoragePrecision::F32).unwrap();
    let hf = vln_model::hf::load_language_tensors(&dir, &Device::Cpu).unwrap();
    let replaced = vln_model::hf::init_language(&mut tensors, &hf, &dir).unwrap();
    assert!(
        replaced.len() >= 6 * 16 + 5,
        "replaced {} tensors",
        replaced.len()
    );
    let tensors: HashMap<String, Tensor> = tensors;
    let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let model = GrvlnBert::load(vb, &cfg).unwrap();
    let n = fx.token_ids.len();
    let ids = Tensor::from_slice(&fx.token_ids, (1, n), &Device::Cpu).unwrap();
    for mode in [Mode::INFERENCE, Mode::TRAIN_NO_DROPOUT] {
        let hs = model.language_hidden_states(&ids, None, mode).unwrap();
        let emb = hs[0].squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let d = emb[0]
            .iter()
            .zip(&fx.embedding_output_row0)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d <= 1e-4, "embedding output differs by {d}");
        let l0 = hs[1].squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let mut worst = 0.0f32;
        for (got, want) in l0.iter().zip(&fx.layer0_output) {
            for (a, b) in got.iter().zip(want) {
                worst = worst.max((a - b).abs());
            }
        }
        assert!(
            worst <= 1e-4,
            "{mode:?}: first-layer hidden states differ by {worst}"
        );
    }
}

#[test]
fn minilm_tokenizer_json_matches_vocab_built_tokenizer_and_reference_ids() {
    let Some(dir) =
        minilm_dir("minilm_tokenizer_json_matches_vocab_built_tokenizer_and_reference_ids")
    else {
        return;
    };
    let fx = fixture();
    let from_json = InstructionTokenizer::from_file(&dir.join("tokenizer.json"), 80).unwrap();
    let from_vocab = InstructionTokenizer::from_vocab(&dir.join("vocab.txt"), 80).unwrap();
    let a = from_json.encode(&fx.text).unwrap();
    let b = from_vocab.encode(&fx.text).unwrap();
    assert_eq!(
        a.ids, fx.token_ids,
        "tokenizer.json ids vs the reference WordPiece"
    );
    assert_eq!(
        b.ids, fx.token_ids,
        "vocab.txt tokenizer vs the reference WordPiece"
    );
}
