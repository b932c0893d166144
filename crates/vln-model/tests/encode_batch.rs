//! `Navigator::encode_instructions`: one padded language pass over several instructions (on one
//! thread), or one share of them per thread (on two, `Navigator::splits_encode_batch`), gives
//! the caches (and so the steps) of one pass per instruction, for both backbones: to rounding
//! padded, bit for bit in shares.

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use vln_model::{ModelConfig, ModelError, StateUpdate, StepInput};

fn flat(t: &candle_core::Tensor) -> Vec<f32> {
    let t = t.flatten_all().unwrap().to_dtype(candle_core::DType::F32);
    t.unwrap().to_vec1::<f32>().unwrap()
}

/// The floats of the storage behind a tensor (all of it, also for a view).
fn storage_len(t: &candle_core::Tensor) -> usize {
    let (storage, _) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => v.len(),
        candle_core::Storage::Cpu(candle_core::CpuStorage::BF16(v)) => v.len(),
        _ => panic!("expected an f32 or bf16 CPU tensor"),
    }
}

fn diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "sizes differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn check(cfg: ModelConfig) {
    let nav = tiny_navigator(&cfg, 31);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let instructions: Vec<Vec<u32>> = [9usize, 4, 17, 3]
        .iter()
        .map(|&n| {
            let mut ids = vec![101u32];
            ids.extend((0..n - 2).map(|_| rng.random_range(103..cfg.vocab_size as u32)));
            ids.push(102);
            ids
        })
        .collect();
    let refs: Vec<&[u32]> = instructions.iter().map(|v| v.as_slice()).collect();
    let batched = nav.encode_instructions(&refs).unwrap();
    assert_eq!(batched.len(), refs.len());
    let feature = vec![0.5f32; cfg.visual_feature_size];
    let cands = [vln_model::CandidateInput {
        feature: &feature,
        heading: 0.4,
        elevation: 0.0,
    }];
    for (ids, b) in refs.iter().zip(&batched) {
        let one = nav.encode_instruction(ids).unwrap();
        assert_eq!(b.token_ids(), one.token_ids());
        assert_eq!(b.memory_bytes(), one.memory_bytes());
        let (lb, lo) = (b.language(), one.language());
        assert_eq!(
            lb.rows.dims(),
            lo.rows.dims(),
            "the cache keeps only its own rows"
        );
        let d = diff(&b.initial_state(), &one.initial_state());
        assert!(d <= 1e-6, "s_0 differs by {d}");
        assert!(diff(&flat(&lb.rows), &flat(&lo.rows)) <= 1e-6);
        // A batched cache holds its own instruction's storage, laid out as the single pass's
        // (not a view into the whole batch, which would live as long as the session).
        for (tb, to, what) in [
            (&lb.rows, &lo.rows, "rows"),
            (&lb.initial_state, &lo.initial_state, "s_0"),
            (&lb.valid, &lo.valid, "valid"),
            (&lb.mask, &lo.mask, "mask"),
        ] {
            assert_eq!(
                storage_len(tb),
                storage_len(to),
                "{} tokens: {what}",
                ids.len()
            );
        }
        for (kb, ko) in lb.kv.iter().zip(&lo.kv) {
            assert_eq!(storage_len(&kb.keys_t), kb.keys_t.elem_count());
            assert_eq!(storage_len(&kb.values), storage_len(&ko.values));
        }
        assert_eq!(lb.kv.len(), cfg.cached_layers());
        for (kb, ko) in lb.kv.iter().zip(&lo.kv) {
            assert!(diff(&flat(&kb.keys_t), &flat(&ko.keys_t)) <= 1e-6);
            assert!(diff(&flat(&kb.values), &flat(&ko.values)) <= 1e-6);
        }
        let step = |c: &vln_model::InstructionCache| {
            let s = c.initial_state();
            nav.step(&[StepInput {
                instruction: c,
                state: &s,
                heading: 0.2,
                elevation: 0.0,
                candidates: &cands,
            }])
            .unwrap()
            .remove(0)
        };
        let d = diff(&step(b).probabilities, &step(&one).probabilities);
        assert!(d <= 1e-6, "steps on the two caches differ by {d}");
    }
    assert!(nav.encode_instructions(&[]).unwrap().is_empty());
    let bad = [instructions[0].as_slice(), &[101, 5000, 102]];
    match nav.encode_instructions(&bad) {
        Err(ModelError::InvalidInput { field, .. }) => assert_eq!(field, "batch[1].token_ids[1]"),
        other => panic!("expected an invalid-input error, got {other:?}"),
    }
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

/// On one thread the padded pass; on two, shares of single passes.
fn check_both(cfg: ModelConfig) {
    pool(1).install(|| check(cfg.clone()));
    pool(2).install(|| check(cfg.clone()));
}

#[test]
fn batched_language_pass_equals_one_by_one_single_stream() {
    check_both(tiny_config(StateUpdate::Gru));
}

#[test]
fn batched_language_pass_equals_one_by_one_two_stream() {
    check_both(tiny_two_stream_config(StateUpdate::Gru));
}

#[test]
fn shares_of_single_passes_give_each_instructions_own_bits() {
    let nav = vln_model::Navigator::load(&vln_model::Navigator::bundled_dir()).unwrap();
    let instructions: Vec<Vec<u32>> = [12usize, 80, 33, 47, 5]
        .iter()
        .map(|&n| {
            let mut ids = vec![101u32];
            ids.extend((0..n - 2).map(|i| 2000 + (i as u32 * 29 + n as u32) % 6000));
            ids.push(102);
            ids
        })
        .collect();
    let refs: Vec<&[u32]> = instructions.iter().map(|v| v.as_slice()).collect();
    assert!(!nav.splits_encode_batch(1));
    if !nav.splits_encode_batch(2) {
        return; // candle's matmul: the padded pass, checked to rounding above
    }
    let batched = pool(2).install(|| nav.encode_instructions(&refs)).unwrap();
    for (ids, b) in refs.iter().zip(&batched) {
        let one = pool(1).install(|| nav.encode_instruction(ids)).unwrap();
        let (lb, lo) = (b.language(), one.language());
        assert_eq!(flat(&lb.rows), flat(&lo.rows), "{} tokens", ids.len());
        for (kb, ko) in lb.kv.iter().zip(&lo.kv) {
            assert_eq!(flat(&kb.keys_t), flat(&ko.keys_t));
            assert_eq!(flat(&kb.values), flat(&ko.values));
        }
    }
}
