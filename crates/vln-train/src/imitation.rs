//! Imitation learning: cross-entropy of the policy (candidates + STOP) toward the expert action
//! at every step of a rollout (the seed's eq. 13), averaged over decisions.

use candle_core::{Tensor, D};

use crate::error::Result;
use crate::rollout::{Rollout, StepRecord};

/// Log-probabilities `[n, C]` of a step (`-inf` at padding).
pub fn log_probs(step: &StepRecord) -> Result<Tensor> {
    Ok(candle_nn::ops::log_softmax(&step.logits, D::Minus1)?)
}

/// The chosen entries `[n]` of `[n, C]` log-probabilities.
pub fn pick(logp: &Tensor, index: &[usize]) -> Result<Tensor> {
    let idx: Vec<u32> = index.iter().map(|&i| i as u32).collect();
    let idx = Tensor::from_vec(idx, (index.len(), 1), logp.device())?;
    Ok(logp.gather(&idx, 1)?.squeeze(1)?)
}

/// Mean negative log-likelihood of the expert actions over every decision of the rollout, and
/// the share of decisions where the policy's most probable action was the expert's.
pub fn il_loss(rollout: &Rollout) -> Result<(Tensor, f64)> {
    let (sum, n, agree) = il_loss_sum(rollout)?;
    let n = n.max(1);
    let loss = match sum {
        Some(t) => (t / n as f64)?,
        None => Tensor::zeros((), candle_core::DType::F32, &candle_core::Device::Cpu)?,
    };
    Ok((loss, agree as f64 / n as f64))
}

/// The summed negative log-likelihood of the expert actions (`None` without decisions), the
/// number of decisions and how many of them the policy's most probable action got right: the
/// parts of [`il_loss`], for a batch split over workers whose shards are normalised by the
/// whole batch's decision count.
pub fn il_loss_sum(rollout: &Rollout) -> Result<(Option<Tensor>, usize, usize)> {
    let mut total: Option<Tensor> = None;
    let mut agree = 0usize;
    for step in &rollout.steps {
        let logp = log_probs(step)?;
        let nll = pick(&logp, &step.experts)?.sum_all()?.neg()?;
        total = Some(match total {
            Some(t) => (t + nll)?,
            None => nll,
        });
        let best = step.logits.argmax(D::Minus1)?.to_vec1::<u32>()?;
        agree += best
            .iter()
            .zip(&step.experts)
            .filter(|(b, e)| **b as usize == **e)
            .count();
    }
    Ok((total, rollout.decisions(), agree))
}
