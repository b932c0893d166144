//! The adapter to the model crate: the only file of the server that names `vln_model`.
//! It loads the model, tokenizes and encodes instructions, and runs batched steps for the
//! compute threads; the rest of the server sees only its plain types. It also measures what
//! an encoded instruction holds, in bytes, from its tensors' storage (the session memory
//! budget counts these bytes).

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{CpuStorage, Storage, Tensor};

use vln_model::cpu_features::CpuFeatures;
use vln_model::kernels::PackedPrecision;
use vln_model::{
    Bf16Kernel, CandidateInput, InferenceOptions, InstructionCache, Navigator, Precision, StepInput,
};

use crate::batcher::StepBackend;
use crate::error::{Result, ServiceError};
use crate::step::{StepJob, StepResult};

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
    /// "single-stream" or "two-stream".
    pub architecture: String,
    /// What an encoded instruction holds, by its length.
    pub instruction_bytes: InstructionBytes,
}

/// The bytes an encoded instruction holds as a function of its length: `at_three_tokens +
/// per_token * (tokens - 3)`, measured at load from two encoded instructions (3 and 4 tokens),
/// so it follows the caches' real layout and dtype.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InstructionBytes {
    /// Bytes of the shortest instruction (`[CLS]`, one word, `[SEP]`).
    pub at_three_tokens: usize,
    /// Bytes per further token.
    pub per_token: usize,
}

impl InstructionBytes {
    /// Bytes for an instruction of `tokens` tokens (`[CLS]` and `[SEP]` included, at least 3).
    pub fn for_tokens(&self, tokens: usize) -> usize {
        self.at_three_tokens + self.per_token * tokens.saturating_sub(3)
    }
}

/// Bytes candle allocates per tensor besides its data: the tensor itself (the `Arc` of its id,
/// storage handle, layout, op and dtype); its shape and strides add 2 x 8 bytes per dimension
/// (counted separately). Measured with a counting allocator (`server/tests/session_memory.rs`
/// checks the whole session against it).
pub const TENSOR_HEADER_BYTES: usize = 176;
/// Bytes candle allocates per storage besides the data: the `Arc<RwLock<Storage>>`.
pub const STORAGE_HEADER_BYTES: usize = 40;

/// Bytes one encoded instruction holds: every distinct storage of its tensors (X's rows, the
/// masks, each layer's keys and values, and the storage behind s_0, which is a view into the
/// language pass's whole output X), the tensors' own headers, the token ids, s_0 as a vector and
/// the cache's struct with its `Arc`.
pub fn instruction_bytes(cache: &Instruction) -> usize {
    let language = cache.language();
    let mut tensors: Vec<&Tensor> = vec![
        &language.rows,
        &language.valid,
        &language.mask,
        &language.initial_state,
    ];
    for kv in &language.kv {
        tensors.push(&kv.keys_t);
        tensors.push(&kv.values);
    }
    let mut storages = HashSet::new();
    let mut bytes = 0;
    for t in tensors {
        bytes += TENSOR_HEADER_BYTES + 2 * std::mem::size_of::<usize>() * t.rank();
        let (storage, _) = t.storage_and_layout();
        if storages.insert(std::ptr::from_ref::<Storage>(&storage).addr()) {
            bytes += STORAGE_HEADER_BYTES + storage_bytes(&storage, t);
        }
    }
    bytes += language.kv.capacity() * 2 * std::mem::size_of::<Tensor>();
    // s_0 as a vector (H floats) and the token ids.
    let hidden = language.initial_state.elem_count();
    bytes += hidden * std::mem::size_of::<f32>() + std::mem::size_of_val(cache.token_ids());
    // The struct in its Arc (strong and weak counts).
    bytes + std::mem::size_of::<Instruction>() + 2 * std::mem::size_of::<usize>()
}

/// The bytes allocated for a storage's data.
fn storage_bytes(storage: &Storage, t: &Tensor) -> usize {
    fn cap<T>(v: &Vec<T>) -> usize {
        v.capacity() * std::mem::size_of::<T>()
    }
    match storage {
        Storage::Cpu(s) => match s {
            CpuStorage::U8(v)
            | CpuStorage::F6E2M3(v)
            | CpuStorage::F6E3M2(v)
            | CpuStorage::F4(v)
            | CpuStorage::F8E8M0(v) => cap(v),
            CpuStorage::U32(v) => cap(v),
            CpuStorage::I16(v) => cap(v),
            CpuStorage::I32(v) => cap(v),
            CpuStorage::I64(v) => cap(v),
            CpuStorage::BF16(v) => cap(v),
            CpuStorage::F16(v) => cap(v),
            CpuStorage::F32(v) => cap(v),
            CpuStorage::F64(v) => cap(v),
            CpuStorage::F8E4M3(v) => cap(v),
        },
        // Not on this CPU build; the tensor's own size is the best estimate.
        _ => t.elem_count() * t.dtype().size_in_bytes(),
    }
}

/// How the model runs its dense layers: the server's model flags (`--precision`,
/// `--plain-matmul`, `--f16-weights`, `--bf16-kernel`, `--disable-cpu-features`), passed to the
/// model crate explicitly.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelOptions {
    /// `f32`, `bf16` or `auto`.
    pub precision: String,
    /// The model crate's plain candle matmuls instead of its packed AVX-512 kernels.
    pub plain_matmul: bool,
    /// f16 weights in the packed f32 kernel (f32 arithmetic).
    pub f16_weights: bool,
    /// Forces one bf16 kernel, `amx` or `avx512` (falling back where it is missing).
    pub bf16_kernel: Option<String>,
    /// CPU features to hide from the kernels (`amx`, `avx512bf16`, `avx512f`); empty: hide none
    /// (or what the model crate's environment says, when nothing was detected yet).
    pub disable_cpu_features: Vec<String>,
}

impl Default for ModelOptions {
    fn default() -> Self {
        Self {
            precision: "auto".into(),
            plain_matmul: false,
            f16_weights: false,
            bf16_kernel: None,
            disable_cpu_features: Vec::new(),
        }
    }
}

impl ModelOptions {
    /// The model crate's options; hides the CPU features first (process-wide, before the
    /// first model is built).
    fn inference(&self) -> std::result::Result<InferenceOptions, String> {
        if !self.disable_cpu_features.is_empty() {
            let list = self.disable_cpu_features.join(",");
            CpuFeatures::init_hiding(&list).map_err(|in_use| {
                format!(
                    "--disable-cpu-features {list}: this process already chose its CPU features \
                     ({in_use:?}); hide them before the first model is loaded"
                )
            })?;
        }
        let precision: Precision = self
            .precision
            .parse()
            .map_err(|e| format!("precision: expected f32, bf16 or auto: {e}"))?;
        let bf16_kernel = match self.bf16_kernel.as_deref() {
            None => None,
            Some("amx") => Some(Bf16Kernel::Amx),
            Some("avx512") => Some(Bf16Kernel::Avx512),
            Some(other) => {
                return Err(format!(
                    "--bf16-kernel: expected amx or avx512, got {other:?}"
                ))
            }
        };
        Ok(InferenceOptions {
            packed: !self.plain_matmul,
            weights: if self.f16_weights {
                PackedPrecision::F16
            } else {
                PackedPrecision::F32
            },
            precision,
            bf16_kernel,
            split_steps: InferenceOptions::split_steps_from_env(),
        })
    }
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
pub type Encoded = crate::step::Encoded<Instruction>;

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

    /// Loads the model in `dir`; `precision` is "f32", "bf16" or "auto"; the other knobs come
    /// from the model crate's environment (for tests and benchmarks).
    pub fn load_with_precision(dir: &Path, precision: &str) -> std::result::Result<Self, String> {
        let precision: Precision = precision
            .parse()
            .map_err(|e| format!("precision: expected f32, bf16 or auto: {e}"))?;
        let options = InferenceOptions {
            precision,
            ..InferenceOptions::from_env()
        };
        Self::load_inference(dir, options)
    }

    /// Loads the model in `dir` with the server's model options.
    pub fn load_with_options(
        dir: &Path,
        options: &ModelOptions,
    ) -> std::result::Result<Self, String> {
        Self::load_inference(dir, options.inference()?)
    }

    fn load_inference(dir: &Path, options: InferenceOptions) -> std::result::Result<Self, String> {
        let precision = options.precision;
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
            architecture: cfg.architecture.name().to_string(),
            instruction_bytes: InstructionBytes {
                at_three_tokens: 0,
                per_token: 0,
            },
        };
        let cls = tokenizer.token_to_id("[CLS]");
        let sep = tokenizer.token_to_id("[SEP]");
        let mut backend = Self {
            navigator,
            description,
            cls,
            sep,
        };
        backend.description.instruction_bytes = backend
            .measure_instruction_bytes()
            .map_err(|e| format!("measuring the instruction cache of {}: {e}", dir.display()))?;
        Ok(backend)
    }

    /// Encodes two short instructions (3 and 4 tokens) and derives from them the bytes of an
    /// encoded instruction by its length.
    fn measure_instruction_bytes(&self) -> std::result::Result<InstructionBytes, String> {
        let bytes = |n: usize| -> std::result::Result<usize, String> {
            let cache = self
                .navigator
                .encode_instruction(&vec![0u32; n])
                .map_err(|e| e.to_string())?;
            Ok(instruction_bytes(&cache))
        };
        let (three, four) = (bytes(3)?, bytes(4)?);
        let per_token = four.checked_sub(three).ok_or_else(|| {
            format!("a 4-token instruction holds {four} bytes, fewer than a 3-token one ({three})")
        })?;
        Ok(InstructionBytes {
            at_three_tokens: three,
            per_token,
        })
    }

    /// The bytes an instruction of `tokens` tokens will hold once encoded.
    pub fn instruction_bytes_for(&self, tokens: usize) -> usize {
        self.description.instruction_bytes.for_tokens(tokens)
    }

    /// The bytes a session with an instruction of `tokens` tokens holds in its instruction and
    /// its state s_t (the session store adds its bookkeeping): what a new session reserves
    /// before its language pass.
    pub fn session_bytes_for(&self, tokens: usize) -> usize {
        self.instruction_bytes_for(tokens)
            + self.description.hidden_size * std::mem::size_of::<f32>()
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
}

fn strip_field(message: &str, field: &str) -> String {
    message
        .strip_prefix(&format!("{field}: "))
        .unwrap_or(message)
        .to_string()
}

/// The compute engine's entrance to the model. Its inputs were checked once, at the request
/// (the observation by [`crate::validate::observation`], the token ids by
/// [`Backend::tokenize`] or [`Backend::check_token_ids`], a rebuilt session's by the failover
/// checks), so the model is asked not to check them again.
impl StepBackend for Backend {
    type Instruction = Instruction;

    fn step_batch(&self, jobs: &[&StepJob<Instruction>]) -> Result<Vec<StepResult>> {
        let candidates: Vec<Vec<CandidateInput<'_>>> = jobs
            .iter()
            .map(|job| {
                let obs = &job.observation;
                obs.candidates()
                    .iter()
                    .map(|c| CandidateInput {
                        feature: obs.view(c.view_index),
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
                heading: job.observation.heading(),
                elevation: job.observation.elevation(),
                candidates: cands,
            })
            .collect();
        let outputs = self
            .navigator
            .step_prevalidated(&inputs)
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

    /// The language pass (costly: the compute threads run it, never the reactor).
    fn encode(&self, ids: &[u32]) -> Result<Encoded> {
        let cache = self
            .navigator
            .encode_instruction_prevalidated(ids)
            .map_err(|e| ServiceError::invalid("token_ids", e.to_string()))?;
        Ok(encoded(cache))
    }

    /// Several language passes as one padded call (each cache equals its single pass to
    /// rounding: the model's `encode_instructions`).
    fn encode_batch(&self, batch: &[&[u32]]) -> Result<Vec<Encoded>> {
        let caches = self
            .navigator
            .encode_instructions(batch)
            .map_err(|e| ServiceError::invalid("token_ids", e.to_string()))?;
        Ok(caches.into_iter().map(encoded).collect())
    }
}

/// What a session keeps of one language pass.
fn encoded(cache: InstructionCache) -> Encoded {
    let initial_state = cache.initial_state();
    let memory_bytes = instruction_bytes(&cache);
    Encoded {
        instruction: Arc::new(cache),
        initial_state,
        memory_bytes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_bytes(t: &Tensor) -> usize {
        t.elem_count() * t.dtype().size_in_bytes()
    }

    /// The bytes of the storage behind a tensor (all of it, also for a view).
    fn storage_of(t: &Tensor) -> usize {
        let (storage, _) = t.storage_and_layout();
        storage_bytes(&storage, t)
    }

    #[test]
    fn the_accounting_is_the_tensors_sizes_and_the_readme_formula() {
        let backend = Backend::load_with_precision(&bundled_model_dir(), "f32").unwrap();
        let d = backend.description().clone();
        let (h, l) = (d.hidden_size, d.num_layers);
        let probe = backend.tokenize("go").unwrap();
        let (cls, sep) = (probe.ids[0], probe.ids[probe.ids.len() - 1]);
        for t in [3, 4, 5, 12, 33, d.max_tokens] {
            let mut ids = vec![cls];
            ids.extend((0..t - 2).map(|i| 1 + (i as u32 * 5) % (d.vocab_size as u32 - 1)));
            ids.push(sep);
            let encoded = backend.encode(&ids).unwrap();
            // What a new session reserves before its language pass is what it then holds.
            assert_eq!(
                backend.instruction_bytes_for(t),
                encoded.memory_bytes,
                "{t} tokens"
            );
            let language = encoded.instruction.language();
            assert_eq!(language.kv.len(), l);
            // The tensors' own sizes: every layer's keys and values of the t - 1 language
            // rows, X's rows, the two masks.
            let kv: usize = language
                .kv
                .iter()
                .map(|kv| f32_bytes(&kv.keys_t) + f32_bytes(&kv.values))
                .sum();
            assert_eq!(kv, 4 * 2 * l * (t - 1) * h, "{t} tokens");
            assert_eq!(f32_bytes(&language.rows), 4 * (t - 1) * h);
            // X's rows and s_0 are views into the language pass's whole output X (t rows):
            // one storage of t x H floats, held once. The validity mask is a view of a
            // t-long vector of ones; the additive mask has its own t - 1 floats.
            assert_eq!(storage_of(&language.rows), 4 * t * h, "X behind the rows");
            assert_eq!(
                storage_of(&language.initial_state),
                4 * t * h,
                "X behind s_0"
            );
            assert_eq!(storage_of(&language.valid), 4 * t);
            assert_eq!(storage_of(&language.mask), 4 * (t - 1));
            for kv in &language.kv {
                assert_eq!(storage_of(&kv.keys_t), f32_bytes(&kv.keys_t));
                assert_eq!(storage_of(&kv.values), f32_bytes(&kv.values));
            }
            // The README's formula: 4 x (X + keys and values + masks + s_0 as a vector) + the
            // token ids, plus candle's headers and the cache's own struct.
            let data = 4 * (t * h + 2 * l * (t - 1) * h + t + (t - 1) + h) + 4 * t;
            let tensors = 4 + 2 * l; // rows, valid, mask, s_0, keys and values per layer
            let storages = 3 + 2 * l; // X, the ones, the mask, keys and values per layer
            let ranks = 3 + 2 + 4 + 2 + 2 * l * 4;
            let headers = tensors * TENSOR_HEADER_BYTES
                + storages * STORAGE_HEADER_BYTES
                + 16 * ranks
                + language.kv.capacity() * 2 * std::mem::size_of::<Tensor>()
                + std::mem::size_of::<Instruction>()
                + 16;
            assert_eq!(
                encoded.memory_bytes,
                data + headers,
                "{t} tokens: the cache's layout changed; update the formula here and in \
                 server/README.md (sizing)"
            );
            assert!(headers < 300 * (2 * l + 4), "{headers} bytes of headers");
        }
    }

    #[test]
    fn a_batched_language_pass_equals_the_single_passes() {
        let backend = Backend::load_with_precision(&bundled_model_dir(), "f32").unwrap();
        let max = backend.description().max_tokens;
        // [CLS] words [SEP] of three lengths, the longest the model's maximum.
        let instr = |n: usize, salt: u32| -> Vec<u32> {
            let mut ids = vec![101];
            ids.extend((0..n - 2).map(|i| 1000 + (i as u32 * 37 + salt) % 5000));
            ids.push(102);
            ids
        };
        let batch = [instr(7, 1), instr(max, 2), instr(20, 3)];
        let refs: Vec<&[u32]> = batch.iter().map(Vec::as_slice).collect();
        let batched = backend.encode_batch(&refs).unwrap();
        assert_eq!(batched.len(), 3);
        let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        for (ids, b) in batch.iter().zip(&batched) {
            let one = backend.encode(ids).unwrap();
            let n = ids.len();
            let close = |x: &[f32], y: &[f32], what: &str| {
                assert_eq!(x.len(), y.len(), "{n} tokens: {what}");
                let worst = x
                    .iter()
                    .zip(y)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(worst < 1e-4, "{n} tokens: {what} differs by {worst}");
            };
            close(&b.initial_state, &one.initial_state, "s_0");
            let (lb, lo) = (b.instruction.language(), one.instruction.language());
            close(&flat(&lb.rows), &flat(&lo.rows), "X's rows");
            for (kb, ko) in lb.kv.iter().zip(&lo.kv) {
                close(&flat(&kb.keys_t), &flat(&ko.keys_t), "keys");
                close(&flat(&kb.values), &flat(&ko.values), "values");
            }
            // The sessions' reservations are sized by the single pass's layout: a batched
            // cache holds the same bytes (its own rows only, not the batch's storage).
            assert!(
                b.memory_bytes == one.memory_bytes,
                "{n} tokens: batched {} bytes, single {}",
                b.memory_bytes,
                one.memory_bytes
            );
        }
    }

    #[test]
    fn the_size_estimate_follows_the_precision() {
        // Whatever dtype the caches are kept in (bf16 caches would halve them), the estimate
        // is measured from encoded instructions, so it equals what a session holds.
        for precision in ["f32", "bf16"] {
            let backend = Backend::load_with_precision(&bundled_model_dir(), precision).unwrap();
            let d = backend.description();
            let ids: Vec<u32> = vec![0; d.max_tokens];
            let encoded = backend.encode(&ids).unwrap();
            assert_eq!(
                backend.instruction_bytes_for(d.max_tokens),
                encoded.memory_bytes,
                "{precision}"
            );
        }
    }
}
