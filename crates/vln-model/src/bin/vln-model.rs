//! `vln-model`: write a randomly initialised model directory, or import a Recurrent VLN-BERT
//! state_dict.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use vln_model::weights::{random_tensors, save_model_dir, StoragePrecision};
use vln_model::{
    Architecture, InstructionTokenizer, ModelConfig, ModelMetadata, Navigator, StateUpdate,
};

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

/// The backbone (`config.json`'s `architecture`).
#[derive(Clone, Copy, ValueEnum)]
enum Arch {
    /// Recurrent VLN-BERT's OSCAR variant: one BERT stack for language and steps.
    SingleStream,
    /// Recurrent VLN-BERT's PREVALENT variant: language layers, then cross-modal layers.
    TwoStream,
}

impl From<Arch> for Architecture {
    fn from(a: Arch) -> Self {
        match a {
            Arch::SingleStream => Architecture::SingleStream,
            Arch::TwoStream => Architecture::TwoStream,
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
        /// Backbone; overrides the configuration's `architecture` (two-stream without
        /// --config: the PREVALENT size, 9 language + 4 cross-modal layers at hidden 768).
        #[arg(long, value_enum)]
        architecture: Option<Arch>,
        /// Initialise a two-stream model's backbone from PREVALENT's pre-trained weights
        /// (upstream's `pytorch_model.bin`: `bert.`-prefixed names; any torch.save or
        /// safetensors file).
        #[arg(long, env = "VLN_MODEL_INIT_PREVALENT")]
        init_prevalent: Option<PathBuf>,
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
    /// Import a published Recurrent VLN-BERT navigator, single-stream (OSCAR) or two-stream
    /// (PREVALENT): a safetensors file or any torch.save file (zip or legacy, any extension or
    /// none), holding a state_dict, a dict with `state_dict`, or upstream's agent checkpoint
    /// (`vln_bert.state_dict`, plus its critic).
    ImportRecurrentVlnbert {
        /// The checkpoint file (e.g. upstream's `snap/<name>/state_dict/best_val_unseen`).
        #[arg(long)]
        state_dict: PathBuf,
        /// Backbone of the checkpoint (default: detected from the tensor names).
        #[arg(long, value_enum)]
        architecture: Option<Arch>,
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
            architecture,
            init_prevalent,
            init_language,
            vocab,
            precision,
            name,
            model_version,
        } => {
            let mut base = match (&config, architecture.map(Architecture::from)) {
                (Some(p), _) => ModelConfig::load(p)?,
                (None, Some(Architecture::TwoStream)) => ModelConfig::prevalent(),
                (None, _) => ModelConfig::default(),
            };
            if let Some(a) = architecture {
                base.architecture = a.into();
            }
            if init_prevalent.is_some() && base.architecture != Architecture::TwoStream {
                bail!("--init-prevalent needs a two-stream model (--architecture two-stream)");
            }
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
            if let Some(file) = &init_prevalent {
                let report = vln_model::import::init_prevalent(&mut tensors, &cfg, file)?;
                source["initialisation"] = format!(
                    "two-stream backbone ({} tensors) from PREVALENT's pre-trained weights, the rest random",
                    report.replaced.len()
                )
                .into();
                println!(
                    "initialised {} backbone tensors from {}",
                    report.replaced.len(),
                    file.display()
                );
                if !report.ignored.is_empty() {
                    println!("ignored: {}", report.ignored.join(", "));
                }
            }
            let meta = metadata(&name, &model_version, false, source);
            let sum = save_model_dir(&out, &cfg, &tokenizer, &meta, &tensors, precision.into())?;
            // Check that the directory loads.
            let nav =
                Navigator::load(&out).with_context(|| format!("reloading {}", out.display()))?;
            println!(
                "wrote {} ({}, hidden {}, {} layers, {} heads, state update {:?}), sha256 {sum}",
                out.display(),
                nav.config().architecture,
                nav.config().hidden_size,
                nav.config().num_hidden_layers,
                nav.config().num_attention_heads,
                nav.config().state_update
            );
        }
        Command::ImportRecurrentVlnbert {
            state_dict,
            architecture,
            out,
            state_update,
            heads,
            vocab,
            precision,
        } => {
            let (cfg, tensors, report) = vln_model::import::import_recurrent_vlnbert(
                &state_dict,
                architecture.map(Into::into),
                state_update.into(),
                heads,
            )?;
            println!(
                "read {} ({}, {}); architecture {} ({})",
                state_dict.display(),
                report.format,
                report.layout,
                report.architecture,
                if report.detected {
                    "detected from the names"
                } else {
                    "given by --architecture"
                }
            );
            let vocab = vocab.unwrap_or_else(default_vocab);
            let tokenizer = InstructionTokenizer::from_vocab(&vocab, cfg.max_instruction_tokens)?;
            let meta = metadata(
                "recurrent-vln-bert",
                "imported",
                true,
                serde_json::json!({
                    "imported_from": state_dict.file_name().map(|s| s.to_string_lossy().to_string()),
                    "architecture": report.architecture.name(),
                    "randomly_initialised": report.initialised,
                }),
            );
            let sum = save_model_dir(&out, &cfg, &tokenizer, &meta, &tensors, precision.into())?;
            Navigator::load(&out).with_context(|| format!("reloading {}", out.display()))?;
            println!(
                "imported {} tensors (hidden {}, {} language layers, {} step layers, D {}, state update {:?}) into {}, sha256 {sum}",
                report.imported.len(),
                cfg.hidden_size,
                cfg.num_hidden_layers,
                cfg.step_layers(),
                cfg.visual_feature_size,
                cfg.state_update,
                out.display()
            );
            if !report.initialised.is_empty() {
                println!("initialised randomly: {}", report.initialised.join(", "));
            }
            if !report.unused.is_empty() {
                println!("ignored ({}):", report.unused.len());
                for u in &report.unused {
                    println!("  {u}");
                }
            }
        }
    }
    Ok(())
}
