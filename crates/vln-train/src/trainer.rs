//! The training loop: batches in a seeded order, IL / RL / IL+RL updates with AdamW, the
//! learning-rate schedule and gradient clipping, periodic evaluation on the selection split
//! (val_seen), the best checkpoint by its SPL, val_unseen evaluated once for the picked
//! checkpoint at the end, curves and a progress bar.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::adamw::{AdamW, ParamsAdamW, OPTIMIZER_STATE_FILE};
use candle_core::Tensor;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use vln_model::weights::random_tensors;
use vln_model::{hf, InstructionTokenizer, Mode, ModelConfig, ModelMetadata, StoragePrecision};

use crate::checkpoint::{load_checkpoint, Trainable, TrainerState};
use crate::config::{Algorithm, Feedback, TrainConfig, TrainMode};
use crate::curves::{append_jsonl, plot_png, read_jsonl, write_csv, CurvePoint};
use crate::data::{default_tokenizer, subset_by_path, Dataset, EpisodeData};
use crate::error::{Result, TrainError};
use crate::eval::{evaluate_on, format_summary, EvalOptions, Evaluation};
use crate::imitation::{il_loss, il_loss_sum};
use crate::optim::clip_grad_norm;
use crate::parallel::{clipped_store, partition, sum_gradients, Workers};
use crate::ppo::{collect, collect_unnormalised, rl_loss, rl_sums, Collected, RlSums, RlTarget};
use crate::rollout::{rollout, Driver, RolloutOptions, RolloutTiming};

/// How the weights start.
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// Seeded random initialisation (BERT style).
    Random,
    /// The language stream from a Hugging Face BERT directory; the rest random.
    Language(PathBuf),
    /// A two-stream model whose backbone comes from PREVALENT's pre-trained weights (a file
    /// with `bert.`-prefixed names); the rest random.
    Prevalent(PathBuf),
    /// Continue from a checkpoint directory; with `Some(config)`, the checkpoint must have it.
    Resume(PathBuf, Option<ModelConfig>),
}

/// The model a run starts from.
pub struct Prepared {
    /// The weights to train.
    pub trainable: Trainable,
    /// The trainer state when resuming.
    pub state: Option<TrainerState>,
    /// How it was initialised (for the metadata).
    pub initialisation: String,
    /// The optimizer state saved beside the resumed checkpoint, when there is one.
    pub optimizer_state: Option<std::path::PathBuf>,
}

/// Builds the starting model.
pub fn prepare(init: &Init, model_config: &ModelConfig, seed: u64) -> Result<Prepared> {
    let (config, tokenizer, tensors, state, initialisation) = match init {
        Init::Random => {
            model_config.validate()?;
            let tok = default_tokenizer(model_config.max_instruction_tokens)?;
            let t = random_tensors(model_config, seed, StoragePrecision::F32)?;
            (model_config.clone(), tok, t, None, "random".to_string())
        }
        Init::Language(dir) => {
            let cfg = hf::language_config(dir, model_config)?;
            let tok = InstructionTokenizer::from_file(
                &dir.join("tokenizer.json"),
                cfg.max_instruction_tokens,
            )?;
            let mut t = random_tensors(&cfg, seed, StoragePrecision::F32)?;
            let src = hf::load_language_tensors(dir, &candle_core::Device::Cpu)?;
            hf::init_language(&mut t, &src, &dir.join("model.safetensors"))?;
            let name = dir
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "bert".into());
            (cfg, tok, t, None, format!("language stream from {name}"))
        }
        Init::Prevalent(file) => {
            let tok = default_tokenizer(model_config.max_instruction_tokens)?;
            let mut t = random_tensors(model_config, seed, StoragePrecision::F32)?;
            let report = vln_model::import::init_prevalent(&mut t, model_config, file)?;
            let init = format!(
                "two-stream backbone ({} tensors) from PREVALENT weights {}",
                report.replaced.len(),
                file.display()
            );
            (model_config.clone(), tok, t, None, init)
        }
        Init::Resume(dir, expected) => {
            let ck = load_checkpoint(dir, expected.as_ref())?;
            let init = ck
                .metadata
                .extra
                .get("initialisation")
                .and_then(|v| v.as_str())
                .unwrap_or("checkpoint")
                .to_string();
            (ck.config, ck.tokenizer, ck.tensors, ck.state, init)
        }
    };
    if tokenizer.vocab_size() > config.vocab_size {
        return Err(TrainError::Config(format!(
            "the tokenizer has {} tokens but vocab_size is {}",
            tokenizer.vocab_size(),
            config.vocab_size
        )));
    }
    let optimizer_state = match init {
        Init::Resume(dir, _) => Some(dir.join(OPTIMIZER_STATE_FILE)).filter(|p| p.is_file()),
        _ => None,
    };
    Ok(Prepared {
        trainable: Trainable::new(config, tokenizer, tensors)?,
        state,
        initialisation,
        optimizer_state,
    })
}

/// Where a run writes and how it reports.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The best checkpoint (a model directory the server loads).
    pub out: PathBuf,
    /// Curves, the last checkpoint (`last/`) and the log of evaluations.
    pub run_dir: PathBuf,
    /// Storage precision of the written weights.
    pub precision: StoragePrecision,
    /// Show a progress bar.
    pub progress: bool,
    /// Log a curve point (and a line to stderr) every this many iterations.
    pub log_every: usize,
    /// Model name in the metadata.
    pub name: String,
    /// Batch size of evaluation rollouts.
    pub eval_batch_size: usize,
    /// Stop after this iteration (evaluating and writing `last/` there) while the schedule
    /// still spans the configuration's iterations: training in phases.
    pub stop_after: Option<usize>,
    /// On resume, start AdamW's moments from zero even when the checkpoint has them (as when
    /// the batch size changes between phases).
    pub fresh_optimizer: bool,
}

/// Seconds spent in each part of training.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Timings {
    /// Language passes (training rollouts).
    pub language: f64,
    /// Feature reads and input tensors.
    pub observe: f64,
    /// Step passes (forward).
    pub step: f64,
    /// PPO/A2C collection rollouts (sampling without gradients, rewards, GAE).
    pub collect: f64,
    /// Losses (log-softmax, critic, bookkeeping).
    pub loss: f64,
    /// Backward passes.
    pub backward: f64,
    /// Clipping and AdamW.
    pub optimizer: f64,
    /// Evaluation and checkpoints.
    pub evaluation: f64,
}

impl Timings {
    fn add_rollout(&mut self, t: &RolloutTiming) {
        self.language += t.language;
        self.observe += t.observe;
        self.step += t.step;
    }

    /// Training time without evaluation.
    pub fn training(&self) -> f64 {
        self.language
            + self.observe
            + self.step
            + self.collect
            + self.loss
            + self.backward
            + self.optimizer
    }

    /// A one-line breakdown in percent of training time.
    pub fn breakdown(&self) -> String {
        let t = self.training().max(1e-9);
        format!(
            "language {:.0}%  observe {:.0}%  step {:.0}%  collect {:.0}%  loss {:.0}%  backward {:.0}%  optimizer {:.0}%  (training {:.1} s, evaluation {:.1} s)",
            100.0 * self.language / t,
            100.0 * self.observe / t,
            100.0 * self.step / t,
            100.0 * self.collect / t,
            100.0 * self.loss / t,
            100.0 * self.backward / t,
            100.0 * self.optimizer / t,
            self.training(),
            self.evaluation
        )
    }
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct TrainReport {
    /// Iterations completed.
    pub iterations: usize,
    /// Episodes trained on.
    pub episodes: usize,
    /// The best checkpoint's iteration.
    pub best_iteration: usize,
    /// Its selection-split SPL.
    pub best_spl: f64,
    /// The split that picked it (`None`: no selection split in the data, the latest kept).
    pub selection_split: Option<String>,
    /// Its evaluations, of the stored checkpoint: the selection split and val_unseen.
    pub best_evaluations: Vec<Evaluation>,
    /// Training episodes per second (evaluation excluded).
    pub episodes_per_second: f64,
    /// Where the time went.
    pub timings: Timings,
    /// Mean loss over the first logged window and the last.
    pub first_loss: f64,
    /// Mean loss over the last logged window.
    pub last_loss: f64,
}

/// The training episodes of iteration `it` (0-based): consecutive batches over per-epoch seeded
/// permutations of `pool`.
pub fn batch_indices(pool: &[usize], batch_size: usize, seed: u64, it: usize) -> Vec<usize> {
    let n = pool.len();
    let mut out = Vec::with_capacity(batch_size);
    let mut pos = it * batch_size;
    let mut cached: Option<(usize, Vec<usize>)> = None;
    while out.len() < batch_size {
        let epoch = pos / n;
        let perm = match &cached {
            Some((e, p)) if *e == epoch => p,
            _ => {
                let mut p = pool.to_vec();
                let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64, 0xe90c));
                p.shuffle(&mut rng);
                cached = Some((epoch, p));
                &cached.as_ref().expect("just set").1
            }
        };
        out.push(perm[pos % n]);
        pos += 1;
    }
    out
}

/// The episodes a run trains on: the main training file (the first of `train_files`, cut to
/// `train_fraction` by path) and the augmented files after it, pooled; each batch takes
/// [`TrainConfig::batch_split`] episodes of each, in its own seeded per-epoch order.
pub struct TrainingPools<'a> {
    main: &'a [EpisodeData],
    main_pool: Vec<usize>,
    aug: Vec<&'a EpisodeData>,
    aug_pool: Vec<usize>,
    split: (usize, usize),
}

impl<'a> TrainingPools<'a> {
    /// The pools of `cfg.train_files` in `data`.
    pub fn new(data: &'a Dataset, cfg: &TrainConfig) -> Result<Self> {
        let first = cfg
            .train_files
            .first()
            .ok_or_else(|| TrainError::Config("train-files: no training file".into()))?;
        let main = data.split(first)?;
        let main_pool = subset_by_path(main, cfg.train_fraction, cfg.seed);
        let mut aug = Vec::new();
        for name in &cfg.train_files[1..] {
            aug.extend(data.split(name)?.iter());
        }
        let (n_main, n_aug) = cfg.batch_split();
        if n_aug > 0 && aug.is_empty() {
            return Err(TrainError::Data(format!(
                "train-files: the augmented files {:?} hold no episodes",
                &cfg.train_files[1..]
            )));
        }
        if n_main > 0 && main_pool.is_empty() {
            return Err(TrainError::Data(format!(
                "train-files: {first:?} holds no episodes"
            )));
        }
        let aug_pool = (0..aug.len()).collect();
        Ok(TrainingPools {
            split: (n_main.min(main_pool.len()), n_aug.min(aug.len())),
            main,
            main_pool,
            aug,
            aug_pool,
        })
    }

    /// Episodes of the main file and of the augmented files in every batch.
    pub fn split(&self) -> (usize, usize) {
        self.split
    }

    /// The batch of iteration `it`: the main file's episodes first, then the augmented ones.
    /// With a single training file it is exactly [`batch_indices`] over the main pool, as
    /// before augmented files existed.
    pub fn batch(&self, seed: u64, it: usize) -> Vec<&'a EpisodeData> {
        let (n_main, n_aug) = self.split;
        let mut out: Vec<&'a EpisodeData> = batch_indices(&self.main_pool, n_main, seed, it)
            .into_iter()
            .map(|i| &self.main[i])
            .collect();
        if n_aug > 0 {
            let aug_seed = mix(seed, 0, 0xa06_f11e);
            out.extend(
                batch_indices(&self.aug_pool, n_aug, aug_seed, it)
                    .into_iter()
                    .map(|i| self.aug[i]),
            );
        }
        out
    }
}

/// A seed for (run seed, counter, purpose).
pub fn mix(seed: u64, counter: u64, tag: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(counter.wrapping_mul(0xBF58_476D_1CE4_E5B9))
        .wrapping_add(tag);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The revision the trainer was built from (`build.rs`; `-modified` when tracked files had
/// uncommitted changes).
pub(crate) fn git_revision() -> String {
    env!("VLN_TRAIN_BUILD_REVISION").to_string()
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
}

struct Window {
    loss: f64,
    il: f64,
    rl: f64,
    il_n: usize,
    rl_n: usize,
    n: usize,
    sr: f64,
    sr_n: usize,
    episodes: usize,
    seconds: f64,
    grad_norm: f64,
}

impl Window {
    fn new() -> Self {
        Window {
            loss: 0.0,
            il: 0.0,
            rl: 0.0,
            il_n: 0,
            rl_n: 0,
            n: 0,
            sr: 0.0,
            sr_n: 0,
            episodes: 0,
            seconds: 0.0,
            grad_norm: 0.0,
        }
    }
    fn mean(sum: f64, n: usize) -> Option<f64> {
        (n > 0).then(|| sum / n as f64)
    }
}

/// Evaluates `model` on the `splits` the data has.
fn evaluate_splits(
    model: &vln_model::GrvlnBert,
    data: &Dataset,
    splits: &[&str],
    cfg: &TrainConfig,
    opts: &RunOptions,
    limit: usize,
    workers: Option<&Workers>,
) -> Result<Vec<Evaluation>> {
    let mut out = Vec::new();
    for &split in splits {
        if data.splits.get(split).is_some_and(|s| !s.is_empty()) {
            let eval = EvalOptions::new(opts.eval_batch_size, cfg.max_steps, limit);
            out.push(evaluate_on(model, data, split, &eval, workers)?);
        }
    }
    Ok(out)
}

/// The picked checkpoint as stored in `opts.out` (loaded as the server loads it), evaluated
/// on the selection split and, once, on `val_unseen`; its `metadata.json` gets these metrics.
/// `None` when there is no stored checkpoint.
fn evaluate_picked(
    data: &Dataset,
    selection: Option<&str>,
    cfg: &TrainConfig,
    opts: &RunOptions,
    state: &TrainerState,
    workers: Option<&Workers>,
) -> Result<Option<Vec<Evaluation>>> {
    let meta_path = opts.out.join(vln_model::weights::METADATA_FILE);
    if !meta_path.is_file() {
        return Ok(None);
    }
    let navigator = vln_model::Navigator::load(&opts.out)?;
    let mut splits: Vec<&str> = selection.into_iter().collect();
    splits.push("val_unseen");
    let evals = evaluate_splits(
        navigator.model(),
        data,
        &splits,
        cfg,
        opts,
        cfg.eval_episodes,
        workers,
    )?;
    let text = std::fs::read_to_string(&meta_path).map_err(|e| TrainError::io(&meta_path, e))?;
    let mut meta: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| TrainError::Config(format!("{}: {e}", meta_path.display())))?;
    if let Some(m) = meta.as_object_mut() {
        let metrics: serde_json::Map<String, serde_json::Value> = evals
            .iter()
            .map(|e| (e.split.clone(), json!(e.summary)))
            .collect();
        m.insert("metrics".into(), serde_json::Value::Object(metrics));
        m.insert("selection".into(), selection_json(state));
    }
    let text = serde_json::to_string_pretty(&meta)
        .map_err(|e| TrainError::Config(format!("{}: {e}", meta_path.display())))?;
    std::fs::write(&meta_path, text + "\n").map_err(|e| TrainError::io(&meta_path, e))?;
    Ok(Some(evals))
}

fn selection_json(state: &TrainerState) -> serde_json::Value {
    json!({
        "split": state.selection_split,
        "iteration": state.best_iteration,
        "spl": if state.best_spl.is_finite() { json!(state.best_spl) } else { serde_json::Value::Null },
        "val_unseen": "evaluated once, for this checkpoint, after it was picked",
    })
}

fn metadata(
    opts: &RunOptions,
    data: &Dataset,
    cfg: &TrainConfig,
    initialisation: &str,
    state: &TrainerState,
    evals: &[Evaluation],
) -> ModelMetadata {
    let mut extra = serde_json::Map::new();
    extra.insert("data".into(), json!(data.description));
    extra.insert("seed".into(), json!(cfg.seed));
    extra.insert("step".into(), json!(state.iteration));
    extra.insert("episodes".into(), json!(state.episodes));
    extra.insert("initialisation".into(), json!(initialisation));
    extra.insert("git_revision".into(), json!(git_revision()));
    extra.insert("trainer".into(), json!("vln-train"));
    let metrics: serde_json::Map<String, serde_json::Value> = evals
        .iter()
        .map(|e| (e.split.clone(), json!(e.summary)))
        .collect();
    extra.insert("metrics".into(), serde_json::Value::Object(metrics));
    extra.insert("selection".into(), selection_json(state));
    extra.insert(
        "training".into(),
        serde_json::to_value(cfg).unwrap_or(serde_json::Value::Null),
    );
    ModelMetadata {
        name: opts.name.clone(),
        version: env!("CARGO_PKG_VERSION").to_string(),
        trained: true,
        extra,
    }
}

fn selection_spl(evals: &[Evaluation], split: Option<&str>) -> f64 {
    split
        .and_then(|s| evals.iter().find(|e| e.split == s))
        .map(|e| e.summary.spl)
        .unwrap_or(f64::NAN)
}

fn eval_point(point: &mut CurvePoint, evals: &[Evaluation], selection: Option<&str>) {
    for e in evals {
        if selection == Some(e.split.as_str()) && e.split != "val_seen" {
            point.selection_sr = Some(e.summary.sr);
            point.selection_spl = Some(e.summary.spl);
        }
        match e.split.as_str() {
            "val_seen" => {
                point.val_seen_sr = Some(e.summary.sr);
                point.val_seen_spl = Some(e.summary.spl);
            }
            "val_unseen" => {
                point.val_unseen_sr = Some(e.summary.sr);
                point.val_unseen_spl = Some(e.summary.spl);
            }
            _ => {}
        }
    }
}

/// The batch in `n` shards of nearly equal work: episodes by decreasing reference-path length
/// (the decisions of a teacher-forced walk), each to the shard with the fewest hops so far, kept
/// in batch order inside a shard; shards without episodes are left out. Deterministic.
pub fn balanced_shards<'a>(batch: &[&'a EpisodeData], n: usize) -> Vec<Vec<&'a EpisodeData>> {
    let weights: Vec<usize> = batch.iter().map(|e| e.reference.len()).collect();
    partition(&weights, n)
        .into_iter()
        .filter(|g| !g.is_empty())
        .map(|g| g.into_iter().map(|i| batch[i]).collect())
        .collect()
}

/// One shard of a batch split over the workers.
struct Shard<'a> {
    /// Its episodes.
    batch: Vec<&'a EpisodeData>,
    /// The shard's own random stream for this iteration.
    rng: ChaCha8Rng,
    /// Its part of the RL collection.
    collected: Option<Collected>,
    /// What its forward pass left for the backward pass.
    forward: Option<ShardForward>,
}

/// A shard's losses before the division by the whole batch's decision counts.
struct ShardForward {
    /// Summed imitation NLL, decisions.
    il: Option<(Option<Tensor>, usize)>,
    /// Its sampled walks' success rate (IL with sampling, no RL).
    sr: Option<f64>,
    /// Summed RL parts.
    rl: Option<RlSums>,
    /// Its rollouts' time.
    timing: RolloutTiming,
}

/// One iteration's updates on a batch split over workers: each shard walks and
/// differentiates on its own worker with its own random stream; the imitation and RL sums are
/// normalised by the whole batch's decision counts, so the summed gradients are the batch's.
struct ShardedStep<'a> {
    workers: &'a Workers,
    t: &'a Trainable,
    vars: &'a [candle_core::Var],
    data: &'a Dataset,
    cfg: &'a TrainConfig,
    it: usize,
    driver_il: Driver<'static>,
    il_options: RolloutOptions,
    train_mode: Mode,
    updates: usize,
}

impl ShardedStep<'_> {
    fn run(
        &self,
        batch: &[&EpisodeData],
        opt: &mut AdamW,
        timings: &mut Timings,
        window: &mut Window,
        last_sr: &mut Option<f64>,
    ) -> Result<()> {
        let (cfg, data, t, w) = (self.cfg, self.data, self.t, self.workers);
        let iteration_seed = mix(cfg.seed, self.it as u64, 0x7a11);
        let (uses_il, target) = objective(cfg, self.it);
        let mut shards: Vec<Shard<'_>> = balanced_shards(batch, w.len())
            .into_iter()
            .enumerate()
            .map(|(k, episodes)| Shard {
                batch: episodes,
                rng: ChaCha8Rng::seed_from_u64(mix(iteration_seed, k as u64, 0x5a4d)),
                collected: None,
                forward: None,
            })
            .collect();
        let mut rl_decisions = 0usize;
        if cfg.mode.uses_rl() {
            let clock = Instant::now();
            let parts = w.run(&mut shards, |_, s| {
                collect_unnormalised(&t.frozen, data, &s.batch, cfg, &mut s.rng)
            });
            let mut sized = Vec::with_capacity(parts.len());
            for (p, s) in parts.into_iter().zip(&shards) {
                sized.push((p?, s.batch.len()));
            }
            let all = Collected::merge(sized);
            rl_decisions = all.decisions();
            // The updates' work is known now (the sampled walks' lengths): re-cut the shards
            // so each replays (and, in il+rl, imitates) about as many decisions.
            let order: Vec<&EpisodeData> = shards
                .iter()
                .flat_map(|s| s.batch.iter().copied())
                .collect();
            let weights: Vec<usize> = order
                .iter()
                .zip(&all.actions)
                .map(|(e, a)| a.len() + if uses_il { e.reference.len() } else { 0 })
                .collect();
            let groups = partition(&weights, shards.len());
            for (s, group) in shards.iter_mut().zip(groups) {
                s.batch = group.iter().map(|&i| order[i]).collect();
                s.collected = Some(all.select(&group));
            }
            timings.collect += clock.elapsed().as_secs_f64();
            window.sr += all.success_rate;
            window.sr_n += 1;
            *last_sr = Some(all.success_rate);
        }
        let il_weight = if cfg.mode == TrainMode::IlRl {
            cfg.il_lambda
        } else {
            1.0
        };
        for _ in 0..self.updates {
            // Forward: every shard's rollouts and summed losses.
            let clock = Instant::now();
            let outs = w.run(&mut shards, |_, s| -> Result<()> {
                let mut f = ShardForward {
                    il: None,
                    sr: None,
                    rl: None,
                    timing: RolloutTiming::default(),
                };
                if uses_il {
                    let ro = rollout(
                        &t.model,
                        data,
                        &s.batch,
                        self.driver_il,
                        self.il_options,
                        &mut s.rng,
                    )?;
                    f.timing.add(&ro.timing);
                    if matches!(self.driver_il, Driver::Sample) && !cfg.mode.uses_rl() {
                        f.sr = Some(ro.success_rate(data, &s.batch)?);
                    }
                    let (sum, n, _) = il_loss_sum(&ro)?;
                    f.il = Some((sum, n));
                }
                if let Some(c) = &s.collected {
                    let sums = rl_sums(
                        &t.model,
                        data,
                        &s.batch,
                        c,
                        cfg,
                        self.train_mode,
                        target,
                        &mut s.rng,
                    )?;
                    f.timing.add(&sums.timing);
                    f.rl = Some(sums);
                }
                s.forward = Some(f);
                Ok(())
            });
            for o in outs {
                o?;
            }
            let forwards: Vec<&ShardForward> =
                shards.iter().filter_map(|s| s.forward.as_ref()).collect();
            let il_n: usize = forwards
                .iter()
                .filter_map(|f| f.il.as_ref().map(|(_, n)| *n))
                .sum();
            let il_n = il_n.max(1) as f64;
            let rl_n = rl_decisions.max(1) as f64;
            // The batch's loss value from the shards' parts, in shard order.
            let (mut il_value, mut rl_value) = (None::<f64>, None::<f64>);
            let mut sr = (0.0, 0usize);
            let mut rollout_time = RolloutTiming::default();
            for (f, s) in forwards.iter().zip(&shards) {
                if let Some((sum, _)) = &f.il {
                    let v = match sum {
                        Some(x) => scalar(x)? / il_n,
                        None => 0.0,
                    };
                    *il_value.get_or_insert(0.0) += v;
                }
                if let Some(r) = &f.rl {
                    let (total, ..) = r.loss(rl_n, cfg)?;
                    *rl_value.get_or_insert(0.0) += scalar(&total)?;
                }
                if let Some(x) = f.sr {
                    sr.0 += x * s.batch.len() as f64;
                    sr.1 += s.batch.len();
                }
                rollout_time.add(&f.timing);
            }
            if sr.1 > 0 {
                let x = sr.0 / sr.1 as f64;
                window.sr += x;
                window.sr_n += 1;
                *last_sr = Some(x);
            }
            if il_value.is_none() && rl_value.is_none() {
                return Err(TrainError::Config("the objective is empty".into()));
            }
            if let Some(v) = il_value {
                window.il += v;
                window.il_n += 1;
            }
            if let Some(v) = rl_value {
                window.rl += v;
                window.rl_n += 1;
            }
            let value = il_value.map_or(0.0, |v| v * il_weight) + rl_value.unwrap_or(0.0);
            // The shards ran side by side: their mean time is the wall time of each part.
            let n = shards.len().max(1) as f64;
            let forward = clock.elapsed().as_secs_f64();
            timings.language += rollout_time.language / n;
            timings.observe += rollout_time.observe / n;
            timings.step += rollout_time.step / n;
            timings.loss += (forward
                - (rollout_time.language + rollout_time.observe + rollout_time.step) / n)
                .max(0.0);
            if !value.is_finite() {
                return Err(TrainError::NonFinite {
                    iteration: self.it,
                    what: "loss".into(),
                    value,
                });
            }
            window.loss += value;
            window.n += 1;
            // Backward: every shard's loss, normalised by the batch's counts.
            let clock = Instant::now();
            let stores = w.run(
                &mut shards,
                |_, s| -> Result<candle_core::backprop::GradStore> {
                    let f = s.forward.take().ok_or_else(|| {
                        TrainError::Config("a shard without a forward pass".into())
                    })?;
                    let mut total: Option<Tensor> = None;
                    if let Some((Some(sum), _)) = f.il {
                        total = Some(((sum / il_n)? * il_weight)?);
                    }
                    if let Some(r) = &f.rl {
                        let (rl, ..) = r.loss(rl_n, cfg)?;
                        total = Some(match total {
                            Some(x) => (x + rl)?,
                            None => rl,
                        });
                    }
                    match total {
                        Some(loss) => Ok(loss.backward()?),
                        None => Ok(candle_core::backprop::GradStore::default()),
                    }
                },
            );
            let stores = stores.into_iter().collect::<Result<Vec<_>>>()?;
            timings.backward += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let (sums, norm) = sum_gradients(w.len(), self.vars, &stores)?;
            drop(stores);
            if !norm.is_finite() {
                return Err(TrainError::NonFinite {
                    iteration: self.it,
                    what: "gradient norm".into(),
                    value: norm,
                });
            }
            window.grad_norm += norm;
            let grads = clipped_store(self.vars, sums, norm, cfg.grad_clip)?;
            opt.step(&grads)?;
            timings.optimizer += clock.elapsed().as_secs_f64();
        }
        Ok(())
    }
}

/// What iteration `it` trains: whether it imitates, and what its RL updates train. A critic
/// warm-up iteration does not imitate and trains the critic alone.
fn objective(cfg: &TrainConfig, it: usize) -> (bool, RlTarget) {
    if cfg.critic_warming(it) {
        (false, RlTarget::CriticOnly)
    } else {
        (cfg.mode.uses_il(), RlTarget::Both)
    }
}

/// Runs the training loop.
pub fn train(
    prepared: Prepared,
    data: &Dataset,
    cfg: &TrainConfig,
    opts: &RunOptions,
) -> Result<TrainReport> {
    cfg.validate()?;
    let Prepared {
        trainable: t,
        state,
        initialisation,
        optimizer_state,
    } = prepared;
    data.check_feature_dim(t.config.visual_feature_size)?;
    std::fs::create_dir_all(&opts.run_dir).map_err(|e| TrainError::io(&opts.run_dir, e))?;
    let pools = TrainingPools::new(data, cfg)?;
    // --threads N > 1: data-parallel workers; 1 thread runs the loop as it always has.
    let workers = if cfg.threads > 1 {
        Some(Workers::new(cfg.threads)?)
    } else {
        None
    };
    let selection = data.selection_split(&cfg.selection_split);
    let selection = selection.as_deref();
    let vars = t.vars()?;
    let mut opt = AdamW::new(
        t.named_vars()?,
        ParamsAdamW {
            lr: cfg.learning_rate,
            weight_decay: cfg.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    opt.set_threads(cfg.threads);
    match (&optimizer_state, &state) {
        (Some(_), Some(_)) if opts.fresh_optimizer => {
            eprintln!("note: fresh optimizer: AdamW's moments start from zero")
        }
        (Some(path), _) => opt.load(path)?,
        (None, Some(_)) => eprintln!(
            "note: the resumed checkpoint has no {OPTIMIZER_STATE_FILE}; AdamW's moments start \
             from zero"
        ),
        (None, None) => {}
    }
    let mut state = state.unwrap_or(TrainerState {
        iteration: 0,
        episodes: 0,
        best_spl: f64::NEG_INFINITY,
        best_iteration: 0,
        selection_split: selection.map(String::from),
    });
    if state.selection_split.as_deref() != selection {
        // A run that picked on another split (before this trainer, val_unseen): its best SPL
        // is no measure of this selection, so the best checkpoint starts again.
        eprintln!(
            "note: the resumed run picked its checkpoint on {}; picking on {} from here, the \
             best checkpoint starts again",
            state.selection_split.as_deref().unwrap_or("val_unseen"),
            selection.unwrap_or("nothing (the latest evaluation is kept)")
        );
        state.best_spl = f64::NEG_INFINITY;
        state.best_iteration = 0;
        state.selection_split = selection.map(String::from);
    }
    if selection.is_none() {
        eprintln!(
            "note: the data has no {} split: no checkpoint selection, the latest evaluation's \
             checkpoint is kept",
            cfg.selection_split
        );
    }
    let curves_path = opts.run_dir.join("curves.jsonl");
    if state.iteration == 0 && curves_path.exists() {
        std::fs::remove_file(&curves_path).map_err(|e| TrainError::io(&curves_path, e))?;
    }
    let train_mode = if cfg.model_dropout {
        Mode::TRAIN
    } else {
        Mode::TRAIN_NO_DROPOUT
    };
    let bar = if opts.progress {
        let b = ProgressBar::new(cfg.iterations as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} {msg} (eta {eta})",
            )
            .map_err(|e| TrainError::Config(format!("progress bar: {e}")))?
            .progress_chars("=> "),
        );
        b.set_position(state.iteration as u64);
        b
    } else {
        ProgressBar::hidden()
    };
    let mut timings = Timings::default();
    let mut window = Window::new();
    let mut first_loss = f64::NAN;
    let mut last_loss = f64::NAN;
    let mut best_evals: Vec<Evaluation> = Vec::new();
    let mut last_sr: Option<f64> = None;
    let start_iteration = state.iteration;
    let start_episodes = state.episodes;
    let mut last_eval_iteration = None;
    let end = opts
        .stop_after
        .map_or(cfg.iterations, |n| n.min(cfg.iterations));
    for it in start_iteration..end {
        let iter_clock = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, it as u64, 0x7a11));
        let batch: Vec<&EpisodeData> = pools.batch(cfg.seed, it);
        let lr = cfg.learning_rate_at(it);
        opt.set_learning_rate(lr);
        let driver_il = match cfg.il_feedback {
            Feedback::Teacher => Driver::Teacher,
            Feedback::Sample => Driver::Sample,
            Feedback::Mixed if it % 2 == 0 => Driver::Teacher,
            Feedback::Mixed => Driver::Sample,
        };
        let il_options = RolloutOptions {
            max_steps: cfg.max_steps,
            feature_dropout: cfg.feature_dropout,
            env_dropout: cfg.env_dropout,
            env_shift: cfg.env_shift,
            mode: train_mode,
        };
        let updates = if cfg.mode.uses_rl() {
            match cfg.algorithm {
                Algorithm::Ppo => cfg.ppo_epochs,
                Algorithm::A2c => 1,
            }
        } else {
            1
        };
        if let Some(w) = &workers {
            let step = ShardedStep {
                workers: w,
                t: &t,
                vars: &vars,
                data,
                cfg,
                it,
                driver_il,
                il_options,
                train_mode,
                updates,
            };
            step.run(&batch, &mut opt, &mut timings, &mut window, &mut last_sr)?;
        } else {
            let collected = if cfg.mode.uses_rl() {
                let clock = Instant::now();
                let c = collect(&t.frozen, data, &batch, cfg, &mut rng)?;
                timings.collect += clock.elapsed().as_secs_f64();
                window.sr += c.success_rate;
                window.sr_n += 1;
                last_sr = Some(c.success_rate);
                Some(c)
            } else {
                None
            };
            let (uses_il, target) = objective(cfg, it);
            for _ in 0..updates {
                let clock = Instant::now();
                let mut rollout_time = RolloutTiming::default();
                let mut total: Option<Tensor> = None;
                if uses_il {
                    let ro = rollout(&t.model, data, &batch, driver_il, il_options, &mut rng)?;
                    rollout_time.add(&ro.timing);
                    if matches!(driver_il, Driver::Sample) && !cfg.mode.uses_rl() {
                        let sr = ro.success_rate(data, &batch)?;
                        window.sr += sr;
                        window.sr_n += 1;
                        last_sr = Some(sr);
                    }
                    let (il, _) = il_loss(&ro)?;
                    window.il += scalar(&il)?;
                    window.il_n += 1;
                    let weight = if cfg.mode == TrainMode::IlRl {
                        cfg.il_lambda
                    } else {
                        1.0
                    };
                    total = Some((il * weight)?);
                }
                if let Some(c) = &collected {
                    let rl = rl_loss(&t.model, data, &batch, c, cfg, train_mode, target, &mut rng)?;
                    rollout_time.add(&rl.timing);
                    window.rl += scalar(&rl.total)?;
                    window.rl_n += 1;
                    total = Some(match total {
                        Some(x) => (x + rl.total)?,
                        None => rl.total,
                    });
                }
                let Some(loss) = total else {
                    return Err(TrainError::Config("the objective is empty".into()));
                };
                let value = scalar(&loss)?;
                let forward = clock.elapsed().as_secs_f64();
                timings.add_rollout(&rollout_time);
                timings.loss +=
                    (forward - rollout_time.language - rollout_time.observe - rollout_time.step)
                        .max(0.0);
                if !value.is_finite() {
                    return Err(TrainError::NonFinite {
                        iteration: it,
                        what: "loss".into(),
                        value,
                    });
                }
                window.loss += value;
                window.n += 1;
                let clock = Instant::now();
                let mut grads = loss.backward()?;
                timings.backward += clock.elapsed().as_secs_f64();
                let clock = Instant::now();
                let norm = clip_grad_norm(&vars, &mut grads, cfg.grad_clip)?;
                if !norm.is_finite() {
                    return Err(TrainError::NonFinite {
                        iteration: it,
                        what: "gradient norm".into(),
                        value: norm,
                    });
                }
                window.grad_norm += norm;
                opt.step(&grads)?;
                timings.optimizer += clock.elapsed().as_secs_f64();
            }
        }
        state.iteration = it + 1;
        state.episodes += batch.len();
        window.episodes += batch.len();
        window.seconds += iter_clock.elapsed().as_secs_f64();
        let eps = window.episodes as f64 / window.seconds.max(1e-9);
        bar.set_message(format!(
            "loss {:.3} SR {} {:.1} ep/s",
            window.loss / window.n.max(1) as f64,
            last_sr.map_or_else(|| "-".into(), |s| format!("{s:.2}")),
            eps
        ));
        bar.inc(1);
        let is_eval =
            (cfg.eval_every > 0 && state.iteration % cfg.eval_every == 0) || state.iteration == end;
        let is_log = opts.log_every > 0 && state.iteration % opts.log_every == 0;
        if is_log || is_eval {
            let mut point = CurvePoint {
                iteration: state.iteration,
                episodes: state.episodes,
                learning_rate: lr,
                loss: window.loss / window.n.max(1) as f64,
                il_loss: Window::mean(window.il, window.il_n),
                rl_loss: Window::mean(window.rl, window.rl_n),
                train_sr: Window::mean(window.sr, window.sr_n),
                episodes_per_second: eps,
                grad_norm: Window::mean(window.grad_norm, window.n),
                ..CurvePoint::default()
            };
            if first_loss.is_nan() {
                first_loss = point.loss;
            }
            last_loss = point.loss;
            if is_eval {
                let clock = Instant::now();
                // Only the selection split: val_unseen is not looked at until a checkpoint is
                // picked.
                let splits: Vec<&str> = selection.into_iter().collect();
                let evals = evaluate_splits(
                    &t.frozen,
                    data,
                    &splits,
                    cfg,
                    opts,
                    cfg.eval_episodes,
                    workers.as_ref(),
                )?;
                eval_point(&mut point, &evals, selection);
                let spl = selection_spl(&evals, selection);
                let line: Vec<String> = evals
                    .iter()
                    .map(|e| format!("{}: {}", e.split, format_summary(&e.summary)))
                    .collect();
                let msg = format!("iteration {} | {}", state.iteration, line.join(" | "));
                if opts.progress {
                    bar.println(msg);
                } else {
                    eprintln!("{msg}");
                }
                if spl > state.best_spl || !state.best_spl.is_finite() {
                    state.best_spl = spl;
                    state.best_iteration = state.iteration;
                    let meta = metadata(opts, data, cfg, &initialisation, &state, &evals);
                    t.save(&opts.out, &meta, opts.precision, None)?;
                    best_evals = evals.clone();
                }
                let meta = metadata(opts, data, cfg, &initialisation, &state, &evals);
                let last = opts.run_dir.join("last");
                t.save(&last, &meta, StoragePrecision::F32, Some(&state))?;
                opt.save(&last.join(OPTIMIZER_STATE_FILE))?;
                timings.evaluation += clock.elapsed().as_secs_f64();
                last_eval_iteration = Some(state.iteration);
            }
            append_jsonl(&curves_path, &point)?;
            if !opts.progress {
                eprintln!(
                    "iteration {}/{} loss {:.4} il {} rl {} train SR {} lr {:.2e} grad norm {} {:.1} ep/s",
                    state.iteration,
                    cfg.iterations,
                    point.loss,
                    point.il_loss.map_or("-".into(), |v| format!("{v:.4}")),
                    point.rl_loss.map_or("-".into(), |v| format!("{v:.4}")),
                    point.train_sr.map_or("-".into(), |v| format!("{v:.3}")),
                    lr,
                    point.grad_norm.map_or("-".into(), |v| format!("{v:.2}")),
                    eps
                );
            }
            window = Window::new();
        }
    }
    bar.finish_and_clear();
    // The picked checkpoint, as stored, on the selection split and once on val_unseen.
    let clock = Instant::now();
    match evaluate_picked(data, selection, cfg, opts, &state, workers.as_ref())? {
        Some(evals) => best_evals = evals,
        None if last_eval_iteration.is_none() && best_evals.is_empty() => {
            // Nothing stored (resumed a finished run elsewhere): the weights as they are.
            let mut splits: Vec<&str> = selection.into_iter().collect();
            splits.push("val_unseen");
            best_evals = evaluate_splits(
                &t.frozen,
                data,
                &splits,
                cfg,
                opts,
                cfg.eval_episodes,
                workers.as_ref(),
            )?;
        }
        None => {}
    }
    timings.evaluation += clock.elapsed().as_secs_f64();
    if !best_evals.is_empty() {
        let line: Vec<String> = best_evals
            .iter()
            .map(|e| format!("{}: {}", e.split, format_summary(&e.summary)))
            .collect();
        let msg = format!(
            "picked checkpoint (iteration {}, by {}) | {}",
            state.best_iteration,
            selection.unwrap_or("latest"),
            line.join(" | ")
        );
        eprintln!("{msg}");
    }
    let points = read_jsonl(&curves_path).unwrap_or_default();
    write_csv(&opts.run_dir.join("curves.csv"), &points)?;
    if let Err(e) = plot_png(&opts.run_dir.join("curves.png"), &points) {
        eprintln!("warning: {e}");
    }
    let trained = state.episodes.saturating_sub(start_episodes);
    Ok(TrainReport {
        iterations: state.iteration,
        episodes: state.episodes,
        best_iteration: state.best_iteration,
        best_spl: state.best_spl,
        selection_split: state.selection_split.clone(),
        best_evaluations: best_evals,
        episodes_per_second: trained as f64 / timings.training().max(1e-9),
        timings,
        first_loss,
        last_loss,
    })
}

/// Writes evaluation summaries as JSON (`evaluations.json` in the run folder).
pub fn write_evaluations(path: &Path, evals: &[Evaluation]) -> Result<()> {
    let map: HashMap<&str, &Evaluation> = evals.iter().map(|e| (e.split.as_str(), e)).collect();
    let text = serde_json::to_string_pretty(&map)
        .map_err(|e| TrainError::Config(format!("evaluations: {e}")))?;
    std::fs::write(path, text + "\n").map_err(|e| TrainError::io(path, e))
}
