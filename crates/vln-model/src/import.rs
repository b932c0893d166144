//! Import of a published Recurrent VLN-BERT navigator, single-stream (OSCAR-initialised) or
//! two-stream (PREVALENT-initialised), from any file the reference code or its users write
//! (see [`crate::checkpoint_file`]: safetensors, `torch.save` zip or legacy; a bare
//! state_dict, a dict with `state_dict`, or upstream's agent checkpoint with its critic).
//!
//! The architecture is detected from the names (`vln_bert.lalayer.*` / `vln_bert.addlayer.*`:
//! two-stream; `vln_bert.bert.encoder.layer.*`: single-stream) unless given. `module.`
//! prefixes are stripped first; LayerNorm `gamma`/`beta` become `weight`/`bias`.
//!
//! Single-stream names (reference name -> project name):
//!
//! | reference (`VLNBERT.state_dict()`, model_OSCAR.py) | project                  |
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
//!
//! Two-stream names (model_PREVALENT.py + vlnbert_PREVALENT.py):
//!
//! | reference                                 | project                        |
//! |-------------------------------------------|--------------------------------|
//! | `vln_bert.embeddings.*`                   | `embeddings.*`                 |
//! | `vln_bert.lalayer.N.*`                    | `lalayer.N.*`                  |
//! | `vln_bert.addlayer.N.{visual_attention,visn_self_att,visn_inter,visn_output}.*` | `addlayer.N.*` |
//! | `vln_bert.addlayer.N.{lang_self_att,lang_inter,lang_output}.*` | ignored (upstream never runs them) |
//! | `vln_bert.vision_encoder.*`               | `vision_encoder.*`             |
//! | `vln_bert.pooler.dense.*`                 | `pooler.dense.*`               |
//! | `action_state_project.0.*`, `action_LayerNorm.*`, `vis_lang_LayerNorm.*`, `state_proj.*`, `state_LayerNorm.*` | same (without `.0`) |
//! | `img_projection.*`, `cand_LayerNorm.*`    | ignored (built but unused by upstream's PREVALENT navigator) |
//!
//! Both: `state_gru.{weight_ih,weight_hh,bias_ih,bias_hh}` (gru only; upstream has none) and the
//! critic, `critic.state2value.{0,3}.*`, or `state2value.{0,3}.*` in the critic's own
//! state_dict of an agent checkpoint. Buffers (`position_ids`) are ignored. The configuration
//! comes from the shapes; the number of heads cannot be seen in shapes and is a flag (12 in
//! the reference). A missing critic is initialised randomly (it is only used in training).
//!
//! PREVALENT's pre-trained weights (the `pytorch_model.bin` upstream passes to
//! `from_pretrained`) name the same backbone modules under `bert.`; [`init_prevalent`] copies
//! them into a two-stream model and lists the pre-training heads (`cls.*`, ...) it ignores.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use candle_core::Tensor;

use crate::checkpoint_file::{read_checkpoint, CheckpointFormat, CheckpointLayout};
use crate::config::{Architecture, ModelConfig, StateUpdate};
use crate::error::{ModelError, Result};
use crate::weights::{random_tensors, StoragePrecision};

/// What the import did.
#[derive(Clone, Debug)]
pub struct ImportReport {
    /// The file's container.
    pub format: CheckpointFormat,
    /// How the file arranged its tensors.
    pub layout: CheckpointLayout,
    /// The architecture imported.
    pub architecture: Architecture,
    /// True when the architecture was detected from the names (not given).
    pub detected: bool,
    /// Tensors taken from the file (project names).
    pub imported: Vec<String>,
    /// Project tensors not in the file, initialised randomly (the critic).
    pub initialised: Vec<String>,
    /// Everything in the file that maps to nothing: tensors (by their names in the file),
    /// buffers, optimizer states and other entries.
    pub unused: Vec<String>,
}

fn strip_module(mut name: &str) -> &str {
    while let Some(rest) = name.strip_prefix("module.") {
        name = rest;
    }
    name
}

fn layer_norm_names(mapped: String) -> String {
    if let Some(p) = mapped.strip_suffix(".gamma") {
        format!("{p}.weight")
    } else if let Some(p) = mapped.strip_suffix(".beta") {
        format!("{p}.bias")
    } else {
        mapped
    }
}

/// The wrapper's and the training heads' names, shared by both architectures.
fn map_heads(name: &str) -> Option<String> {
    if let Some(rest) = name.strip_prefix("action_state_project.0.") {
        Some(format!("action_state_project.{rest}"))
    } else if name.starts_with("action_LayerNorm.")
        || name.starts_with("state_gru.")
        || name.starts_with("critic.state2value.")
    {
        Some(name.to_string())
    } else if name.starts_with("state2value.") {
        Some(format!("critic.{name}"))
    } else {
        None
    }
}

/// Maps one single-stream reference name onto the project's name (`None`: not part of the
/// model).
pub fn map_reference_name(name: &str) -> Option<String> {
    let name = strip_module(name);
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
    } else if name.starts_with("img_projection.") || name.starts_with("cand_LayerNorm.") {
        name.to_string()
    } else {
        map_heads(name)?
    };
    Some(layer_norm_names(mapped))
}

/// The two-stream backbone's module names after `prefix` (`vln_bert.` in a navigator
/// checkpoint, `bert.` in PREVALENT's pre-trained weights); the language branch of the
/// cross-modal layers (`lang_self_att`, `lang_inter`, `lang_output`) maps to nothing.
fn map_two_stream_backbone(name: &str, prefix: &str) -> Option<String> {
    let rest = name.strip_prefix(prefix)?;
    if rest.ends_with("position_ids") {
        return None;
    }
    let used = if let Some(layer) = rest.strip_prefix("addlayer.") {
        let module = layer.split_once('.')?.1;
        [
            "visual_attention.",
            "visn_self_att.",
            "visn_inter.",
            "visn_output.",
        ]
        .iter()
        .any(|m| module.starts_with(m))
    } else {
        ["embeddings.", "lalayer.", "vision_encoder.", "pooler."]
            .iter()
            .any(|m| rest.starts_with(m))
    };
    used.then(|| layer_norm_names(rest.to_string()))
}

/// Maps one two-stream (PREVALENT navigator) reference name onto the project's name (`None`:
/// not part of the model, e.g. `img_projection`, which upstream's PREVALENT navigator builds
/// but never uses).
pub fn map_prevalent_name(name: &str) -> Option<String> {
    let name = strip_module(name);
    if name.starts_with("vln_bert.") {
        return map_two_stream_backbone(name, "vln_bert.");
    }
    if name.starts_with("vis_lang_LayerNorm.")
        || name.starts_with("state_proj.")
        || name.starts_with("state_LayerNorm.")
    {
        return Some(layer_norm_names(name.to_string()));
    }
    map_heads(name).map(layer_norm_names)
}

/// The architecture the names describe, if they describe one.
pub fn detect_architecture<'a>(
    names: impl IntoIterator<Item = &'a String>,
) -> Option<Architecture> {
    let (mut single, mut two) = (false, false);
    for n in names {
        let n = strip_module(n);
        single |= n.starts_with("vln_bert.bert.encoder.layer.");
        two |= n.starts_with("vln_bert.lalayer.") || n.starts_with("vln_bert.addlayer.");
    }
    match (single, two) {
        (true, false) => Some(Architecture::SingleStream),
        (false, true) => Some(Architecture::TwoStream),
        _ => None,
    }
}

fn dims(path: &Path, t: &HashMap<String, Tensor>, name: &str) -> Result<Vec<usize>> {
    t.get(name).map(|t| t.dims().to_vec()).ok_or_else(|| {
        ModelError::weights(
            path,
            format!("{name}: missing (needed to infer the configuration)"),
        )
    })
}

/// The layer numbers under `prefix` (`encoder.layer.`, `lalayer.`, `addlayer.`), checked to
/// be `0..n`.
fn layer_count(path: &Path, mapped: &HashMap<String, Tensor>, prefix: &str) -> Result<usize> {
    let layers: BTreeSet<usize> = mapped
        .keys()
        .filter_map(|k| k.strip_prefix(prefix)?.split('.').next()?.parse().ok())
        .collect();
    if layers.iter().copied().ne(0..layers.len()) {
        return Err(ModelError::weights(
            path,
            format!(
                "{prefix}N: expected layers 0..{}, found {layers:?}",
                layers.len()
            ),
        ));
    }
    Ok(layers.len())
}

/// Infers the configuration from the mapped tensors' shapes.
pub fn infer_config(
    path: &Path,
    mapped: &HashMap<String, Tensor>,
    architecture: Architecture,
    state_update: StateUpdate,
    heads: usize,
) -> Result<ModelConfig> {
    let word = dims(path, mapped, "embeddings.word_embeddings.weight")?;
    let pos = dims(path, mapped, "embeddings.position_embeddings.weight")?;
    let tt = dims(path, mapped, "embeddings.token_type_embeddings.weight")?;
    let action = dims(path, mapped, "action_state_project.weight")?;
    let (language_prefix, visual_name) = match architecture {
        Architecture::SingleStream => ("encoder.layer.", "img_projection.weight"),
        Architecture::TwoStream => ("lalayer.", "vision_encoder.visn_fc.weight"),
    };
    let inter = dims(
        path,
        mapped,
        &format!("{language_prefix}0.intermediate.dense.weight"),
    )?;
    let img = dims(path, mapped, visual_name)?;
    let hidden = word[1];
    let angle = action[1].checked_sub(hidden).ok_or_else(|| {
        ModelError::weights(
            path,
            format!("action_state_project.0.weight: expected [H, H + A], got {action:?}"),
        )
    })?;
    let visual = img[1].checked_sub(angle).ok_or_else(|| {
        ModelError::weights(
            path,
            format!("{visual_name}: expected [H, D + {angle}], got {img:?}"),
        )
    })?;
    let critic_hidden = mapped
        .get("critic.state2value.0.weight")
        .map(|t| t.dims()[0])
        .unwrap_or(512);
    let num_cross_layers = match architecture {
        Architecture::SingleStream => ModelConfig::default().num_cross_layers,
        Architecture::TwoStream => layer_count(path, mapped, "addlayer.")?,
    };
    let cfg = ModelConfig {
        architecture,
        hidden_size: hidden,
        num_attention_heads: heads,
        num_hidden_layers: layer_count(path, mapped, language_prefix)?,
        num_cross_layers,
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
    cfg.validate()
        .map_err(|e| ModelError::weights(path, format!("inferred configuration: {e}")))?;
    Ok(cfg)
}

/// Imports a reference navigator: reads the file, detects (or takes) the architecture, maps
/// names, infers the configuration, checks every shape.
pub fn import_recurrent_vlnbert(
    path: &Path,
    architecture: Option<Architecture>,
    state_update: StateUpdate,
    heads: usize,
) -> Result<(ModelConfig, HashMap<String, Tensor>, ImportReport)> {
    let contents = read_checkpoint(path)?;
    let detected = detect_architecture(contents.model.keys());
    let architecture = match (architecture, detected) {
        (Some(a), _) => a,
        (None, Some(a)) => a,
        (None, None) => {
            let mut sample: Vec<&String> = contents.model.keys().collect();
            sample.sort();
            sample.truncate(8);
            return Err(ModelError::weights(
                path,
                format!(
                    "cannot tell the architecture from the names (expected \
                     vln_bert.bert.encoder.layer.* for single-stream or vln_bert.lalayer.* / \
                     vln_bert.addlayer.* for two-stream; found e.g. {sample:?}): pass \
                     --architecture"
                ),
            ));
        }
    };
    let map: fn(&str) -> Option<String> = match architecture {
        Architecture::SingleStream => map_reference_name,
        Architecture::TwoStream => map_prevalent_name,
    };
    let mut report = ImportReport {
        format: contents.format,
        layout: contents.layout,
        architecture,
        detected: detected == Some(architecture),
        imported: Vec::new(),
        initialised: Vec::new(),
        unused: contents.ignored,
    };
    let mut mapped = HashMap::new();
    let critic = contents.critic.into_iter().flatten().map(|(k, t)| {
        let k = if k.starts_with("state2value.") {
            k
        } else {
            format!("critic.{k}")
        };
        (k, t)
    });
    for (k, t) in contents.model.into_iter().chain(critic) {
        match map(&k) {
            Some(m) => {
                mapped.insert(m, t);
            }
            None => report.unused.push(k),
        }
    }
    let config = infer_config(path, &mapped, architecture, state_update, heads)?;
    let template = random_tensors(&config, 0, StoragePrecision::F32)?;
    let mut out = HashMap::with_capacity(template.len());
    for (name, init) in template {
        match mapped.remove(&name) {
            Some(t) => {
                check_shape(path, &name, &init, &t)?;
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

fn check_shape(path: &Path, name: &str, want: &Tensor, got: &Tensor) -> Result<()> {
    if got.dims() != want.dims() {
        return Err(ModelError::weights(
            path,
            format!(
                "{name}: expected shape {:?}, got {:?}",
                want.dims(),
                got.dims()
            ),
        ));
    }
    Ok(())
}

/// What [`init_prevalent`] did.
#[derive(Clone, Debug, Default)]
pub struct InitReport {
    /// Project tensors replaced by pre-trained ones.
    pub replaced: Vec<String>,
    /// Entries of the file not used (pre-training heads, the cross-modal layers' language
    /// branch, buffers, other entries).
    pub ignored: Vec<String>,
}

/// Initialises a two-stream model's backbone (embeddings, language layers, cross-modal layers,
/// vision encoder, pooler) from PREVALENT's pre-trained weights (`bert.`-prefixed names, any
/// format [`read_checkpoint`] reads). Every backbone tensor of `tensors` must be in the file
/// with the same shape; the step heads (`action_state_project`, `state_proj`, ...), the GRU and
/// the critic stay as they are.
pub fn init_prevalent(
    tensors: &mut HashMap<String, Tensor>,
    config: &ModelConfig,
    path: &Path,
) -> Result<InitReport> {
    if config.architecture != Architecture::TwoStream {
        return Err(ModelError::Config(format!(
            "--init-prevalent initialises a two-stream model, but the configuration is {}",
            config.architecture
        )));
    }
    let contents = read_checkpoint(path)?;
    let mut report = InitReport {
        ignored: contents.ignored,
        ..InitReport::default()
    };
    let mut mapped = HashMap::new();
    for (k, t) in contents.model {
        match map_two_stream_backbone(&k, "bert.") {
            Some(m) => {
                mapped.insert(m, t);
            }
            None => report.ignored.push(k),
        }
    }
    let backbone = |n: &str| {
        [
            "embeddings.",
            "lalayer.",
            "addlayer.",
            "vision_encoder.",
            "pooler.",
        ]
        .iter()
        .any(|p| n.starts_with(p))
    };
    let mut names: Vec<String> = tensors.keys().filter(|n| backbone(n)).cloned().collect();
    names.sort();
    for name in names {
        let t = mapped.remove(&name).ok_or_else(|| {
            ModelError::weights(
                path,
                format!("bert.{name}: missing (PREVALENT's pre-trained weights name the backbone under bert.)"),
            )
        })?;
        if let Some(want) = tensors.get(&name) {
            check_shape(path, &format!("bert.{name}"), want, &t)?;
        }
        tensors.insert(name.clone(), t);
        report.replaced.push(name);
    }
    report.ignored.extend(
        mapped
            .into_keys()
            .map(|k| format!("bert.{k} (not in this configuration)")),
    );
    report.ignored.sort();
    Ok(report)
}
