//! A model directory on disk: `config.json`, `model.safetensors`, `tokenizer.json`,
//! `metadata.json`; random initialisation; sha256 checksums.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal, Uniform};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::model::GrvlnBert;
use crate::tokenizer::InstructionTokenizer;

/// File names inside a model directory.
pub const CONFIG_FILE: &str = "config.json";
/// Weights file.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Tokenizer file.
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// Metadata file.
pub const METADATA_FILE: &str = "metadata.json";

/// Descriptive metadata saved with a model (`metadata.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelMetadata {
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// False for a randomly initialised model.
    pub trained: bool,
    /// Any further fields (provenance, seed, training run, ...).
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Storage precision of `model.safetensors` (always computed in f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoragePrecision {
    /// 32-bit floats.
    F32,
    /// 16-bit floats, widened to f32 when loaded.
    F16,
}

/// Hex sha256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Reads and parses a JSON file.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| ModelError::Json {
        path: path.to_path_buf(),
        source: e,
    })
}

/// Writes pretty JSON.
pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| ModelError::Json {
        path: path.to_path_buf(),
        source: e,
    })?;
    std::fs::write(path, text + "\n").map_err(|e| ModelError::io(path, e))
}

/// Loads `model.safetensors` bytes as f32 tensors (f16/bf16 entries are widened).
pub fn tensors_from_safetensors(
    path: &Path,
    bytes: &[u8],
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let raw = candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| ModelError::weights(path, e))?;
    raw.into_iter()
        .map(|(k, t)| {
            let t = if t.dtype() == DType::F32 {
                t
            } else {
                t.to_dtype(DType::F32)
                    .map_err(|e| ModelError::weights(path, format!("{k}: {e}")))?
            };
            Ok((k, t))
        })
        .collect()
}

/// Builds the network from named f32 tensors; missing or mis-shaped tensors are errors that
/// name the tensor.
pub fn model_from_tensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    config: &ModelConfig,
    device: &Device,
) -> Result<GrvlnBert> {
    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, device);
    GrvlnBert::load(vb, config).map_err(|e| ModelError::weights(path, e))
}

/// Writes named tensors as safetensors in the given precision; returns the file's sha256.
pub fn save_tensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    precision: StoragePrecision,
) -> Result<String> {
    let mut converted = HashMap::with_capacity(tensors.len());
    for (k, t) in tensors {
        let t = match precision {
            StoragePrecision::F32 => t.to_dtype(DType::F32)?,
            StoragePrecision::F16 => t.to_dtype(DType::F16)?,
        };
        converted.insert(k.clone(), t);
    }
    candle_core::safetensors::save(&converted, path).map_err(|e| ModelError::weights(path, e))?;
    #[cfg(unix)]
    {
        // Readable like the other files of the directory (the writer creates it private).
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644))
            .map_err(|e| ModelError::io(path, e))?;
    }
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    Ok(sha256_hex(&bytes))
}

/// Writes a complete model directory (creating it). Returns the weights' sha256.
pub fn save_model_dir(
    dir: &Path,
    config: &ModelConfig,
    tokenizer: &InstructionTokenizer,
    metadata: &ModelMetadata,
    tensors: &HashMap<String, Tensor>,
    precision: StoragePrecision,
) -> Result<String> {
    std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    config.save(&dir.join(CONFIG_FILE))?;
    tokenizer.save(&dir.join(TOKENIZER_FILE))?;
    write_json(&dir.join(METADATA_FILE), metadata)?;
    save_tensors(&dir.join(WEIGHTS_FILE), tensors, precision)
}

/// Every weight name of a configuration with its shape, in sorted order.
pub fn weight_shapes(config: &ModelConfig) -> Result<Vec<(String, Vec<usize>)>> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    GrvlnBert::load(vb, config)?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Config("poisoned var map".into()))?;
    let mut out: Vec<(String, Vec<usize>)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect();
    out.sort();
    Ok(out)
}

/// True for a LayerNorm's scale (`*LayerNorm.weight`, or the two-stream vision encoder's
/// `visn_layer_norm.weight`).
pub fn is_layer_norm_weight(name: &str) -> bool {
    name.ends_with("LayerNorm.weight") || name.ends_with("layer_norm.weight")
}

/// A deterministic random initialisation from a seed, BERT style: LayerNorm weights 1, biases 0
/// (GRU biases uniform), GRU weights uniform(-1/sqrt(H), 1/sqrt(H)), every other weight
/// normal(0, 0.02). Values are rounded to f16 when `precision` is F16, so the in-memory model is
/// exactly the one that is stored.
pub fn random_tensors(
    config: &ModelConfig,
    seed: u64,
    precision: StoragePrecision,
) -> Result<HashMap<String, Tensor>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0f32, 0.02).map_err(|e| ModelError::Config(e.to_string()))?;
    let k = 1.0 / (config.hidden_size as f32).sqrt();
    let uniform = Uniform::new(-k, k).map_err(|e| ModelError::Config(e.to_string()))?;
    let mut out = HashMap::new();
    for (name, shape) in weight_shapes(config)? {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.contains("state_gru.") {
            (0..n).map(|_| uniform.sample(&mut rng)).collect()
        } else if is_layer_norm_weight(&name) {
            vec![1.0; n]
        } else if name.ends_with(".bias") {
            vec![0.0; n]
        } else {
            (0..n).map(|_| normal.sample(&mut rng)).collect()
        };
        let data = match precision {
            StoragePrecision::F32 => data,
            StoragePrecision::F16 => data
                .into_iter()
                .map(|v| half::f16::from_f32(v).to_f32())
                .collect(),
        };
        out.insert(name, Tensor::from_vec(data, shape, &Device::Cpu)?);
    }
    Ok(out)
}
