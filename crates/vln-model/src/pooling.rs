//! The step's attention pooling: softmax weights of the state row's scores over the language
//! rows (or the candidates) and the weighted sum of those rows, which form the new state.
//!
//! In a batch the rows are padded to the batch's longest, and candle's softmax and batched
//! matmul group their sums by the padded length, so an episode's new state moved by rounding
//! with the batch it ran in, and bf16 products downstream could turn that rounding into a
//! bf16 step. For no-grad inference each episode is pooled here over its own valid positions
//! only, in one fixed order, so its weights and its state are the same bits alone and in any
//! batch. Padded positions get weight 0, as the padded softmax gives them (their scores carry
//! the -10000 mask). Training keeps candle's differentiable ops.

use candle_core::{DType, Result, Tensor};

use crate::attention::f32_slice;
use crate::nn::{softmax_last, Mode};

/// `scores` `[B, N]`, `rows` `[B, N, H]`, `valid` `[B, N]` (non-zero where a position is real):
/// the softmax weights `[B, N]` (0 where not valid) and the pooled rows `[B, H]`.
pub(crate) fn attention_pool(
    scores: &Tensor,
    rows: &Tensor,
    valid: &Tensor,
    mode: Mode,
) -> Result<(Tensor, Tensor)> {
    let plain = !mode.differentiable
        && scores.device().is_cpu()
        && scores.dtype() == DType::F32
        && rows.dtype() == DType::F32;
    if !plain {
        let weights = softmax_last(scores, mode)?;
        let pooled = weights.unsqueeze(1)?.matmul(rows)?.squeeze(1)?;
        return Ok((weights, pooled));
    }
    let (b, n) = scores.dims2()?;
    let (rb, rn, h) = rows.dims3()?;
    if (rb, rn) != (b, n) || valid.dims2()? != (b, n) {
        candle_core::bail!(
            "attention pool: scores {b}x{n}, rows {rb}x{rn}x{h}, mask {:?}",
            valid.dims()
        );
    }
    let (scores, rows) = (scores.contiguous()?, rows.contiguous()?);
    let valid = valid.to_dtype(DType::F32)?.contiguous()?;
    let mut weights = vec![0f32; b * n];
    let mut pooled = vec![0f32; b * h];
    {
        let (gs, ls) = scores.storage_and_layout();
        let (gr, lr) = rows.storage_and_layout();
        let (gv, lv) = valid.storage_and_layout();
        let (s, r, v) = (
            f32_slice(&gs, ls)?,
            f32_slice(&gr, lr)?,
            f32_slice(&gv, lv)?,
        );
        for i in 0..b {
            let (si, vi) = (&s[i * n..(i + 1) * n], &v[i * n..(i + 1) * n]);
            let wi = &mut weights[i * n..(i + 1) * n];
            pool_one(si, vi, wi);
            let out = &mut pooled[i * h..(i + 1) * h];
            for (j, &w) in wi.iter().enumerate() {
                if w != 0.0 {
                    let row = &r[(i * n + j) * h..(i * n + j + 1) * h];
                    for (o, x) in out.iter_mut().zip(row) {
                        *o += w * x;
                    }
                }
            }
        }
    }
    let dev = scores.device();
    Ok((
        Tensor::from_vec(weights, (b, n), dev)?,
        Tensor::from_vec(pooled, (b, h), dev)?,
    ))
}

/// Softmax of `scores` over the positions where `valid` is non-zero, into `weights` (0
/// elsewhere; all 0 when none is valid).
fn pool_one(scores: &[f32], valid: &[f32], weights: &mut [f32]) {
    let real = || {
        scores
            .iter()
            .zip(valid)
            .filter(|(_, v)| **v != 0.0)
            .map(|(s, _)| *s)
    };
    let max = real().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        return;
    }
    let mut sum = 0f32;
    for ((w, &s), &v) in weights.iter_mut().zip(scores).zip(valid) {
        if v != 0.0 {
            *w = (s - max).exp();
            sum += *w;
        }
    }
    weights.iter_mut().for_each(|w| *w /= sum);
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn pools_equal_the_padded_softmax_and_ignore_the_padding() {
        let dev = Device::Cpu;
        // Episode 0 has 3 real positions of 5, episode 1 all 5; padded scores carry the mask.
        let scores = vec![
            0.3f32, -1.2, 2.0, -10000.0, -10000.0, 0.1, 0.2, -0.4, 1.5, 0.0,
        ];
        let valid = vec![1f32, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let rows: Vec<f32> = (0..2 * 5 * 3).map(|i| (i as f32 * 0.7).sin()).collect();
        let s = Tensor::from_vec(scores.clone(), (2, 5), &dev).unwrap();
        let v = Tensor::from_vec(valid, (2, 5), &dev).unwrap();
        let r = Tensor::from_vec(rows.clone(), (2, 5, 3), &dev).unwrap();
        let (w, p) = attention_pool(&s, &r, &v, Mode::INFERENCE).unwrap();
        let (w, p) = (
            w.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            p.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        // Hand-computed softmax in f64, padding excluded.
        for (i, real) in [(0usize, 3usize), (1, 5)] {
            let e: Vec<f64> = (0..real)
                .map(|j| (scores[i * 5 + j] as f64).exp())
                .collect();
            let z: f64 = e.iter().sum();
            for j in 0..5 {
                let want = if j < real { e[j] / z } else { 0.0 };
                assert!((w[i * 5 + j] as f64 - want).abs() < 1e-6, "weight {i},{j}");
            }
            for c in 0..3 {
                let want: f64 = (0..real)
                    .map(|j| e[j] / z * rows[(i * 5 + j) * 3 + c] as f64)
                    .sum();
                assert!((p[i * 3 + c] as f64 - want).abs() < 1e-6, "pooled {i},{c}");
            }
        }
        // Episode 0 alone (its 3 positions) gives the same bits as in the padded batch.
        let s0 = Tensor::from_vec(scores[..3].to_vec(), (1, 3), &dev).unwrap();
        let v0 = Tensor::ones((1, 3), DType::F32, &dev).unwrap();
        let r0 = Tensor::from_vec(rows[..9].to_vec(), (1, 3, 3), &dev).unwrap();
        let (w0, p0) = attention_pool(&s0, &r0, &v0, Mode::INFERENCE).unwrap();
        let bits = |t: &Tensor| {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(
            bits(&w0),
            w[..3].iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(
            bits(&p0),
            p[..3].iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }
}
