//! The non-insKV variant (`language_update`, the seed's GRVLN-BERT-noninsKV): the language rows
//! are queries in every layer of every step and change with the state and candidates. Checked
//! against the naive full-attention step of `tests/common` (every row a query), for the
//! navigator's inference path, batched over episodes of different lengths, and the
//! differentiable path.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::*;
use rand::{Rng, SeedableRng};
use vln_model::model::{angle_tensor, candidate_tensors};
use vln_model::{CandidateInput, GrvlnBert, Mode, ModelConfig, StateUpdate, StepBatch, StepInput};

fn config() -> ModelConfig {
    ModelConfig {
        language_update: true,
        ..tiny_config(StateUpdate::Gru)
    }
}

struct Episode {
    ids: Vec<u32>,
    cands: Vec<NaiveCandidate>,
    heading: f32,
}

fn episodes(cfg: &ModelConfig) -> Vec<Episode> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    [(9, 3), (5, 0), (14, 5)]
        .iter()
        .map(|&(n, c)| {
            let mut ids = vec![101u32];
            ids.extend((0..n - 2).map(|_| rng.random_range(103..cfg.vocab_size as u32)));
            ids.push(102);
            Episode {
                ids,
                cands: (0..c)
                    .map(|_| NaiveCandidate {
                        feature: random_vec(&mut rng, cfg.visual_feature_size, 2.0),
                        heading: rng.random_range(-3.0..3.0),
                        elevation: rng.random_range(-0.5..0.5),
                    })
                    .collect(),
                heading: rng.random_range(-3.0..3.0),
            }
        })
        .collect()
}

#[test]
fn non_inskv_step_equals_naive_full_attention() {
    let cfg = config();
    let nav = tiny_navigator(&cfg, 13);
    let w = NaiveWeights::from_tensors(nav.tensors(), |k| k.to_string());
    let naive = Naive { w: &w, cfg: &cfg };
    let eps = episodes(&cfg);
    let caches: Vec<_> = eps
        .iter()
        .map(|e| nav.encode_instruction(&e.ids).unwrap())
        .collect();
    // Nothing is cached per layer: the language rows change at every step.
    assert!(caches.iter().all(|c| c.language().kv.is_empty()));
    let cands: Vec<_> = eps.iter().map(|e| candidate_inputs(&e.cands)).collect();
    let mut states: Vec<Vec<f32>> = caches.iter().map(|c| c.initial_state()).collect();
    let xs: Vec<_> = eps.iter().map(|e| naive.language(&e.ids)).collect();
    let mut naive_states: Vec<Vec<f64>> = xs.iter().map(|x| x[0].clone()).collect();
    for t in 0..2 {
        let inputs: Vec<StepInput<'_>> = (0..eps.len())
            .map(|i| StepInput {
                instruction: &caches[i],
                state: &states[i],
                heading: eps[i].heading,
                elevation: 0.1,
                candidates: &cands[i],
            })
            .collect();
        let out = nav.step(&inputs).unwrap();
        for (i, e) in eps.iter().enumerate() {
            let want = naive.step(
                &xs[i],
                &xs[i][0],
                &naive_states[i],
                e.heading,
                0.1,
                &e.cands,
            );
            for (name, got, want) in [
                ("logits", &out[i].logits, &want.logits),
                ("probabilities", &out[i].probabilities, &want.probabilities),
                ("state", &out[i].state, &want.state),
            ] {
                let d = max_abs_diff(got, want);
                assert!(d <= 1e-5, "episode {i} step {t}: {name} differs by {d}");
            }
            let d = max_abs_diff(&out[i].language_attention[1..], &want.language_attention);
            assert!(d <= 1e-5, "language attention differs by {d}");
            let alone = nav.step(std::slice::from_ref(&inputs[i])).unwrap();
            let d = max_abs_diff(&alone[0].probabilities, &want.probabilities);
            assert!(d <= 1e-5, "episode {i} alone differs by {d}");
            naive_states[i] = want.state;
        }
        states = out.into_iter().map(|o| o.state).collect();
    }
    // The insKV model with the same weights answers differently: from the second layer on its
    // language keys are X, not X updated by the first layer (with two layers the logits of the
    // first step still agree, since the state and candidate rows enter layer 2 unchanged; the
    // language attention, and so the new state, differ).
    let inskv = tiny_navigator(&tiny_config(StateUpdate::Gru), 13);
    let c = inskv.encode_instruction(&eps[0].ids).unwrap();
    let s = c.initial_state();
    let a = inskv
        .step(&[StepInput {
            instruction: &c,
            state: &s,
            heading: eps[0].heading,
            elevation: 0.1,
            candidates: &cands[0],
        }])
        .unwrap();
    let want = naive.step(
        &xs[0],
        &xs[0][0],
        &xs[0][0],
        eps[0].heading,
        0.1,
        &eps[0].cands,
    );
    let d = max_abs_diff(&a[0].language_attention[1..], &want.language_attention);
    assert!(
        d > 1e-3,
        "insKV and non-insKV agree ({d}): the variant changes nothing"
    );
}

#[test]
fn non_inskv_differentiable_step_equals_naive() {
    let cfg = config();
    let tensors = random_weights(&cfg, 17);
    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu);
    let model = GrvlnBert::load(vb, &cfg).unwrap();
    let w = NaiveWeights::from_tensors(&tensors, |k| k.to_string());
    let naive = Naive { w: &w, cfg: &cfg };
    let eps = episodes(&cfg);
    let dev = Device::Cpu;
    let t_max = eps.iter().map(|e| e.ids.len()).max().unwrap();
    let (mut ids, mut valid) = (Vec::new(), Vec::new());
    for e in &eps {
        for j in 0..t_max {
            ids.push(e.ids.get(j).copied().unwrap_or(0));
            valid.push(if j < e.ids.len() { 1f32 } else { 0.0 });
        }
    }
    let ids = Tensor::from_vec(ids, (eps.len(), t_max), &dev).unwrap();
    let valid = Tensor::from_vec(valid, (eps.len(), t_max), &dev).unwrap();
    let lang = model
        .encode_language(&ids, Some(&valid), Mode::TRAIN_NO_DROPOUT)
        .unwrap();
    let cands: Vec<_> = eps.iter().map(|e| candidate_inputs(&e.cands)).collect();
    let lists: Vec<&[CandidateInput<'_>]> = cands.iter().map(|c| c.as_slice()).collect();
    let (candidates, candidate_valid) = candidate_tensors(
        &lists,
        cfg.visual_feature_size,
        cfg.angle_feature_size,
        &dev,
    )
    .unwrap();
    let poses: Vec<(f32, f32)> = eps.iter().map(|e| (e.heading, 0.1)).collect();
    let agent_angle = angle_tensor(&poses, cfg.angle_feature_size, &dev).unwrap();
    let out = model
        .step(
            &StepBatch {
                language: &lang,
                language_parts: None,
                state: &lang.initial_state,
                agent_angle: &agent_angle,
                candidates: &candidates,
                candidate_valid: &candidate_valid,
            },
            Mode::TRAIN_NO_DROPOUT,
        )
        .unwrap();
    let probs = out.probabilities.to_vec2::<f32>().unwrap();
    for (i, e) in eps.iter().enumerate() {
        let x = naive.language(&e.ids);
        let want = naive.step(&x, &x[0], &x[0], e.heading, 0.1, &e.cands);
        let k = e.cands.len() + 1;
        let d = max_abs_diff(&probs[i][..k], &want.probabilities);
        assert!(d <= 1e-5, "episode {i}: probabilities differ by {d}");
    }
}

#[test]
fn non_inskv_is_single_stream_only() {
    let cfg = ModelConfig {
        language_update: true,
        ..tiny_two_stream_config(StateUpdate::Gru)
    };
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("language_update"), "{err}");
}
