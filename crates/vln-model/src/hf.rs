//! Initialising the language stream from a Hugging Face BERT directory (`config.json`,
//! `model.safetensors`, `tokenizer.json`). The project's language-stream names are the HF BERT
//! names, so tensors map one to one (a `bert.` prefix is stripped; old `gamma`/`beta`
//! LayerNorm names become `weight`/`bias`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::Deserialize;

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::weights::{read_json, tensors_from_safetensors};

/// The fields of a Hugging Face BERT `config.json` that shape the language stream.
#[derive(Clone, Debug, Deserialize)]
pub struct HfBertConfig {
    /// Hidden size.
    pub hidden_size: usize,
    /// Heads.
    pub num_attention_heads: usize,
    /// Layers.
    pub num_hidden_layers: usize,
    /// Feed-forward width.
    pub intermediate_size: usize,
    /// Vocabulary size.
    pub vocab_size: usize,
    /// Position table rows.
    pub max_position_embeddings: usize,
    /// Token-type rows.
    #[serde(default = "two")]
    pub type_vocab_size: usize,
    /// LayerNorm epsilon.
    #[serde(default = "eps")]
    pub layer_norm_eps: f64,
    /// Activation; only `gelu` (exact erf) is supported.
    #[serde(default = "gelu")]
    pub hidden_act: String,
}

fn two() -> usize {
    2
}
fn eps() -> f64 {
    1e-12
}
fn gelu() -> String {
    "gelu".into()
}

/// Reads `dir/config.json` and returns `base` with the language-stream fields replaced.
pub fn language_config(dir: &Path, base: &ModelConfig) -> Result<ModelConfig> {
    let path = dir.join("config.json");
    let hf: HfBertConfig = read_json(&path)?;
    if hf.hidden_act != "gelu" {
        return Err(ModelError::Config(format!(
            "{}: hidden_act: expected \"gelu\" (exact erf), got {:?}",
            path.display(),
            hf.hidden_act
        )));
    }
    let cfg = ModelConfig {
        hidden_size: hf.hidden_size,
        num_attention_heads: hf.num_attention_heads,
        num_hidden_layers: hf.num_hidden_layers,
        intermediate_size: hf.intermediate_size,
        vocab_size: hf.vocab_size,
        max_position_embeddings: hf.max_position_embeddings,
        type_vocab_size: hf.type_vocab_size,
        layer_norm_eps: hf.layer_norm_eps,
        max_instruction_tokens: base.max_instruction_tokens.min(hf.max_position_embeddings),
        ..base.clone()
    };
    cfg.validate()
        .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
    Ok(cfg)
}

/// Maps one HF BERT tensor name onto the project's name; `None` for tensors outside the
/// language stream (heads, `position_ids` buffers).
pub fn map_hf_name(name: &str) -> Option<String> {
    let name = name.strip_prefix("bert.").unwrap_or(name);
    if !(name.starts_with("embeddings.")
        || name.starts_with("encoder.")
        || name.starts_with("pooler."))
        || name.ends_with("position_ids")
    {
        return None;
    }
    let name = if let Some(p) = name.strip_suffix(".gamma") {
        format!("{p}.weight")
    } else if let Some(p) = name.strip_suffix(".beta") {
        format!("{p}.bias")
    } else {
        name.to_string()
    };
    Some(name)
}

/// Reads `dir/model.safetensors` and returns the language-stream tensors under project names.
pub fn load_language_tensors(dir: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let path = dir.join("model.safetensors");
    let bytes = std::fs::read(&path).map_err(|e| ModelError::io(&path, e))?;
    let raw = tensors_from_safetensors(&path, &bytes, device)?;
    Ok(raw
        .into_iter()
        .filter_map(|(k, t)| map_hf_name(&k).map(|k| (k, t)))
        .collect())
}

/// Overwrites the language-stream tensors of `target` (a full model's named tensors) with a
/// HF BERT's. Every `embeddings.*` and `encoder.*` tensor (a two-stream model's `lalayer.N.*`,
/// taken from the BERT's `encoder.layer.N.*`) must be present with the same shape; a missing
/// pooler keeps its initialisation. Returns the names that were replaced.
pub fn init_language(
    target: &mut HashMap<String, Tensor>,
    source: &HashMap<String, Tensor>,
    source_path: &Path,
) -> Result<Vec<String>> {
    let mut replaced = Vec::new();
    let mut names: Vec<&String> = target.keys().collect();
    names.sort();
    let names: Vec<String> = names.into_iter().cloned().collect();
    for name in names {
        let in_stream = name.starts_with("embeddings.")
            || name.starts_with("encoder.")
            || name.starts_with("lalayer.");
        let is_pooler = name.starts_with("pooler.");
        if !in_stream && !is_pooler {
            continue;
        }
        let source_name = match name.strip_prefix("lalayer.") {
            Some(rest) => format!("encoder.layer.{rest}"),
            None => name.clone(),
        };
        match source.get(&source_name) {
            Some(t) => {
                let want = target[&name].dims().to_vec();
                if t.dims() != want.as_slice() {
                    return Err(ModelError::weights(
                        source_path,
                        format!("{name}: expected shape {want:?}, got {:?}", t.dims()),
                    ));
                }
                target.insert(name.clone(), t.clone());
                replaced.push(name);
            }
            None if in_stream => {
                return Err(ModelError::weights(
                    source_path,
                    format!("{source_name}: missing from the BERT checkpoint"),
                ))
            }
            None => {}
        }
    }
    Ok(replaced)
}
