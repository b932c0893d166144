//! The cached-K/V batched step against the naive full-attention implementation.

mod common;

use candle_core::{Device, Tensor};
use common::*;
use rand::SeedableRng;
use vln_model::{
    CandidateInput, InstructionCache, ModelError, Navigator, StateUpdate, StepInput, StepOutput,
};

struct Episode {
    ids: Vec<u32>,
    state: Vec<f32>,
    heading: f32,
    elevation: f32,
    cands: Vec<NaiveCandidate>,
}

fn episode(
    rng: &mut impl rand::Rng,
    n_tokens: usize,
    n_cands: usize,
    cfg: &vln_model::ModelConfig,
) -> Episode {
    let mut ids = vec![101u32];
    ids.extend((0..n_tokens - 2).map(|_| rng.random_range(103..cfg.vocab_size as u32)));
    ids.push(102);
    Episode {
        ids,
        state: random_vec(rng, cfg.hidden_size, 1.0),
        heading: rng.random_range(-3.0..3.0),
        elevation: rng.random_range(-0.5..0.5),
        cands: (0..n_cands)
            .map(|_| NaiveCandidate {
                feature: random_vec(rng, cfg.visual_feature_size, 2.0),
                heading: rng.random_range(-3.0..3.0),
                elevation: rng.random_range(-0.6..0.6),
            })
            .collect(),
    }
}

fn inputs<'a>(
    ep: &'a Episode,
    cache: &'a InstructionCache,
    cands: &'a [CandidateInput<'a>],
) -> StepInput<'a> {
    StepInput {
        instruction: cache,
        state: &ep.state,
        heading: ep.heading,
        elevation: ep.elevation,
        candidates: cands,
    }
}

fn cand_inputs(ep: &Episode) -> Vec<CandidateInput<'_>> {
    ep.cands
        .iter()
        .map(|c| CandidateInput {
            feature: &c.feature,
            heading: c.heading,
            elevation: c.elevation,
        })
        .collect()
}

fn check_against_naive(update: StateUpdate) {
    let cfg = tiny_config(update);
    let nav = tiny_navigator(&cfg, 7);
    // Where the packed kernel runs, every layer projects q/k/v in one fused product: the
    // comparison below then covers that path.
    if nav.model().is_packed() {
        assert!(nav.model().layers().iter().all(|l| l.has_fused_qkv()));
    }
    let w = NaiveWeights::from_tensors(nav.tensors(), |k| k.to_string());
    let naive = Naive { w: &w, cfg: &cfg };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for (n_tok, n_cand) in [(7, 3), (12, 0), (5, 6)] {
        let ep = episode(&mut rng, n_tok, n_cand, &cfg);
        let cache = nav.encode_instruction(&ep.ids).unwrap();
        let x = naive.language(&ep.ids);
        let d0 = max_abs_diff(&cache.initial_state(), &x[0]);
        assert!(d0 <= 1e-5, "s_0 differs by {d0}");
        let cands = cand_inputs(&ep);
        let out = nav.step(&[inputs(&ep, &cache, &cands)]).unwrap();
        let want = naive.step(
            &x,
            &x[0],
            &ep.state.iter().map(|v| *v as f64).collect::<Vec<_>>(),
            ep.heading,
            ep.elevation,
            &ep.cands,
        );
        let o = &out[0];
        for (name, got, want) in [
            ("logits", &o.logits, &want.logits),
            ("probabilities", &o.probabilities, &want.probabilities),
            ("state", &o.state, &want.state),
        ] {
            let d = max_abs_diff(got, want);
            assert!(
                d <= 1e-5,
                "{update:?} {name} differs from the naive step by {d}"
            );
        }
        let d = max_abs_diff(&o.language_attention[1..], &want.language_attention);
        assert!(d <= 1e-5, "language attention differs by {d}");
        assert_eq!(o.language_attention.len(), ep.ids.len());
        assert_eq!(o.language_attention[0], 0.0);
    }
}

#[test]
fn cached_step_equals_naive_full_attention_gru() {
    check_against_naive(StateUpdate::Gru);
}

#[test]
fn cached_step_equals_naive_full_attention_direct() {
    check_against_naive(StateUpdate::Direct);
}

#[test]
fn cached_step_equals_naive_full_attention_none() {
    check_against_naive(StateUpdate::None);
}

#[test]
fn batch_equals_one_by_one() {
    let cfg = tiny_config(StateUpdate::Gru);
    let nav = tiny_navigator(&cfg, 3);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let eps: Vec<Episode> = [(6, 2), (15, 5), (3, 0), (9, 1)]
        .iter()
        .map(|&(t, c)| episode(&mut rng, t, c, &cfg))
        .collect();
    let caches: Vec<InstructionCache> = eps
        .iter()
        .map(|e| nav.encode_instruction(&e.ids).unwrap())
        .collect();
    let cands: Vec<Vec<CandidateInput>> = eps.iter().map(cand_inputs).collect();
    let batch: Vec<StepInput> = eps
        .iter()
        .zip(&caches)
        .zip(&cands)
        .map(|((e, c), k)| inputs(e, c, k))
        .collect();
    let together = nav.step(&batch).unwrap();
    for (i, input) in batch.iter().enumerate() {
        let alone: StepOutput = nav.step(std::slice::from_ref(input)).unwrap().remove(0);
        let t = &together[i];
        assert_eq!(t.logits.len(), eps[i].cands.len() + 1);
        for (name, a, b) in [
            ("logits", &t.logits, &alone.logits),
            ("probabilities", &t.probabilities, &alone.probabilities),
            ("state", &t.state, &alone.state),
            (
                "language_attention",
                &t.language_attention,
                &alone.language_attention,
            ),
        ] {
            assert_eq!(a.len(), b.len(), "{name} length, episode {i}");
            let d = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(
                d <= 1e-5,
                "episode {i} {name}: batched differs from alone by {d}"
            );
        }
    }
}

#[test]
fn probabilities_are_a_distribution_with_stop_last_and_padding_zero() {
    let cfg = tiny_config(StateUpdate::Gru);
    let nav = tiny_navigator(&cfg, 9);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let eps: Vec<Episode> = [(5, 4), (8, 0), (4, 1)]
        .iter()
        .map(|&(t, c)| episode(&mut rng, t, c, &cfg))
        .collect();
    let caches: Vec<InstructionCache> = eps
        .iter()
        .map(|e| nav.encode_instruction(&e.ids).unwrap())
        .collect();
    let cands: Vec<Vec<CandidateInput>> = eps.iter().map(cand_inputs).collect();
    let batch: Vec<StepInput> = eps
        .iter()
        .zip(&caches)
        .zip(&cands)
        .map(|((e, c), k)| inputs(e, c, k))
        .collect();
    let out = nav.step(&batch).unwrap();
    for (e, o) in eps.iter().zip(&out) {
        assert_eq!(
            o.probabilities.len(),
            e.cands.len() + 1,
            "candidates + STOP"
        );
        let s: f32 = o.probabilities.iter().sum();
        assert!((s - 1.0).abs() < 1e-5, "sum {s}");
        assert!(o.probabilities.iter().all(|p| *p > 0.0 && p.is_finite()));
        assert!(o.logits.iter().all(|l| l.is_finite()));
        let a: f32 = o.language_attention.iter().sum();
        assert!((a - 1.0).abs() < 1e-5, "language attention sums to {a}");
    }
    // Zero candidates: STOP is the only choice.
    assert_eq!(out[1].probabilities, vec![1.0]);

    // Tensor level: padded positions are exactly 0 and their logits -inf.
    let parts: Vec<&vln_model::LanguageBatch> = caches.iter().map(|c| c.language()).collect();
    let lang = vln_model::LanguageBatch::concat(&parts).unwrap();
    let b = eps.len();
    let c_max = 5;
    let width = cfg.candidate_input_size();
    let mut cand = vec![0f32; b * c_max * width];
    let mut valid = vec![0f32; b * c_max];
    let mut state = Vec::new();
    let mut agent = Vec::new();
    for (i, e) in eps.iter().enumerate() {
        state.extend_from_slice(&e.state);
        agent.push((e.heading, e.elevation));
        for (j, c) in e.cands.iter().enumerate() {
            let row = &mut cand[(i * c_max + j) * width..(i * c_max + j + 1) * width];
            row[..cfg.visual_feature_size].copy_from_slice(&c.feature);
            row[cfg.visual_feature_size..].copy_from_slice(&vln_model::angle_feature(
                c.heading,
                c.elevation,
                cfg.angle_feature_size,
            ));
        }
        for v in &mut valid[i * c_max..i * c_max + e.cands.len() + 1] {
            *v = 1.0;
        }
    }
    let dev = Device::Cpu;
    let state = Tensor::from_vec(state, (b, cfg.hidden_size), &dev).unwrap();
    let angle = vln_model::model::angle_tensor(&agent, cfg.angle_feature_size, &dev).unwrap();
    let cand = Tensor::from_vec(cand, (b, c_max, width), &dev).unwrap();
    let valid_t = Tensor::from_vec(valid.clone(), (b, c_max), &dev).unwrap();
    let o = nav
        .model()
        .step(
            &vln_model::StepBatch {
                language: &lang,
                language_parts: None,
                state: &state,
                agent_angle: &angle,
                candidates: &cand,
                candidate_valid: &valid_t,
            },
            vln_model::Mode::INFERENCE,
        )
        .unwrap();
    let probs = o.probabilities.to_vec2::<f32>().unwrap();
    let logits = o.logits.to_vec2::<f32>().unwrap();
    for i in 0..b {
        for j in 0..c_max {
            if valid[i * c_max + j] == 0.0 {
                assert_eq!(probs[i][j], 0.0, "padded probability [{i}][{j}]");
                assert_eq!(logits[i][j], f32::NEG_INFINITY);
            }
        }
        // Tensor-level results equal the Navigator's.
        let k = eps[i].cands.len() + 1;
        let d = probs[i][..k]
            .iter()
            .zip(&out[i].probabilities)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d <= 1e-6);
        // Padded language rows get no attention.
        let la = o.language_attention.to_vec2::<f32>().unwrap();
        let rows = eps[i].ids.len() - 1;
        assert!(la[i][rows..].iter().all(|v| *v == 0.0));
    }
}

fn run_steps(nav: &Navigator, ep: &Episode, steps: usize) -> Vec<Vec<f32>> {
    let cache = nav.encode_instruction(&ep.ids).unwrap();
    let cands = cand_inputs(ep);
    let mut state = cache.initial_state();
    let mut states = vec![state.clone()];
    for t in 0..steps {
        let input = StepInput {
            instruction: &cache,
            state: &state,
            heading: ep.heading + t as f32 * 0.5,
            elevation: ep.elevation,
            candidates: &cands,
        };
        state = nav.step(&[input]).unwrap().remove(0).state;
        states.push(state.clone());
    }
    states
}

#[test]
fn none_keeps_initial_state_and_direct_changes_it() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    let cfg = tiny_config(StateUpdate::None);
    let ep = episode(&mut rng, 8, 3, &cfg);
    let none = tiny_navigator(&cfg, 4);
    let states = run_steps(&none, &ep, 4);
    for s in &states[1..] {
        assert_eq!(s, &states[0], "none must keep s_0 at every step");
    }
    for update in [StateUpdate::Direct, StateUpdate::Gru] {
        let nav = tiny_navigator(&tiny_config(update), 4);
        let states = run_steps(&nav, &ep, 3);
        for t in 1..states.len() {
            let d = states[t]
                .iter()
                .zip(&states[t - 1])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(d > 1e-3, "{update:?}: state did not change at step {t}");
        }
    }
}

#[test]
fn gru_cell_matches_hand_written_formula() {
    let h = 12;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let dev = Device::Cpu;
    let mut map = std::collections::HashMap::new();
    for (name, shape) in [
        ("g.weight_ih", vec![3 * h, h]),
        ("g.weight_hh", vec![3 * h, h]),
        ("g.bias_ih", vec![3 * h]),
        ("g.bias_hh", vec![3 * h]),
    ] {
        let n = shape.iter().product();
        map.insert(
            name.to_string(),
            Tensor::from_vec(random_vec(&mut rng, n, 0.6), shape, &dev).unwrap(),
        );
    }
    let vb = candle_nn::VarBuilder::from_tensors(map.clone(), candle_core::DType::F32, &dev);
    let cell = vln_model::state::GruCell::load(vb.pp("g"), h).unwrap();
    let b = 3;
    let x = random_vec(&mut rng, b * h, 1.5);
    let hid = random_vec(&mut rng, b * h, 1.0);
    let out = cell
        .forward(
            &Tensor::from_vec(x.clone(), (b, h), &dev).unwrap(),
            &Tensor::from_vec(hid.clone(), (b, h), &dev).unwrap(),
        )
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let w = NaiveWeights::from_tensors(&map, |k| k.to_string());
    for i in 0..b {
        let xi: Vec<f64> = x[i * h..(i + 1) * h].iter().map(|v| *v as f64).collect();
        let hi: Vec<f64> = hid[i * h..(i + 1) * h].iter().map(|v| *v as f64).collect();
        let want = gru_reference(&w, "g", &xi, &hi);
        let d = max_abs_diff(&out[i], &want);
        assert!(d <= 1e-6, "GRU row {i} differs by {d}");
    }
}

#[test]
fn invalid_inputs_are_typed_errors_naming_the_field() {
    let cfg = tiny_config(StateUpdate::Gru);
    let nav = tiny_navigator(&cfg, 1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    let ep = episode(&mut rng, 6, 4, &cfg);
    let cache = nav.encode_instruction(&ep.ids).unwrap();
    let short = vec![0.0f32; cfg.visual_feature_size - 1];
    let mut nan = ep.cands[1].feature.clone();
    nan[5] = f32::NAN;
    let mut cands = cand_inputs(&ep);
    cands[3].feature = &short;
    let err = nav.step(&[inputs(&ep, &cache, &cands)]).unwrap_err();
    assert!(matches!(err, ModelError::Shape { .. }));
    assert!(
        err.to_string().contains("batch[0].candidates[3].feature"),
        "{err}"
    );
    let mut cands = cand_inputs(&ep);
    cands[1].feature = &nan;
    let good = cand_inputs(&ep);
    let err = nav
        .step(&[inputs(&ep, &cache, &good), inputs(&ep, &cache, &cands)])
        .unwrap_err();
    assert!(
        err.to_string().contains("batch[1].candidates[1].feature"),
        "{err}"
    );
    assert!(matches!(err, ModelError::NonFinite { index: 5, .. }));
    let bad_state = vec![0.0f32; 3];
    let err = nav
        .step(&[StepInput {
            state: &bad_state,
            ..inputs(&ep, &cache, &good)
        }])
        .unwrap_err();
    assert!(err.to_string().contains("state"), "{err}");
    assert!(nav.encode_instruction(&[101, 102]).is_err());
    let err = nav.encode_instruction(&[101, 5000, 102]).unwrap_err();
    assert!(err.to_string().contains("token_ids[1]"), "{err}");
    assert!(nav.step(&[]).unwrap().is_empty());
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let cfg = tiny_config(StateUpdate::Gru);
    let nav = tiny_navigator(&cfg, 13);
    let dir = tempfile::tempdir().unwrap();
    nav.save(dir.path(), vln_model::StoragePrecision::F32)
        .unwrap();
    let back = Navigator::load(dir.path()).unwrap();
    assert_eq!(back.config(), nav.config());
    assert_eq!(back.metadata(), nav.metadata());
    let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    assert_eq!(back.checksum(), vln_model::weights::sha256_hex(&bytes));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let ep = episode(&mut rng, 9, 3, &cfg);
    let a = run_steps(&nav, &ep, 3);
    let b = run_steps(&back, &ep, 3);
    assert_eq!(a, b);
    let c1 = nav.encode_instruction(&ep.ids).unwrap();
    let c2 = back.encode_instruction(&ep.ids).unwrap();
    let cands = cand_inputs(&ep);
    assert_eq!(
        nav.step(&[inputs(&ep, &c1, &cands)]).unwrap(),
        back.step(&[inputs(&ep, &c2, &cands)]).unwrap()
    );
    let tok = back.tokenizer().encode("w5 w7 w9").unwrap();
    assert_eq!(tok.ids, vec![101, 5, 7, 9, 102]);
}

#[test]
fn bundled_default_model_loads_and_steps() {
    let nav = Navigator::load(&Navigator::bundled_dir()).unwrap();
    let cfg = nav.config();
    assert_eq!(cfg.visual_feature_size, 2048);
    assert_eq!(cfg.max_instruction_tokens, 80);
    assert_eq!(cfg.state_update, StateUpdate::Gru);
    assert!(
        nav.metadata().trained,
        "the bundled default model is a trained one"
    );
    assert_eq!(nav.checksum().len(), 64);
    let size = std::fs::metadata(Navigator::bundled_dir().join("model.safetensors"))
        .unwrap()
        .len();
    assert!(size <= 20_000_000, "bundled weights are {size} bytes");
    let tok = nav
        .tokenizer()
        .encode("Walk past the sofa and stop at the kitchen door.")
        .unwrap();
    let cache = nav.encode_instruction(&tok.ids).unwrap();
    assert!(cache.memory_bytes() > 0);
    let feat = vec![0.5f32; 2048];
    let cands = [CandidateInput {
        feature: &feat,
        heading: 0.3,
        elevation: 0.0,
    }];
    let s = cache.initial_state();
    let out = nav
        .step(&[StepInput {
            instruction: &cache,
            state: &s,
            heading: 0.0,
            elevation: 0.0,
            candidates: &cands,
        }])
        .unwrap();
    assert_eq!(out[0].probabilities.len(), 2);
    assert_eq!(out[0].language_attention.len(), tok.ids.len());
}

#[test]
fn navigator_and_cache_are_send_and_sync() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Navigator>();
    assert_send_sync::<InstructionCache>();
}

#[test]
fn f16_packed_weights_keep_logits_within_1e_2() {
    if !vln_model::kernels::PackedLinear::supported() {
        eprintln!("SKIPPED: no AVX-512 on this CPU");
        return;
    }
    let cfg = tiny_config(StateUpdate::Gru);
    let tensors = random_weights(&cfg, 7);
    let vb = candle_nn::VarBuilder::from_tensors(tensors, candle_core::DType::F32, &Device::Cpu);
    let mut f32_model = vln_model::GrvlnBert::load(vb, &cfg).unwrap();
    let mut f16_model = f32_model.clone();
    f32_model
        .pack_for_inference(vln_model::kernels::PackedPrecision::F32)
        .unwrap();
    f16_model
        .pack_for_inference(vln_model::kernels::PackedPrecision::F16)
        .unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let ep = episode(&mut rng, 10, 5, &cfg);
    let ids = Tensor::from_slice(&ep.ids, (1, ep.ids.len()), &Device::Cpu).unwrap();
    let cands = cand_inputs(&ep);
    let (cand, valid) = vln_model::model::candidate_tensors(
        &[&cands],
        cfg.visual_feature_size,
        cfg.angle_feature_size,
        &Device::Cpu,
    )
    .unwrap();
    let angle = vln_model::model::angle_tensor(
        &[(ep.heading, ep.elevation)],
        cfg.angle_feature_size,
        &Device::Cpu,
    )
    .unwrap();
    let run = |m: &vln_model::GrvlnBert| {
        let lang = m
            .encode_language(&ids, None, vln_model::Mode::INFERENCE)
            .unwrap();
        let out = m
            .step(
                &vln_model::StepBatch {
                    language: &lang,
                    language_parts: None,
                    state: &lang.initial_state,
                    agent_angle: &angle,
                    candidates: &cand,
                    candidate_valid: &valid,
                },
                vln_model::Mode::INFERENCE,
            )
            .unwrap();
        out.logits.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let (a, b) = (run(&f32_model), run(&f16_model));
    let d = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(d <= 1e-2, "f16 weights move logits by {d}");
    assert!(d > 0.0, "f16 packing had no effect");
}

#[test]
fn first_non_finite_finds_the_first_bad_value_anywhere() {
    use vln_model::navigator::first_non_finite;
    let naive = |v: &[f32]| v.iter().position(|x| !x.is_finite());
    for len in [0usize, 1, 63, 64, 65, 200] {
        let clean: Vec<f32> = (0..len).map(|i| i as f32 * 0.5 - 3.0).collect();
        assert_eq!(first_non_finite(&clean), None, "len {len}");
        for at in 0..len {
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let mut v = clean.clone();
                v[at] = bad;
                // A second bad value later must not hide the first.
                if at + 70 < len {
                    v[at + 70] = f32::NAN;
                }
                assert_eq!(first_non_finite(&v), naive(&v), "len {len} at {at} {bad}");
                assert_eq!(first_non_finite(&v), Some(at));
            }
        }
    }
    // The largest finite values and subnormals are finite.
    let edge = [f32::MAX, f32::MIN, f32::MIN_POSITIVE / 2.0, -0.0];
    assert_eq!(first_non_finite(&edge), None);
}
