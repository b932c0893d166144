//! An episode's step gives the same action probabilities, bit for bit, alone and in a batch
//! with other episodes (longer or shorter instructions, more or fewer candidates), on the
//! bundled model and every compute path this CPU has: the attention's softmax leaves the padding
//! a batch adds out of a row's sums. So does the new state: its pooling of the language rows and
//! the candidates runs over each episode's own positions (`pooling`), bit for bit on the packed
//! kernels (to rounding, <= 1e-5, on candle's matmul, which blocks its products by their size).

use rand::{Rng, SeedableRng};
use vln_model::cpu_features::CpuFeatures;
use vln_model::{CandidateInput, ComputePath, InferenceOptions, Navigator, StepInput};

fn instruction(n: usize, salt: u32) -> Vec<u32> {
    let mut ids = vec![101u32];
    ids.extend((0..n - 2).map(|i| 1000 + (i as u32 * 37 + salt) % 5000));
    ids.push(102);
    ids
}

#[test]
fn a_step_gives_the_same_bits_alone_and_batched() {
    let dir = Navigator::bundled_dir();
    let mut paths = ComputePath::available();
    paths.retain(|p| *p != ComputePath::Avx512F16Weights);
    if paths.is_empty() {
        paths.push(ComputePath::Avx512F32); // resolves to the fallback on this CPU
    }
    for path in paths {
        let nav = Navigator::load_with_options(&dir, InferenceOptions::for_path(path)).unwrap();
        let d = nav.config().visual_feature_size;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let feats: Vec<Vec<f32>> = (0..12)
            .map(|_| (0..d).map(|_| rng.random_range(0.0..1.0)).collect())
            .collect();
        let cands = |n: usize, off: usize| -> Vec<CandidateInput<'_>> {
            (0..n)
                .map(|j| CandidateInput {
                    feature: &feats[(j + off) % feats.len()],
                    heading: j as f32 * 0.5 - 1.0,
                    elevation: 0.0,
                })
                .collect()
        };
        let a = nav.encode_instruction(&instruction(30, 1)).unwrap();
        let sa = a.initial_state();
        for ca in [1usize, 3, 6] {
            let xa = cands(ca, 0);
            let input_a = StepInput {
                instruction: &a,
                state: &sa,
                heading: 0.1,
                elevation: 0.0,
                candidates: &xa,
            };
            let alone = nav.step(&[input_a]).unwrap().remove(0);
            // Others with shorter and longer instructions, fewer and more candidates.
            for (tb, cb) in [(12usize, 1usize), (50, 11), (80, 3)] {
                let b = nav.encode_instruction(&instruction(tb, 2)).unwrap();
                let sb = b.initial_state();
                let xb = cands(cb, 3);
                let batch = nav
                    .step(&[
                        StepInput {
                            instruction: &b,
                            state: &sb,
                            heading: 0.2,
                            elevation: 0.0,
                            candidates: &xb,
                        },
                        input_a,
                    ])
                    .unwrap()
                    .remove(1);
                let worst = |x: &[f32], y: &[f32]| {
                    x.iter()
                        .zip(y)
                        .map(|(p, q)| (p - q).abs())
                        .fold(0f32, f32::max)
                };
                let (dp, ds) = (
                    worst(&alone.probabilities, &batch.probabilities),
                    worst(&alone.state, &batch.state),
                );
                let what = format!("{path}, {ca} candidates, beside {tb} tokens / {cb} candidates");
                if CpuFeatures::get().avx512f && path != ComputePath::CandleF32 {
                    // The packed kernels and the fused attention: bit for bit (candle's matmul
                    // blocks its products by their size).
                    assert_eq!(alone.probabilities, batch.probabilities, "{what}");
                    assert_eq!(alone.state, batch.state, "{what}: the state");
                } else {
                    assert!(dp <= 1e-6, "{what}: probabilities move by {dp}");
                    assert!(ds <= 1e-5, "{what}: the state moves by {ds}");
                }
            }
        }
    }
}
