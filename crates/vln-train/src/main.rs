//! `vln-train`: train GRVLN-BERT (imitation, PPO/A2C, or both) and evaluate checkpoints.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use vln_model::{
    Architecture, InstructionTokenizer, ModelConfig, Navigator, StateUpdate, StoragePrecision,
};
use vln_train::checkpoint::load_checkpoint;
use vln_train::curves::{plot_png, read_jsonl, write_csv};
use vln_train::data::{default_tokenizer, DataSource, Dataset};
use vln_train::eval::{evaluate_on, format_summary, EvalOptions};
use vln_train::parallel::Workers;
use vln_train::trainer::{prepare, train, write_evaluations, Init, RunOptions};
use vln_train::{Algorithm, Feedback, Schedule, TrainConfig, TrainMode};

/// Train GRVLN-BERT on R2R-format episodes with panorama features, and evaluate checkpoints.
#[derive(Debug, Parser)]
#[command(name = "vln-train", version, about)]
struct Cli {
    /// Data-parallel workers: each training batch (and each evaluation) is split over this many
    /// threads, the gradients summed in a fixed order (reproducible bit for bit for a given
    /// number; 1 is the sequential loop). The compute kernels then run single-threaded inside
    /// each worker (RAYON_NUM_THREADS=1 unless it is set).
    #[arg(long, global = true, env = "VLN_TRAIN_THREADS", default_value_t = 1)]
    threads: usize,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train a model; the best checkpoint (by val_seen SPL; val_unseen is evaluated once, for
    /// it, at the end) is a model directory the server loads.
    Train(Box<TrainArgs>),
    /// Evaluate a model directory on a split: TL NE OSR SR SPL nDTW SDTW, trajectories as JSON.
    Eval(EvalArgs),
    /// Compare two model directories on the same episodes of a split: each metric's mean for
    /// both, the mean of the per-episode differences and its paired standard error.
    Compare(CompareArgs),
    /// Average the weights of model directories of one configuration (uniform mean, in the
    /// order given) into a new model directory: stochastic weight averaging over a run's
    /// checkpoints, or a soup of fine-tunes from one start.
    Average(AverageArgs),
    /// Print a Markdown table of finished runs (their evaluations.json and speed.json): the
    /// training cost per 1000 episodes, SR/SPL on val_seen, TL/NE/OSR/SR/SPL on val_unseen and SR
    /// on the history-dependent episodes, each as mean ± standard error.
    Table {
        /// Run folders.
        run_dirs: Vec<PathBuf>,
    },
    /// Redraw curves.csv and curves.png from a run folder's curves.jsonl.
    Plot {
        /// The run folder.
        #[arg(long)]
        run_dir: PathBuf,
    },
}

/// Where the episodes and features come from (default: the full benchmark world).
#[derive(Debug, Args, Clone)]
struct DataArgs {
    /// Use the small benchmark world (6 scans, D = 64) used by tests and CI.
    #[arg(long, env = "VLN_TRAIN_SMALL")]
    small: bool,
    /// Use (or generate) the benchmark world in this folder instead of the cache.
    #[arg(long, env = "VLN_TRAIN_BENCHMARK_DIR")]
    benchmark_dir: Option<PathBuf>,
    /// Train on real R2R files `R2R_<split>.json[.gz]` in this folder (needs --features).
    #[arg(long, env = "VLN_TRAIN_R2R_DIR", requires = "features")]
    r2r_dir: Option<PathBuf>,
    /// Feature store (.store) or precomputed ResNet-152 TSV (.tsv) for --r2r-dir.
    #[arg(long, env = "VLN_TRAIN_FEATURES")]
    features: Option<PathBuf>,
}

impl DataArgs {
    fn source(&self) -> Result<DataSource> {
        match (&self.r2r_dir, &self.features) {
            (Some(dir), Some(features)) => Ok(DataSource::R2r {
                dir: dir.clone(),
                features: features.clone(),
            }),
            (None, Some(_)) => bail!("--features is for --r2r-dir; the benchmark has its own"),
            _ => Ok(DataSource::Benchmark {
                small: self.small,
                dir: self.benchmark_dir.clone(),
            }),
        }
    }
}

/// Model shape flags (default: the bundled compact configuration; the visual feature size
/// follows the data).
#[derive(Debug, Args, Clone)]
struct ModelArgs {
    /// Hidden size H.
    #[arg(long)]
    hidden_size: Option<usize>,
    /// Backbone: single-stream (one BERT stack) or two-stream (PREVALENT: language layers,
    /// then cross-modal layers).
    #[arg(long)]
    architecture: Option<String>,
    /// Number of layers (two-stream: the language layers).
    #[arg(long)]
    layers: Option<usize>,
    /// Cross-modal layers of a two-stream model.
    #[arg(long)]
    cross_layers: Option<usize>,
    /// The seed's non-insKV ablation (single-stream): the language rows are updated with the
    /// state and candidates in every layer at every step instead of being cached keys/values.
    #[arg(long)]
    language_update: bool,
    /// Attention heads.
    #[arg(long)]
    heads: Option<usize>,
    /// Feed-forward width.
    #[arg(long)]
    intermediate_size: Option<usize>,
    /// State update: gru, direct or none.
    #[arg(long)]
    state_update: Option<String>,
    /// Visual feature size D (default: the data's).
    #[arg(long)]
    visual_feature_size: Option<usize>,
    /// Longest instruction in tokens, [CLS] and [SEP] included.
    #[arg(long)]
    max_instruction_tokens: Option<usize>,
}

impl ModelArgs {
    fn any(&self) -> bool {
        self.hidden_size.is_some()
            || self.architecture.is_some()
            || self.layers.is_some()
            || self.cross_layers.is_some()
            || self.language_update
            || self.heads.is_some()
            || self.intermediate_size.is_some()
            || self.state_update.is_some()
            || self.visual_feature_size.is_some()
            || self.max_instruction_tokens.is_some()
    }

    fn apply(&self, mut c: ModelConfig, data_dim: usize) -> Result<ModelConfig> {
        if let Some(v) = self.hidden_size {
            c.hidden_size = v;
        }
        if let Some(v) = &self.architecture {
            c.architecture = v.parse::<Architecture>()?;
        }
        if let Some(v) = self.layers {
            c.num_hidden_layers = v;
        }
        if let Some(v) = self.cross_layers {
            c.num_cross_layers = v;
        }
        if self.language_update {
            c.language_update = true;
        }
        if let Some(v) = self.heads {
            c.num_attention_heads = v;
        }
        if let Some(v) = self.intermediate_size {
            c.intermediate_size = v;
        }
        if let Some(v) = &self.state_update {
            c.state_update = v.parse::<StateUpdate>()?;
        }
        c.visual_feature_size = self.visual_feature_size.unwrap_or(data_dim);
        if let Some(v) = self.max_instruction_tokens {
            c.max_instruction_tokens = v;
        }
        c.validate()?;
        Ok(c)
    }
}

#[derive(Debug, Args)]
struct TrainArgs {
    #[command(flatten)]
    data: DataArgs,
    #[command(flatten)]
    model: ModelArgs,
    /// Where the best checkpoint is written (a model directory).
    #[arg(long, env = "VLN_TRAIN_OUT", default_value = "models/trained")]
    out: PathBuf,
    /// Run folder: curves.jsonl/csv/png, last/ checkpoint, evaluations.json (default: <out>/../.. /.cache/runs/<out name>).
    #[arg(long, env = "VLN_TRAIN_RUN_DIR")]
    run_dir: Option<PathBuf>,
    /// Continue from a checkpoint directory (a run's last/ or any model directory).
    #[arg(long, conflicts_with_all = ["init_language", "init_prevalent"])]
    resume: Option<PathBuf>,
    /// Initialise a two-stream model's backbone from PREVALENT's pre-trained weights
    /// (upstream's `pytorch_model.bin`, `bert.`-prefixed names); needs `--architecture
    /// two-stream` and the file's shapes.
    #[arg(
        long,
        env = "VLN_TRAIN_INIT_PREVALENT",
        conflicts_with = "init_language"
    )]
    init_prevalent: Option<PathBuf>,
    /// Initialise the language stream from a Hugging Face BERT directory (config.json,
    /// model.safetensors, tokenizer.json), e.g. all-MiniLM-L6-v2; sets the shape of the model.
    #[arg(long, env = "VLN_TRAIN_INIT_LANGUAGE")]
    init_language: Option<PathBuf>,
    /// il, rl or il+rl.
    #[arg(long, default_value = "il")]
    mode: String,
    /// ppo or a2c (the RL part).
    #[arg(long, default_value = "ppo")]
    rl_algorithm: String,
    /// Imitation feedback: teacher, sample or mixed (alternating).
    #[arg(long, default_value = "mixed")]
    il_feedback: String,
    /// Weight of the imitation loss in il+rl mode.
    #[arg(long, default_value_t = 0.2)]
    il_lambda: f64,
    /// Optimiser updates (one batch each).
    #[arg(long, default_value_t = 1000)]
    iterations: usize,
    /// Episodes per batch.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Peak learning rate (AdamW).
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    /// Linear warm-up iterations.
    #[arg(long, default_value_t = 50)]
    warmup: usize,
    /// Schedule after warm-up: constant, linear or cosine.
    #[arg(long, default_value = "cosine")]
    schedule: String,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Clip the global gradient norm (0: off).
    #[arg(long, default_value_t = 5.0)]
    grad_clip: f64,
    /// Most actions per episode.
    #[arg(long, default_value_t = 15)]
    max_steps: usize,
    /// Feature dropout on the visual part (seeded).
    #[arg(long, default_value_t = 0.4)]
    feature_dropout: f64,
    /// Environment dropout: visual channels dropped for a whole episode (EnvDrop), seeded.
    #[arg(long, default_value_t = 0.0)]
    env_dropout: f64,
    /// Environment shift: standard deviation of a per-episode offset of every visual channel
    /// (a house with another decor), seeded.
    #[arg(long, default_value_t = 0.0)]
    env_shift: f64,
    /// Also use the model's hidden/attention dropout (not bit-for-bit reproducible).
    #[arg(long)]
    model_dropout: bool,
    /// Seed of everything random in the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Share of the training paths to use (data-scarcity ablation); of the first of
    /// --train-files only.
    #[arg(long, default_value_t = 1.0)]
    train_fraction: f64,
    /// The R2R files to train on, by name (R2R_<name>.json of the data folder), comma-
    /// separated: the first is the main training file, the others are pooled as augmented data
    /// (`train,train_aug`: the benchmark's training split and its augmented paths).
    #[arg(long, value_delimiter = ',', default_value = "train")]
    train_files: Vec<String>,
    /// Share of every batch drawn from the augmented files (those after the first of
    /// --train-files): round(batch size x ratio) episodes, the rest from the first file; 0.5
    /// mixes them one to one, as the reference work alternates R2R and augmented batches.
    #[arg(long, default_value_t = 0.5)]
    aug_ratio: f64,
    /// RL discount.
    #[arg(long, default_value_t = 0.9)]
    gamma: f64,
    /// GAE lambda.
    #[arg(long, default_value_t = 0.95)]
    gae_lambda: f64,
    /// PPO clip epsilon.
    #[arg(long, default_value_t = 0.2)]
    ppo_clip: f64,
    /// PPO epochs per batch.
    #[arg(long, default_value_t = 2)]
    ppo_epochs: usize,
    /// Critic loss weight.
    #[arg(long, default_value_t = 0.5)]
    value_coef: f64,
    /// Entropy bonus weight.
    #[arg(long, default_value_t = 0.01)]
    entropy_coef: f64,
    /// Add nDTW shaping to the reward.
    #[arg(long)]
    ndtw_reward: bool,
    /// RL modes: train the critic alone (policy frozen) for the first N iterations, then run
    /// the learning-rate schedule over the rest.
    #[arg(long, default_value_t = 0)]
    critic_warmup: usize,
    /// Learning rate of the critic warm-up iterations (0: --lr).
    #[arg(long, default_value_t = 0.0)]
    critic_lr: f64,
    /// The split whose SPL picks the best checkpoint: val_seen, or a held-out split of
    /// training-scan paths (R2R_<name>.json, e.g. val_train_seen); val_unseen is refused. The
    /// periodic evaluations run on it alone; val_unseen is evaluated once, for the picked
    /// checkpoint, at the end of the run.
    #[arg(long, default_value = "val_seen")]
    selection_split: String,
    /// Evaluate every this many iterations (0: only at the end).
    #[arg(long, default_value_t = 200)]
    eval_every: usize,
    /// Episodes per validation split in the periodic evaluations (0: all).
    #[arg(long, default_value_t = 0)]
    eval_episodes: usize,
    /// Log a curve point every this many iterations.
    #[arg(long, default_value_t = 20)]
    log_every: usize,
    /// Store the weights in f32 instead of f16.
    #[arg(long)]
    f32: bool,
    /// Hide the progress bar.
    #[arg(long, env = "VLN_TRAIN_NO_PROGRESS")]
    no_progress: bool,
    /// Model name in metadata.json.
    #[arg(long, default_value = "grvln-bert")]
    name: String,
    /// Stop after this iteration (evaluating and writing last/ there); the schedule still
    /// spans --iterations, so a later --resume continues it: training in phases.
    #[arg(long)]
    stop_after: Option<usize>,
    /// With --resume: start AdamW's moments from zero even if the checkpoint has them.
    #[arg(long)]
    fresh_optimizer: bool,
}

#[derive(Debug, Args)]
struct EvalArgs {
    #[command(flatten)]
    data: DataArgs,
    /// The model directory.
    #[arg(long, default_value = "models/trained")]
    model: PathBuf,
    /// The split: val_seen, val_unseen, train, train_aug, ...
    #[arg(long, default_value = "val_unseen")]
    split: String,
    /// Write the trajectories in R2R submission format.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write every episode's scores as JSON lines: {"instr_id", "tl", "ne", "osr", "sr", "spl",
    /// "ndtw", "sdtw"}, in episode order (for analyses by path length, house, ...).
    #[arg(long)]
    scores: Option<PathBuf>,
    #[command(flatten)]
    walk: WalkArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
    /// Diagnosis: add a per-episode offset of this standard deviation to every visual channel
    /// (the same house in another decor, as the trainer's --env-shift), to tell how much of a
    /// split's score rests on how its houses look.
    #[arg(long, default_value_t = 0.0)]
    env_shift: f64,
    /// Diagnosis: per-element dropout of this probability on the visual features at every
    /// step (a fresh mask each time, as the trainer's --feature-dropout), to tell how much of
    /// a split's score rests on recognising individual views.
    #[arg(long, default_value_t = 0.0)]
    feature_dropout: f64,
    /// Seed of --env-shift's offsets and --feature-dropout's masks.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// How `eval` and `compare` walk a split's episodes.
#[derive(Debug, Args)]
struct WalkArgs {
    /// Episodes per rollout batch.
    #[arg(long, default_value_t = 64)]
    batch_size: usize,
    /// Most actions per episode.
    #[arg(long, default_value_t = 15)]
    max_steps: usize,
    /// Walk only the first N episodes (0: all).
    #[arg(long, default_value_t = 0)]
    limit: usize,
}

impl WalkArgs {
    fn options(&self) -> EvalOptions {
        EvalOptions::new(self.batch_size, self.max_steps, self.limit)
    }
}

#[derive(Debug, Args)]
struct CompareArgs {
    #[command(flatten)]
    data: DataArgs,
    /// The first model directory (A).
    #[arg(long)]
    model: PathBuf,
    /// The second model directory (B).
    #[arg(long)]
    against: PathBuf,
    /// The split.
    #[arg(long, default_value = "val_unseen")]
    split: String,
    #[command(flatten)]
    walk: WalkArgs,
    /// Print the comparison as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct AverageArgs {
    /// A model directory to average (give two or more: --model A --model B ...).
    #[arg(long = "model", required = true)]
    models: Vec<PathBuf>,
    /// The model directory to write.
    #[arg(long)]
    out: PathBuf,
    /// Storage precision of the averaged weights: f16 (as models/default) or f32.
    #[arg(long, default_value = "f16", value_parser = ["f16", "f32"])]
    precision: String,
}

fn run_average(a: &AverageArgs) -> Result<()> {
    let precision = match a.precision.as_str() {
        "f32" => vln_model::StoragePrecision::F32,
        _ => vln_model::StoragePrecision::F16,
    };
    let sha = vln_train::average::average_model_dirs(&a.models, &a.out, precision)?;
    println!(
        "averaged {} models into {} (model.safetensors sha256 {sha})",
        a.models.len(),
        a.out.display()
    );
    Ok(())
}

fn parse<T: std::str::FromStr<Err = vln_train::TrainError>>(s: &str) -> Result<T> {
    Ok(s.parse::<T>()?)
}

fn train_config(a: &TrainArgs, threads: usize) -> Result<TrainConfig> {
    let cfg = TrainConfig {
        mode: parse::<TrainMode>(&a.mode)?,
        algorithm: parse::<Algorithm>(&a.rl_algorithm)?,
        il_feedback: parse::<Feedback>(&a.il_feedback)?,
        il_lambda: a.il_lambda,
        iterations: a.iterations,
        batch_size: a.batch_size,
        learning_rate: a.lr,
        warmup: a.warmup,
        schedule: parse::<Schedule>(&a.schedule)?,
        weight_decay: a.weight_decay,
        grad_clip: a.grad_clip,
        max_steps: a.max_steps,
        feature_dropout: a.feature_dropout,
        env_dropout: a.env_dropout,
        env_shift: a.env_shift,
        model_dropout: a.model_dropout,
        seed: a.seed,
        train_fraction: a.train_fraction,
        train_files: a.train_files.clone(),
        aug_ratio: a.aug_ratio,
        gamma: a.gamma,
        gae_lambda: a.gae_lambda,
        ppo_clip: a.ppo_clip,
        ppo_epochs: a.ppo_epochs,
        value_coef: a.value_coef,
        entropy_coef: a.entropy_coef,
        ndtw_reward: a.ndtw_reward,
        critic_warmup: a.critic_warmup,
        critic_lr: a.critic_lr,
        threads,
        selection_split: a.selection_split.clone(),
        eval_every: a.eval_every,
        eval_episodes: a.eval_episodes,
    };
    cfg.validate()?;
    Ok(cfg)
}

/// The tokenizer the run will save with its model (needed before the data is tokenized).
fn tokenizer_for(a: &TrainArgs) -> Result<InstructionTokenizer> {
    let max = a
        .model
        .max_instruction_tokens
        .unwrap_or(ModelConfig::default().max_instruction_tokens);
    if let Some(dir) = &a.resume {
        let cfg = ModelConfig::load(&dir.join("config.json"))
            .with_context(|| format!("--resume {}", dir.display()))?;
        return Ok(InstructionTokenizer::from_file(
            &dir.join("tokenizer.json"),
            cfg.max_instruction_tokens,
        )?);
    }
    if let Some(dir) = &a.init_language {
        return InstructionTokenizer::from_file(&dir.join("tokenizer.json"), max)
            .with_context(|| format!("--init-language {}", dir.display()));
    }
    Ok(default_tokenizer(max)?)
}

fn default_run_dir(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    vln_env::benchmark::cache_dir().join("runs").join(name)
}

fn run_train(a: &TrainArgs, threads: usize) -> Result<()> {
    let cfg = train_config(a, threads)?;
    let source = a.data.source()?;
    let tokenizer = tokenizer_for(a)?;
    eprintln!("loading {} ...", source.describe());
    // The training files and the selection split (a held-out file is loaded like them).
    let mut files = cfg.train_files.clone();
    files.push(cfg.selection_split.clone());
    let data = Dataset::load_with_files(&source, &tokenizer, &files)?;
    eprintln!(
        "{}: {}",
        data.description,
        data.splits
            .iter()
            .map(|(k, v)| format!("{k} {}", v.len()))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if cfg.train_files.len() > 1 {
        let (main, aug) = cfg.batch_split();
        eprintln!(
            "training files: {} (batch: {main} of {}, {aug} of {}; --aug-ratio {})",
            cfg.train_files.join(" + "),
            cfg.train_files[0],
            cfg.train_files[1..].join(" + "),
            cfg.aug_ratio
        );
    }
    let base = a.model.apply(ModelConfig::default(), data.features.dim())?;
    let init = match (&a.resume, &a.init_language, &a.init_prevalent) {
        (Some(dir), _, _) => Init::Resume(dir.clone(), a.model.any().then(|| base.clone())),
        (None, Some(dir), _) => Init::Language(dir.clone()),
        (None, None, Some(file)) => Init::Prevalent(file.clone()),
        (None, None, None) => Init::Random,
    };
    let prepared = prepare(&init, &base, cfg.seed)?;
    let c = &prepared.trainable.config;
    // On --resume the stored initialisation is the lineage (how the first phase started).
    let start = match &a.resume {
        Some(dir) => format!(
            "resumed from {} (first initialised: {})",
            dir.display(),
            prepared.initialisation
        ),
        None => prepared.initialisation.clone(),
    };
    eprintln!(
        "model: {}, hidden {} x {} layers ({} step layers), {} heads, state update {:?}, D = {}; {start}",
        c.architecture,
        c.hidden_size,
        c.num_hidden_layers,
        c.step_layers(),
        c.num_attention_heads,
        c.state_update,
        c.visual_feature_size,
    );
    let run_dir = a.run_dir.clone().unwrap_or_else(|| default_run_dir(&a.out));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let text = serde_json::to_string_pretty(&cfg)?;
    std::fs::write(run_dir.join("training.json"), text + "\n")?;
    let opts = RunOptions {
        out: a.out.clone(),
        run_dir: run_dir.clone(),
        precision: if a.f32 {
            StoragePrecision::F32
        } else {
            StoragePrecision::F16
        },
        progress: !a.no_progress && std::io::IsTerminal::is_terminal(&std::io::stderr()),
        log_every: a.log_every,
        name: a.name.clone(),
        eval_batch_size: 64,
        stop_after: a.stop_after,
        fresh_optimizer: a.fresh_optimizer,
    };
    let report = train(prepared, &data, &cfg, &opts)?;
    write_evaluations(&run_dir.join("evaluations.json"), &report.best_evaluations)?;
    // The cost of the run, for the ablation tables' wall-time column (vln-train table).
    let speed = serde_json::json!({
        "iterations": report.iterations,
        "episodes": report.episodes,
        "episodes_per_second": report.episodes_per_second,
        "seconds_per_1000_episodes": 1000.0 / report.episodes_per_second.max(1e-9),
        "threads": threads,
        "timings": report.timings,
    });
    std::fs::write(
        run_dir.join("speed.json"),
        serde_json::to_string_pretty(&speed)? + "\n",
    )?;
    println!(
        "trained {} iterations ({} episodes) at {:.2} episodes/s; loss {:.4} -> {:.4}",
        report.iterations,
        report.episodes,
        report.episodes_per_second,
        report.first_loss,
        report.last_loss
    );
    println!("time: {}", report.timings.breakdown());
    println!(
        "best checkpoint (iteration {}, picked by {} SPL {:.3}; val_unseen evaluated once, \
         for it) in {}:",
        report.best_iteration,
        report
            .selection_split
            .as_deref()
            .unwrap_or("nothing: the latest,"),
        report.best_spl,
        a.out.display()
    );
    for e in &report.best_evaluations {
        println!("  {:<10} {}", e.split, format_summary(&e.summary));
        if let Some(m) = &e.memory {
            println!(
                "  {:<10} {} [history-dependent only]",
                e.split,
                format_summary(m)
            );
        }
    }
    println!("curves: {}", run_dir.join("curves.png").display());
    Ok(())
}

fn run_eval(a: &EvalArgs, threads: usize) -> Result<()> {
    if !(a.env_shift.is_finite() && a.env_shift >= 0.0) {
        bail!(
            "--env-shift: expected a finite standard deviation >= 0, got {}",
            a.env_shift
        );
    }
    if !(0.0..1.0).contains(&a.feature_dropout) {
        bail!(
            "--feature-dropout: expected a probability in [0, 1), got {}",
            a.feature_dropout
        );
    }
    let opts = EvalOptions {
        env_shift: a.env_shift,
        feature_dropout: a.feature_dropout,
        seed: a.seed,
        ..a.walk.options()
    };
    let ev = evaluate_model(&a.model, &a.data, &a.split, &opts, threads)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&ev)?);
    } else {
        println!("{} {}", a.split, format_summary(&ev.summary));
        println!(
            "{} standard errors: SR {:.3}  SPL {:.3}",
            a.split, ev.standard_error.sr, ev.standard_error.spl
        );
        if let Some(m) = &ev.memory {
            println!("{} {} [history-dependent only]", a.split, format_summary(m));
        }
    }
    if let Some(out) = &a.out {
        vln_env::write_submission(out, &ev.trajectories)?;
        eprintln!("trajectories: {}", out.display());
    }
    if let Some(path) = &a.scores {
        write_scores(path, &ev.scores)?;
        eprintln!("per-episode scores: {}", path.display());
    }
    Ok(())
}

/// Writes per-episode scores as JSON lines, the instruction id first.
fn write_scores(path: &Path, scores: &[(String, vln_env::EpisodeScore)]) -> Result<()> {
    let mut text = String::new();
    for (id, s) in scores {
        let mut line = serde_json::to_value(s)?;
        if let serde_json::Value::Object(m) = &mut line {
            m.insert("instr_id".into(), serde_json::Value::String(id.clone()));
        }
        text.push_str(&serde_json::to_string(&line)?);
        text.push('\n');
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Loads a model directory and the split's episodes (tokenised with the model's own tokenizer)
/// and evaluates it on `threads` workers.
fn evaluate_model(
    model: &Path,
    data: &DataArgs,
    split: &str,
    opts: &EvalOptions,
    threads: usize,
) -> Result<vln_train::eval::Evaluation> {
    let ck = load_checkpoint(model, None)?;
    let navigator =
        Navigator::load(model).with_context(|| format!("loading the model {}", model.display()))?;
    let data = Dataset::load_with_files(&data.source()?, &ck.tokenizer, &[split.to_string()])?;
    data.check_feature_dim(ck.config.visual_feature_size)?;
    let workers = if threads > 1 {
        Some(Workers::new(threads)?)
    } else {
        None
    };
    Ok(evaluate_on(
        navigator.model(),
        &data,
        split,
        opts,
        workers.as_ref(),
    )?)
}

fn run_compare(a: &CompareArgs, threads: usize) -> Result<()> {
    let opts = a.walk.options();
    let ea = evaluate_model(&a.model, &a.data, &a.split, &opts, threads)?;
    let eb = evaluate_model(&a.against, &a.data, &a.split, &opts, threads)?;
    let c = vln_train::compare::paired(&ea, &eb)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&c)?);
    } else {
        print!(
            "{}",
            vln_train::compare::format_comparison(
                &c,
                &a.model.display().to_string(),
                &a.against.display().to_string()
            )
        );
    }
    Ok(())
}

fn print_table(run_dirs: &[PathBuf]) -> Result<()> {
    println!(
        "| run | s / 1000 episodes | val_seen SR | val_seen SPL | val_unseen TL | NE | OSR | SR | SPL \
         | val_seen SR (history) | val_unseen SR (history) |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for dir in run_dirs {
        let read = |file: &str| -> Result<Option<serde_json::Value>> {
            let path = dir.join(file);
            if !path.exists() {
                return Ok(None);
            }
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            Ok(Some(
                serde_json::from_str(&text)
                    .with_context(|| format!("parsing {}", path.display()))?,
            ))
        };
        let v = read("evaluations.json")?
            .with_context(|| format!("{}: no evaluations.json", dir.display()))?;
        let speed = read("speed.json")?;
        let name = dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        println!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            speed
                .as_ref()
                .and_then(|s| s["seconds_per_1000_episodes"].as_f64())
                .map_or_else(|| "-".to_string(), |x| format!("{x:.0}")),
            table_cell(&v, "val_seen", "", "sr", 3),
            table_cell(&v, "val_seen", "", "spl", 3),
            table_cell(&v, "val_unseen", "", "tl", 2),
            table_cell(&v, "val_unseen", "", "ne", 2),
            table_cell(&v, "val_unseen", "", "osr", 3),
            table_cell(&v, "val_unseen", "", "sr", 3),
            table_cell(&v, "val_unseen", "", "spl", 3),
            table_cell(&v, "val_seen", "memory", "sr", 3),
            table_cell(&v, "val_unseen", "memory", "sr", 3),
        );
    }
    Ok(())
}

/// One metric of an evaluations.json as `mean ± standard error` (the error when the file has
/// it); `part` is "" for the whole split or "memory" for its history-dependent episodes.
fn table_cell(
    v: &serde_json::Value,
    split: &str,
    part: &str,
    metric: &str,
    digits: usize,
) -> String {
    let (mean, se) = if part.is_empty() {
        ("summary", "standard_error")
    } else {
        ("memory", "memory_standard_error")
    };
    match (
        v[split][mean][metric].as_f64(),
        v[split][se][metric].as_f64(),
    ) {
        (Some(m), Some(e)) => format!("{m:.digits$} ± {e:.digits$}"),
        (Some(m), None) => format!("{m:.digits$}"),
        _ => "-".to_string(),
    }
}

fn main() -> Result<()> {
    vln_env::cli::exit_quietly_on_closed_stdout();
    let cli = Cli::parse();
    // Freed step buffers stay in the heap for the next step (see vln_model::allocator).
    vln_model::allocator::keep_freed_buffers();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // Before any compute thread pool exists: the parallelism is the workers' (--threads),
        // not the kernels' (their intra-op splitting of this model's small matrices costs
        // more in barrier waits than it gains).
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let threads = cli.threads.max(1);
    match &cli.command {
        Command::Train(a) => run_train(a, threads),
        Command::Eval(a) => run_eval(a, threads),
        Command::Compare(a) => run_compare(a, threads),
        Command::Average(a) => run_average(a),
        Command::Table { run_dirs } => print_table(run_dirs),
        Command::Plot { run_dir } => {
            let points = read_jsonl(&run_dir.join("curves.jsonl"))?;
            write_csv(&run_dir.join("curves.csv"), &points)?;
            plot_png(&run_dir.join("curves.png"), &points)?;
            println!("{}", run_dir.join("curves.png").display());
            Ok(())
        }
    }
}
