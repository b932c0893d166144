//! GRVLN-BERT (gated recurrent VLN-BERT) for Vision-and-Language Navigation, on candle.
//!
//! * The instruction is encoded once per episode ([`Navigator::encode_instruction`]); every
//!   layer's key/value projections of its language rows are cached with the episode
//!   ([`InstructionCache`]), so a step only computes the state and candidate rows.
//! * [`Navigator::step`] runs one batched step over many episodes with different instruction
//!   lengths and candidate counts (padding and masks inside the batch).
//! * The state update is `gru` (GRVLN-BERT), `direct` (Recurrent VLN-BERT) or `none`
//!   ([`StateUpdate`]).
//!
//! The tensor-level network ([`GrvlnBert`], [`LanguageBatch`], [`StepBatch`]) is public and
//! differentiable: build it over a `VarMap`-backed `VarBuilder` and run it with [`Mode::TRAIN`]
//! to train; [`Navigator`] wraps the same code with [`Mode::INFERENCE`].

pub mod activation;
pub mod allocator;
pub mod attention;
mod awake;
pub mod bert;
pub mod checkpoint_file;
pub mod config;
pub mod cpu_features;
pub mod error;
pub mod fuzzing;
mod heads;
pub mod hf;
pub mod import;
pub mod kernels;
mod language_kv;
pub mod model;
pub mod navigator;
pub mod nn;
mod pooling;
pub mod precision;
pub mod state;
pub mod tokenizer;
pub mod two_stream;
pub mod weights;

pub use config::{Architecture, ModelConfig, StateUpdate};
pub use error::{ModelError, Result};
pub use kernels::Bf16Kernel;
pub use model::{GrvlnBert, LanguageBatch, StepBatch, StepBatchOutput};
pub use navigator::{
    CandidateInput, InferenceOptions, InstructionCache, Navigator, StepInput, StepOutput,
    STEP_SPLIT_BATCH,
};
pub use nn::{angle_feature, Mode};
pub use precision::{ComputePath, Precision};
pub use tokenizer::{InstructionTokenizer, Tokenized};
pub use weights::{ModelMetadata, StoragePrecision};
