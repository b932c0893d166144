//! The adapter to the model crate: the only file of the server that names `vln_model`.
//! It loads the model, tokenizes and encodes instructions, and runs batched steps for the
//! compute threads; the rest of the server sees only its plain types.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use vln_model::{
    CandidateInput, InferenceOptions, InstructionCache, Navigator, Precision, StepInput,
};

use crate::batcher::{StepBackend, StepJob, StepResult};
use crate::error::{Result, ServiceError};

/// The encoded instruction a session keeps (language pass and per-layer K/V).
pub type Instruction = InstructionCache;

/// What GetModelInfo reports about the model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelDescription {
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// False for an untrained model.
    pub trained: bool,
    /// sha256 (hex) of model.safetensors.
    pub checksum: String,
    /// D: floats per view.
    pub feature_size: usize,
    /// H.
    pub hidden_size: usize,
    /// L.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Most instruction tokens.
    pub max_tokens: usize,
    /// Vocabulary size.
    pub vocab_size: usize,
    /// "gru", "direct" or "none".
    pub state_update: String,
    /// The whole config as JSON.
    pub config_json: String,
    /// Where the model was loaded from.
    pub dir: PathBuf,
    /// Requested precision: "f32", "bf16" or "auto".
    pub precision: String,
    /// The dense-layer kernel in use, e.g. "amx-bf16", "avx512-bf16", "avx512-f32", "candle-f32".
    pub compute_path: String,
}

/// A tokenized instruction.
#[derive(Debug, Clone, PartialEq)]
pub struct Tokens {
    /// Ids, [CLS] first and [SEP] last.
    pub ids: Vec<u32>,
    /// The tokens as text (empty when the client sent ids).
    pub tokens: Vec<String>,
    /// True when cut to the maximum.
    pub truncated: bool,
}

/// An encoded instruction ready to become a session.
pub struct Encoded {
    /// The cached language pass.
    pub instruction: Arc<Instruction>,
    /// s_0.
    pub initial_state: Vec<f32>,
    /// Bytes the cache holds.
    pub memory_bytes: usize,
}

/// The loaded model.
pub struct Backend {
    navigator: Navigator,
    description: ModelDescription,
    cls: Option<u32>,
    sep: Option<u32>,
}

/// The bundled model's directory (models/default in the repository).
pub fn bundled_model_dir() -> PathBuf {
    Navigator::bundled_dir()
}

impl Backend {
    /// Loads the model in `dir` with the precision of the model crate's environment
    /// (`VLN_PRECISION`, default f32).
    pub fn load(dir: &Path) -> std::result::Result<Self, String> {
        Self::load_with_precision(dir, InferenceOptions::from_env().precision.as_str())
    }

    /// Loads the model in `dir`; `precision` is "f32", "bf16" or "auto".
    pub fn load_with_precision(dir: &Path, precision: &str) -> std::result::Result<Self, String> {
        let precision: Precision = precision
            .parse()
            .map_err(|e| format!("precision: expected f32, bf16 or auto: {e}"))?;
        let options = InferenceOptions {
            precision,
            ..InferenceOptions::from_env()
        };
        let navigator = Navigator::load_with_options(dir, options)
            .map_err(|e| format!("loading the model in {}: {e}", dir.display()))?;
        let cfg = navigator.config();
        let meta = navigator.metadata();
        let config_json = serde_json::to_string(cfg).unwrap_or_default();
        let state_update = serde_json::to_value(cfg.state_update)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_else(|| format!("{:?}", cfg.state_update).to_lowercase());
        let tokenizer = navigator.tokenizer();
        let description = ModelDescription {
            name: meta.name.clone(),
            version: meta.version.clone(),
            trained: meta.trained,
            checksum: navigator.checksum().to_string(),
            feature_size: cfg.visual_feature_size,
            hidden_size: cfg.hidden_size,
            num_layers: cfg.num_hidden_layers,
            num_heads: cfg.num_attention_heads,
            max_tokens: cfg.max_instruction_tokens,
            vocab_size: tokenizer.vocab_size().min(cfg.vocab_size),
            state_update,
            config_json,
            dir: dir.to_path_buf(),
            precision: precision.as_str().to_string(),
            compute_path: navigator.compute_path().to_string(),
        };
        let cls = tokenizer.token_to_id("[CLS]");
        let sep = tokenizer.token_to_id("[SEP]");
        Ok(Self {
            navigator,
            description,
            cls,
            sep,
        })
    }

    /// The model description.
    pub fn description(&self) -> &ModelDescription {
        &self.description
    }

    /// Tokenizes instruction text.
    pub fn tokenize(&self, text: &str) -> Result<Tokens> {
        let t = self.navigator.tokenizer().encode(text).map_err(|e| {
            ServiceError::invalid("instruction", strip_field(&e.to_string(), "instruction"))
        })?;
        Ok(Tokens {
            ids: t.ids,
            tokens: t.tokens,
            truncated: t.truncated,
        })
    }

    /// Checks pre-tokenized ids: within the vocabulary and the maximum length, [CLS] first
    /// and [SEP] last.
    pub fn check_token_ids(&self, ids: &[u32]) -> Result<Tokens> {
        let d = &self.description;
        if ids.len() < 3 {
            return Err(ServiceError::invalid(
                "token_ids",
                format!(
                    "expected [CLS], at least one word and [SEP] (3 or more ids), got {}",
                    ids.len()
                ),
            ));
        }
        if ids.len() > d.max_tokens {
            return Err(ServiceError::invalid(
                "token_ids",
                format!(
                    "expected at most {} ids ([CLS] and [SEP] included), got {}",
                    d.max_tokens,
                    ids.len()
                ),
            ));
        }
        if let Some((i, id)) = ids
            .iter()
            .enumerate()
            .find(|(_, &id)| id as usize >= d.vocab_size)
        {
            return Err(ServiceError::invalid(
                format!("token_ids[{i}]"),
                format!(
                    "{id} is outside the vocabulary (expected 0..{})",
                    d.vocab_size
                ),
            ));
        }
        if let Some(cls) = self.cls {
            if ids[0] != cls {
                return Err(ServiceError::invalid(
                    "token_ids[0]",
                    format!("expected [CLS] ({cls}), got {}", ids[0]),
                ));
            }
        }
        if let Some(sep) = self.sep {
            let last = ids.len() - 1;
            if ids[last] != sep {
                return Err(ServiceError::invalid(
                    format!("token_ids[{last}]"),
                    format!("expected [SEP] ({sep}), got {}", ids[last]),
                ));
            }
        }
        Ok(Tokens {
            ids: ids.to_vec(),
            tokens: Vec::new(),
            truncated: false,
        })
    }

    /// Runs the language pass (costly: call it off the async reactor).
    pub fn encode(&self, ids: &[u32]) -> Result<Encoded> {
        let cache = self
            .navigator
            .encode_instruction(ids)
            .map_err(|e| ServiceError::invalid("token_ids", e.to_string()))?;
        let initial_state = cache.initial_state();
        let memory_bytes = cache.memory_bytes() + std::mem::size_of_val(ids);
        Ok(Encoded {
            instruction: Arc::new(cache),
            initial_state,
            memory_bytes,
        })
    }
}

fn strip_field(message: &str, field: &str) -> String {
    message
        .strip_prefix(&format!("{field}: "))
        .unwrap_or(message)
        .to_string()
}

impl StepBackend for Backend {
    type Instruction = Instruction;

    fn step_batch(&self, jobs: &[&StepJob<Instruction>]) -> Result<Vec<StepResult>> {
        let d = self.description.feature_size;
        let candidates: Vec<Vec<CandidateInput<'_>>> = jobs
            .iter()
            .map(|job| {
                let obs = &job.observation;
                obs.candidates
                    .iter()
                    .map(|c| CandidateInput {
                        feature: &obs.features[c.view_index * d..(c.view_index + 1) * d],
                        heading: c.heading,
                        elevation: c.elevation,
                    })
                    .collect()
            })
            .collect();
        let inputs: Vec<StepInput<'_>> = jobs
            .iter()
            .zip(&candidates)
            .map(|(job, cands)| StepInput {
                instruction: &job.instruction,
                state: &job.state,
                heading: job.observation.heading,
                elevation: job.observation.elevation,
                candidates: cands,
            })
            .collect();
        let outputs = self
            .navigator
            .step(&inputs)
            .map_err(|e| ServiceError::Internal(format!("model step: {e}")))?;
        Ok(outputs
            .into_iter()
            .map(|o| StepResult {
                probabilities: o.probabilities,
                state: o.state,
                language_attention: o.language_attention,
            })
            .collect())
    }
}
