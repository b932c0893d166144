//! AdamW whose state can be saved and restored. The update is candle-nn's `AdamW` rule
//! (decoupled weight decay, bias-corrected first and second moments, `eps` outside the square
//! root), written out because candle-nn keeps the moment estimates private; with them saved
//! beside the `last/` checkpoint (`optimizer.safetensors`), `--resume` continues exactly where
//! the run stopped.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
pub use candle_nn::ParamsAdamW;

use crate::error::{Result, TrainError};

/// File name of the optimizer state inside a checkpoint directory.
pub const OPTIMIZER_STATE_FILE: &str = "optimizer.safetensors";

/// Name of the step counter inside the state file.
const STEP_KEY: &str = "adamw.step";

struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

/// AdamW over named variables.
pub struct AdamW {
    slots: Vec<Slot>,
    step_t: usize,
    params: ParamsAdamW,
}

impl AdamW {
    /// Zero moments for every floating-point variable.
    pub fn new(vars: Vec<(String, Var)>, params: ParamsAdamW) -> Result<Self> {
        let slots = vars
            .into_iter()
            .filter(|(_, var)| var.dtype().is_float())
            .map(|(name, var)| {
                let m = Var::zeros(var.shape(), var.dtype(), var.device())?;
                let v = Var::zeros(var.shape(), var.dtype(), var.device())?;
                Ok(Slot { name, var, m, v })
            })
            .collect::<std::result::Result<Vec<_>, candle_core::Error>>()?;
        Ok(AdamW {
            slots,
            step_t: 0,
            params,
        })
    }

    /// Sets the learning rate of the next steps.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Steps taken so far (restored by [`Self::load`]).
    pub fn steps(&self) -> usize {
        self.step_t
    }

    /// One update from `grads` (variables without a gradient are left alone).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let ParamsAdamW {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.params;
        let scale_m = 1.0 / (1.0 - beta1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - beta2.powi(self.step_t as i32));
        for s in &self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let next_m = ((s.m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((s.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let decayed = (s.var.as_tensor() * (1.0 - lr * weight_decay))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next = (decayed - (adjusted * lr)?)?;
            s.m.set(&next_m)?;
            s.v.set(&next_v)?;
            s.var.set(&next)?;
        }
        Ok(())
    }

    /// Writes the step count and both moments of every variable (safetensors, f32).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut out: HashMap<String, Tensor> = HashMap::new();
        for s in &self.slots {
            out.insert(
                format!("m.{}", s.name),
                s.m.as_tensor().to_dtype(DType::F32)?,
            );
            out.insert(
                format!("v.{}", s.name),
                s.v.as_tensor().to_dtype(DType::F32)?,
            );
        }
        // Exact as f64 for any realistic step count.
        let step = Tensor::new(&[self.step_t as f64], &candle_core::Device::Cpu)?;
        out.insert(STEP_KEY.into(), step);
        candle_core::safetensors::save(&out, path).map_err(|e| TrainError::Checkpoint {
            path: path.to_path_buf(),
            message: format!("writing the optimizer state: {e}"),
        })
    }

    /// Restores a state written by [`Self::save`] for the same variables; a missing or
    /// mis-shaped moment is an error naming the variable.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let bad = |message: String| TrainError::Checkpoint {
            path: path.to_path_buf(),
            message,
        };
        let device = self
            .slots
            .first()
            .map_or(candle_core::Device::Cpu, |s| s.var.device().clone());
        let saved = candle_core::safetensors::load(path, &device)
            .map_err(|e| bad(format!("reading the optimizer state: {e}")))?;
        let step = saved
            .get(STEP_KEY)
            .ok_or_else(|| bad(format!("no {STEP_KEY} in the optimizer state")))?
            .to_vec1::<f64>()?;
        let step = step.first().copied().unwrap_or(-1.0);
        if !(step >= 0.0 && step.fract() == 0.0) {
            return Err(bad(format!("{STEP_KEY} is {step}, expected a step count")));
        }
        for s in &self.slots {
            for (kind, target) in [("m", &s.m), ("v", &s.v)] {
                let key = format!("{kind}.{}", s.name);
                let t = saved.get(&key).ok_or_else(|| {
                    bad(format!("no moment {key}: the state is of another model"))
                })?;
                if t.dims() != target.dims() {
                    return Err(bad(format!(
                        "moment {key} has shape {:?}, the variable {:?}",
                        t.dims(),
                        target.dims()
                    )));
                }
                target.set(&t.to_dtype(target.dtype())?)?;
            }
        }
        self.step_t = step as usize;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;

    fn grads_of(x: &Var) -> GradStore {
        // loss = sum((x - 3)^2 * w): a gradient that differs per element.
        let w = Tensor::new(&[1f32, 2.0, 0.5], &Device::Cpu).unwrap();
        let loss = ((x.as_tensor() - 3.0).unwrap().sqr().unwrap() * &w)
            .unwrap()
            .sum_all()
            .unwrap();
        loss.backward().unwrap()
    }

    fn params() -> ParamsAdamW {
        ParamsAdamW {
            lr: 0.1,
            weight_decay: 0.01,
            ..ParamsAdamW::default()
        }
    }

    #[test]
    fn same_updates_as_candle_nn_adamw() {
        let start = Tensor::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
        let a = Var::from_tensor(&start).unwrap();
        let b = Var::from_tensor(&start).unwrap();
        let mut ours = AdamW::new(vec![("x".into(), a.clone())], params()).unwrap();
        let mut theirs = candle_nn::AdamW::new(vec![b.clone()], params()).unwrap();
        for _ in 0..5 {
            ours.step(&grads_of(&a)).unwrap();
            theirs.step(&grads_of(&b)).unwrap();
        }
        let (x, y) = (
            a.as_tensor().to_vec1::<f32>().unwrap(),
            b.as_tensor().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(x, y);
        assert_ne!(x, start.to_vec1::<f32>().unwrap());
    }

    #[test]
    fn saved_and_restored_state_continues_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(OPTIMIZER_STATE_FILE);
        let start = Tensor::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
        // Uninterrupted: 6 steps.
        let a = Var::from_tensor(&start).unwrap();
        let mut straight = AdamW::new(vec![("x".into(), a.clone())], params()).unwrap();
        for _ in 0..6 {
            straight.step(&grads_of(&a)).unwrap();
        }
        // 3 steps, save, a new optimizer over a copy of the weights, restore, 3 more.
        let b = Var::from_tensor(&start).unwrap();
        let mut first = AdamW::new(vec![("x".into(), b.clone())], params()).unwrap();
        for _ in 0..3 {
            first.step(&grads_of(&b)).unwrap();
        }
        first.save(&path).unwrap();
        let c = Var::from_tensor(b.as_tensor()).unwrap();
        let mut resumed = AdamW::new(vec![("x".into(), c.clone())], params()).unwrap();
        resumed.load(&path).unwrap();
        assert_eq!(resumed.steps(), 3);
        for _ in 0..3 {
            resumed.step(&grads_of(&c)).unwrap();
        }
        assert_eq!(
            c.as_tensor().to_vec1::<f32>().unwrap(),
            a.as_tensor().to_vec1::<f32>().unwrap()
        );
        // Restarting the moments from zero would not give the same weights.
        let d = Var::from_tensor(b.as_tensor()).unwrap();
        let mut fresh = AdamW::new(vec![("x".into(), d.clone())], params()).unwrap();
        for _ in 0..3 {
            fresh.step(&grads_of(&d)).unwrap();
        }
        assert_ne!(
            d.as_tensor().to_vec1::<f32>().unwrap(),
            a.as_tensor().to_vec1::<f32>().unwrap()
        );
        // A state of another model is refused, naming the variable.
        let e = Var::from_tensor(&start).unwrap();
        let mut other = AdamW::new(vec![("y".into(), e)], params()).unwrap();
        let err = other.load(&path).unwrap_err().to_string();
        assert!(err.contains("m.y"), "{err}");
    }
}
