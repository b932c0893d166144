//! The batch-1 language pass split over two threads (`bert::split_language_layers`: rows in two
//! halves, one rayon task each, meeting once per layer for the keys/values) gives the same bits
//! as the whole-matrix pass, layer by layer, on the bundled model and every packed compute path
//! this CPU has (on candle's own f32 matmul, the fallback, whose blocking depends on the row
//! count, the halves agree to rounding). `Navigator::encode_instruction` on a two-thread pool
//! (which takes the split) gives the caches of a one-thread pool (which does not), bit for bit
//! on every path: the fallback never splits.

mod common;

use candle_core::{Device, Tensor};
use common::{bits, instruction};
use vln_model::bert::{additive_mask, split_language_layers};
use vln_model::{ComputePath, InferenceOptions, Mode, Navigator};

/// Bit for bit on the packed kernels, to rounding on candle's matmul.
fn same(packed: bool, a: &Tensor, b: &Tensor, what: &str) {
    if packed {
        assert!(bits(a) == bits(b), "{what} differs");
    } else {
        let f = |t: &Tensor| {
            let t = t.flatten_all().unwrap().to_dtype(candle_core::DType::F32);
            t.unwrap().to_vec1::<f32>().unwrap()
        };
        let (a, b) = (f(a), f(b));
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(d <= 1e-4, "{what} differs by {d}");
    }
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

fn navigators() -> Vec<(ComputePath, Navigator)> {
    let dir = Navigator::bundled_dir();
    let mut paths = ComputePath::available();
    paths.retain(|p| *p != ComputePath::Avx512F16Weights);
    if paths.is_empty() {
        paths.push(ComputePath::Avx512F32); // resolves to the fallback on this CPU
    }
    paths
        .into_iter()
        .map(|p| {
            let nav = Navigator::load_with_options(&dir, InferenceOptions::for_path(p)).unwrap();
            (p, nav)
        })
        .collect()
}

#[test]
fn split_layers_equal_the_whole_matrix_pass_bit_for_bit() {
    for (path, nav) in navigators() {
        let model = nav.model();
        for (tokens, split) in [(80usize, 48usize), (80, 40), (33, 16), (47, 1), (47, 46)] {
            let ids = Tensor::from_vec(instruction(tokens), (1, tokens), &Device::Cpu).unwrap();
            // One thread: the layer-by-layer pass (the split needs two).
            let whole = pool(1)
                .install(|| model.language_hidden_states(&ids, None, Mode::INFERENCE))
                .unwrap();
            let mask = additive_mask(
                &Tensor::ones((1, tokens), candle_core::DType::F32, &Device::Cpu).unwrap(),
            )
            .unwrap();
            let split_out = pool(2)
                .install(|| split_language_layers(model.layers(), &whole[0], &mask, split))
                .unwrap();
            assert_eq!(
                split_out.len(),
                whole.len() - 1,
                "{path}: one output per layer"
            );
            for (l, (a, b)) in split_out.iter().zip(&whole[1..]).enumerate() {
                assert_eq!(a.dims(), b.dims());
                let what = format!("{path}: {tokens} tokens split at {split}, layer {l}");
                same(model.is_packed(), a, b, &what);
            }
        }
    }
}

#[test]
fn split_rejects_a_batch_and_an_empty_half() {
    let (_, nav) = navigators().remove(0);
    let model = nav.model();
    let h = nav.config().hidden_size;
    let mask = Tensor::zeros((2, 1, 1, 40), candle_core::DType::F32, &Device::Cpu).unwrap();
    let two = Tensor::zeros((2, 40, h), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(split_language_layers(model.layers(), &two, &mask, 16).is_err());
    let one = two.narrow(0, 0, 1).unwrap();
    let mask1 = mask.narrow(0, 0, 1).unwrap();
    for split in [0, 40, 41] {
        assert!(split_language_layers(model.layers(), &one, &mask1, split).is_err());
    }
}

#[test]
fn two_thread_instruction_caches_equal_one_thread_caches() {
    for (path, nav) in navigators() {
        for tokens in [80usize, 32, 31, 12] {
            let ids = instruction(tokens);
            let one = pool(1).install(|| nav.encode_instruction(&ids)).unwrap();
            let two = pool(2).install(|| nav.encode_instruction(&ids)).unwrap();
            let (a, b) = (one.language(), two.language());
            let packed = true; // bit for bit on every path
            let what = format!("{path}, {tokens} tokens");
            same(packed, &a.rows, &b.rows, &format!("{what}: rows"));
            same(
                packed,
                &a.initial_state,
                &b.initial_state,
                &format!("{what}: s_0"),
            );
            assert_eq!(a.kv.len(), b.kv.len());
            for (l, (ka, kb)) in a.kv.iter().zip(&b.kv).enumerate() {
                same(
                    packed,
                    &ka.keys_t,
                    &kb.keys_t,
                    &format!("{what}: layer {l} keys"),
                );
                same(
                    packed,
                    &ka.values,
                    &kb.values,
                    &format!("{what}: layer {l} values"),
                );
            }
        }
    }
}
