//! Greedy evaluation on a split, in-process, with the environment's metric code; trajectories
//! in R2R submission format.

use rand::SeedableRng;
use serde::Serialize;
use vln_env::{score_episode, EpisodeScore, Summary, TrajectoryEntry};
use vln_model::{GrvlnBert, Mode};

use crate::data::{Dataset, EpisodeData};
use crate::error::Result;
use crate::parallel::Workers;
use crate::rollout::{rollout, Driver, RolloutOptions};

/// The result of evaluating a split.
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    /// The split.
    pub split: String,
    /// Mean metrics over every episode.
    pub summary: Summary,
    /// The standard error of each mean of `summary` (see [`Summary::standard_errors`]).
    pub standard_error: Summary,
    /// Mean metrics over the history-dependent episodes, when the data marks them.
    pub memory: Option<Summary>,
    /// The standard errors of `memory`.
    pub memory_standard_error: Option<Summary>,
    /// Per-episode scores (instr_id, score), in episode order.
    #[serde(skip)]
    pub scores: Vec<(String, EpisodeScore)>,
    /// The walked trajectories, in episode order.
    #[serde(skip)]
    pub trajectories: Vec<TrajectoryEntry>,
}

/// How an evaluation walks its episodes.
#[derive(Clone, Copy, Debug)]
pub struct EvalOptions {
    /// Episodes per rollout batch.
    pub batch_size: usize,
    /// Most actions per episode.
    pub max_steps: usize,
    /// Keep only the first that many episodes (0: all).
    pub limit: usize,
    /// A diagnosis, not a score: the standard deviation of a per-episode offset added to every
    /// visual channel (the trainer's `--env-shift`: the same house in another decor; 0: none).
    pub env_shift: f64,
    /// A diagnosis too: per-element feature dropout on the visual part (the trainer's
    /// `--feature-dropout`, a fresh mask at every step; 0: none).
    pub feature_dropout: f64,
    /// Seed of the shifts and dropout masks (batch `i` draws from `seed + i`, so any number
    /// of workers agrees).
    pub seed: u64,
}

impl EvalOptions {
    /// Plain greedy evaluation: no shift, no dropout.
    pub fn new(batch_size: usize, max_steps: usize, limit: usize) -> Self {
        Self {
            batch_size,
            max_steps,
            limit,
            env_shift: 0.0,
            feature_dropout: 0.0,
            seed: 0,
        }
    }
}

/// Walks every episode greedily (most probable action, no dropout) in batches and scores it.
/// `limit` keeps only the first that many episodes (0: all).
pub fn evaluate(
    model: &GrvlnBert,
    data: &Dataset,
    split: &str,
    batch_size: usize,
    max_steps: usize,
    limit: usize,
) -> Result<Evaluation> {
    let opts = EvalOptions::new(batch_size, max_steps, limit);
    evaluate_on(model, data, split, &opts, None)
}

/// [`evaluate`] with the rollout batches spread over `workers` (the same batches, each walked
/// exactly as on one thread: the same numbers and trajectories for any number of workers).
pub fn evaluate_on(
    model: &GrvlnBert,
    data: &Dataset,
    split: &str,
    opts: &EvalOptions,
    workers: Option<&Workers>,
) -> Result<Evaluation> {
    let episodes = data.split(split)?;
    let limit = opts.limit;
    let episodes = if limit > 0 && limit < episodes.len() {
        &episodes[..limit]
    } else {
        episodes
    };
    let options = RolloutOptions {
        max_steps: opts.max_steps,
        feature_dropout: opts.feature_dropout,
        env_dropout: 0.0,
        env_shift: opts.env_shift,
        mode: Mode::INFERENCE,
    };
    let batch_size = opts.batch_size;
    let chunks: Vec<&[EpisodeData]> = episodes.chunks(batch_size.max(1)).collect();
    let walk = |i: usize| -> Result<Vec<((String, EpisodeScore), TrajectoryEntry)>> {
        // Greedy rollouts draw random numbers only for the diagnostic shift and dropout.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed.wrapping_add(i as u64));
        let batch: Vec<&EpisodeData> = chunks[i].iter().collect();
        let ro = rollout(model, data, &batch, Driver::Argmax, options, &mut rng)?;
        let mut out = Vec::with_capacity(batch.len());
        for (agent, ep) in ro.agents.iter().zip(&batch) {
            let graph = data.graph(ep)?;
            out.push((
                (
                    ep.episode.instr_id.clone(),
                    score_episode(graph, &ep.reference, &agent.path),
                ),
                agent.entry(ep, data)?,
            ));
        }
        Ok(out)
    };
    let walked: Vec<Result<_>> = match workers {
        Some(w) if w.len() > 1 && chunks.len() > 1 => {
            let sizes: Vec<usize> = chunks.iter().map(|c| c.len()).collect();
            w.map_indices(&sizes, walk)
        }
        _ => (0..chunks.len()).map(walk).collect(),
    };
    let mut scores = Vec::with_capacity(episodes.len());
    let mut trajectories = Vec::with_capacity(episodes.len());
    for chunk in walked {
        for (score, trajectory) in chunk? {
            scores.push(score);
            trajectories.push(trajectory);
        }
    }
    let all: Vec<EpisodeScore> = scores.iter().map(|(_, s)| *s).collect();
    let memory: Option<Vec<EpisodeScore>> = data.memory_ids.get(split).and_then(|ids| {
        let sel: Vec<EpisodeScore> = scores
            .iter()
            .filter(|(id, _)| ids.contains(id))
            .map(|(_, s)| *s)
            .collect();
        (!sel.is_empty()).then_some(sel)
    });
    Ok(Evaluation {
        split: split.to_string(),
        summary: Summary::from_scores(&all),
        standard_error: Summary::standard_errors(&all),
        memory: memory.as_deref().map(Summary::from_scores),
        memory_standard_error: memory.as_deref().map(Summary::standard_errors),
        scores,
        trajectories,
    })
}

/// One line of metrics: `TL NE OSR SR SPL nDTW SDTW` with the episode count.
pub fn format_summary(s: &Summary) -> String {
    format!(
        "TL {:.2}  NE {:.2}  OSR {:.3}  SR {:.3}  SPL {:.3}  nDTW {:.3}  SDTW {:.3}  ({} episodes)",
        s.tl, s.ne, s.osr, s.sr, s.spl, s.ndtw, s.sdtw, s.episodes
    )
}
