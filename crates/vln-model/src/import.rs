//! Import of a published Recurrent VLN-BERT (single-stream, OSCAR-initialised) state_dict.
//!
//! Name mapping (reference name -> project name; `module.` prefixes are stripped first, and
//! LayerNorm `gamma`/`beta` become `weight`/`bias`):
//!
//! | reference (`VLNBERT.state_dict()`)        | project                        |
//! |-------------------------------------------|--------------------------------|
//! | `vln_bert.bert.embeddings.*`              | `embeddings.*`                 |
//! | `vln_bert.bert.encoder.layer.N.*`         | `encoder.layer.N.*`            |
//! | `vln_bert.bert.pooler.dense.*`            | `pooler.dense.*`               |
//! | `vln_bert.state_proj.*`                   | `state_proj.*`                 |
//! | `vln_bert.vis_lang_LayerNorm.*`           | `vis_lang_LayerNorm.*`         |
//! | `vln_bert.state_LayerNorm.*`              | `state_LayerNorm.*`            |
//! | `action_state_project.0.*`                | `action_state_project.*`       |
//! | `action_LayerNorm.*`                      | `action_LayerNorm.*`           |
//! | `img_projection.*`                        | `img_projection.*`             |
//! | `cand_LayerNorm.*`                        | `cand_LayerNorm.*`             |
//! | `state_gru.{weight_ih,weight_hh,bias_ih,bias_hh}` (gru only) | same        |
//! | `critic.state2value.{0,3}.*` or `state2value.{0,3}.*` (optional) | `critic.state2value.{0,3}.*` |
//!
//! `vln_bert.bert.embeddings.position_ids` is a buffer and is ignored. The configuration comes
//! from the shapes (hidden size, vocabulary, positions, token types, layers, intermediate size,
//! angle and visual feature sizes); the number of heads cannot be seen in shapes and is a flag
//! (12 in the reference). A missing critic is initialised randomly (it is only used in training).

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::config::{ModelConfig, StateUpdate};
use crate::error::{ModelError, Result};
use crate::weights::{random_tensors, tensors_from_safetensors, StoragePrecision};

/// What the import did.
#[derive(Clone, Debug, Default)]
pub struct ImportReport {
    /// Tensors taken from the state_dict (project names).
    pub imported: Vec<String>,
    /// Project tensors not in the state_dict, initialised randomly (the critic).
    pub initialised: Vec<String>,
    /// State_dict entries that map to nothing.
    pub unused: Vec<String>,
}

/// Maps one reference name onto the project's name (`None`: not part of the model).
pub fn map_reference_name(name: &str) -> Option<String> {
    let mut name = name;
    while let Some(rest) = name.strip_prefix("module.") {
        name = rest;
    }
    if name.ends_with("position_ids") {
        return None;
    }
    let mapped = if let Some(rest) = name.strip_prefix("vln_bert.bert.") {
        if rest.starts_with("embeddings.")
            || rest.starts_with("encoder.")
            || rest.starts_with("pooler.")
        {
            rest.to_string()
        } else {
            return None;
        }
    } else if let Some(rest) = name.strip_prefix("vln_bert.") {
        if rest.starts_with("state_proj.")
            || rest.starts_with("vis_lang_LayerNorm.")
            || rest.starts_with("state_LayerNorm.")
        {
            rest.to_string()
        } else {
            return None;
        }
    } else if let Some(rest) = name.strip_prefix("action_state_project.0.") {
        format!("action_state_project.{rest}")
    } else if name.starts_with("action_LayerNorm.")
        || name.starts_with("img_projection.")
        || name.starts_with("cand_LayerNorm.")
        || name.starts_with("state_gru.")
        || name.starts_with("critic.state2value.")
    {
        name.to_string()
    } else if name.starts_with("state2value.") {
        format!("critic.{name}")
    } else {
        return None;
    };
    let mapped = if let Some(p) = mapped.strip_suffix(".gamma") {
        format!("{p}.weight")
    } else if let Some(p) = mapped.strip_suffix(".beta") {
        format!("{p}.bias")
    } else {
        mapped
    };
    Some(mapped)
}

/// Reads a state_dict from `.safetensors` or a PyTorch `.pth`/`.pt` (candle's pickle reader; a
/// checkpoint dict with a `state_dict` entry also works).
pub fn read_state_dict(path: &Path) -> Result<HashMap<String, Tensor>> {
    let is_safetensors = path
        .extension()
        .map(|e| e == "safetensors")
        .unwrap_or(false);
    if is_safetensors {
        let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
        return tensors_from_safetensors(path, &bytes, &Device::Cpu);
    }
    let mut entries = candle_core::pickle::read_all(path).unwrap_or_default();
    if entries.is_empty() {
        entries =
            candle_core::pickle::read_all_with_key(path, Some("state_dict")).map_err(|e| {
                ModelError::weights(path, format!("not a readable PyTorch state_dict: {e}"))
            })?;
    }
    if entries.is_empty() {
        return Err(ModelError::weights(path, "no tensors found"));
    }
    entries
        .into_iter()
        .map(|(k, t)| {
            let t = t
                .to_dtype(candle_core::DType::F32)
                .map_err(|e| ModelError::weights(path, format!("{k}: {e}")))?;
            Ok((k, t))
        })
        .collect()
}

fn dims(path: &Path, t: &HashMap<String, Tensor>, name: &str) -> Result<Vec<usize>> {
    t.get(name).map(|t| t.dims().to_vec()).ok_or_else(|| {
        ModelError::weights(
            path,
            format!("{name}: missing (needed to infer the configuration)"),
        )
    })
}

/// Infers the configuration from the mapped tensors' shapes.
pub fn infer_config(
    path: &Path,
    mapped: &HashMap<String, Tensor>,
    state_update: StateUpdate,
    heads: usize,
) -> Result<ModelConfig> {
    let word = dims(path, mapped, "embeddings.word_embeddings.weight")?;
    let pos = dims(path, mapped, "embeddings.position_embeddings.weight")?;
    let tt = dims(path, mapped, "embeddings.token_type_embeddings.weight")?;
    let inter = dims(path, mapped, "encoder.layer.0.intermediate.dense.weight")?;
    let action = dims(path, mapped, "action_state_project.weight")?;
    let img = dims(path, mapped, "img_projection.weight")?;
    let hidden = word[1];
    let layers: BTreeSet<usize> = mapped
        .keys()
        .filter_map(|k| {
            k.strip_prefix("encoder.layer.")?
                .split('.')
                .next()?
                .parse()
                .ok()
        })
        .collect();
    let angle = action[1].checked_sub(hidden).ok_or_else(|| {
        ModelError::weights(
            path,
            format!("action_state_project.0.weight: expected [H, H + A], got {action:?}"),
        )
    })?;
    let visual = img[1].checked_sub(angle).ok_or_else(|| {
        ModelError::weights(
            path,
            format!("img_projection.weight: expected [H, D + {angle}], got {img:?}"),
        )
    })?;
    let critic_hidden = mapped
        .get("critic.state2value.0.weight")
        .map(|t| t.dims()[0])
        .unwrap_or(512);
    let cfg = ModelConfig {
        hidden_size: hidden,
        num_attention_heads: heads,
        num_hidden_layers: layers.len(),
        intermediate_size: inter[0],
        vocab_size: word[0],
        max_position_embeddings: pos[0],
        type_vocab_size: tt[0],
        visual_feature_size: visual,
        angle_feature_size: angle,
        max_instruction_tokens: 80.min(pos[0]),
        state_update,
        critic_hidden_size: critic_hidden,
        ..ModelConfig::default()
    };
    if layers.iter().copied().ne(0..layers.len()) {
        return Err(ModelError::weights(
            path,
            format!(
                "encoder layers: expected 0..{}, found {layers:?}",
                layers.len()
            ),
        ));
    }
    cfg.validate()
        .map_err(|e| ModelError::weights(path, format!("inferred configuration: {e}")))?;
    Ok(cfg)
}

/// Imports a reference state_dict: maps names, infers the configuration, checks every shape.
pub fn import_recurrent_vlnbert(
    path: &Path,
    state_update: StateUpdate,
    heads: usize,
) -> Result<(ModelConfig, HashMap<String, Tensor>, ImportReport)> {
    let raw = read_state_dict(path)?;
    let mut report = ImportReport::default();
    let mut mapped = HashMap::new();
    for (k, t) in raw {
        match map_reference_name(&k) {
            Some(m) => {
                mapped.insert(m, t);
            }
            None if k.ends_with("position_ids") => {}
            None => report.unused.push(k),
        }
    }
    let config = infer_config(path, &mapped, state_update, heads)?;
    let template = random_tensors(&config, 0, StoragePrecision::F32)?;
    let mut out = HashMap::with_capacity(template.len());
    for (name, init) in template {
        match mapped.remove(&name) {
            Some(t) => {
                if t.dims() != init.dims() {
                    return Err(ModelError::weights(
                        path,
                        format!(
                            "{name}: expected shape {:?}, got {:?}",
                            init.dims(),
                            t.dims()
                        ),
                    ));
                }
                report.imported.push(name.clone());
                out.insert(name, t);
            }
            None if name.starts_with("critic.") => {
                report.initialised.push(name.clone());
                out.insert(name, init);
            }
            None => {
                let hint = if name.starts_with("state_gru.") {
                    " (a gru import needs a GRUCell under the prefix state_gru.)"
                } else {
                    ""
                };
                return Err(ModelError::weights(path, format!("{name}: missing{hint}")));
            }
        }
    }
    report.unused.extend(mapped.into_keys());
    report.imported.sort();
    report.initialised.sort();
    report.unused.sort();
    Ok((config, out, report))
}
