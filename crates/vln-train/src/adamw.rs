//! AdamW whose state can be saved and restored. The update is candle-nn's `AdamW` rule
//! (decoupled weight decay, bias-corrected first and second moments, `eps` outside the square
//! root), written out because candle-nn keeps the moment estimates private; with them saved
//! beside the `last/` checkpoint (`optimizer.safetensors`), `--resume` continues exactly where
//! the run stopped.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp2, InplaceOp3, Layout, Tensor, Var};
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

/// Elements below which a fused update runs on the calling thread alone (in practice only the
/// word-embedding table is split: starting threads costs more than small variables take).
const SPLIT_MIN: usize = 1 << 20;

fn f32_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("adamw: the {what} must be a contiguous f32 tensor"),
    }
}

fn f32_of_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("adamw: the {what} must be a contiguous f32 tensor"),
    }
}

/// Runs `f(offset, chunk)` over `dst` in `threads` contiguous chunks side by side (one chunk
/// below [`SPLIT_MIN`] elements). Every element is computed the same way whatever the split.
fn for_chunks(dst: &mut [f32], threads: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let n = dst.len();
    if threads <= 1 || n < SPLIT_MIN {
        f(0, dst);
        return;
    }
    let chunk = n.div_ceil(threads);
    let f = &f;
    std::thread::scope(|s| {
        let mut parts = dst.chunks_mut(chunk).enumerate();
        let first = parts.next();
        for (k, part) in parts {
            s.spawn(move || f(k * chunk, part));
        }
        // the calling thread takes the first chunk
        if let Some((_, part)) = first {
            f(0, part);
        }
    });
}

/// `m <- m * beta + g * (1 - beta)` (first moment) or `v <- v * beta + g^2 * (1 - beta)`
/// (second), in place, with exactly candle's per-element f32 operations (`affine` is
/// `x * mul + add` with both cast to f32).
struct MomentUpdate {
    beta: f32,
    one_minus_beta: f32,
    square: bool,
    threads: usize,
}

impl InplaceOp2 for MomentUpdate {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let g = f32_of(s2, l2, "gradient")?;
        let m = f32_of_mut(s1, l1, "moment")?;
        if g.len() != m.len() {
            candle_core::bail!("adamw: gradient of {} for {} values", g.len(), m.len());
        }
        let (b, c, square) = (self.beta, self.one_minus_beta, self.square);
        for_chunks(m, self.threads, |at, part| {
            let g = &g[at..at + part.len()];
            for (x, &gi) in part.iter_mut().zip(g) {
                let gg = if square { gi * gi } else { gi };
                *x = (*x * b + 0.0) + (gg * c + 0.0);
            }
        });
        Ok(())
    }
}

/// `w <- w * (1 - lr wd) - lr * (m * scale_m) / (sqrt(v * scale_v) + eps)`, in place, with
/// exactly candle's per-element f32 operations.
struct WeightUpdate {
    decay: f32,
    scale_m: f32,
    scale_v: f32,
    eps: f32,
    lr: f32,
    threads: usize,
}

impl InplaceOp3 for WeightUpdate {
    fn name(&self) -> &'static str {
        "adamw-weights"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<()> {
        let m = f32_of(s2, l2, "first moment")?;
        let v = f32_of(s3, l3, "second moment")?;
        let w = f32_of_mut(s1, l1, "variable")?;
        if m.len() != w.len() || v.len() != w.len() {
            candle_core::bail!("adamw: moments of another size than the variable");
        }
        let WeightUpdate {
            decay,
            scale_m,
            scale_v,
            eps,
            lr,
            ..
        } = *self;
        for_chunks(w, self.threads, |at, part| {
            let len = part.len();
            let (m, v) = (&m[at..at + len], &v[at..at + len]);
            for ((x, &mi), &vi) in part.iter_mut().zip(m).zip(v) {
                let m_hat = mi * scale_m + 0.0;
                let v_hat = vi * scale_v + 0.0;
                let decayed = *x * decay + 0.0;
                let adjusted = m_hat / (v_hat.sqrt() * 1.0 + eps);
                *x = decayed - (adjusted * lr + 0.0);
            }
        });
        Ok(())
    }
}

/// candle-nn's AdamW rule for one variable at step `t` (1-based), fused: three in-place passes
/// (first moment, second moment, weights) instead of a dozen tensor operations, each element
/// computed with exactly the f32 operations candle-nn's chain performs (the same bits; the
/// test `same_updates_as_candle_nn_adamw` checks it), split over `threads` for large variables.
fn update_slot(
    s: &Slot,
    grads: &GradStore,
    params: &ParamsAdamW,
    t: usize,
    threads: usize,
) -> Result<()> {
    let Some(g) = grads.get(s.var.as_tensor()) else {
        return Ok(());
    };
    let g = g.contiguous()?;
    let ParamsAdamW {
        lr,
        beta1,
        beta2,
        eps,
        weight_decay,
    } = *params;
    let scale_m = 1.0 / (1.0 - beta1.powi(t as i32));
    let scale_v = 1.0 / (1.0 - beta2.powi(t as i32));
    if s.var.dtype() != DType::F32 || !s.var.device().is_cpu() {
        // The tensor-operation form, for what the fused kernels do not cover.
        let next_m = ((s.m.as_tensor() * beta1)? + (&g * (1.0 - beta1))?)?;
        let next_v = ((s.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
        let m_hat = (&next_m * scale_m)?;
        let v_hat = (&next_v * scale_v)?;
        let decayed = (s.var.as_tensor() * (1.0 - lr * weight_decay))?;
        let adjusted = (m_hat / (v_hat.sqrt()? + eps)?)?;
        let next = (decayed - (adjusted * lr)?)?;
        s.m.set(&next_m)?;
        s.v.set(&next_v)?;
        s.var.set(&next)?;
        return Ok(());
    }
    s.m.as_tensor().inplace_op2(
        &g,
        &MomentUpdate {
            beta: beta1 as f32,
            one_minus_beta: (1.0 - beta1) as f32,
            square: false,
            threads,
        },
    )?;
    s.v.as_tensor().inplace_op2(
        &g,
        &MomentUpdate {
            beta: beta2 as f32,
            one_minus_beta: (1.0 - beta2) as f32,
            square: true,
            threads,
        },
    )?;
    s.var.as_tensor().inplace_op3(
        s.m.as_tensor(),
        s.v.as_tensor(),
        &WeightUpdate {
            decay: (1.0 - lr * weight_decay) as f32,
            scale_m: scale_m as f32,
            scale_v: scale_v as f32,
            eps: eps as f32,
            lr: lr as f32,
            threads,
        },
    )?;
    Ok(())
}

/// AdamW over named variables.
pub struct AdamW {
    slots: Vec<Slot>,
    step_t: usize,
    params: ParamsAdamW,
    threads: usize,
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
            threads: 1,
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
        let params = self.params.clone();
        for s in &self.slots {
            update_slot(s, grads, &params, self.step_t, self.threads)?;
        }
        Ok(())
    }

    /// Splits the update of every large variable over this many threads (the weights do not
    /// depend on it: each element is computed alike).
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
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
        // on two workers: the same weights
        let c = Var::from_tensor(&start).unwrap();
        let d = Var::from_tensor(&Tensor::new(&[4f32, 5.0], &Device::Cpu).unwrap()).unwrap();
        let mut split = AdamW::new(
            vec![("x".into(), c.clone()), ("y".into(), d.clone())],
            params(),
        )
        .unwrap();
        split.set_threads(2);
        for _ in 0..5 {
            split.step(&grads_of(&c)).unwrap();
        }
        assert_eq!(c.as_tensor().to_vec1::<f32>().unwrap(), x);
        assert_eq!(split.steps(), 5);
        assert_eq!(d.as_tensor().to_vec1::<f32>().unwrap(), vec![4.0, 5.0]);
    }

    #[test]
    fn the_fused_update_equals_candle_nn_on_a_large_split_variable() {
        // Large enough to be split over threads; values of every sign and magnitude.
        let n = SPLIT_MIN + 17;
        let start: Vec<f32> = (0..n)
            .map(|i| ((i as f32) * 0.37).sin() * 10f32.powi((i % 7) as i32 - 3))
            .collect();
        let weights: Vec<f32> = (0..n).map(|i| ((i as f32) * 1.3).cos()).collect();
        let dev = Device::Cpu;
        let w = Tensor::from_vec(weights, n, &dev).unwrap();
        let grads = |x: &Var| {
            ((x.as_tensor() - 0.5).unwrap().sqr().unwrap() * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
        };
        let t = Tensor::from_vec(start, n, &dev).unwrap();
        let a = Var::from_tensor(&t).unwrap();
        let b = Var::from_tensor(&t).unwrap();
        let mut ours = AdamW::new(vec![("x".into(), a.clone())], params()).unwrap();
        ours.set_threads(3);
        let mut theirs = candle_nn::AdamW::new(vec![b.clone()], params()).unwrap();
        for _ in 0..4 {
            ours.step(&grads(&a)).unwrap();
            theirs.step(&grads(&b)).unwrap();
        }
        let (x, y) = (
            a.as_tensor().to_vec1::<f32>().unwrap(),
            b.as_tensor().to_vec1::<f32>().unwrap(),
        );
        assert!(x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()));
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
