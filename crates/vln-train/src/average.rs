//! Uniform weight averaging of model directories of one configuration (stochastic weight
//! averaging over a run's checkpoints, or a "model soup" of fine-tunes from one start): every
//! weight of the result is the mean of that weight over the models, summed in f32 in the order
//! given, so the same inputs in the same order give the same file bit for bit.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;
use serde_json::json;
use vln_model::weights::{self, ModelMetadata, StoragePrecision};

use crate::checkpoint::{config_difference, load_checkpoint, LoadedCheckpoint};
use crate::error::{Result, TrainError};

/// The element-wise mean of named tensor sets that hold the same names and shapes. An error
/// names the first tensor (sorted) that one set lacks, adds, or has in another shape.
pub fn average_tensors(sets: &[HashMap<String, Tensor>]) -> Result<HashMap<String, Tensor>> {
    let Some(first) = sets.first() else {
        return Err(TrainError::Config(
            "averaging needs at least one model".into(),
        ));
    };
    let mut names: Vec<&String> = first.keys().collect();
    names.sort();
    for (i, set) in sets.iter().enumerate().skip(1) {
        let mut extra: Vec<&String> = set.keys().filter(|k| !first.contains_key(*k)).collect();
        extra.sort();
        if let Some(name) = extra.first() {
            return Err(TrainError::Config(format!(
                "model {} has a tensor {name} that model 1 lacks",
                i + 1
            )));
        }
    }
    let mut out = HashMap::with_capacity(first.len());
    for name in names {
        let base = &first[name];
        let mut sum = base.to_dtype(candle_core::DType::F32)?;
        for (i, set) in sets.iter().enumerate().skip(1) {
            let t = set.get(name).ok_or_else(|| {
                TrainError::Config(format!("model {} lacks the tensor {name}", i + 1))
            })?;
            if t.dims() != base.dims() {
                return Err(TrainError::Config(format!(
                    "tensor {name}: model {} has shape {:?}, model 1 {:?}",
                    i + 1,
                    t.dims(),
                    base.dims()
                )));
            }
            sum = (sum + t.to_dtype(candle_core::DType::F32)?)?;
        }
        out.insert(name.clone(), (sum / sets.len() as f64)?);
    }
    Ok(out)
}

/// Averages the weights of model directories and writes the result as a model directory:
/// the first model's configuration and tokenizer, metadata that lists the sources (their paths,
/// weights' sha256 and own metadata). The models must share the configuration (dropout rates aside) and the
/// tokenizer. Returns the new weights' sha256.
pub fn average_model_dirs(
    models: &[PathBuf],
    out: &Path,
    precision: StoragePrecision,
) -> Result<String> {
    if models.len() < 2 {
        return Err(TrainError::Config(format!(
            "--model: averaging needs two or more model directories, got {}",
            models.len()
        )));
    }
    let loaded: Vec<LoadedCheckpoint> = models
        .iter()
        .map(|m| load_checkpoint(m, None))
        .collect::<Result<_>>()?;
    let first = &loaded[0];
    let first_tokenizer = tokenizer_bytes(&first.dir)?;
    for ck in &loaded[1..] {
        if let Some(field) = config_difference(&ck.config, &first.config) {
            return Err(TrainError::Checkpoint {
                path: ck.dir.clone(),
                message: format!(
                    "its configuration differs from {}'s ({field}); only models of one shape \
                     can be averaged",
                    first.dir.display()
                ),
            });
        }
        if tokenizer_bytes(&ck.dir)? != first_tokenizer {
            return Err(TrainError::Checkpoint {
                path: ck.dir.clone(),
                message: format!(
                    "its tokenizer.json differs from {}'s; averaged models must share one",
                    first.dir.display()
                ),
            });
        }
    }
    let sets: Vec<HashMap<String, Tensor>> = loaded.iter().map(|c| c.tensors.clone()).collect();
    let mean = average_tensors(&sets)?;
    let sources = loaded
        .iter()
        .map(|c| {
            let path = c.dir.join(weights::WEIGHTS_FILE);
            let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
            // The source's own metadata (its training run, selection, or its own sources)
            // keeps the lineage readable once the source folders are gone.
            Ok(json!({
                "path": c.dir.display().to_string(),
                "weights_sha256": weights::sha256_hex(&bytes),
                "step": c.metadata.extra.get("step").cloned().unwrap_or(serde_json::Value::Null),
                "metadata": c.metadata.extra,
            }))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut extra = serde_json::Map::new();
    if let Some(init) = first.metadata.extra.get("initialisation") {
        extra.insert("initialisation".into(), init.clone());
    }
    extra.insert("averaged_from".into(), json!(sources));
    extra.insert("git_revision".into(), json!(crate::trainer::git_revision()));
    extra.insert("trainer".into(), json!("vln-train average"));
    let metadata = ModelMetadata {
        name: first.metadata.name.clone(),
        version: env!("CARGO_PKG_VERSION").to_string(),
        trained: true,
        extra,
    };
    Ok(weights::save_model_dir(
        out,
        &first.config,
        &first.tokenizer,
        &metadata,
        &mean,
        precision,
    )?)
}

fn tokenizer_bytes(dir: &Path) -> Result<Vec<u8>> {
    let path = dir.join(weights::TOKENIZER_FILE);
    std::fs::read(&path).map_err(|e| TrainError::io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn set(values: &[(&str, Vec<f32>, &[usize])]) -> HashMap<String, Tensor> {
        values
            .iter()
            .map(|(k, v, shape)| {
                let t = Tensor::from_vec(v.clone(), *shape, &Device::Cpu).expect("tensor");
                (k.to_string(), t)
            })
            .collect()
    }

    #[test]
    fn mean_of_three_sets_matches_hand_worked_values() {
        let a = set(&[
            ("w", vec![1.0, 2.0, 3.0, 4.0], &[2, 2]),
            ("b", vec![0.0], &[1]),
        ]);
        let b = set(&[
            ("w", vec![3.0, 2.0, 0.0, -4.0], &[2, 2]),
            ("b", vec![3.0], &[1]),
        ]);
        let c = set(&[
            ("w", vec![2.0, 5.0, 6.0, 3.0], &[2, 2]),
            ("b", vec![-6.0], &[1]),
        ]);
        let m = average_tensors(&[a, b, c]).expect("average");
        let w: Vec<f32> = m["w"].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(w, vec![2.0, 3.0, 3.0, 1.0]);
        assert_eq!(m["w"].dims(), &[2, 2]);
        let b: Vec<f32> = m["b"].to_vec1().unwrap();
        assert_eq!(b, vec![-1.0]);
    }

    #[test]
    fn mismatched_sets_name_the_tensor() {
        let a = set(&[("w", vec![1.0, 2.0], &[2])]);
        let shape = set(&[("w", vec![1.0, 2.0], &[1, 2])]);
        let e = average_tensors(&[a.clone(), shape])
            .unwrap_err()
            .to_string();
        assert!(e.contains("tensor w") && e.contains("[1, 2]"), "{e}");
        let missing = set(&[("v", vec![1.0, 2.0], &[2])]);
        let e = average_tensors(&[a.clone(), missing])
            .unwrap_err()
            .to_string();
        assert!(e.contains("v") && e.contains("model 2"), "{e}");
        let mut more = a.clone();
        more.insert("z".into(), Tensor::new(&[1f32], &Device::Cpu).unwrap());
        let e = average_tensors(&[a, more]).unwrap_err().to_string();
        assert!(e.contains("tensor z"), "{e}");
    }
}
