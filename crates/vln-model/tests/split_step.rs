//! A large batched step on a pool of two threads runs as one share of the batch per thread
//! (`Navigator::splits_step`): every episode gets the probabilities and language attention of
//! the whole-batch step on one thread, bit for bit, in the batch's order, on the bundled model
//! and every packed compute path this CPU has, and so does the new state (its pooling runs over
//! each episode's own positions, as `batch_invariance.rs` checks). candle's matmul (the
//! fallback) never splits.

use rand::{Rng, SeedableRng};
use vln_model::{
    CandidateInput, ComputePath, InferenceOptions, Navigator, StepInput, StepOutput,
    STEP_SPLIT_BATCH,
};

fn instruction(n: usize, salt: u32) -> Vec<u32> {
    let mut ids = vec![101u32];
    ids.extend((0..n - 2).map(|i| 1000 + (i as u32 * 41 + salt) % 7000));
    ids.push(102);
    ids
}

/// The largest absolute difference of two equally long vectors.
fn worst(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool")
}

#[test]
fn a_split_step_gives_every_episode_the_whole_batchs_answer() {
    let mut paths = ComputePath::available();
    paths.retain(|p| *p != ComputePath::Avx512F16Weights);
    paths.push(ComputePath::CandleF32);
    let episodes = STEP_SPLIT_BATCH + 5; // an odd count: unequal shares
    for path in paths {
        let nav = Navigator::load_with_options(
            &Navigator::bundled_dir(),
            InferenceOptions::for_path(path),
        )
        .expect("bundled model");
        let d = nav.config().visual_feature_size;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let feats: Vec<Vec<f32>> = (0..16)
            .map(|_| (0..d).map(|_| rng.random_range(0.0..1.0)).collect())
            .collect();
        // Instructions of 10 to 80 tokens and 1 to 12 candidates, so the shares pad differently.
        let caches: Vec<_> = (0..episodes)
            .map(|i| {
                nav.encode_instruction(&instruction(10 + (i * 13) % 71, i as u32))
                    .expect("encode")
            })
            .collect();
        let states: Vec<Vec<f32>> = caches.iter().map(|c| c.initial_state()).collect();
        let cands: Vec<Vec<CandidateInput<'_>>> = (0..episodes)
            .map(|i| {
                (0..1 + (i * 7) % 12)
                    .map(|j| CandidateInput {
                        feature: &feats[(i + j) % feats.len()],
                        heading: j as f32 * 0.4 - 1.5,
                        elevation: 0.1 * (i % 3) as f32,
                    })
                    .collect()
            })
            .collect();
        let batch: Vec<StepInput<'_>> = (0..episodes)
            .map(|i| StepInput {
                instruction: &caches[i],
                state: &states[i],
                heading: 0.3 * i as f32,
                elevation: 0.0,
                candidates: &cands[i],
            })
            .collect();
        let packed = path != ComputePath::CandleF32 && ComputePath::available().contains(&path);
        assert!(!nav.splits_step(episodes, 1), "one thread never splits");
        assert!(
            !nav.splits_step(STEP_SPLIT_BATCH - 1, 2),
            "a small batch never splits"
        );
        assert_eq!(nav.splits_step(episodes, 2), packed, "{path}");

        let whole: Vec<StepOutput> = pool(1).install(|| nav.step(&batch)).expect("one thread");
        let split: Vec<StepOutput> = pool(2).install(|| nav.step(&batch)).expect("two threads");
        assert_eq!(whole.len(), split.len());
        for (i, (w, s)) in whole.iter().zip(&split).enumerate() {
            let what = format!("{path}, episode {i}");
            if packed {
                assert_eq!(w.probabilities, s.probabilities, "{what}");
                assert_eq!(w.logits, s.logits, "{what}");
                assert_eq!(w.language_attention, s.language_attention, "{what}");
                assert_eq!(w.state, s.state, "{what}: the state");
            } else {
                let dp = worst(&w.probabilities, &s.probabilities);
                assert!(dp <= 1e-6, "{what}: probabilities move by {dp}");
                let ds = worst(&w.state, &s.state);
                assert!(ds <= 1e-5, "{what}: the state moves by {ds}");
            }
        }
    }
}

#[test]
fn the_split_can_be_turned_off() {
    let options = InferenceOptions {
        split_steps: false,
        ..InferenceOptions::default()
    };
    let nav = Navigator::load_with_options(&Navigator::bundled_dir(), options).expect("model");
    assert!(!nav.splits_step(64, 2));
}
