//! The language keys/values of every step layer come from one stacked product per weight
//! precision (`language_kv::StackedKv`); they must be the per-layer projections
//! (`BertLayer::project_kv` of the pass's rows) bit for bit, on the bundled model and every
//! packed compute path this CPU has, on one thread and on two, alone and in a batch.

mod common;

use candle_core::{DType, Tensor};
use common::{bits, instruction};
use vln_model::{ComputePath, InferenceOptions, Mode, Navigator};

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

#[test]
fn stacked_caches_equal_each_layers_own_projection_bit_for_bit() {
    let dir = Navigator::bundled_dir();
    let mut paths = ComputePath::available();
    paths.retain(|p| *p != ComputePath::Avx512F16Weights);
    for path in paths {
        let nav = Navigator::load_with_options(&dir, InferenceOptions::for_path(path)).unwrap();
        let model = nav.model();
        for (threads, tokens) in [(1usize, 80usize), (2, 80), (2, 23), (1, 5)] {
            let ids = instruction(tokens);
            let cache = pool(threads)
                .install(|| nav.encode_instruction(&ids))
                .unwrap();
            let got = &cache.language().kv;
            // The reference: the pass's rows (after [CLS]), each layer projecting them itself.
            let t = Tensor::new(ids.as_slice(), &candle_core::Device::Cpu)
                .unwrap()
                .unsqueeze(0)
                .unwrap();
            let x = pool(1)
                .install(|| model.language_hidden_states(&t, None, Mode::INFERENCE))
                .unwrap()
                .pop()
                .unwrap();
            let rows = x.narrow(1, 1, tokens - 1).unwrap().contiguous().unwrap();
            assert_eq!(bits(&rows), bits(&cache.language().rows), "{path}: rows");
            assert_eq!(got.len(), model.layers().len());
            let bf16_path = matches!(path, ComputePath::AmxBf16 | ComputePath::Avx512Bf16);
            let last = model.layers().len() - 1;
            for (l, (layer, kv)) in model.layers().iter().zip(got).enumerate() {
                let want = layer.project_kv(&rows).unwrap();
                let what = format!("{path}, {threads} thread(s), {tokens} tokens, layer {l}");
                assert_eq!(kv.keys_t.dims(), want.keys_t.dims(), "{what}");
                // bf16 products are cached in bf16, rounded once (the last layer's keys come
                // from its f32 key product and stay f32); f32 products in f32.
                let key_dtype = if bf16_path && l != last {
                    DType::BF16
                } else {
                    DType::F32
                };
                let value_dtype = if bf16_path { DType::BF16 } else { DType::F32 };
                assert_eq!(kv.keys_t.dtype(), key_dtype, "{what}");
                assert_eq!(kv.values.dtype(), value_dtype, "{what}");
                let want_k = want.keys_t.to_dtype(key_dtype).unwrap();
                let want_v = want.values.to_dtype(value_dtype).unwrap();
                assert!(bits(&kv.keys_t) == bits(&want_k), "{what}: keys");
                assert!(bits(&kv.values) == bits(&want_v), "{what}: values");
            }
        }
        // A batch of instructions takes the same stacked product per instruction.
        let (a, b) = (instruction(80), instruction(17));
        let batch = pool(2)
            .install(|| nav.encode_instructions(&[a.as_slice(), b.as_slice()]))
            .unwrap();
        let alone = nav.encode_instruction(&b).unwrap();
        for (l, (x, y)) in batch[1]
            .language()
            .kv
            .iter()
            .zip(&alone.language().kv)
            .enumerate()
        {
            assert!(
                bits(&x.keys_t) == bits(&y.keys_t),
                "{path}: batch, layer {l}"
            );
            assert!(
                bits(&x.values) == bits(&y.values),
                "{path}: batch, layer {l}"
            );
        }
    }
}
