//! Reinforcement learning: PPO (clipped surrogate, critic value loss, entropy bonus, GAE) and,
//! as an option, A2C (one unclipped update per batch).
//!
//! A batch is first walked by sampling from the current policy without gradients
//! ([`collect`]); every update then replays the same actions through the differentiable network
//! ([`rl_loss`]), so the recurrent state is recomputed with gradients.

use candle_core::{Tensor, D};
use rand_chacha::ChaCha8Rng;
use vln_model::{GrvlnBert, Mode};

use crate::config::{Algorithm, TrainConfig};
use crate::data::{Dataset, EpisodeData};
use crate::error::Result;
use crate::imitation::{log_probs, pick};
use crate::reward::{episode_rewards, gae};
use crate::rollout::{rollout, Driver, RolloutOptions, RolloutTiming};

/// A sampled batch with everything the updates need, per agent and decision.
#[derive(Clone, Debug)]
pub struct Collected {
    /// The actions taken.
    pub actions: Vec<Vec<usize>>,
    /// Log-probability of each action under the collecting policy.
    pub old_log_probs: Vec<Vec<f64>>,
    /// Normalised GAE advantages.
    pub advantages: Vec<Vec<f64>>,
    /// Value targets (GAE returns).
    pub returns: Vec<Vec<f64>>,
    /// Success rate of the sampled walks.
    pub success_rate: f64,
    /// Mean undiscounted reward per episode.
    pub mean_reward: f64,
}

/// Samples a batch from the policy (no dropout, no gradients) and computes the advantages.
pub fn collect(
    model: &GrvlnBert,
    data: &Dataset,
    batch: &[&EpisodeData],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Collected> {
    let mut c = collect_unnormalised(model, data, batch, cfg, rng)?;
    normalise(&mut c.advantages);
    Ok(c)
}

impl Collected {
    /// The shards' collections as one, in shard order, with the advantages normalised over
    /// the whole batch (what [`collect`] gives for the batch, up to the shards' own samples).
    pub fn merge(parts: Vec<(Collected, usize)>) -> Collected {
        let total: usize = parts.iter().map(|(_, n)| n).sum();
        let mut out = Collected {
            actions: Vec::with_capacity(total),
            old_log_probs: Vec::with_capacity(total),
            advantages: Vec::with_capacity(total),
            returns: Vec::with_capacity(total),
            success_rate: 0.0,
            mean_reward: 0.0,
        };
        for (c, n) in parts {
            out.success_rate += c.success_rate * n as f64 / total.max(1) as f64;
            out.mean_reward += c.mean_reward * n as f64 / total.max(1) as f64;
            out.actions.extend(c.actions);
            out.old_log_probs.extend(c.old_log_probs);
            out.advantages.extend(c.advantages);
            out.returns.extend(c.returns);
        }
        normalise(&mut out.advantages);
        out
    }

    /// The agents at `indices` of the batch, in that order.
    pub fn select(&self, indices: &[usize]) -> Collected {
        let pick = |v: &Vec<Vec<f64>>| indices.iter().map(|&i| v[i].clone()).collect();
        Collected {
            actions: indices.iter().map(|&i| self.actions[i].clone()).collect(),
            old_log_probs: pick(&self.old_log_probs),
            advantages: pick(&self.advantages),
            returns: pick(&self.returns),
            success_rate: self.success_rate,
            mean_reward: self.mean_reward,
        }
    }

    /// Decisions (actions) over all agents.
    pub fn decisions(&self) -> usize {
        self.actions.iter().map(Vec::len).sum()
    }
}

/// [`collect`] without normalising the advantages (a shard of a batch split over workers).
pub fn collect_unnormalised(
    model: &GrvlnBert,
    data: &Dataset,
    batch: &[&EpisodeData],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Collected> {
    let options = RolloutOptions {
        max_steps: cfg.max_steps,
        feature_dropout: 0.0,
        env_dropout: 0.0,
        env_shift: 0.0,
        mode: Mode::INFERENCE,
    };
    let ro = rollout(model, data, batch, Driver::Sample, options, rng)?;
    let b = batch.len();
    let mut old: Vec<Vec<f64>> = vec![Vec::new(); b];
    let mut values: Vec<Vec<f64>> = vec![Vec::new(); b];
    for step in &ro.steps {
        let logp = pick(&log_probs(step)?, &step.actions)?.to_vec1::<f32>()?;
        let v = model
            .critic(&step.state, Mode::INFERENCE)?
            .to_vec1::<f32>()?;
        for (k, &i) in step.agents.iter().enumerate() {
            old[i].push(logp[k] as f64);
            values[i].push(v[k] as f64);
        }
    }
    let mut advantages = Vec::with_capacity(b);
    let mut returns = Vec::with_capacity(b);
    let mut reward_sum = 0.0;
    for (i, ep) in batch.iter().enumerate() {
        let agent = &ro.agents[i];
        let rewards = episode_rewards(
            data.graph(ep)?,
            &ep.reference,
            &agent.path,
            ro.actions[i].len(),
            agent.stopped,
            cfg.ndtw_reward,
        );
        reward_sum += rewards.iter().sum::<f64>();
        let (a, r) = gae(&rewards, &values[i], cfg.gamma, cfg.gae_lambda);
        advantages.push(a);
        returns.push(r);
    }
    Ok(Collected {
        success_rate: ro.success_rate(data, batch)?,
        mean_reward: reward_sum / b.max(1) as f64,
        actions: ro.actions,
        old_log_probs: old,
        advantages,
        returns,
    })
}

/// Normalises all advantages of a batch to mean 0 and standard deviation 1.
pub fn normalise(adv: &mut [Vec<f64>]) {
    let all: Vec<f64> = adv.iter().flatten().copied().collect();
    let n = all.len();
    if n < 2 {
        return;
    }
    let mean = all.iter().sum::<f64>() / n as f64;
    let var = all.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n as f64;
    let std = var.sqrt().max(1e-8);
    for a in adv.iter_mut().flatten() {
        *a = (*a - mean) / std;
    }
}

/// The RL loss of one update and what it is made of (means per decision).
#[derive(Clone, Debug)]
pub struct RlLoss {
    /// `policy + value_coef * value - entropy_coef * entropy`.
    pub total: Tensor,
    /// Policy-gradient term (negated surrogate).
    pub policy: f64,
    /// Critic squared error.
    pub value: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Share of decisions whose ratio was clipped (PPO).
    pub clip_fraction: f64,
    /// Time of the replayed rollout.
    pub timing: RolloutTiming,
}

/// The summed parts of the RL loss over a replayed batch (or shard), before the division by
/// the number of decisions.
#[derive(Clone, Debug)]
pub struct RlSums {
    /// Summed negated surrogate.
    pub policy: Tensor,
    /// Summed critic squared error.
    pub value: Tensor,
    /// Summed entropy.
    pub entropy: Tensor,
    /// Decisions whose ratio was clipped.
    pub clipped: usize,
    /// Decisions replayed.
    pub decisions: usize,
    /// Time of the replayed rollout.
    pub timing: RolloutTiming,
}

impl RlSums {
    /// `(policy + value_coef * value - entropy_coef * entropy) / n` and its three parts / n.
    pub fn loss(&self, n: f64, cfg: &TrainConfig) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
        let policy = (&self.policy / n)?;
        let value = (&self.value / n)?;
        let entropy = (&self.entropy / n)?;
        let total = ((&policy + (&value * cfg.value_coef)?)? - (&entropy * cfg.entropy_coef)?)?;
        Ok((total, policy, value, entropy))
    }
}

/// What an RL update trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RlTarget {
    /// The policy and the critic (the PPO or A2C loss).
    Both,
    /// The critic alone (the critic warm-up): its squared error on detached states, so no
    /// gradient reaches the shared network; the policy and entropy terms are zero.
    CriticOnly,
}

/// Replays a collected batch through the differentiable network and returns the PPO (or A2C)
/// loss.
#[allow(clippy::too_many_arguments)]
pub fn rl_loss(
    model: &GrvlnBert,
    data: &Dataset,
    batch: &[&EpisodeData],
    collected: &Collected,
    cfg: &TrainConfig,
    mode: Mode,
    target: RlTarget,
    rng: &mut ChaCha8Rng,
) -> Result<RlLoss> {
    let sums = rl_sums(model, data, batch, collected, cfg, mode, target, rng)?;
    let n = sums.decisions.max(1) as f64;
    let (total, policy, value, entropy) = sums.loss(n, cfg)?;
    Ok(RlLoss {
        total,
        policy: policy.to_scalar::<f32>()? as f64,
        value: value.to_scalar::<f32>()? as f64,
        entropy: entropy.to_scalar::<f32>()? as f64,
        clip_fraction: sums.clipped as f64 / n,
        timing: sums.timing,
    })
}

/// Replays a collected batch (or shard) through the differentiable network and returns the
/// summed parts of the PPO (or A2C) loss.
#[allow(clippy::too_many_arguments)]
pub fn rl_sums(
    model: &GrvlnBert,
    data: &Dataset,
    batch: &[&EpisodeData],
    collected: &Collected,
    cfg: &TrainConfig,
    mode: Mode,
    target: RlTarget,
    rng: &mut ChaCha8Rng,
) -> Result<RlSums> {
    let options = RolloutOptions {
        max_steps: cfg.max_steps,
        feature_dropout: 0.0,
        env_dropout: 0.0,
        env_shift: 0.0,
        mode,
    };
    let ro = rollout(
        model,
        data,
        batch,
        Driver::Replay(&collected.actions),
        options,
        rng,
    )?;
    let dev = candle_core::Device::Cpu;
    let mut policy: Option<Tensor> = None;
    let mut value: Option<Tensor> = None;
    let mut entropy: Option<Tensor> = None;
    let mut clipped = 0usize;
    let add = |acc: &mut Option<Tensor>, t: Tensor| -> Result<()> {
        *acc = Some(match acc.take() {
            Some(a) => (a + t)?,
            None => t,
        });
        Ok(())
    };
    for (t, step) in ro.steps.iter().enumerate() {
        let n = step.agents.len();
        let gather = |src: &Vec<Vec<f64>>| -> Vec<f32> {
            step.agents.iter().map(|&i| src[i][t] as f32).collect()
        };
        let old = Tensor::from_vec(gather(&collected.old_log_probs), n, &dev)?;
        let adv = Tensor::from_vec(gather(&collected.advantages), n, &dev)?;
        let ret = Tensor::from_vec(gather(&collected.returns), n, &dev)?;
        if target == RlTarget::CriticOnly {
            let v = model.critic(&step.state.detach(), mode)?;
            add(&mut value, (v - ret)?.sqr()?.sum_all()?)?;
            continue;
        }
        let logp_all = log_probs(step)?;
        let logp = pick(&logp_all, &step.actions)?;
        let ratio = (&logp - &old)?.exp()?;
        let surrogate = match cfg.algorithm {
            Algorithm::Ppo => {
                let unclipped = (&ratio * &adv)?;
                let clipped_ratio = ratio.clamp(1.0 - cfg.ppo_clip, 1.0 + cfg.ppo_clip)?;
                let r = ratio.to_vec1::<f32>()?;
                clipped += r
                    .iter()
                    .filter(|&&x| (x as f64 - 1.0).abs() > cfg.ppo_clip)
                    .count();
                unclipped.minimum(&(clipped_ratio * &adv)?)?
            }
            Algorithm::A2c => (&ratio * &adv)?,
        };
        add(&mut policy, surrogate.sum_all()?.neg()?)?;
        let v = model.critic(&step.state, mode)?;
        add(&mut value, (v - ret)?.sqr()?.sum_all()?)?;
        let mask = step.valid.ne(0f32)?;
        let safe = mask.where_cond(&logp_all, &logp_all.zeros_like()?)?;
        let ent = (logp_all.exp()? * safe)?.sum(D::Minus1)?.neg()?.sum_all()?;
        add(&mut entropy, ent)?;
    }
    let zero = || Tensor::zeros((), candle_core::DType::F32, &dev);
    Ok(RlSums {
        policy: policy.map_or_else(zero, Ok)?,
        value: value.map_or_else(zero, Ok)?,
        entropy: entropy.map_or_else(zero, Ok)?,
        clipped,
        decisions: ro.decisions(),
        timing: ro.timing,
    })
}
