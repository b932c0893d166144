//! Walking a batch of agents through their graphs with the network choosing (or being told)
//! the actions, exactly as a client drives the server: the agent faces the direction it moved,
//! its elevation stays 0, STOP is the last choice.

use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use vln_env::{candidates, Candidate, TrajectoryEntry};
use vln_model::{GrvlnBert, Mode, StepBatch};

use crate::data::{Dataset, EpisodeData};
use crate::error::{Result, TrainError};
use crate::inputs::{
    environment_mask, environment_shift, select_language, step_tensors, token_batch, ObservationRef,
};

/// Absolute heading in `[0, 2pi)`.
pub fn wrap(h: f64) -> f64 {
    h.rem_euclid(std::f64::consts::TAU)
}

/// Who picks the action at each step.
#[derive(Clone, Copy, Debug)]
pub enum Driver<'a> {
    /// The expert (next hop on the shortest path to the goal; STOP at the goal).
    Teacher,
    /// A sample from the policy.
    Sample,
    /// The most probable action.
    Argmax,
    /// Given actions: `actions[i][t]` for agent `i` at step `t` (from an earlier rollout).
    Replay(&'a [Vec<usize>]),
}

/// Settings of one rollout.
#[derive(Clone, Copy, Debug)]
pub struct RolloutOptions {
    /// Most actions per agent.
    pub max_steps: usize,
    /// Feature dropout on the visual part (0: none).
    pub feature_dropout: f64,
    /// Environment dropout: visual channels dropped for a whole episode (0: none).
    pub env_dropout: f64,
    /// Environment shift: standard deviation of a per-episode offset of every visual
    /// channel (0: none).
    pub env_shift: f64,
    /// How the network runs.
    pub mode: Mode,
}

/// One agent walking one episode.
#[derive(Clone, Debug)]
pub struct Agent {
    /// Current viewpoint.
    pub at: usize,
    /// Goal viewpoint.
    pub goal: usize,
    /// Absolute heading, radians in `[0, 2pi)`.
    pub heading: f64,
    /// Elevation, radians.
    pub elevation: f64,
    /// Visited viewpoints, start first.
    pub path: Vec<usize>,
    /// `(heading, elevation)` at each visited viewpoint.
    pub poses: Vec<(f64, f64)>,
    /// True once the agent chose STOP.
    pub stopped: bool,
    /// True once the agent stopped or ran out of steps.
    pub done: bool,
}

impl Agent {
    /// An agent at the episode's start, facing its initial heading.
    pub fn start(ep: &EpisodeData) -> Self {
        let heading = wrap(ep.episode.heading);
        Agent {
            at: ep.start(),
            goal: ep.goal(),
            heading,
            elevation: 0.0,
            path: vec![ep.start()],
            poses: vec![(heading, 0.0)],
            stopped: false,
            done: false,
        }
    }

    /// The walked trajectory in R2R submission form.
    pub fn entry(&self, ep: &EpisodeData, data: &Dataset) -> Result<TrajectoryEntry> {
        let graph = data.graph(ep)?;
        Ok(TrajectoryEntry {
            instr_id: ep.episode.instr_id.clone(),
            trajectory: self
                .path
                .iter()
                .zip(&self.poses)
                .map(|(&v, &(h, e))| (graph.viewpoint(v).id.clone(), h, e))
                .collect(),
        })
    }
}

/// What one step of a rollout produced, for the agents active at that step (in batch order).
#[derive(Clone, Debug)]
pub struct StepRecord {
    /// Batch positions of the agents that acted.
    pub agents: Vec<usize>,
    /// Action logits `[n, C]` (`-inf` at padding).
    pub logits: Tensor,
    /// 1/0 validity of the logits `[n, C]`.
    pub valid: Tensor,
    /// The new states `[n, H]` (the critic's input).
    pub state: Tensor,
    /// The action each agent took (its STOP index is its candidate count).
    pub actions: Vec<usize>,
    /// The expert action of each agent.
    pub experts: Vec<usize>,
    /// Candidate count (= STOP index) of each agent.
    pub counts: Vec<usize>,
    /// Distance to the goal before the action.
    pub dist_before: Vec<f64>,
    /// Distance to the goal after the action.
    pub dist_after: Vec<f64>,
}

/// A finished rollout.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// The agents at the end.
    pub agents: Vec<Agent>,
    /// One record per step (step `t` holds every agent's `t`-th action).
    pub steps: Vec<StepRecord>,
    /// The actions each agent took, in order.
    pub actions: Vec<Vec<usize>>,
    /// Where the rollout's time went.
    pub timing: RolloutTiming,
}

/// Seconds a rollout spent in each part (forward only; the backward pass is timed by the
/// trainer).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RolloutTiming {
    /// The language pass.
    pub language: f64,
    /// Reading features and building the step inputs.
    pub observe: f64,
    /// The step passes.
    pub step: f64,
}

impl RolloutTiming {
    /// Adds another rollout's times.
    pub fn add(&mut self, other: &RolloutTiming) {
        self.language += other.language;
        self.observe += other.observe;
        self.step += other.step;
    }
}

impl Rollout {
    /// Share of agents that ended within 3 m of the goal.
    pub fn success_rate(&self, data: &Dataset, batch: &[&EpisodeData]) -> Result<f64> {
        let mut ok = 0usize;
        for (a, ep) in self.agents.iter().zip(batch) {
            if data.graph(ep)?.distance(a.at, a.goal) < vln_env::metrics::SUCCESS_DISTANCE {
                ok += 1;
            }
        }
        Ok(ok as f64 / self.agents.len().max(1) as f64)
    }

    /// Number of decisions over all steps and agents.
    pub fn decisions(&self) -> usize {
        self.steps.iter().map(|s| s.agents.len()).sum()
    }
}

/// The expert action at `at`: the candidate holding the next hop of a shortest path to the
/// goal, STOP (= `cands.len()`) at the goal or when the goal cannot be reached.
pub fn expert_action(
    graph: &vln_env::ScanGraph,
    at: usize,
    goal: usize,
    cands: &[Candidate],
) -> usize {
    match graph.next_hop(at, goal) {
        Some(hop) => cands
            .iter()
            .position(|c| c.viewpoint == hop)
            .unwrap_or(cands.len()),
        None => cands.len(),
    }
}

/// Index of a sample from probabilities (`probs` over the valid entries `0..k`).
fn sample(probs: &[f32], k: usize, rng: &mut ChaCha8Rng) -> usize {
    let total: f64 = probs[..k].iter().map(|&p| p as f64).sum();
    let mut u = rng.random::<f64>() * total;
    for (j, &p) in probs[..k].iter().enumerate() {
        u -= p as f64;
        if u <= 0.0 {
            return j;
        }
    }
    k - 1
}

fn argmax(values: &[f32], k: usize) -> usize {
    let mut best = 0;
    for j in 1..k {
        if values[j] > values[best] {
            best = j;
        }
    }
    best
}

/// Runs a batch of episodes to the end (every agent stopped or out of steps).
pub fn rollout(
    model: &GrvlnBert,
    data: &Dataset,
    batch: &[&EpisodeData],
    driver: Driver<'_>,
    options: RolloutOptions,
    rng: &mut ChaCha8Rng,
) -> Result<Rollout> {
    let cfg = model.config();
    let device = Device::Cpu;
    let seqs: Vec<&[u32]> = batch.iter().map(|e| e.tokens.as_slice()).collect();
    let mut timing = RolloutTiming::default();
    let clock = Instant::now();
    let (ids, valid) = token_batch(&seqs, &device)?;
    let lang = model.encode_language(&ids, Some(&valid), options.mode)?;
    timing.language += clock.elapsed().as_secs_f64();
    let b = batch.len();
    let mut states: Vec<Tensor> = (0..b)
        .map(|i| lang.initial_state.narrow(0, i, 1))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let mut agents: Vec<Agent> = batch.iter().map(|e| Agent::start(e)).collect();
    let dim = cfg.visual_feature_size;
    // One mask per episode, drawn before the walk so that it holds at every step.
    let env_masks: Option<Vec<Vec<f32>>> = (options.env_dropout > 0.0).then(|| {
        (0..b)
            .map(|_| environment_mask(dim, options.env_dropout, rng))
            .collect()
    });
    let env_shifts: Option<Vec<Vec<f32>>> = (options.env_shift > 0.0).then(|| {
        (0..b)
            .map(|_| environment_shift(dim, options.env_shift, rng))
            .collect()
    });
    let graphs = batch
        .iter()
        .map(|e| data.graph(e))
        .collect::<Result<Vec<_>>>()?;
    let mut steps = Vec::new();
    let mut actions: Vec<Vec<usize>> = vec![Vec::new(); b];
    for t in 0..options.max_steps {
        let active: Vec<usize> = (0..b).filter(|&i| !agents[i].done).collect();
        if active.is_empty() {
            break;
        }
        let clock = Instant::now();
        let mut cands: Vec<Vec<Candidate>> = Vec::with_capacity(active.len());
        let mut panoramas = Vec::with_capacity(active.len());
        for &i in &active {
            let g = graphs[i];
            let a = &agents[i];
            cands.push(candidates(g, a.at, a.heading));
            let vp = &g.viewpoint(a.at).id;
            panoramas.push(data.features.view_features(&batch[i].episode.scan, vp)?);
        }
        let obs: Vec<ObservationRef<'_>> = active
            .iter()
            .enumerate()
            .map(|(k, &i)| ObservationRef {
                panorama: &panoramas[k],
                candidates: &cands[k],
                heading: agents[i].heading,
                elevation: agents[i].elevation,
                channel_scale: env_masks.as_ref().map(|m| m[i].as_slice()),
                channel_shift: env_shifts.as_ref().map(|m| m[i].as_slice()),
            })
            .collect();
        let dropout =
            (options.feature_dropout > 0.0).then_some((&mut *rng, options.feature_dropout));
        let inputs = step_tensors(&obs, dim, cfg.angle_feature_size, dropout, &device)?;
        drop(obs);
        drop(panoramas);
        timing.observe += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let sub = select_language(&lang, &active)?;
        let state_refs: Vec<&Tensor> = active.iter().map(|&i| &states[i]).collect();
        let state = Tensor::cat(&state_refs, 0)?;
        let out = model.step(
            &StepBatch {
                language: &sub,
                language_parts: None,
                state: &state,
                agent_angle: &inputs.agent_angle,
                candidates: &inputs.candidates,
                candidate_valid: &inputs.valid,
            },
            options.mode,
        )?;
        timing.step += clock.elapsed().as_secs_f64();
        let needs_probs = matches!(driver, Driver::Sample | Driver::Argmax);
        let probs = if needs_probs {
            Some(out.probabilities.to_vec2::<f32>()?)
        } else {
            None
        };
        let mut record = StepRecord {
            agents: active.clone(),
            logits: out.logits.clone(),
            valid: inputs.valid.clone(),
            state: out.state.clone(),
            actions: Vec::with_capacity(active.len()),
            experts: Vec::with_capacity(active.len()),
            counts: Vec::with_capacity(active.len()),
            dist_before: Vec::with_capacity(active.len()),
            dist_after: Vec::with_capacity(active.len()),
        };
        for (k, &i) in active.iter().enumerate() {
            let g = graphs[i];
            let cs = &cands[k];
            let n = cs.len();
            let expert = expert_action(g, agents[i].at, agents[i].goal, cs);
            let action = match driver {
                Driver::Teacher => expert,
                Driver::Sample => sample(&probs.as_ref().expect("probs")[k], n + 1, rng),
                Driver::Argmax => argmax(&probs.as_ref().expect("probs")[k], n + 1),
                Driver::Replay(given) => *given.get(i).and_then(|a| a.get(t)).ok_or_else(|| {
                    TrainError::Config(format!("replay: no action for agent {i} at step {t}"))
                })?,
            };
            if action > n {
                return Err(TrainError::Config(format!(
                    "replay: action {action} for agent {i} at step {t}, but it has {n} candidates + STOP"
                )));
            }
            let before = g.distance(agents[i].at, agents[i].goal);
            let a = &mut agents[i];
            if action == n {
                a.stopped = true;
                a.done = true;
            } else {
                let c = &cs[action];
                a.heading = wrap(a.heading + c.heading);
                a.elevation = 0.0;
                a.at = c.viewpoint;
                a.path.push(c.viewpoint);
                a.poses.push((a.heading, a.elevation));
            }
            if t + 1 == options.max_steps {
                a.done = true;
            }
            let after = g.distance(a.at, a.goal);
            actions[i].push(action);
            record.actions.push(action);
            record.experts.push(expert);
            record.counts.push(n);
            record.dist_before.push(before);
            record.dist_after.push(after);
            states[i] = out.state.narrow(0, k, 1)?;
        }
        steps.push(record);
    }
    Ok(Rollout {
        agents,
        steps,
        actions,
        timing,
    })
}
