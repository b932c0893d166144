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
    normalise(&mut advantages);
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

/// Replays a collected batch through the differentiable network and returns the PPO (or A2C)
/// loss.
pub fn rl_loss(
    model: &GrvlnBert,
    data: &Dataset,
    batch: &[&EpisodeData],
    collected: &Collected,
    cfg: &TrainConfig,
    mode: Mode,
    rng: &mut ChaCha8Rng,
) -> Result<RlLoss> {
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
    let n = ro.decisions().max(1) as f64;
    let zero = || Tensor::zeros((), candle_core::DType::F32, &dev);
    let policy = (policy.map_or_else(zero, Ok)? / n)?;
    let value = (value.map_or_else(zero, Ok)? / n)?;
    let entropy = (entropy.map_or_else(zero, Ok)? / n)?;
    let total = ((&policy + (&value * cfg.value_coef)?)? - (&entropy * cfg.entropy_coef)?)?;
    Ok(RlLoss {
        total,
        policy: policy.to_scalar::<f32>()? as f64,
        value: value.to_scalar::<f32>()? as f64,
        entropy: entropy.to_scalar::<f32>()? as f64,
        clip_fraction: clipped as f64 / n,
        timing: ro.timing,
    })
}
