//! Trained weights: a `VarMap` the optimiser updates, a gradient-free view of the same storage
//! for rollouts and evaluation, and model directories the server loads unchanged
//! (`config.json`, `model.safetensors`, `tokenizer.json`, `metadata.json`), written through
//! vln-model's writer.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use vln_model::weights::{self, save_model_dir};
use vln_model::{GrvlnBert, InstructionTokenizer, ModelConfig, ModelMetadata, StoragePrecision};

use crate::error::{Result, TrainError};

/// The trainer's own state, saved beside a checkpoint (`trainer_state.json`) for `--resume`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// Iterations completed.
    pub iteration: usize,
    /// Episodes trained on so far.
    pub episodes: usize,
    /// Best selection-split SPL so far.
    pub best_spl: f64,
    /// The iteration of the best checkpoint.
    pub best_iteration: usize,
    /// The split `best_spl` was measured on (absent in states written when the trainer picked
    /// on val_unseen).
    #[serde(default)]
    pub selection_split: Option<String>,
}

/// File name of [`TrainerState`] inside a checkpoint directory.
pub const TRAINER_STATE_FILE: &str = "trainer_state.json";

/// A model being trained.
pub struct Trainable {
    /// The trained variables.
    pub varmap: VarMap,
    /// The network over the variables (differentiable).
    pub model: GrvlnBert,
    /// The same weights without gradient tracking (shares their storage; sees every update).
    pub frozen: GrvlnBert,
    /// The configuration.
    pub config: ModelConfig,
    /// The tokenizer saved with the model.
    pub tokenizer: InstructionTokenizer,
}

impl std::fmt::Debug for Trainable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainable")
            .field("config", &self.config)
            .finish()
    }
}

impl Trainable {
    /// Builds the trainable model from named tensors (every weight of `config` must be there).
    pub fn new(
        config: ModelConfig,
        tokenizer: InstructionTokenizer,
        tensors: HashMap<String, Tensor>,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        {
            let mut data = varmap
                .data()
                .lock()
                .map_err(|_| TrainError::Config("poisoned variable map".into()))?;
            for (name, t) in &tensors {
                data.insert(name.clone(), Var::from_tensor(&t.to_dtype(DType::F32)?)?);
            }
        }
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = GrvlnBert::load(vb, &config)?;
        let expected = weights::weight_shapes(&config)?;
        let missing: Vec<&str> = expected
            .iter()
            .filter(|(n, _)| !tensors.contains_key(n))
            .map(|(n, _)| n.as_str())
            .collect();
        if !missing.is_empty() {
            return Err(TrainError::Config(format!(
                "initial weights lack {} tensors (e.g. {})",
                missing.len(),
                missing[0]
            )));
        }
        let detached = Self::detached(&varmap)?;
        let frozen = GrvlnBert::load(
            VarBuilder::from_tensors(detached, DType::F32, &Device::Cpu),
            &config,
        )?;
        Ok(Trainable {
            varmap,
            model,
            frozen,
            config,
            tokenizer,
        })
    }

    fn detached(varmap: &VarMap) -> Result<HashMap<String, Tensor>> {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| TrainError::Config("poisoned variable map".into()))?;
        Ok(data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect())
    }

    /// The variables, in a fixed (name) order.
    pub fn vars(&self) -> Result<Vec<Var>> {
        Ok(self.named_vars()?.into_iter().map(|(_, v)| v).collect())
    }

    /// The trained variables with their names, sorted by name.
    pub fn named_vars(&self) -> Result<Vec<(String, Var)>> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| TrainError::Config("poisoned variable map".into()))?;
        let mut named: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(named)
    }

    /// Copies of the current weights.
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| TrainError::Config("poisoned variable map".into()))?;
        data.iter()
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().detach().copy()?)))
            .collect()
    }

    /// Writes a model directory (and, when given, the trainer state beside it); returns the
    /// weights' sha256.
    pub fn save(
        &self,
        dir: &Path,
        metadata: &ModelMetadata,
        precision: StoragePrecision,
        state: Option<&TrainerState>,
    ) -> Result<String> {
        let tensors = self.tensors()?;
        let sha = save_model_dir(
            dir,
            &self.config,
            &self.tokenizer,
            metadata,
            &tensors,
            precision,
        )?;
        if let Some(state) = state {
            let path = dir.join(TRAINER_STATE_FILE);
            let text = serde_json::to_string_pretty(state)
                .map_err(|e| TrainError::Config(format!("trainer state: {e}")))?;
            std::fs::write(&path, text + "\n").map_err(|e| TrainError::io(&path, e))?;
        }
        Ok(sha)
    }
}

/// A model directory read back for `--resume` or evaluation.
#[derive(Debug)]
pub struct LoadedCheckpoint {
    /// Its directory.
    pub dir: PathBuf,
    /// Its configuration.
    pub config: ModelConfig,
    /// Its tokenizer.
    pub tokenizer: InstructionTokenizer,
    /// Its weights (f32).
    pub tensors: HashMap<String, Tensor>,
    /// Its metadata.
    pub metadata: ModelMetadata,
    /// The trainer state, when the directory has one.
    pub state: Option<TrainerState>,
}

/// Reads a model directory. With `expected`, a different configuration is an error that names
/// the first field that differs.
pub fn load_checkpoint(dir: &Path, expected: Option<&ModelConfig>) -> Result<LoadedCheckpoint> {
    let bad = |message: String| TrainError::Checkpoint {
        path: dir.to_path_buf(),
        message,
    };
    for f in [
        weights::CONFIG_FILE,
        weights::WEIGHTS_FILE,
        weights::TOKENIZER_FILE,
        weights::METADATA_FILE,
    ] {
        if !dir.join(f).is_file() {
            return Err(bad(format!(
                "{f} is missing; a checkpoint directory holds config.json, model.safetensors, \
                 tokenizer.json and metadata.json"
            )));
        }
    }
    let config = ModelConfig::load(&dir.join(weights::CONFIG_FILE))?;
    if let Some(want) = expected {
        if let Some(field) = config_difference(&config, want) {
            return Err(bad(format!(
                "it was trained with another configuration ({field}); drop the model flags \
                 to continue with the checkpoint's own, or start a fresh run"
            )));
        }
    }
    let tokenizer = InstructionTokenizer::from_file(
        &dir.join(weights::TOKENIZER_FILE),
        config.max_instruction_tokens,
    )?;
    let wpath = dir.join(weights::WEIGHTS_FILE);
    let bytes = std::fs::read(&wpath).map_err(|e| TrainError::io(&wpath, e))?;
    let tensors = weights::tensors_from_safetensors(&wpath, &bytes, &Device::Cpu)?;
    let mpath = dir.join(weights::METADATA_FILE);
    let text = std::fs::read_to_string(&mpath).map_err(|e| TrainError::io(&mpath, e))?;
    let metadata: ModelMetadata =
        serde_json::from_str(&text).map_err(|e| bad(format!("metadata.json: {e}")))?;
    let spath = dir.join(TRAINER_STATE_FILE);
    let state = if spath.is_file() {
        let text = std::fs::read_to_string(&spath).map_err(|e| TrainError::io(&spath, e))?;
        Some(serde_json::from_str(&text).map_err(|e| bad(format!("{TRAINER_STATE_FILE}: {e}")))?)
    } else {
        None
    };
    Ok(LoadedCheckpoint {
        dir: dir.to_path_buf(),
        config,
        tokenizer,
        tensors,
        metadata,
        state,
    })
}

/// A two-stream model's cross-modal layer count ("-" for single-stream, which has none).
fn cross_layers(c: &ModelConfig) -> String {
    match c.architecture {
        vln_model::Architecture::TwoStream => c.num_cross_layers.to_string(),
        vln_model::Architecture::SingleStream => "-".into(),
    }
}

/// The first field (as `name: a vs b`) where two configurations differ in shape or behaviour;
/// dropout rates are training settings and may differ.
pub fn config_difference(a: &ModelConfig, b: &ModelConfig) -> Option<String> {
    let fields: [(&str, String, String); 14] = [
        (
            "language_update",
            a.language_update.to_string(),
            b.language_update.to_string(),
        ),
        (
            "architecture",
            a.architecture.to_string(),
            b.architecture.to_string(),
        ),
        ("num_cross_layers", cross_layers(a), cross_layers(b)),
        (
            "hidden_size",
            a.hidden_size.to_string(),
            b.hidden_size.to_string(),
        ),
        (
            "num_attention_heads",
            a.num_attention_heads.to_string(),
            b.num_attention_heads.to_string(),
        ),
        (
            "num_hidden_layers",
            a.num_hidden_layers.to_string(),
            b.num_hidden_layers.to_string(),
        ),
        (
            "intermediate_size",
            a.intermediate_size.to_string(),
            b.intermediate_size.to_string(),
        ),
        (
            "vocab_size",
            a.vocab_size.to_string(),
            b.vocab_size.to_string(),
        ),
        (
            "max_position_embeddings",
            a.max_position_embeddings.to_string(),
            b.max_position_embeddings.to_string(),
        ),
        (
            "visual_feature_size",
            a.visual_feature_size.to_string(),
            b.visual_feature_size.to_string(),
        ),
        (
            "angle_feature_size",
            a.angle_feature_size.to_string(),
            b.angle_feature_size.to_string(),
        ),
        (
            "max_instruction_tokens",
            a.max_instruction_tokens.to_string(),
            b.max_instruction_tokens.to_string(),
        ),
        (
            "state_update",
            format!("{:?}", a.state_update),
            format!("{:?}", b.state_update),
        ),
        (
            "critic_hidden_size",
            a.critic_hidden_size.to_string(),
            b.critic_hidden_size.to_string(),
        ),
    ];
    fields
        .into_iter()
        .find(|(_, x, y)| x != y)
        .map(|(n, x, y)| format!("{n}: checkpoint {x}, this run {y}"))
}
