//! The bf16 compute path: kernel dispatch (every path this CPU has, forced one by one, and the
//! resolution rules on simulated CPUs) and bf16 logits against the f32 path (<= 1e-2) at the
//! bert-base and PREVALENT sizes, and on the bundled default model (<= 2e-2, same actions).

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use vln_model::cpu_features::CpuFeatures;
use vln_model::precision::resolve;
use vln_model::{
    Bf16Kernel, CandidateInput, ComputePath, InferenceOptions, InstructionTokenizer, ModelConfig,
    ModelMetadata, Navigator, Precision, StateUpdate, StepInput,
};

fn features(avx512f: bool, avx512bf16: bool, amx_bf16: bool) -> CpuFeatures {
    CpuFeatures {
        avx512f,
        avx512bf16,
        amx_bf16,
    }
}

#[test]
fn resolution_picks_the_best_kernel_and_falls_back() {
    use ComputePath::*;
    let all = features(true, true, true);
    let bf16_only = features(true, true, false);
    let avx512_only = features(true, false, false);
    let none = features(false, false, false);
    for p in [Precision::Bf16, Precision::Auto] {
        assert_eq!(resolve(all, true, p, false, None), AmxBf16);
        assert_eq!(
            resolve(all, true, p, false, Some(Bf16Kernel::Avx512)),
            Avx512Bf16
        );
        assert_eq!(resolve(bf16_only, true, p, false, None), Avx512Bf16);
        assert_eq!(
            resolve(bf16_only, true, p, false, Some(Bf16Kernel::Amx)),
            Avx512Bf16
        );
        assert_eq!(resolve(avx512_only, true, p, false, None), Avx512F32);
        assert_eq!(resolve(avx512_only, true, p, true, None), Avx512F16Weights);
        assert_eq!(resolve(none, true, p, false, None), CandleF32);
        assert_eq!(resolve(all, false, p, false, None), CandleF32);
    }
    assert_eq!(resolve(all, true, Precision::F32, false, None), Avx512F32);
    assert_eq!(
        resolve(all, true, Precision::F32, true, None),
        Avx512F16Weights
    );
    assert_eq!(resolve(none, true, Precision::F32, false, None), CandleF32);
}

#[test]
fn precision_parses_and_rejects_unknown_values() {
    assert_eq!("bf16".parse::<Precision>().unwrap(), Precision::Bf16);
    assert_eq!("F32".parse::<Precision>().unwrap(), Precision::F32);
    assert_eq!("auto".parse::<Precision>().unwrap(), Precision::Auto);
    let e = "int4".parse::<Precision>().unwrap_err().to_string();
    assert!(e.contains("precision") && e.contains("int4"), "{e}");
}

fn navigator(cfg: &ModelConfig, seed: u64, options: InferenceOptions) -> Navigator {
    let dir = tempfile::tempdir().unwrap();
    let vocab = write_tiny_vocab(dir.path(), cfg.vocab_size);
    let tok = InstructionTokenizer::from_vocab(&vocab, cfg.max_instruction_tokens).unwrap();
    let meta = ModelMetadata {
        name: "bf16-test".into(),
        version: "0".into(),
        trained: false,
        extra: Default::default(),
    };
    let tensors = random_weights(cfg, seed);
    Navigator::from_parts_with_options(cfg.clone(), tok, meta, tensors, "none".into(), options)
        .unwrap()
}

/// Logits of two steps of `episodes` random episodes (batched), flattened.
fn logits(nav: &Navigator, seed: u64, episodes: usize, tokens: usize, cands: usize) -> Vec<f32> {
    let cfg = nav.config();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let caches: Vec<_> = (0..episodes)
        .map(|_| {
            let mut ids = vec![101u32];
            ids.extend((0..tokens - 2).map(|_| rng.random_range(103..cfg.vocab_size as u32)));
            ids.push(102);
            nav.encode_instruction(&ids).unwrap()
        })
        .collect();
    let feats: Vec<Vec<f32>> = (0..cands)
        .map(|_| random_vec(&mut rng, cfg.visual_feature_size, 1.0))
        .collect();
    let cand: Vec<CandidateInput> = feats
        .iter()
        .enumerate()
        .map(|(j, f)| CandidateInput {
            feature: f,
            heading: j as f32 * 0.4 - 2.0,
            elevation: 0.1,
        })
        .collect();
    let mut states: Vec<Vec<f32>> = caches.iter().map(|c| c.initial_state()).collect();
    let mut all = Vec::new();
    for _ in 0..2 {
        let inputs: Vec<StepInput> = caches
            .iter()
            .zip(&states)
            .map(|(c, s)| StepInput {
                instruction: c,
                state: s,
                heading: 0.3,
                elevation: 0.0,
                candidates: &cand,
            })
            .collect();
        let out = nav.step(&inputs).unwrap();
        for o in &out {
            all.extend_from_slice(&o.logits);
        }
        states = out.into_iter().map(|o| o.state).collect();
    }
    all
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn every_available_path_is_chosen_reported_and_close_to_f32() {
    every_path_close_to_f32(tiny_config(StateUpdate::Gru));
}

#[test]
fn every_available_path_is_close_to_f32_two_stream() {
    every_path_close_to_f32(tiny_two_stream_config(StateUpdate::Gru));
}

fn every_path_close_to_f32(cfg: ModelConfig) {
    let reference = logits(
        &navigator(&cfg, 5, InferenceOptions::for_path(ComputePath::CandleF32)),
        9,
        3,
        9,
        4,
    );
    for path in ComputePath::available() {
        let nav = navigator(&cfg, 5, InferenceOptions::for_path(path));
        assert_eq!(nav.compute_path(), path.name());
        assert_eq!(nav.compute(), path);
        let d = max_diff(&logits(&nav, 9, 3, 9, 4), &reference);
        let bound = if path.is_bf16() || path == ComputePath::Avx512F16Weights {
            1e-2
        } else {
            1e-5
        };
        assert!(d <= bound, "{path}: logits move by {d}");
        eprintln!("{path}: max |logit - f32| = {d:.2e}");
    }
    // Auto is bf16 exactly where a bf16 kernel exists.
    let auto = navigator(&cfg, 5, InferenceOptions::with_precision(Precision::Auto));
    assert_eq!(
        auto.compute().is_bf16(),
        Bf16Kernel::best().is_some() && CpuFeatures::get().avx512f
    );
}

/// bert-base sizes (hidden 768, 12 heads, intermediate 3072, D = 2048, 80 tokens, 14 candidates)
/// with 2 layers instead of 12 to keep the test fast, random weights, 4 episodes, 2 steps.
#[test]
fn bf16_logits_within_1e_2_of_f32_at_bert_base_sizes() {
    bert_base_check(ModelConfig {
        num_hidden_layers: 2,
        ..ModelConfig::bert_base()
    });
}

/// The same with all 12 layers (slow; `cargo test --release -p vln-model --test bf16 -- --ignored`).
#[test]
#[ignore]
fn bf16_logits_within_1e_2_of_f32_at_full_bert_base() {
    bert_base_check(ModelConfig::bert_base());
}

/// The two-stream model at PREVALENT's sizes (hidden 768, 12 heads, 3072) with 2 language and
/// 2 cross-modal layers instead of 9 and 4.
#[test]
fn bf16_logits_within_1e_2_of_f32_at_prevalent_sizes() {
    bert_base_check(ModelConfig {
        num_hidden_layers: 2,
        num_cross_layers: 2,
        ..ModelConfig::prevalent()
    });
}

/// The same with all 9 + 4 layers (slow; `-- --ignored`).
#[test]
#[ignore]
fn bf16_logits_within_1e_2_of_f32_at_full_prevalent() {
    bert_base_check(ModelConfig::prevalent());
}

fn bert_base_check(cfg: ModelConfig) {
    let kernels: Vec<_> = [Bf16Kernel::Amx, Bf16Kernel::Avx512]
        .into_iter()
        .filter(|k| k.available())
        .collect();
    if kernels.is_empty() {
        eprintln!("SKIPPED: no bf16 kernel on this CPU (bf16 resolves to f32 there)");
        return;
    }
    let cfg = ModelConfig {
        vocab_size: 1000,
        ..cfg
    };
    let layers = format!(
        "{}, {} language / {} step layers",
        cfg.architecture,
        cfg.num_hidden_layers,
        cfg.step_layers()
    );
    let f32_nav = navigator(&cfg, 21, InferenceOptions::for_path(ComputePath::Avx512F32));
    let reference = logits(&f32_nav, 4, 4, 80, 14);
    drop(f32_nav);
    for kernel in kernels {
        let path = if kernel == Bf16Kernel::Amx {
            ComputePath::AmxBf16
        } else {
            ComputePath::Avx512Bf16
        };
        let nav = navigator(&cfg, 21, InferenceOptions::for_path(path));
        assert_eq!(nav.compute(), path);
        let d = max_diff(&logits(&nav, 4, 4, 80, 14), &reference);
        eprintln!("bert-base sizes, {layers}, {path}: max |logit - f32| = {d:.2e}");
        assert!(d <= 1e-2, "{path}: bf16 logits move by {d}");
        assert!(d > 0.0, "{path}: bf16 had no effect");
    }
}

/// Softmax of each episode-step's logits (`group` of them: the candidates and STOP).
fn probabilities(logits: &[f32], group: usize) -> Vec<f32> {
    logits
        .chunks(group)
        .flat_map(|g| {
            let m = g.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let e: Vec<f32> = g.iter().map(|x| (x - m).exp()).collect();
            let z: f32 = e.iter().sum();
            e.into_iter().map(move |x| x / z)
        })
        .collect()
}

fn argmaxes(logits: &[f32], group: usize) -> Vec<usize> {
    logits
        .chunks(group)
        .map(|g| {
            (0..g.len())
                .max_by(|&a, &b| g[a].total_cmp(&g[b]))
                .unwrap_or(0)
        })
        .collect()
}

/// The bundled model is a trained one: its logits are sharper than random weights' (up to 6 on
/// these inputs, random token ids and features far from its data) and its bf16 logits move
/// further than the random-weight models' above. The model of phase 9 (the current one): 1.34e-2
/// (AMX) on the logits, 2.3e-3 on the probabilities; phases 6-8's: 1.18e-2 (AMX) / 1.37e-2
/// (AVX512-BF16), probabilities within 1.7e-3; the one before: 8.8e-3. So the bound here is 2e-2
/// on the logits, with the probabilities within 3e-3 and the same action at every step; the
/// 1e-2 bound stays on the random-weight models at bert-base and PREVALENT sizes.
#[test]
fn bf16_logits_within_2e_2_of_f32_on_the_bundled_model_with_the_same_actions() {
    let dir = Navigator::bundled_dir();
    let f32_nav = Navigator::load_with_options(&dir, InferenceOptions::default()).unwrap();
    let (cands, group) = (10, 11);
    let reference = logits(&f32_nav, 8, 4, 30, cands);
    for path in ComputePath::available().into_iter().filter(|p| p.is_bf16()) {
        let nav = Navigator::load_with_options(&dir, InferenceOptions::for_path(path)).unwrap();
        assert_eq!(nav.compute(), path);
        let got = logits(&nav, 8, 4, 30, cands);
        let d = max_diff(&got, &reference);
        let dp = max_diff(
            &probabilities(&got, group),
            &probabilities(&reference, group),
        );
        eprintln!("bundled model, {path}: max |logit - f32| = {d:.2e}, max |p - f32| = {dp:.2e}");
        assert!(d <= 2e-2, "{path}: bf16 logits move by {d}");
        assert!(dp <= 3e-3, "{path}: bf16 probabilities move by {dp}");
        assert_eq!(
            argmaxes(&got, group),
            argmaxes(&reference, group),
            "{path}: bf16 changes an action"
        );
    }
}

#[test]
fn hiding_features_removes_the_paths_that_need_them() {
    let all = features(true, true, true);
    assert_eq!(all.without("amx"), features(true, true, false));
    assert_eq!(all.without("avx512bf16"), features(true, false, false));
    assert_eq!(all.without("avx512f"), features(false, false, false));
    assert_eq!(all.without(" AMX , nonsense"), features(true, true, false));
    assert_eq!(all.without(""), all);
}
