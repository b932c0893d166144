//! Parity with upstream Recurrent VLN-BERT's PREVALENT navigator: scripts/make_prevalent_fixture.py
//! re-states it in plain torch at a small size with random weights under upstream's state_dict
//! names, drives three episodes of four steps as agent.py's rollout does, and writes upstream's
//! agent checkpoint (`best_val_unseen`) and the expected outputs (float64 forward). Here the
//! checkpoint goes through `vln-model import-recurrent-vlnbert` and the imported model, batched
//! over the episodes, must give the same probabilities, logits and states (<= 1e-5 in f32;
//! logits relative to their magnitude), in
//! upstream's direct mode and in the GRU variant. PREVALENT's pre-trained weights
//! (`pretrained/pytorch_model.bin`, `bert.` names) initialise the same backbone through
//! `vln-model init --init-prevalent`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};
use serde::Deserialize;
use vln_model::{
    Architecture, CandidateInput, InferenceOptions, Mode, ModelConfig, Navigator, StateUpdate,
    StepInput,
};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/prevalent")
}

#[derive(Deserialize)]
struct Expected {
    config: FixtureConfig,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct FixtureConfig {
    hidden_size: usize,
    num_attention_heads: usize,
    la_layers: usize,
    vl_layers: usize,
    intermediate_size: usize,
    visual_feature_size: usize,
    angle_feature_size: usize,
}

#[derive(Deserialize)]
struct Episode {
    token_ids: Vec<u32>,
    initial_state: Vec<f64>,
    steps: Vec<Step>,
}

#[derive(Deserialize)]
struct Step {
    heading: f32,
    elevation: f32,
    candidates: Vec<Candidate>,
    logits: Vec<f64>,
    probabilities: Vec<f64>,
    state: Vec<f64>,
    critic_value: f64,
}

#[derive(Deserialize)]
struct Candidate {
    feature: Vec<f32>,
    heading: f32,
    elevation: f32,
}

fn expected(variant: &str) -> Expected {
    let text = std::fs::read_to_string(fixtures().join(variant).join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn max_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - y).abs())
        .fold(0.0, f64::max)
}

fn run(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

fn check_variant(variant: &str, update: &str, state_update: StateUpdate) {
    let want = expected(variant);
    let dir = tempfile::tempdir().unwrap();
    let vocab = common::write_tiny_vocab(dir.path(), 120);
    let out = dir.path().join("model");
    let report = run(Command::new(env!("CARGO_BIN_EXE_vln-model"))
        .args(["import-recurrent-vlnbert", "--state-dict"])
        .arg(fixtures().join(variant).join("best_val_unseen"))
        .arg("--out")
        .arg(&out)
        .args(["--heads", "4", "--state-update", update, "--vocab"])
        .arg(&vocab));
    assert!(
        report.contains("architecture two-stream (detected from the names)"),
        "{report}"
    );
    // Every unused tensor of upstream's state_dict is listed.
    for ignored in [
        "img_projection.weight",
        "cand_LayerNorm.bias",
        "lang_self_att",
        "lang_inter",
    ] {
        assert!(report.contains(ignored), "{ignored} not listed: {report}");
    }
    let nav = Navigator::load_with_options(&out, InferenceOptions::default()).unwrap();
    let cfg = nav.config();
    let fc = &want.config;
    assert_eq!(cfg.architecture, Architecture::TwoStream);
    assert_eq!(cfg.state_update, state_update);
    assert_eq!(
        (
            cfg.hidden_size,
            cfg.num_attention_heads,
            cfg.num_hidden_layers,
            cfg.num_cross_layers
        ),
        (
            fc.hidden_size,
            fc.num_attention_heads,
            fc.la_layers,
            fc.vl_layers
        )
    );
    assert_eq!(cfg.intermediate_size, fc.intermediate_size);
    assert_eq!(
        (cfg.visual_feature_size, cfg.angle_feature_size),
        (fc.visual_feature_size, fc.angle_feature_size)
    );
    let caches: Vec<_> = want
        .episodes
        .iter()
        .map(|e| nav.encode_instruction(&e.token_ids).unwrap())
        .collect();
    let mut states: Vec<Vec<f32>> = Vec::new();
    for (i, (c, e)) in caches.iter().zip(&want.episodes).enumerate() {
        let d = max_diff(&c.initial_state(), &e.initial_state);
        assert!(
            d <= 1e-5,
            "{variant} episode {i}: initial state differs by {d}"
        );
        states.push(c.initial_state());
    }
    let steps = want.episodes[0].steps.len();
    for t in 0..steps {
        let cands: Vec<Vec<CandidateInput<'_>>> = want
            .episodes
            .iter()
            .map(|e| {
                e.steps[t]
                    .candidates
                    .iter()
                    .map(|c| CandidateInput {
                        feature: &c.feature,
                        heading: c.heading,
                        elevation: c.elevation,
                    })
                    .collect()
            })
            .collect();
        let inputs: Vec<StepInput<'_>> = want
            .episodes
            .iter()
            .enumerate()
            .map(|(i, e)| StepInput {
                instruction: &caches[i],
                state: &states[i],
                heading: e.steps[t].heading,
                elevation: e.steps[t].elevation,
                candidates: &cands[i],
            })
            .collect();
        let outs = nav.step(&inputs).unwrap();
        for (i, (o, e)) in outs.iter().zip(&want.episodes).enumerate() {
            let s = &e.steps[t];
            for (name, got, want) in [
                ("probabilities", &o.probabilities, &s.probabilities),
                ("logits", &o.logits, &s.logits),
                ("state", &o.state, &s.state),
            ] {
                let d = max_diff(got, want);
                // Logits are scores of magnitude up to ~4 here: their 1e-5 is relative to
                // that scale (f32 rounding through four recurrent steps; torch's own f32 run
                // of the same model is 6.4e-6 from the float64 reference).
                let scale = if name == "logits" {
                    want.iter().fold(1.0f64, |m, v| m.max(v.abs()))
                } else {
                    1.0
                };
                assert!(
                    d <= 1e-5 * scale,
                    "{variant} episode {i} step {t}: {name} differs from upstream by {d}"
                );
            }
            // The critic came from the agent checkpoint's own state_dict.
            let state = Tensor::from_slice(&o.state, (1, o.state.len()), &Device::Cpu).unwrap();
            let v = nav.model().critic(&state, Mode::INFERENCE).unwrap();
            let v = v.to_vec1::<f32>().unwrap()[0] as f64;
            assert!(
                (v - s.critic_value).abs() <= 1e-5,
                "{variant} episode {i} step {t}: critic {v} vs upstream {}",
                s.critic_value
            );
        }
        states = outs.into_iter().map(|o| o.state).collect();
    }
}

#[test]
fn prevalent_navigator_matches_upstream_in_direct_mode() {
    check_variant("direct", "direct", StateUpdate::Direct);
}

#[test]
fn prevalent_navigator_matches_upstream_with_a_gru() {
    check_variant("gru", "gru", StateUpdate::Gru);
}

/// `vln-model init --architecture two-stream --init-prevalent pytorch_model.bin` takes every
/// backbone tensor from the pre-trained file (bit-identical to the navigator checkpoint's
/// `vln_bert.*` in the fixture) and lists the pre-training heads it ignored.
#[test]
fn init_prevalent_takes_the_pretrained_backbone() {
    let dir = tempfile::tempdir().unwrap();
    let vocab = common::write_tiny_vocab(dir.path(), 120);
    let fc = expected("direct").config;
    let cfg = ModelConfig {
        architecture: Architecture::TwoStream,
        hidden_size: fc.hidden_size,
        num_attention_heads: fc.num_attention_heads,
        num_hidden_layers: fc.la_layers,
        num_cross_layers: fc.vl_layers,
        intermediate_size: fc.intermediate_size,
        vocab_size: 120,
        max_position_embeddings: 40,
        visual_feature_size: fc.visual_feature_size,
        angle_feature_size: fc.angle_feature_size,
        max_instruction_tokens: 20,
        state_update: StateUpdate::Direct,
        critic_hidden_size: 16,
        ..ModelConfig::default()
    };
    let config = dir.path().join("config.json");
    cfg.save(&config).unwrap();
    let out = dir.path().join("init");
    let report = run(Command::new(env!("CARGO_BIN_EXE_vln-model"))
        .args(["init", "--architecture", "two-stream", "--config"])
        .arg(&config)
        .arg("--init-prevalent")
        .arg(fixtures().join("pretrained/pytorch_model.bin"))
        .arg("--vocab")
        .arg(&vocab)
        .arg("--out")
        .arg(&out));
    for ignored in [
        "cls.predictions.bias",
        "cls.seq_relationship.weight",
        "lang_output",
    ] {
        assert!(report.contains(ignored), "{ignored} not listed: {report}");
    }
    // The same backbone as the navigator checkpoint imported directly.
    let imported = dir.path().join("imported");
    run(Command::new(env!("CARGO_BIN_EXE_vln-model"))
        .args(["import-recurrent-vlnbert", "--state-dict"])
        .arg(fixtures().join("direct/best_val_unseen"))
        .arg("--out")
        .arg(&imported)
        .args(["--heads", "4", "--vocab"])
        .arg(&vocab));
    let a = Navigator::load(&out).unwrap();
    let b = Navigator::load(&imported).unwrap();
    let mut compared = 0;
    for (name, t) in a.tensors() {
        let backbone = [
            "embeddings.",
            "lalayer.",
            "addlayer.",
            "vision_encoder.",
            "pooler.",
        ]
        .iter()
        .any(|p| name.starts_with(p));
        let other = &b.tensors()[name];
        let same = (t - other).unwrap().abs().unwrap().max_all().unwrap();
        let same = same.to_scalar::<f32>().unwrap() == 0.0;
        assert_eq!(same, backbone, "{name}: backbone {backbone}, equal {same}");
        compared += usize::from(backbone);
    }
    assert!(compared > 50, "only {compared} backbone tensors");
}
