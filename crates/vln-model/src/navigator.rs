//! [`Navigator`]: a loaded model for no-grad inference over many concurrent episodes.

use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::config::{Architecture, ModelConfig};
use crate::cpu_features::CpuFeatures;
use crate::error::{ModelError, Result};
use crate::kernels::{Bf16Kernel, PackedPrecision};
use crate::model::{angle_tensor, candidate_tensors, GrvlnBert, LanguageBatch, StepBatch};
use crate::nn::Mode;
use crate::precision::{self, ComputePath, Precision};
use crate::tokenizer::InstructionTokenizer;
use crate::weights::{
    self, ModelMetadata, StoragePrecision, CONFIG_FILE, METADATA_FILE, TOKENIZER_FILE, WEIGHTS_FILE,
};

/// What an episode keeps from its instruction: X, s_0 and every layer's keys/values of X's
/// language rows. Immutable for the episode; cheap to share (`Arc`-backed tensors).
#[derive(Clone, Debug)]
pub struct InstructionCache {
    token_ids: Vec<u32>,
    initial_state: Vec<f32>,
    hidden_size: usize,
    layers: usize,
    language: LanguageBatch,
}

impl InstructionCache {
    /// The instruction's token ids (`[CLS] .. [SEP]`).
    pub fn token_ids(&self) -> &[u32] {
        &self.token_ids
    }

    /// s_0, X's `[CLS]` row (length H).
    pub fn initial_state(&self) -> Vec<f32> {
        self.initial_state.clone()
    }

    /// Number of tokens, `[CLS]` and `[SEP]` included.
    pub fn num_tokens(&self) -> usize {
        self.token_ids.len()
    }

    /// Bytes held by the cached tensors (X rows, s_0 and per-layer keys/values, and the
    /// validity and additive masks of the language rows).
    pub fn memory_bytes(&self) -> usize {
        let rows = self.num_tokens().saturating_sub(1);
        let floats =
            rows * self.hidden_size * (1 + 2 * self.layers) + 2 * self.hidden_size + 2 * rows;
        floats * std::mem::size_of::<f32>() + self.token_ids.len() * std::mem::size_of::<u32>()
    }

    /// The tensors, as a single-episode [`LanguageBatch`].
    pub fn language(&self) -> &LanguageBatch {
        &self.language
    }
}

/// One episode's input to a step.
#[derive(Clone, Copy, Debug)]
pub struct StepInput<'a> {
    /// The episode's instruction cache.
    pub instruction: &'a InstructionCache,
    /// Current state s_t (length H); s_0 is [`InstructionCache::initial_state`].
    pub state: &'a [f32],
    /// Agent heading, radians.
    pub heading: f32,
    /// Agent elevation, radians.
    pub elevation: f32,
    /// Navigable candidates (may be empty: STOP is then the only choice).
    pub candidates: &'a [CandidateInput<'a>],
}

/// One navigable candidate.
#[derive(Clone, Copy, Debug)]
pub struct CandidateInput<'a> {
    /// Visual feature (D floats) of the panorama view the candidate lies in.
    pub feature: &'a [f32],
    /// Heading relative to the agent's heading, radians.
    pub heading: f32,
    /// Elevation, radians.
    pub elevation: f32,
}

/// One episode's output of a step.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutput {
    /// Logits over the candidates and STOP (STOP last).
    pub logits: Vec<f32>,
    /// Probabilities over the candidates and STOP (STOP last), summing to 1.
    pub probabilities: Vec<f32>,
    /// New state s_{t+1} (length H).
    pub state: Vec<f32>,
    /// Head-averaged attention of the state over the instruction, one value per token; the
    /// `[CLS]` position (replaced by the state in the step) is 0.
    pub language_attention: Vec<f32>,
}

/// How [`Navigator`] runs its dense layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InferenceOptions {
    /// Use the packed AVX-512 kernels where the CPU has them (default true;
    /// `VLN_MODEL_PLAIN_MATMUL=1` turns it off).
    pub packed: bool,
    /// Weight precision of the packed f32 kernel (default f32; `VLN_MODEL_F16_WEIGHTS=1` selects
    /// f16, which halves the weight bytes streamed per step; arithmetic stays f32). Used when the
    /// precision resolves to f32.
    pub weights: PackedPrecision,
    /// Requested precision (default f32; `VLN_PRECISION=f32|bf16|auto`).
    pub precision: Precision,
    /// Forces one bf16 kernel (falling back where it is missing); `None` picks the best
    /// (`VLN_BF16_KERNEL=amx|avx512`).
    pub bf16_kernel: Option<Bf16Kernel>,
    /// Cut a large batched step into one share per thread ([`Navigator::splits_step`];
    /// default true; `VLN_MODEL_NO_STEP_SPLIT=1` turns it off, for comparisons).
    pub split_steps: bool,
}

impl Default for InferenceOptions {
    fn default() -> Self {
        InferenceOptions {
            packed: true,
            weights: PackedPrecision::F32,
            precision: Precision::F32,
            bf16_kernel: None,
            split_steps: true,
        }
    }
}

impl InferenceOptions {
    /// Defaults with the given precision.
    pub fn with_precision(precision: Precision) -> Self {
        InferenceOptions {
            precision,
            ..Default::default()
        }
    }

    /// Options that run exactly `path` (for tests and benchmarks; a path this CPU lacks falls
    /// back as [`InferenceOptions::resolve`] does), with `split_steps` from the environment.
    pub fn for_path(path: ComputePath) -> Self {
        let base = InferenceOptions {
            split_steps: Self::split_steps_from_env(),
            ..InferenceOptions::default()
        };
        match path {
            ComputePath::AmxBf16 => InferenceOptions {
                precision: Precision::Bf16,
                bf16_kernel: Some(Bf16Kernel::Amx),
                ..base
            },
            ComputePath::Avx512Bf16 => InferenceOptions {
                precision: Precision::Bf16,
                bf16_kernel: Some(Bf16Kernel::Avx512),
                ..base
            },
            ComputePath::Avx512F32 => base,
            ComputePath::Avx512F16Weights => InferenceOptions {
                weights: PackedPrecision::F16,
                ..base
            },
            ComputePath::CandleF32 => InferenceOptions {
                packed: false,
                ..base
            },
        }
    }

    /// `split_steps` as the environment sets it: false when `VLN_MODEL_NO_STEP_SPLIT` is set
    /// to anything but `0`.
    pub fn split_steps_from_env() -> bool {
        std::env::var("VLN_MODEL_NO_STEP_SPLIT")
            .ok()
            .filter(|v| !v.is_empty())
            .is_none_or(|v| v == "0")
    }

    /// Defaults, overridden by `VLN_MODEL_PLAIN_MATMUL`, `VLN_MODEL_NO_STEP_SPLIT`,
    /// `VLN_MODEL_F16_WEIGHTS`, `VLN_PRECISION` and `VLN_BF16_KERNEL` (an unknown value is
    /// logged and ignored; use
    /// [`InferenceOptions::try_from_env`] to get the error).
    pub fn from_env() -> Self {
        Self::try_from_env().unwrap_or_else(|e| {
            tracing::warn!("{e}; using f32");
            let mut o = Self::try_from_env_parts(false).unwrap_or_default();
            o.precision = Precision::F32;
            o
        })
    }

    /// [`InferenceOptions::from_env`], failing on an unknown `VLN_PRECISION` or
    /// `VLN_BF16_KERNEL`.
    pub fn try_from_env() -> Result<Self> {
        Self::try_from_env_parts(true)
    }

    fn try_from_env_parts(with_precision: bool) -> Result<Self> {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
        let on = |name: &str| var(name).is_some_and(|v| v != "0");
        let mut o = InferenceOptions {
            packed: !on("VLN_MODEL_PLAIN_MATMUL"),
            weights: if on("VLN_MODEL_F16_WEIGHTS") {
                PackedPrecision::F16
            } else {
                PackedPrecision::F32
            },
            split_steps: Self::split_steps_from_env(),
            ..Default::default()
        };
        if !with_precision {
            return Ok(o);
        }
        if let Some(p) = var("VLN_PRECISION") {
            o.precision = p.parse().map_err(|_| ModelError::InvalidInput {
                field: "VLN_PRECISION".into(),
                message: format!("expected f32, bf16 or auto, got {p:?}"),
            })?;
        }
        if let Some(k) = var("VLN_BF16_KERNEL") {
            o.bf16_kernel = Some(match k.trim().to_ascii_lowercase().as_str() {
                "amx" => Bf16Kernel::Amx,
                "avx512" => Bf16Kernel::Avx512,
                other => {
                    return Err(ModelError::InvalidInput {
                        field: "VLN_BF16_KERNEL".into(),
                        message: format!("expected amx or avx512, got {other:?}"),
                    })
                }
            });
        }
        Ok(o)
    }

    /// The kernel these options give on this CPU.
    pub fn resolve(&self) -> ComputePath {
        precision::resolve(
            CpuFeatures::get(),
            self.packed,
            self.precision,
            self.weights == PackedPrecision::F16,
            self.bf16_kernel,
        )
    }
}

/// A loaded GRVLN-BERT model for no-grad inference. `Send + Sync`: share it behind an `Arc`.
#[derive(Debug)]
pub struct Navigator {
    model: GrvlnBert,
    tensors: HashMap<String, Tensor>,
    config: ModelConfig,
    tokenizer: InstructionTokenizer,
    metadata: ModelMetadata,
    checksum: String,
    device: Device,
    compute: ComputePath,
    options: InferenceOptions,
}

/// The index of the first NaN or infinity in `values`, if any. Scans 64 values at a time with
/// no early exit inside a block, which the compiler vectorises (a plain `position` stops to
/// branch on every value): a step's 15 x 2048 candidate features are checked in microseconds.
pub fn first_non_finite(values: &[f32]) -> Option<usize> {
    const EXPONENT: u32 = 0x7f80_0000;
    let blocks = values.chunks(64);
    for (b, block) in blocks.enumerate() {
        let bad = block
            .iter()
            .fold(false, |bad, v| bad | (v.to_bits() & EXPONENT == EXPONENT));
        if bad {
            let i = block.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Some(b * 64 + i);
        }
    }
    None
}

fn check_finite(field: &str, values: &[f32]) -> Result<()> {
    match first_non_finite(values) {
        Some(index) => Err(ModelError::NonFinite {
            field: field.to_string(),
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

fn check_angle(field: &str, v: f32) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ModelError::InvalidInput {
            field: field.to_string(),
            message: format!("expected a finite angle in radians, got {v}"),
        })
    }
}

impl Navigator {
    /// Loads a model directory: `config.json`, `model.safetensors`, `tokenizer.json`,
    /// `metadata.json`, with [`InferenceOptions::from_env`].
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_with_options(dir, InferenceOptions::from_env())
    }

    /// [`Navigator::load`] with explicit options (e.g. the server's `--precision`).
    pub fn load_with_options(dir: &Path, options: InferenceOptions) -> Result<Self> {
        let config = ModelConfig::load(&dir.join(CONFIG_FILE))?;
        let tokenizer = InstructionTokenizer::from_file(
            &dir.join(TOKENIZER_FILE),
            config.max_instruction_tokens,
        )?;
        if tokenizer.vocab_size() > config.vocab_size {
            return Err(ModelError::Config(format!(
                "{}: tokenizer has {} tokens but the model's vocab_size is {}",
                dir.join(TOKENIZER_FILE).display(),
                tokenizer.vocab_size(),
                config.vocab_size
            )));
        }
        let metadata: ModelMetadata = weights::read_json(&dir.join(METADATA_FILE))?;
        let path = dir.join(WEIGHTS_FILE);
        let bytes = std::fs::read(&path).map_err(|e| ModelError::io(&path, e))?;
        let checksum = weights::sha256_hex(&bytes);
        let device = Device::Cpu;
        let tensors = weights::tensors_from_safetensors(&path, &bytes, &device)?;
        drop(bytes);
        Self::from_parts_with_options(config, tokenizer, metadata, tensors, checksum, options)
    }

    /// Builds a navigator from in-memory parts (`checksum` is reported as given), with
    /// [`InferenceOptions::from_env`].
    pub fn from_parts(
        config: ModelConfig,
        tokenizer: InstructionTokenizer,
        metadata: ModelMetadata,
        tensors: HashMap<String, Tensor>,
        checksum: String,
    ) -> Result<Self> {
        let options = InferenceOptions::from_env();
        Self::from_parts_with_options(config, tokenizer, metadata, tensors, checksum, options)
    }

    /// [`Navigator::from_parts`] with explicit options.
    pub fn from_parts_with_options(
        config: ModelConfig,
        tokenizer: InstructionTokenizer,
        metadata: ModelMetadata,
        tensors: HashMap<String, Tensor>,
        checksum: String,
        options: InferenceOptions,
    ) -> Result<Self> {
        let device = Device::Cpu;
        let mut model =
            weights::model_from_tensors(Path::new(WEIGHTS_FILE), &tensors, &config, &device)?;
        let compute = options.resolve();
        if let Some(packing) = compute.packing() {
            model.pack_for_inference(packing)?;
        }
        let f = CpuFeatures::get();
        tracing::info!(
            compute_path = compute.name(),
            precision = %options.precision,
            avx512f = f.avx512f,
            avx512bf16 = f.avx512bf16,
            amx_bf16 = f.amx_bf16,
            "dense-layer kernel chosen"
        );
        Ok(Navigator {
            compute,
            options,
            model,
            tensors,
            config,
            tokenizer,
            metadata,
            checksum,
            device,
        })
    }

    /// Writes the model to a directory (f32 weights); returns the new weights' sha256.
    pub fn save(&self, dir: &Path, precision: StoragePrecision) -> Result<String> {
        weights::save_model_dir(
            dir,
            &self.config,
            &self.tokenizer,
            &self.metadata,
            &self.tensors,
            precision,
        )
    }

    /// The bundled untrained default model, `<repo>/models/default`.
    pub fn bundled_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("..")
            .join("models")
            .join("default")
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &InstructionTokenizer {
        &self.tokenizer
    }

    /// The metadata.
    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    /// Hex sha256 of `model.safetensors`.
    pub fn checksum(&self) -> &str {
        &self.checksum
    }

    /// The dense-layer kernel in use: `amx-bf16`, `avx512-bf16`, `avx512-f32`, `avx512-f16w`
    /// or `candle-f32` (see [`ComputePath`]).
    pub fn compute_path(&self) -> &'static str {
        self.compute.name()
    }

    /// The dense-layer kernel in use.
    pub fn compute(&self) -> ComputePath {
        self.compute
    }

    /// The options the navigator was built with (the requested precision).
    pub fn options(&self) -> InferenceOptions {
        self.options
    }

    /// The underlying network (tensor-level API).
    pub fn model(&self) -> &GrvlnBert {
        &self.model
    }

    /// The named weights.
    pub fn tensors(&self) -> &HashMap<String, Tensor> {
        &self.tensors
    }

    /// Checks one tokenized instruction: `[CLS] word [SEP]` at least, at most
    /// `max_position_embeddings` ids, every id below the vocabulary size.
    fn check_token_ids(&self, token_ids: &[u32]) -> Result<()> {
        let n = token_ids.len();
        if n < 3 {
            return Err(ModelError::Shape {
                field: "token_ids".into(),
                expected: "at least 3 tokens ([CLS] word [SEP])".into(),
                got: format!("{n}"),
            });
        }
        if n > self.config.max_position_embeddings {
            return Err(ModelError::Shape {
                field: "token_ids".into(),
                expected: format!("at most {} tokens", self.config.max_position_embeddings),
                got: format!("{n}"),
            });
        }
        if let Some((i, id)) = token_ids
            .iter()
            .enumerate()
            .find(|(_, &id)| id as usize >= self.config.vocab_size)
        {
            return Err(ModelError::InvalidInput {
                field: format!("token_ids[{i}]"),
                message: format!(
                    "expected an id below vocab_size {}, got {id}",
                    self.config.vocab_size
                ),
            });
        }
        Ok(())
    }

    fn cache(&self, token_ids: &[u32], language: LanguageBatch) -> Result<InstructionCache> {
        let initial_state = language.initial_state.flatten_all()?.to_vec1::<f32>()?;
        Ok(InstructionCache {
            token_ids: token_ids.to_vec(),
            initial_state,
            hidden_size: self.config.hidden_size,
            layers: self.config.cached_layers(),
            language,
        })
    }

    /// Language pass over one tokenized instruction (`[CLS] .. [SEP]`): X, s_0 and every
    /// step layer's keys/values of X's language rows.
    pub fn encode_instruction(&self, token_ids: &[u32]) -> Result<InstructionCache> {
        on_compute_threads(self.language_work(token_ids.len()), || {
            self.check_token_ids(token_ids)?;
            self.encode_one(token_ids, true)
        })
    }

    /// [`Self::encode_instruction`] for ids the caller has already checked at its own boundary
    /// (at least `[CLS] word [SEP]`, at most `max_position_embeddings`, every id below the
    /// vocabulary size), so they are not checked a second time. Ids that would fail the check
    /// give an error from the tensor code, never undefined behaviour.
    pub fn encode_instruction_prevalidated(&self, token_ids: &[u32]) -> Result<InstructionCache> {
        on_compute_threads(self.language_work(token_ids.len()), || {
            self.encode_one(token_ids, true)
        })
    }

    /// One instruction's pass; `split` allows it to split its rows over two threads (not when
    /// it runs in a share beside other passes).
    fn encode_one(&self, token_ids: &[u32], split: bool) -> Result<InstructionCache> {
        let ids = Tensor::from_slice(token_ids, (1, token_ids.len()), &self.device)?;
        let language = self
            .model
            .encode_language_with(&ids, None, Mode::INFERENCE, split)?;
        self.cache(token_ids, language)
    }

    /// [`Self::encode_instruction`] for several instructions in one padded language pass (every
    /// dense layer multiplies all their rows as one matrix; padded positions are masked, so each
    /// cache equals the one-by-one result to rounding). Each returned cache holds its own
    /// instruction's rows only. Errors name the instruction (`batch[2].token_ids[5]`).
    pub fn encode_instructions(&self, batch: &[&[u32]]) -> Result<Vec<InstructionCache>> {
        let work = match batch {
            [one] => self.language_work(one.len()),
            _ => self.work(batch.iter().map(|ids| ids.len()).sum()),
        };
        on_compute_threads(work, || self.encode_batch(batch))
    }

    fn encode_batch(&self, batch: &[&[u32]]) -> Result<Vec<InstructionCache>> {
        for (i, ids) in batch.iter().enumerate() {
            self.check_token_ids(ids)
                .map_err(|e| e.in_field(&format!("batch[{i}].")))?;
        }
        match batch {
            [] => return Ok(Vec::new()),
            [one] => return Ok(vec![self.encode_one(one, true)?]), // checked above
            _ => {}
        }
        let threads = rayon::current_num_threads();
        if self.splits_encode_batch(threads) {
            // One share of the instructions per thread, each pass on its own: the threads meet
            // once, and every cache is its single pass's, bit for bit. A pass in a share does
            // not split its rows: the other thread is busy with its own share, so the halves
            // would run one after the other, each streaming every weight.
            return in_shares(batch, threads, |part| {
                part.iter().map(|ids| self.encode_one(ids, false)).collect()
            });
        }
        let t = batch.iter().map(|ids| ids.len()).max().unwrap_or(0);
        let (mut ids, mut valid) = (Vec::with_capacity(batch.len() * t), Vec::new());
        for b in batch {
            ids.extend(b.iter().copied().chain(std::iter::repeat_n(0, t - b.len())));
            valid.extend((0..t).map(|j| if j < b.len() { 1f32 } else { 0.0 }));
        }
        let dev = &self.device;
        let ids = Tensor::from_vec(ids, (batch.len(), t), dev)?;
        let valid = Tensor::from_vec(valid, (batch.len(), t), dev)?;
        let all = self
            .model
            .encode_language(&ids, Some(&valid), Mode::INFERENCE)?;
        batch
            .iter()
            .enumerate()
            .map(|(i, token_ids)| {
                let rows = token_ids.len() - 1;
                // Copies, not views: a view of one instruction would keep the whole batch's
                // storage alive for as long as its session lives.
                let kv = all
                    .kv
                    .iter()
                    .map(|l| {
                        Ok(crate::bert::LayerKv {
                            keys_t: l
                                .keys_t
                                .narrow(0, i, 1)?
                                .narrow(3, 0, rows)?
                                .force_contiguous()?,
                            values: l
                                .values
                                .narrow(0, i, 1)?
                                .narrow(2, 0, rows)?
                                .force_contiguous()?,
                        })
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                // The single pass's layout, so a session's bytes do not depend on whether its
                // pass was batched: X's rows are a view into one (rows + 1) x H storage whose
                // first row is s_0 (single-stream: X's [CLS] row; two-stream, whose s_0 is the
                // pooler's own vector, the row only keeps the storage's size), and the
                // validity mask a view into rows + 1 ones.
                let s0 = all.initial_state.narrow(0, i, 1)?;
                let x = Tensor::cat(
                    &[
                        &s0.unsqueeze(1)?,
                        &all.rows.narrow(0, i, 1)?.narrow(1, 0, rows)?,
                    ],
                    1,
                )?;
                let initial_state = match self.config.architecture {
                    Architecture::SingleStream => x.narrow(1, 0, 1)?.squeeze(1)?,
                    Architecture::TwoStream => s0.force_contiguous()?,
                };
                let valid_rows =
                    Tensor::ones((1, rows + 1), DType::F32, dev)?.narrow(1, 1, rows)?;
                let language = LanguageBatch {
                    rows: x.narrow(1, 1, rows)?,
                    mask: crate::bert::additive_mask(&valid_rows)?,
                    valid: valid_rows,
                    initial_state,
                    kv,
                };
                self.cache(token_ids, language)
            })
            .collect()
    }

    /// Checks one step input (field names like `candidates[3].feature`).
    pub fn validate_step_input(&self, input: &StepInput<'_>) -> Result<()> {
        let h = self.config.hidden_size;
        let d = self.config.visual_feature_size;
        let layers = self.config.cached_layers();
        if input.instruction.hidden_size != h || input.instruction.layers != layers {
            return Err(ModelError::InvalidInput {
                field: "instruction".into(),
                message: format!(
                    "cache was made by a different model (hidden {} x {} layers, expected {h} x {layers})",
                    input.instruction.hidden_size, input.instruction.layers
                ),
            });
        }
        if input.state.len() != h {
            return Err(ModelError::Shape {
                field: "state".into(),
                expected: format!("{h} floats (hidden size)"),
                got: format!("{}", input.state.len()),
            });
        }
        check_finite("state", input.state)?;
        check_angle("heading", input.heading)?;
        check_angle("elevation", input.elevation)?;
        for (j, c) in input.candidates.iter().enumerate() {
            // Named only on error: formatting it for every candidate of every step costs more
            // than the checks.
            let field = || format!("candidates[{j}].feature");
            if c.feature.len() != d {
                return Err(ModelError::Shape {
                    field: field(),
                    expected: format!("{d} floats (visual feature size)"),
                    got: format!("{}", c.feature.len()),
                });
            }
            if first_non_finite(c.feature).is_some() {
                check_finite(&field(), c.feature)?;
            }
            check_angle(&format!("candidates[{j}].heading"), c.heading)?;
            check_angle(&format!("candidates[{j}].elevation"), c.elevation)?;
        }
        Ok(())
    }

    /// One batched step over episodes with different instruction lengths and candidate counts.
    pub fn step(&self, batch: &[StepInput<'_>]) -> Result<Vec<StepOutput>> {
        on_compute_threads(self.step_work(batch), || {
            for (i, input) in batch.iter().enumerate() {
                self.validate_step_input(input)
                    .map_err(|e| e.in_field(&format!("batch[{i}].")))?;
            }
            self.step_batch_split(batch)
        })
    }

    /// [`Self::step`] for inputs the caller has already validated at its own boundary (what
    /// [`Self::validate_step_input`] checks: a cache of this model, H finite state floats,
    /// finite angles, D finite floats per candidate feature), so they are not checked a second
    /// time. An input that would fail validation gives an error from the tensor code or
    /// meaningless numbers, never undefined behaviour.
    pub fn step_prevalidated(&self, batch: &[StepInput<'_>]) -> Result<Vec<StepOutput>> {
        on_compute_threads(self.step_work(batch), || self.step_batch_split(batch))
    }

    /// [`Self::step_batch`], the batch cut into one share per thread of the pool where that
    /// pays ([`Self::splits_step`]): each share runs as one rayon task, its products' own
    /// loops then mostly on the thread that runs it, so the threads meet once per step instead
    /// of at every product, attention and LayerNorm.
    fn step_batch_split(&self, batch: &[StepInput<'_>]) -> Result<Vec<StepOutput>> {
        let threads = rayon::current_num_threads();
        if !self.splits_step(batch.len(), threads) {
            return self.step_batch(batch);
        }
        in_shares(batch, threads, |part| self.step_batch(part))
    }

    /// Whether a batched language pass (two or more instructions) on a pool of `threads` runs
    /// as one share of the instructions per thread, each instruction's pass on its own (as
    /// [`Self::splits_step`], without a batch floor: the padded batched pass runs its small
    /// products at a fraction of the step's rate).
    pub fn splits_encode_batch(&self, threads: usize) -> bool {
        self.options.split_steps && threads >= 2 && self.model.is_packed()
    }

    /// Whether a batched step of `batch` episodes on a pool of `threads` runs as one share per
    /// thread: from [`STEP_SPLIT_BATCH`] episodes, on two or more threads, on the packed
    /// kernels (whose every output row is the same sum whatever the batch holds, so the shares
    /// give the whole batch's probabilities bit for bit, the state to rounding; candle's
    /// matmul, the fallback, blocks by row count).
    pub fn splits_step(&self, batch: usize, threads: usize) -> bool {
        self.options.split_steps
            && batch >= STEP_SPLIT_BATCH
            && threads >= 2
            && self.model.is_packed()
    }

    fn step_batch(&self, batch: &[StepInput<'_>]) -> Result<Vec<StepOutput>> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let cfg = &self.config;
        let (h, d, a) = (
            cfg.hidden_size,
            cfg.visual_feature_size,
            cfg.angle_feature_size,
        );
        let b = batch.len();
        let mut state = Vec::with_capacity(b * h);
        let mut agent = Vec::with_capacity(b);
        for input in batch {
            state.extend_from_slice(input.state);
            agent.push((input.heading, input.elevation));
        }
        let dev = &self.device;
        let state = Tensor::from_vec(state, (b, h), dev)?;
        let agent_angle = angle_tensor(&agent, a, dev)?;
        let lists: Vec<&[CandidateInput<'_>]> = batch.iter().map(|x| x.candidates).collect();
        let (candidates, candidate_valid) = candidate_tensors(&lists, d, a, dev)?;
        let parts: Vec<&LanguageBatch> = batch.iter().map(|x| &x.instruction.language).collect();
        // On the CPU the fused step reads each episode's key/value cache in place.
        let in_place = dev.is_cpu();
        let language = if in_place {
            LanguageBatch::gather(&parts)?
        } else {
            LanguageBatch::concat(&parts)?
        };
        let out = self.model.step(
            &StepBatch {
                language: &language,
                language_parts: in_place.then_some(&parts[..]),
                state: &state,
                agent_angle: &agent_angle,
                candidates: &candidates,
                candidate_valid: &candidate_valid,
            },
            Mode::INFERENCE,
        )?;
        let logits = out.logits.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let probs = out.probabilities.to_vec2::<f32>()?;
        let states = out.state.to_vec2::<f32>()?;
        let lang_att = out.language_attention.to_vec2::<f32>()?;
        let mut results = Vec::with_capacity(b);
        for (i, input) in batch.iter().enumerate() {
            let k = input.candidates.len() + 1;
            let rows = input.instruction.num_tokens() - 1;
            let mut attention = Vec::with_capacity(rows + 1);
            attention.push(0.0);
            attention.extend_from_slice(&lang_att[i][..rows]);
            results.push(StepOutput {
                logits: logits[i][..k].to_vec(),
                probabilities: probs[i][..k].to_vec(),
                state: states[i].clone(),
                language_attention: attention,
            });
        }
        Ok(results)
    }
}

/// Below this much work (rows x hidden^2 of a call's dense layers) a call runs on one thread:
/// its products are too small for the other worker's wake-up at each parallel loop to pay. On
/// the 2-core development machine, quiet, the default model (hidden 192): a batch-1 step took
/// 0.74-0.80 ms on one thread against 0.86 ms on two, an 80-token language pass 2.07 against
/// 2.66-2.79 ms; from batch 8 (4.4 M) two threads were ahead (3% at 8, 32% at 32). bert-base
/// (hidden 768) is above it even at batch 1.
pub const SERIAL_WORK: usize = 4 << 20;

/// From this many episodes a batched step splits into one share per thread
/// ([`Navigator::splits_step`]).
pub const STEP_SPLIT_BATCH: usize = 8;

impl Navigator {
    /// The work measure of [`SERIAL_WORK`] for `rows` rows through the dense layers.
    fn work(&self, rows: usize) -> usize {
        rows.saturating_mul(self.config.hidden_size.pow(2))
    }

    /// The work measure of one instruction's language pass: where the pass splits
    /// ([`GrvlnBert::splits_language_pass`]), at least [`SERIAL_WORK`], so it runs on the
    /// shared pool and splits its rows over two of its threads (a pair of tasks per layer,
    /// each a fifth of a millisecond or more for the default model, where the products' own
    /// loops would each wake the other worker).
    fn language_work(&self, tokens: usize) -> usize {
        if self.model.splits_language_pass(tokens) {
            self.work(tokens).max(SERIAL_WORK)
        } else {
            self.work(tokens)
        }
    }

    /// The work of one batched step: every episode padded to the batch's candidates + STOP
    /// and the state row.
    fn step_work(&self, batch: &[StepInput<'_>]) -> usize {
        let cands = batch.iter().map(|i| i.candidates.len()).max().unwrap_or(0);
        self.work(batch.len() * (cands + 2))
    }
}

/// `f` over `items` cut into `threads` equal shares (the last may be shorter), one rayon task
/// each, the results in the items' order; the first share's error, if any.
fn in_shares<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&[T]) -> Result<Vec<R>> + Sync + Send,
) -> Result<Vec<R>> {
    let share = items.len().div_ceil(threads.max(1)).max(1);
    let parts: Vec<Result<Vec<R>>> = items.par_chunks(share).map(f).collect();
    let mut out = Vec::with_capacity(items.len());
    for part in parts {
        out.extend(part?);
    }
    Ok(out)
}

/// Runs `f` on one of rayon's compute threads (inline when the caller already is one). The
/// kernels' parallel loops then start from a worker, which shares its work with the other
/// workers as they steal it; called from any other thread, every loop of a pass would be
/// handed to the pool and waited for on its own, a sleep and a wake-up per product. A call
/// below [`SERIAL_WORK`] runs on a one-thread pool of the calling thread's own instead, so
/// its loops run in order on that one worker and wake no other.
fn on_compute_threads<R: Send>(work: usize, f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    if work < SERIAL_WORK && rayon::current_num_threads() > 1 {
        thread_local! {
            // One per calling thread (a server's compute threads each get their own), built on
            // first use; `None` if the OS refused the thread, and the shared pool is used.
            static SERIAL: Option<rayon::ThreadPool> = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(|_| "vln-serial".into())
                .build()
                .ok();
        }
        return SERIAL.with(|pool| match pool {
            Some(pool) => pool.install(f),
            None => rayon::scope(|_| f()),
        });
    }
    rayon::scope(|_| f())
}
