//! `vln-model`: write a randomly initialised model directory, or import a Recurrent VLN-BERT
//! state_dict.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use vln_model::weights::{random_tensors, save_model_dir, StoragePrecision};
use vln_model::{InstructionTokenizer, ModelConfig, ModelMetadata, Navigator, StateUpdate};

/// GRVLN-BERT model tools.
#[derive(Parser)]
#[command(name = "vln-model", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Precision {
    F32,
    F16,
}

impl From<Precision> for StoragePrecision {
    fn from(p: Precision) -> Self {
        match p {
            Precision::F32 => StoragePrecision::F32,
            Precision::F16 => StoragePrecision::F16,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum Update {
    Gru,
    Direct,
    None,
}

impl From<Update> for StateUpdate {
    fn from(u: Update) -> Self {
        match u {
            Update::Gru => StateUpdate::Gru,
            Update::Direct => StateUpdate::Direct,
            Update::None => StateUpdate::None,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Write a randomly initialised (untrained) model directory.
    Init {
        /// Output directory (created).
        #[arg(long, env = "VLN_MODEL_OUT")]
        out: PathBuf,
        /// Model configuration JSON (default: the compact bundled configuration).
        #[arg(long, env = "VLN_MODEL_CONFIG")]
        config: Option<PathBuf>,
        /// Random seed.
        #[arg(long, env = "VLN_MODEL_SEED", default_value_t = 0)]
        seed: u64,
        /// Initialise the language stream from a Hugging Face BERT directory (config.json,
        /// model.safetensors, tokenizer.json); its shapes override the configuration's.
        #[arg(long, env = "VLN_MODEL_INIT_LANGUAGE")]
        init_language: Option<PathBuf>,
        /// BERT vocabulary (vocab.txt or .txt.gz) for the tokenizer (default: the repository's
        /// bert-base-uncased vocabulary); ignored with --init-language.
        #[arg(long, env = "VLN_MODEL_VOCAB")]
        vocab: Option<PathBuf>,
        /// Storage precision of model.safetensors (always computed in f32).
        #[arg(long, value_enum, default_value = "f32")]
        precision: Precision,
        /// Model name written to metadata.json.
        #[arg(long, default_value = "grvln-bert")]
        name: String,
        /// Model version written to metadata.json.
        #[arg(long, default_value = "0.1.0")]
        model_version: String,
    },
    /// Import a published Recurrent VLN-BERT (OSCAR) state_dict (.pth or .safetensors).
    ImportRecurrentVlnbert {
        /// The state_dict file.
        #[arg(long)]
        state_dict: PathBuf,
        /// Output model directory (created).
        #[arg(long)]
        out: PathBuf,
        /// State update of the imported model; `gru` needs `state_gru.*` tensors.
        #[arg(long, value_enum, default_value = "direct")]
        state_update: Update,
        /// Attention heads (cannot be inferred from shapes).
        #[arg(long, default_value_t = 12)]
        heads: usize,
        /// BERT vocabulary for the tokenizer (default: the repository's bert-base-uncased).
        #[arg(long)]
        vocab: Option<PathBuf>,
        /// Storage precision of model.safetensors.
        #[arg(long, value_enum, default_value = "f32")]
        precision: Precision,
    },
}

fn default_vocab() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/r2r/bert-base-uncased-vocab.txt.gz")
}

fn metadata(name: &str, version: &str, trained: bool, extra: serde_json::Value) -> ModelMetadata {
    ModelMetadata {
        name: name.to_string(),
        version: version.to_string(),
        trained,
        extra: extra.as_object().cloned().unwrap_or_default(),
    }
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Init {
            out,
            config,
            seed,
            init_language,
            vocab,
            precision,
            name,
            model_version,
        } => {
            let base = match &config {
                Some(p) => ModelConfig::load(p)?,
                None => ModelConfig::default(),
            };
            let (cfg, tokenizer) = match &init_language {
                Some(dir) => {
                    let cfg = vln_model::hf::language_config(dir, &base)?;
                    let tok = InstructionTokenizer::from_file(
                        &dir.join("tokenizer.json"),
                        cfg.max_instruction_tokens,
                    )?;
                    (cfg, tok)
                }
                None => {
                    let vocab = vocab.unwrap_or_else(default_vocab);
                    let tok = InstructionTokenizer::from_vocab(&vocab, base.max_instruction_tokens)
                        .with_context(|| {
                            format!("building the tokenizer from {}", vocab.display())
                        })?;
                    (base, tok)
                }
            };
            if tokenizer.vocab_size() > cfg.vocab_size {
                bail!(
                    "tokenizer has {} tokens but vocab_size is {}",
                    tokenizer.vocab_size(),
                    cfg.vocab_size
                );
            }
            let mut tensors = random_tensors(&cfg, seed, precision.into())?;
            let mut source = serde_json::json!({ "seed": seed, "initialisation": "random" });
            if let Some(dir) = &init_language {
                let hf = vln_model::hf::load_language_tensors(dir, &candle_core::Device::Cpu)?;
                let replaced = vln_model::hf::init_language(
                    &mut tensors,
                    &hf,
                    &dir.join("model.safetensors"),
                )?;
                source["initialisation"] = format!(
                    "language stream ({} tensors) from a pre-trained BERT, the rest random",
                    replaced.len()
                )
                .into();
            }
            let meta = metadata(&name, &model_version, false, source);
            let sum = save_model_dir(&out, &cfg, &tokenizer, &meta, &tensors, precision.into())?;
            // Check that the directory loads.
            let nav =
                Navigator::load(&out).with_context(|| format!("reloading {}", out.display()))?;
            println!(
                "wrote {} (hidden {}, {} layers, {} heads, state update {:?}), sha256 {sum}",
                out.display(),
                nav.config().hidden_size,
                nav.config().num_hidden_layers,
                nav.config().num_attention_heads,
                nav.config().state_update
            );
        }
        Command::ImportRecurrentVlnbert {
            state_dict,
            out,
            state_update,
            heads,
            vocab,
            precision,
        } => {
            let (cfg, tensors, report) = vln_model::import::import_recurrent_vlnbert(
                &state_dict,
                state_update.into(),
                heads,
            )?;
            let vocab = vocab.unwrap_or_else(default_vocab);
            let tokenizer = InstructionTokenizer::from_vocab(&vocab, cfg.max_instruction_tokens)?;
            let meta = metadata(
                "recurrent-vln-bert",
                "imported",
                true,
                serde_json::json!({
                    "imported_from": state_dict.file_name().map(|s| s.to_string_lossy().to_string()),
                    "randomly_initialised": report.initialised,
                }),
            );
            let sum = save_model_dir(&out, &cfg, &tokenizer, &meta, &tensors, precision.into())?;
            Navigator::load(&out).with_context(|| format!("reloading {}", out.display()))?;
            println!(
                "imported {} tensors (hidden {}, {} layers, D {}, state update {:?}) into {}, sha256 {sum}",
                report.imported.len(),
                cfg.hidden_size,
                cfg.num_hidden_layers,
                cfg.visual_feature_size,
                cfg.state_update,
                out.display()
            );
            if !report.initialised.is_empty() {
                println!("initialised randomly: {}", report.initialised.join(", "));
            }
            if !report.unused.is_empty() {
                println!("ignored: {}", report.unused.join(", "));
            }
        }
    }
    Ok(())
}
