//! Gradient clipping by the global norm over every trained variable.

use candle_core::backprop::GradStore;
use candle_core::Var;

use crate::error::Result;

/// The global L2 norm of the gradients of `vars` (variables without a gradient count as 0).
pub fn global_norm(vars: &[Var], grads: &GradStore) -> Result<f64> {
    let mut sum = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sum += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sum.sqrt())
}

/// Scales every gradient so the global norm is at most `max_norm` (0: no clipping). Returns
/// the norm before clipping.
pub fn clip_grad_norm(vars: &[Var], grads: &mut GradStore, max_norm: f64) -> Result<f64> {
    let norm = global_norm(vars, grads)?;
    if max_norm > 0.0 && norm > max_norm && norm.is_finite() {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn clipping_scales_to_the_global_norm() {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[3f32], &dev).unwrap()).unwrap();
        // loss = 3 a0 + 4 a1 + 12 b0 -> grads (3, 4) and (12): norm 13.
        let w = Tensor::new(&[3f32, 4.0], &dev).unwrap();
        let loss = ((a.as_tensor() * &w).unwrap().sum_all().unwrap()
            + (b.as_tensor() * 12.0).unwrap().sum_all().unwrap())
        .unwrap();
        let mut grads = loss.backward().unwrap();
        let vars = vec![a.clone(), b.clone()];
        let norm = clip_grad_norm(&vars, &mut grads, 6.5).unwrap();
        assert!((norm - 13.0).abs() < 1e-5);
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let gb = grads.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!((ga[0] - 1.5).abs() < 1e-4 && (ga[1] - 2.0).abs() < 1e-4);
        assert!((gb[0] - 6.0).abs() < 1e-4);
        assert!((global_norm(&vars, &grads).unwrap() - 6.5).abs() < 1e-3);
    }
}
