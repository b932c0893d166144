//! `vln-train average`: the averaged model directory holds, for every weight, the mean of the
//! sources' values (checked against a per-element sum in f64), loads as a model, lists its
//! sources, and refuses models of different shapes.

mod common;

use std::path::Path;

use common::*;
use vln_model::weights::{random_tensors, save_model_dir, ModelMetadata};
use vln_model::{ModelConfig, StateUpdate, StoragePrecision};
use vln_train::average::average_model_dirs;
use vln_train::checkpoint::load_checkpoint;
use vln_train::data::default_tokenizer;

fn write_model(dir: &Path, config: &ModelConfig, seed: u64) {
    let tokenizer = default_tokenizer(config.max_instruction_tokens).unwrap();
    let metadata = ModelMetadata {
        name: "m".into(),
        version: "0".into(),
        trained: true,
        extra: serde_json::Map::from_iter([("step".to_string(), serde_json::json!(seed))]),
    };
    let tensors = random_tensors(config, seed, StoragePrecision::F32).unwrap();
    save_model_dir(
        dir,
        config,
        &tokenizer,
        &metadata,
        &tensors,
        StoragePrecision::F32,
    )
    .unwrap();
}

fn values(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn averaged_weights_are_the_mean_of_the_sources() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tiny_model(StateUpdate::Gru);
    let dirs: Vec<_> = (1..=3).map(|i| tmp.path().join(format!("m{i}"))).collect();
    for (i, d) in dirs.iter().enumerate() {
        write_model(d, &config, 10 + i as u64);
    }
    let out = tmp.path().join("avg");
    average_model_dirs(&dirs, &out, StoragePrecision::F32).unwrap();
    let avg = load_checkpoint(&out, Some(&config)).unwrap();
    let sources: Vec<_> = dirs
        .iter()
        .map(|d| load_checkpoint(d, None).unwrap())
        .collect();
    assert_eq!(avg.tensors.len(), sources[0].tensors.len());
    let mut differing = 0;
    for (name, t) in &avg.tensors {
        let got = values(t);
        let per: Vec<Vec<f32>> = sources.iter().map(|s| values(&s.tensors[name])).collect();
        for (j, g) in got.iter().enumerate() {
            let want = per.iter().map(|p| f64::from(p[j])).sum::<f64>() / 3.0;
            assert!(
                (f64::from(*g) - want).abs() <= 1e-6 * (1.0 + want.abs()),
                "{name}[{j}]: {g} vs {want}"
            );
        }
        differing += usize::from(per[0] != per[1]);
    }
    // Random initialisations differ, so the test averages something.
    assert!(differing > 10);
    let from = avg.metadata.extra["averaged_from"].as_array().unwrap();
    assert_eq!(from.len(), 3);
    assert_eq!(from[1]["step"], serde_json::json!(11));
    assert_eq!(from[2]["metadata"]["step"], serde_json::json!(12));
    // An average of averages keeps the whole lineage.
    let out2 = tmp.path().join("avg2");
    average_model_dirs(
        &[out.clone(), dirs[0].clone()],
        &out2,
        StoragePrecision::F32,
    )
    .unwrap();
    let avg2 = load_checkpoint(&out2, None).unwrap();
    let inner = &avg2.metadata.extra["averaged_from"][0]["metadata"]["averaged_from"];
    assert_eq!(inner.as_array().map(Vec::len), Some(3));
    // The result loads as a network.
    vln_model::weights::model_from_tensors(&out, &avg.tensors, &config, &candle_core::Device::Cpu)
        .unwrap();
}

#[test]
fn models_of_different_shapes_are_refused_and_one_model_is_not_enough() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    write_model(&a, &tiny_model(StateUpdate::Gru), 1);
    write_model(
        &b,
        &ModelConfig {
            hidden_size: 64,
            ..tiny_model(StateUpdate::Gru)
        },
        2,
    );
    let out = tmp.path().join("avg");
    let e = average_model_dirs(&[a.clone(), b], &out, StoragePrecision::F16)
        .unwrap_err()
        .to_string();
    assert!(e.contains("hidden") && e.contains("configuration"), "{e}");
    assert!(!out.exists(), "a refused average wrote {}", out.display());
    let e = average_model_dirs(&[a], &out, StoragePrecision::F16)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--model") && e.contains("two or more"), "{e}");
}
