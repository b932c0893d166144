//! Model configuration, saved as `config.json` beside the weights.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// How the recurrent state is updated after each step (the seed paper's Table 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum StateUpdate {
    /// GRVLN-BERT: `s_{t+1} = GRUCell(input = s', hidden = s_t)`.
    #[default]
    Gru,
    /// Recurrent VLN-BERT: `s_{t+1} = s'`.
    Direct,
    /// No history: `s_{t+1} = s_0`.
    None,
}

impl std::str::FromStr for StateUpdate {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "gru" => Ok(StateUpdate::Gru),
            "direct" => Ok(StateUpdate::Direct),
            "none" => Ok(StateUpdate::None),
            other => Err(ModelError::Config(format!(
                "state_update: expected gru, direct or none, got {other:?}"
            ))),
        }
    }
}

/// The backbone: how language and vision meet in the step pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// Recurrent VLN-BERT's OSCAR variant: one stack of BERT layers for the language pass and
    /// the step, whose queries (state and candidates) attend to the cached language keys/values
    /// and to each other in one softmax (weights `encoder.layer.N.*`, `img_projection`).
    #[default]
    SingleStream,
    /// Recurrent VLN-BERT's PREVALENT variant (the seed's backbone): `num_hidden_layers`
    /// language layers (`lalayer.N.*`), then `num_cross_layers` LXMERT-style cross-modal
    /// layers (`addlayer.N.*`) in which state and candidates first attend to the language rows
    /// only, then to each other, then go through a feed-forward block; candidates enter
    /// through `vision_encoder.*`.
    TwoStream,
}

impl Architecture {
    /// The name used in `config.json` and `ModelInfo.architecture`.
    pub fn name(self) -> &'static str {
        match self {
            Architecture::SingleStream => "single-stream",
            Architecture::TwoStream => "two-stream",
        }
    }
}

impl std::fmt::Display for Architecture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Architecture {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "single-stream" => Ok(Architecture::SingleStream),
            "two-stream" => Ok(Architecture::TwoStream),
            other => Err(ModelError::Config(format!(
                "architecture: expected single-stream or two-stream, got {other:?}"
            ))),
        }
    }
}

fn default_cross_layers() -> usize {
    4
}

fn default_layer_norm_eps() -> f64 {
    1e-12
}
fn default_critic_hidden() -> usize {
    512
}

/// Hyper-parameters of a GRVLN-BERT model. Field names follow Hugging Face BERT's `config.json`
/// where they overlap, so the language stream's part reads like a BERT config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Width H of every token.
    pub hidden_size: usize,
    /// Attention heads per layer (H must be divisible by it).
    pub num_attention_heads: usize,
    /// Single-stream or two-stream backbone (default single-stream, so older model
    /// directories load unchanged).
    #[serde(default)]
    pub architecture: Architecture,
    /// Number L of BERT layers: shared by the language pass and the step pass (single-stream),
    /// or the language pass's layers alone (two-stream; 9 in PREVALENT).
    pub num_hidden_layers: usize,
    /// Cross-modal layers of the step pass (two-stream only; 4 in PREVALENT).
    #[serde(default = "default_cross_layers")]
    pub num_cross_layers: usize,
    /// Width of each layer's feed-forward block.
    pub intermediate_size: usize,
    /// WordPiece vocabulary size.
    pub vocab_size: usize,
    /// Rows of the position embedding table (longest token sequence the language pass accepts).
    pub max_position_embeddings: usize,
    /// Rows of the token-type embedding table (only type 0 is used).
    pub type_vocab_size: usize,
    /// LayerNorm epsilon (1e-12 as in BERT).
    #[serde(default = "default_layer_norm_eps")]
    pub layer_norm_eps: f64,
    /// Visual feature size D of one panorama view (2048 for ResNet-152).
    pub visual_feature_size: usize,
    /// Angle feature size (128: `[sin h, cos h, sin e, cos e]` repeated 32 times); a multiple of 4.
    pub angle_feature_size: usize,
    /// Longest tokenized instruction, `[CLS]` and `[SEP]` included (80 in the reference work).
    pub max_instruction_tokens: usize,
    /// State-update mode.
    #[serde(default)]
    pub state_update: StateUpdate,
    /// The seed's non-insKV ablation (single-stream only): in every layer of every step the
    /// language rows are queries too and are updated with the state and the candidates (full
    /// self-attention over `[state ; X[1:] ; candidates]`, starting from the episode's X at each
    /// step), instead of entering only as cached keys/values. Default false (insKV).
    #[serde(default)]
    pub language_update: bool,
    /// Dropout after embeddings and inside each layer (training only).
    pub hidden_dropout_prob: f64,
    /// Dropout on attention probabilities (training only).
    pub attention_probs_dropout_prob: f64,
    /// Dropout on the visual part of candidate features (training only).
    pub feature_dropout_prob: f64,
    /// Hidden width of the critic MLP (512 in the reference work).
    #[serde(default = "default_critic_hidden")]
    pub critic_hidden_size: usize,
}

impl Default for ModelConfig {
    /// The compact configuration of the bundled model (`models/default`): hidden 192, 6 heads,
    /// 4 layers; D = 2048, 80 instruction tokens, GRU state update.
    fn default() -> Self {
        ModelConfig {
            architecture: Architecture::SingleStream,
            hidden_size: 192,
            num_attention_heads: 6,
            num_hidden_layers: 4,
            num_cross_layers: default_cross_layers(),
            intermediate_size: 768,
            vocab_size: 30522,
            max_position_embeddings: 512,
            type_vocab_size: 2,
            layer_norm_eps: 1e-12,
            visual_feature_size: 2048,
            angle_feature_size: 128,
            max_instruction_tokens: 80,
            state_update: StateUpdate::Gru,
            language_update: false,
            hidden_dropout_prob: 0.1,
            attention_probs_dropout_prob: 0.1,
            feature_dropout_prob: 0.4,
            critic_hidden_size: 512,
        }
    }
}

impl ModelConfig {
    /// The bert-base configuration of the reference work (hidden 768, 12 heads, 12 layers, 3072).
    pub fn bert_base() -> Self {
        ModelConfig {
            hidden_size: 768,
            num_attention_heads: 12,
            num_hidden_layers: 12,
            intermediate_size: 3072,
            ..ModelConfig::default()
        }
    }

    /// The PREVALENT two-stream configuration of the reference work (hidden 768, 12 heads,
    /// 9 language layers, 4 cross-modal layers, 3072).
    pub fn prevalent() -> Self {
        ModelConfig {
            architecture: Architecture::TwoStream,
            num_hidden_layers: 9,
            num_cross_layers: 4,
            ..ModelConfig::bert_base()
        }
    }

    /// Layers the step pass runs through: every layer (single-stream) or every cross-modal
    /// layer (two-stream).
    pub fn step_layers(&self) -> usize {
        match self.architecture {
            Architecture::SingleStream => self.num_hidden_layers,
            Architecture::TwoStream => self.num_cross_layers,
        }
    }

    /// Layers whose language keys/values an episode caches: every step layer, or none with
    /// [`Self::language_update`] (the language rows then change in every layer of every step).
    pub fn cached_layers(&self) -> usize {
        if self.language_update {
            0
        } else {
            self.step_layers()
        }
    }

    /// Width of one attention head.
    pub fn head_size(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    /// Width of one candidate's input: visual feature plus angle feature (2176 by default).
    pub fn candidate_input_size(&self) -> usize {
        self.visual_feature_size + self.angle_feature_size
    }

    /// Checks the configuration for consistency.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("hidden_size", self.hidden_size),
            ("num_attention_heads", self.num_attention_heads),
            ("num_hidden_layers", self.num_hidden_layers),
            ("intermediate_size", self.intermediate_size),
            ("vocab_size", self.vocab_size),
            ("max_position_embeddings", self.max_position_embeddings),
            ("type_vocab_size", self.type_vocab_size),
            ("visual_feature_size", self.visual_feature_size),
            ("angle_feature_size", self.angle_feature_size),
            ("critic_hidden_size", self.critic_hidden_size),
        ];
        let positive = positive.into_iter().chain(
            (self.architecture == Architecture::TwoStream)
                .then_some(("num_cross_layers", self.num_cross_layers)),
        );
        for (name, v) in positive {
            if v == 0 {
                return Err(ModelError::Config(format!(
                    "{name}: expected a positive number, got 0"
                )));
            }
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return Err(ModelError::Config(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            )));
        }
        if self.language_update && self.architecture != Architecture::SingleStream {
            return Err(ModelError::Config(
                "language_update: the non-insKV variant is single-stream only".into(),
            ));
        }
        if !self.angle_feature_size.is_multiple_of(4) {
            return Err(ModelError::Config(format!(
                "angle_feature_size: expected a multiple of 4, got {}",
                self.angle_feature_size
            )));
        }
        if self.max_instruction_tokens < 3
            || self.max_instruction_tokens > self.max_position_embeddings
        {
            return Err(ModelError::Config(format!(
                "max_instruction_tokens: expected 3..={} (max_position_embeddings), got {}",
                self.max_position_embeddings, self.max_instruction_tokens
            )));
        }
        for (name, p) in [
            ("hidden_dropout_prob", self.hidden_dropout_prob),
            (
                "attention_probs_dropout_prob",
                self.attention_probs_dropout_prob,
            ),
            ("feature_dropout_prob", self.feature_dropout_prob),
        ] {
            if !(0.0..1.0).contains(&p) {
                return Err(ModelError::Config(format!(
                    "{name}: expected a probability in [0, 1), got {p}"
                )));
            }
        }
        if self.layer_norm_eps.is_nan() || self.layer_norm_eps <= 0.0 {
            return Err(ModelError::Config(format!(
                "layer_norm_eps: expected a positive number, got {}",
                self.layer_norm_eps
            )));
        }
        Ok(())
    }

    /// Reads and validates a `config.json`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        let cfg: ModelConfig = serde_json::from_str(&text).map_err(|e| ModelError::Json {
            path: path.to_path_buf(),
            source: e,
        })?;
        cfg.validate()
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        Ok(cfg)
    }

    /// Writes the configuration as pretty JSON.
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| ModelError::Json {
            path: path.to_path_buf(),
            source: e,
        })?;
        std::fs::write(path, text + "\n").map_err(|e| ModelError::io(path, e))
    }
}
