//! The two-stream (PREVALENT) model's cached, batched step against a naive f64 implementation
//! that recomputes every attention from the raw weights, for all three state updates, over
//! several steps of episodes with different instruction lengths and candidate counts.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::naive_two_stream::NaiveTwoStream;
use common::*;
use rand::{Rng, SeedableRng};
use vln_model::model::{angle_tensor, candidate_tensors};
use vln_model::{
    Architecture, CandidateInput, GrvlnBert, InstructionCache, LanguageBatch, Mode, StateUpdate,
    StepBatch, StepInput,
};

/// One episode: its instruction and, per step, the agent's pose and candidates.
struct Episode {
    ids: Vec<u32>,
    steps: Vec<(f32, f32, Vec<NaiveCandidate>)>,
}

fn episodes(cfg: &vln_model::ModelConfig, seed: u64) -> Vec<Episode> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // (tokens, candidate counts per step): different lengths, an empty candidate list.
    let shapes: [(usize, [usize; 3]); 3] = [(7, [3, 0, 5]), (12, [1, 4, 2]), (4, [6, 2, 0])];
    shapes
        .iter()
        .map(|&(n_tok, counts)| {
            let mut ids = vec![101u32];
            ids.extend((0..n_tok - 2).map(|_| rng.random_range(103..cfg.vocab_size as u32)));
            ids.push(102);
            let steps = counts
                .iter()
                .map(|&n| {
                    let cands = (0..n)
                        .map(|_| NaiveCandidate {
                            feature: random_vec(&mut rng, cfg.visual_feature_size, 2.0),
                            heading: rng.random_range(-3.0..3.0),
                            elevation: rng.random_range(-0.6..0.6),
                        })
                        .collect();
                    (
                        rng.random_range(-3.0..3.0),
                        rng.random_range(-0.5..0.5),
                        cands,
                    )
                })
                .collect();
            Episode { ids, steps }
        })
        .collect()
}

fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|x| *x as f64).collect()
}

/// The navigator's batched step over all episodes, step after step, against the naive model.
fn check_navigator_against_naive(update: StateUpdate) {
    let cfg = tiny_two_stream_config(update);
    let nav = tiny_navigator(&cfg, 21);
    assert_eq!(nav.config().architecture, Architecture::TwoStream);
    let w = NaiveWeights::from_tensors(nav.tensors(), |k| k.to_string());
    let naive = NaiveTwoStream { w: &w, cfg: &cfg };
    let eps = episodes(&cfg, 4);
    let caches: Vec<InstructionCache> = eps
        .iter()
        .map(|e| nav.encode_instruction(&e.ids).unwrap())
        .collect();
    let langs: Vec<(Vec<Vec<f64>>, Vec<f64>)> =
        eps.iter().map(|e| naive.language(&e.ids)).collect();
    let mut states: Vec<Vec<f32>> = caches.iter().map(|c| c.initial_state()).collect();
    let mut naive_states: Vec<Vec<f64>> = langs.iter().map(|(_, s0)| s0.clone()).collect();
    for (c, (_, s0)) in caches.iter().zip(&langs) {
        let d = max_abs_diff(&c.initial_state(), s0);
        assert!(
            d <= 1e-5,
            "s_0 (pooled [CLS]) differs from the naive one by {d}"
        );
    }
    for t in 0..3 {
        let cands: Vec<Vec<CandidateInput<'_>>> = eps
            .iter()
            .map(|e| candidate_inputs(&e.steps[t].2))
            .collect();
        let inputs: Vec<StepInput<'_>> = eps
            .iter()
            .enumerate()
            .map(|(i, e)| StepInput {
                instruction: &caches[i],
                state: &states[i],
                heading: e.steps[t].0,
                elevation: e.steps[t].1,
                candidates: &cands[i],
            })
            .collect();
        let out = nav.step(&inputs).unwrap();
        // One by one gives the same answers as the batch.
        for (i, input) in inputs.iter().enumerate() {
            let alone = nav.step(std::slice::from_ref(input)).unwrap();
            let d = max_abs_diff(&alone[0].probabilities, &to_f64(&out[i].probabilities));
            assert!(
                d <= 1e-6,
                "episode {i} step {t}: batch vs alone differ by {d}"
            );
        }
        for (i, e) in eps.iter().enumerate() {
            let (heading, elevation, c) = &e.steps[t];
            let want = naive.step(
                &langs[i].0,
                &langs[i].1,
                &naive_states[i],
                *heading,
                *elevation,
                c,
            );
            let o = &out[i];
            for (name, got, want) in [
                ("logits", &o.logits, &want.logits),
                ("probabilities", &o.probabilities, &want.probabilities),
                ("state", &o.state, &want.state),
            ] {
                let d = max_abs_diff(got, want);
                assert!(
                    d <= 1e-5,
                    "{update:?} episode {i} step {t}: {name} differs from the naive step by {d}"
                );
            }
            let d = max_abs_diff(&o.language_attention[1..], &want.language_attention);
            assert!(d <= 1e-5, "language attention differs by {d}");
            assert_eq!(o.probabilities.len(), c.len() + 1);
            states[i] = o.state.clone();
            naive_states[i] = want.state;
        }
    }
}

#[test]
fn two_stream_step_equals_naive_gru() {
    check_navigator_against_naive(StateUpdate::Gru);
}

#[test]
fn two_stream_step_equals_naive_direct() {
    check_navigator_against_naive(StateUpdate::Direct);
}

#[test]
fn two_stream_step_equals_naive_none() {
    check_navigator_against_naive(StateUpdate::None);
}

/// The differentiable network (training path: padded language batch, plain candle ops) gives
/// the naive model's answers too.
#[test]
fn two_stream_differentiable_step_equals_naive() {
    let cfg = tiny_two_stream_config(StateUpdate::Gru);
    let tensors = random_weights(&cfg, 8);
    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu);
    let model = GrvlnBert::load(vb, &cfg).unwrap();
    assert_eq!(model.cross_layers().len(), 2);
    assert!(!model.is_packed());
    let w = NaiveWeights::from_tensors(&tensors, |k| k.to_string());
    let naive = NaiveTwoStream { w: &w, cfg: &cfg };
    let eps = episodes(&cfg, 9);
    let t_max = eps.iter().map(|e| e.ids.len()).max().unwrap();
    let (mut ids, mut valid) = (Vec::new(), Vec::new());
    for e in &eps {
        for j in 0..t_max {
            ids.push(e.ids.get(j).copied().unwrap_or(0));
            valid.push(if j < e.ids.len() { 1f32 } else { 0.0 });
        }
    }
    let dev = Device::Cpu;
    let ids = Tensor::from_vec(ids, (eps.len(), t_max), &dev).unwrap();
    let valid = Tensor::from_vec(valid, (eps.len(), t_max), &dev).unwrap();
    let lang: LanguageBatch = model
        .encode_language(&ids, Some(&valid), Mode::TRAIN_NO_DROPOUT)
        .unwrap();
    let mut state = lang.initial_state.clone();
    let langs: Vec<_> = eps.iter().map(|e| naive.language(&e.ids)).collect();
    let mut naive_states: Vec<Vec<f64>> = langs.iter().map(|(_, s0)| s0.clone()).collect();
    for t in 0..3 {
        let cands: Vec<Vec<CandidateInput<'_>>> = eps
            .iter()
            .map(|e| candidate_inputs(&e.steps[t].2))
            .collect();
        let lists: Vec<&[CandidateInput<'_>]> = cands.iter().map(|c| c.as_slice()).collect();
        let (candidates, candidate_valid) = candidate_tensors(
            &lists,
            cfg.visual_feature_size,
            cfg.angle_feature_size,
            &dev,
        )
        .unwrap();
        let poses: Vec<(f32, f32)> = eps.iter().map(|e| (e.steps[t].0, e.steps[t].1)).collect();
        let agent_angle = angle_tensor(&poses, cfg.angle_feature_size, &dev).unwrap();
        let out = model
            .step(
                &StepBatch {
                    language: &lang,
                    language_parts: None,
                    state: &state,
                    agent_angle: &agent_angle,
                    candidates: &candidates,
                    candidate_valid: &candidate_valid,
                },
                Mode::TRAIN_NO_DROPOUT,
            )
            .unwrap();
        let probs = out.probabilities.to_vec2::<f32>().unwrap();
        let states = out.state.to_vec2::<f32>().unwrap();
        for (i, e) in eps.iter().enumerate() {
            let (heading, elevation, c) = &e.steps[t];
            let want = naive.step(
                &langs[i].0,
                &langs[i].1,
                &naive_states[i],
                *heading,
                *elevation,
                c,
            );
            let k = c.len() + 1;
            let d = max_abs_diff(&probs[i][..k], &want.probabilities);
            assert!(
                d <= 1e-5,
                "episode {i} step {t}: probabilities differ by {d}"
            );
            assert!(
                probs[i][k..].iter().all(|p| *p == 0.0),
                "padding gets probability"
            );
            let d = max_abs_diff(&states[i], &want.state);
            assert!(d <= 1e-5, "episode {i} step {t}: state differs by {d}");
            naive_states[i] = want.state;
        }
        state = out.state;
    }
}

/// A two-stream configuration round-trips through config.json, and an old config without
/// the field loads as single-stream.
#[test]
fn architecture_in_config_json() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("config.json");
    let cfg = tiny_two_stream_config(StateUpdate::Direct);
    cfg.save(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("\"architecture\": \"two-stream\""), "{text}");
    assert_eq!(vln_model::ModelConfig::load(&path).unwrap(), cfg);
    let mut old: serde_json::Value = serde_json::from_str(&text).unwrap();
    let obj = old.as_object_mut().unwrap();
    obj.remove("architecture");
    obj.remove("num_cross_layers");
    std::fs::write(&path, old.to_string()).unwrap();
    let loaded = vln_model::ModelConfig::load(&path).unwrap();
    assert_eq!(loaded.architecture, Architecture::SingleStream);
    let mut bad = serde_json::from_str::<serde_json::Value>(&text).unwrap();
    bad["architecture"] = "three-stream".into();
    std::fs::write(&path, bad.to_string()).unwrap();
    let err = vln_model::ModelConfig::load(&path).unwrap_err().to_string();
    assert!(err.contains("three-stream"), "{err}");
}
