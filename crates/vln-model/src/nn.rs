//! Small building blocks on plain candle tensor ops: [`Linear`], [`LayerNorm`], softmax and
//! dropout that switch between fused (inference) and differentiable (training) kernels.

use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// How a forward pass runs.
///
/// `differentiable` selects kernels with backward passes (candle's fused softmax and LayerNorm
/// have none); `dropout` turns the configured dropouts on. Both are off for inference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Mode {
    /// Apply the configured dropouts.
    pub dropout: bool,
    /// Use only ops that candle can back-propagate through.
    pub differentiable: bool,
}

impl Mode {
    /// No-grad inference: fused kernels, no dropout.
    pub const INFERENCE: Mode = Mode {
        dropout: false,
        differentiable: false,
    };
    /// Training: differentiable ops with dropout.
    pub const TRAIN: Mode = Mode {
        dropout: true,
        differentiable: true,
    };
    /// Differentiable ops without dropout (e.g. gradient checks, deterministic training).
    pub const TRAIN_NO_DROPOUT: Mode = Mode {
        dropout: false,
        differentiable: true,
    };
}

/// BERT's initialiser for weights: normal with standard deviation 0.02.
pub const BERT_INIT: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

/// A dense layer `y = x W^T + b` over the last dimension, PyTorch layout (`weight` is
/// `[out, in]`). Inputs of any rank are flattened to one `[rows, in]` matrix, so every row of a
/// batch goes through a single matrix product.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    packed: Option<std::sync::Arc<crate::kernels::PackedLinear>>,
}

impl Linear {
    /// Loads `weight` `[out, in]` and `bias` `[out]` (BERT initialisation for new variables).
    pub fn load(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        Self::load_with_init(vb, in_dim, out_dim, BERT_INIT, Init::Const(0.0))
    }

    /// Loads with explicit initialisers for new variables.
    pub fn load_with_init(
        vb: VarBuilder,
        in_dim: usize,
        out_dim: usize,
        weight_init: Init,
        bias_init: Init,
    ) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", weight_init)?;
        let bias = vb.get_with_hints(out_dim, "bias", bias_init)?;
        Ok(Linear {
            weight,
            bias: Some(bias),
            packed: None,
        })
    }

    /// The layers' outputs side by side: one layer whose weight stacks theirs (`[sum out, in]`)
    /// and whose output is their outputs concatenated over the last dimension. All must have
    /// the same input width; a missing bias counts as zeros.
    pub fn stacked(parts: &[&Linear]) -> Result<Self> {
        let weights: Vec<&Tensor> = parts.iter().map(|l| &l.weight).collect();
        let weight = Tensor::cat(&weights, 0)?;
        let biases = parts
            .iter()
            .map(|l| match &l.bias {
                Some(b) => Ok(b.clone()),
                None => Tensor::zeros(l.weight.dim(0)?, l.weight.dtype(), l.weight.device()),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Linear {
            weight,
            bias: Some(Tensor::cat(&biases, 0)?),
            packed: None,
        })
    }

    /// Builds a layer from tensors.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Linear {
            weight,
            bias,
            packed: None,
        }
    }

    /// Packs the weights for the AVX-512 inference kernel when this CPU has it (no-op
    /// otherwise). A packed layer is no longer differentiable and ignores later changes to the
    /// weight tensor: use it for no-grad inference only.
    pub fn pack_for_inference(&mut self) -> Result<()> {
        self.pack_for_inference_with(crate::kernels::PackedPrecision::F32)
    }

    /// [`Linear::pack_for_inference`] with a chosen weight precision (f16 halves the bytes
    /// streamed per product; arithmetic stays f32).
    pub fn pack_for_inference_with(
        &mut self,
        precision: crate::kernels::PackedPrecision,
    ) -> Result<()> {
        if !crate::kernels::PackedLinear::supported() || !self.weight.device().is_cpu() {
            return Ok(());
        }
        let (n, k) = self.weight.dims2()?;
        let w = self
            .weight
            .to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let b = match &self.bias {
            Some(b) => Some(b.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?),
            None => None,
        };
        self.packed = Some(std::sync::Arc::new(
            crate::kernels::PackedLinear::pack_with(&w, b.as_deref(), n, k, precision),
        ));
        Ok(())
    }

    /// True when the packed inference kernel is in use.
    pub fn is_packed(&self) -> bool {
        self.packed.is_some()
    }

    /// True when it is packed for a bf16 kernel (inputs and weights rounded to bf16).
    pub fn computes_in_bf16(&self) -> bool {
        self.packed.as_ref().is_some_and(|p| p.is_bf16())
    }

    /// The `[out, in]` weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// No-grad inference: `gelu_erf(self.forward(x))`, the GELU fused into the packed
    /// product's epilogue when the layer is packed (the same bits either way).
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = self.forward_packed(x, crate::kernels::Epilogue::BiasGelu) {
            return y;
        }
        // The product's own output: overwritten in place.
        crate::activation::gelu_erf_fresh(self.forward(x)?)
    }

    /// The packed product with `epilogue`, where the layer is packed and `x` is f32.
    fn forward_packed(
        &self,
        x: &Tensor,
        epilogue: crate::kernels::Epilogue,
    ) -> Option<Result<Tensor>> {
        let p = self.packed.as_ref()?;
        (x.dtype() == candle_core::DType::F32).then(|| {
            x.contiguous()?
                .apply_op1_no_bwd(&crate::kernels::PackedMatmul(p, epilogue))
        })
    }

    /// Applies the layer over the last dimension.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = self.forward_packed(x, crate::kernels::Epilogue::Bias) {
            return y;
        }
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        let x2 = x.reshape((rows, in_dim))?;
        let mut y = x2.matmul(&self.weight.t()?)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        let mut out_dims = dims;
        let last = out_dims.len() - 1;
        out_dims[last] = self.weight.dim(0)?;
        y.reshape(out_dims)
    }
}

/// BERT LayerNorm over the last dimension (`weight`, `bias`; epsilon inside the square root).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads `weight` (ones when new) and `bias` (zeros when new).
    pub fn load(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(LayerNorm { weight, bias, eps })
    }

    /// Normalises over the last dimension.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        if mode.differentiable {
            let mean = x.mean_keepdim(D::Minus1)?;
            let centred = x.broadcast_sub(&mean)?;
            let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
            let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
            normed
                .broadcast_mul(&self.weight)?
                .broadcast_add(&self.bias)
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)
        }
    }

    /// `forward(x + residual)`. In no-grad inference, with `x` a product's fresh output that
    /// nothing else holds (the caller's guarantee) and everything f32 on the CPU, the sum and
    /// the normalisation are one pass over `x`'s own storage: no sum tensor, no output buffer.
    pub fn forward_residual(&self, x: Tensor, residual: &Tensor, mode: Mode) -> Result<Tensor> {
        let fused = !mode.differentiable
            && !mode.dropout
            && x.dims() == residual.dims()
            && crate::attention::owns_whole_f32_storage(&x);
        if !fused {
            return self.forward(&(x + residual)?, mode);
        }
        let (residual, weight, bias) = (
            residual.contiguous()?,
            self.weight.contiguous()?,
            self.bias.contiguous()?,
        );
        let op = ResidualLayerNorm {
            weight: &weight,
            bias: &bias,
            eps: self.eps as f32,
        };
        x.inplace_op2(&residual, &op)?;
        Ok(x)
    }
}

/// `x <- LayerNorm(x + residual)` row by row over the last dimension, in place.
struct ResidualLayerNorm<'a> {
    weight: &'a Tensor,
    bias: &'a Tensor,
    eps: f32,
}

impl candle_core::InplaceOp2 for ResidualLayerNorm<'_> {
    fn name(&self) -> &'static str {
        "residual-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &mut candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<()> {
        use crate::attention::f32_slice;
        use candle_core::CpuStorage;
        use rayon::prelude::*;
        let (x, (a, b)) = match (s1, l1.contiguous_offsets()) {
            (CpuStorage::F32(v), Some(r)) => (v, r),
            _ => candle_core::bail!("residual layer norm: expected contiguous f32"),
        };
        let r = match (s2, l2.contiguous_offsets()) {
            (CpuStorage::F32(v), Some((c, d))) => &v[c..d],
            _ => candle_core::bail!("residual layer norm: expected contiguous f32"),
        };
        // The weights are read in place (no copy per call).
        let (gamma_guard, gamma_layout) = self.weight.storage_and_layout();
        let (beta_guard, beta_layout) = self.bias.storage_and_layout();
        let gamma = f32_slice(&gamma_guard, gamma_layout)?;
        let beta = f32_slice(&beta_guard, beta_layout)?;
        let h = l1.dims().last().copied().unwrap_or(0);
        let x = &mut x[a..b];
        if h == 0 || x.len() != r.len() || gamma.len() != h || beta.len() != h {
            candle_core::bail!("residual layer norm: shapes do not match");
        }
        let eps = self.eps;
        #[cfg(target_arch = "x86_64")]
        let (wide, avx2) = (
            crate::cpu_features::CpuFeatures::get().avx512f,
            std::arch::is_x86_feature_detected!("avx2"),
        );
        x.par_chunks_mut(h * 32)
            .zip(r.par_chunks(h * 32))
            .for_each(|(xs, rs)| {
                #[cfg(target_arch = "x86_64")]
                {
                    // SAFETY: each variant runs only where the CPU has its features.
                    if wide {
                        return unsafe {
                            residual_layer_norm_rows_avx512(xs, rs, gamma, beta, eps)
                        };
                    }
                    if avx2 {
                        return unsafe { residual_layer_norm_rows_avx2(xs, rs, gamma, beta, eps) };
                    }
                }
                residual_layer_norm_rows(xs, rs, gamma, beta, eps)
            });
        Ok(())
    }
}

/// Lanes of the LayerNorm sums: a fixed order of additions the compiler can keep in vector
/// registers (a single running sum is a serial chain of scalar adds), the same on every CPU.
const NORM_LANES: usize = 16;

/// The sum of `v` in [`NORM_LANES`] interleaved partial sums, then the partials in order.
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; NORM_LANES];
    let chunks = v.chunks_exact(NORM_LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += f(x);
        }
    }
    for (a, &x) in acc.iter_mut().zip(tail) {
        *a += f(x);
    }
    acc.iter().fold(0f32, |s, &a| s + a)
}

/// `row <- LayerNorm(row + res)` for every row of `xs` (rows of `gamma.len()` values).
#[inline(always)]
fn residual_layer_norm_rows(xs: &mut [f32], rs: &[f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let h = gamma.len();
    for (row, res) in xs.chunks_mut(h).zip(rs.chunks(h)) {
        for (v, &q) in row.iter_mut().zip(res) {
            *v += q;
        }
        let mean = lane_sum(row, |v| v) / h as f32;
        let var = lane_sum(row, |v| (v - mean) * (v - mean)) / h as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
            *v = (*v - mean) * inv * g + b;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn residual_layer_norm_rows_avx512(
    xs: &mut [f32],
    rs: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    residual_layer_norm_rows(xs, rs, gamma, beta, eps)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn residual_layer_norm_rows_avx2(
    xs: &mut [f32],
    rs: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    residual_layer_norm_rows(xs, rs, gamma, beta, eps)
}

/// Softmax over the last dimension.
pub fn softmax_last(x: &Tensor, mode: Mode) -> Result<Tensor> {
    if mode.differentiable {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// Dropout with probability `p` when the mode asks for it.
pub fn dropout(x: &Tensor, p: f64, mode: Mode) -> Result<Tensor> {
    if mode.dropout && p > 0.0 {
        candle_nn::ops::dropout(x, p as f32)
    } else {
        Ok(x.clone())
    }
}

/// The angle feature of a heading and an elevation (radians):
/// `[sin h, cos h, sin e, cos e]` repeated `size / 4` times.
pub fn angle_feature(heading: f32, elevation: f32, size: usize) -> Vec<f32> {
    let (h, e) = (heading as f64, elevation as f64);
    let quad = [
        h.sin() as f32,
        h.cos() as f32,
        e.sin() as f32,
        e.cos() as f32,
    ];
    (0..size).map(|i| quad[i % 4]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// LayerNorm of `x + r` in f64, row by row: the reference.
    fn naive(x: &[f32], r: &[f32], g: &[f32], b: &[f32], h: usize, eps: f64) -> Vec<f32> {
        let mut out = Vec::new();
        for (xs, rs) in x.chunks(h).zip(r.chunks(h)) {
            let v: Vec<f64> = xs.iter().zip(rs).map(|(a, c)| f64::from(a + c)).collect();
            let mean = v.iter().sum::<f64>() / h as f64;
            let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / h as f64;
            for (j, a) in v.iter().enumerate() {
                let y = (a - mean) / (var + eps).sqrt() * f64::from(g[j]) + f64::from(b[j]);
                out.push(y as f32);
            }
        }
        out
    }

    /// The largest |a - b| over the pairs.
    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    }

    #[test]
    fn the_layer_norm_rows_match_a_naive_one_on_every_vector_unit_bit_for_bit() {
        // 37: two full lanes' chunks and a tail of 5; 192: the default model's width.
        for h in [37usize, 192] {
            let rows = 5;
            let x: Vec<f32> = (0..rows * h)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.07 + 3.0)
                .collect();
            let r: Vec<f32> = (0..rows * h)
                .map(|i| ((i * 13 % 29) as f32 - 14.0) * 0.11)
                .collect();
            let g: Vec<f32> = (0..h).map(|j| 0.5 + j as f32 * 0.02).collect();
            let b: Vec<f32> = (0..h).map(|j| j as f32 * 0.01 - 0.2).collect();
            let want = naive(&x, &r, &g, &b, h, 1e-12);
            let mut plain = x.clone();
            residual_layer_norm_rows(&mut plain, &r, &g, &b, 1e-12);
            let worst = max_abs_diff(&plain, &want);
            assert!(worst < 2e-5, "h {h}: {worst}");
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    let mut y = x.clone();
                    // SAFETY: the CPU has AVX2.
                    unsafe { residual_layer_norm_rows_avx2(&mut y, &r, &g, &b, 1e-12) };
                    assert_eq!(y, plain, "h {h}: avx2");
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    let mut y = x.clone();
                    // SAFETY: the CPU has AVX-512F.
                    unsafe { residual_layer_norm_rows_avx512(&mut y, &r, &g, &b, 1e-12) };
                    assert_eq!(y, plain, "h {h}: avx512");
                }
            }
        }
    }

    #[test]
    fn the_fused_residual_layer_norm_matches_a_naive_one() {
        let (rows, h) = (70, 48);
        let dev = Device::Cpu;
        let x: Vec<f32> = (0..rows * h)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.07)
            .collect();
        let r: Vec<f32> = (0..rows * h)
            .map(|i| ((i * 13 % 29) as f32 - 14.0) * 0.11)
            .collect();
        let g: Vec<f32> = (0..h).map(|j| 0.5 + j as f32 * 0.02).collect();
        let b: Vec<f32> = (0..h).map(|j| j as f32 * 0.01 - 0.2).collect();
        let ln = LayerNorm {
            weight: Tensor::from_vec(g.clone(), h, &dev).unwrap(),
            bias: Tensor::from_vec(b.clone(), h, &dev).unwrap(),
            eps: 1e-12,
        };
        let want = naive(&x, &r, &g, &b, h, 1e-12);
        let residual = Tensor::from_vec(r.clone(), (2, rows / 2, h), &dev).unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let worst = |got: &[f32]| max_abs_diff(got, &want);
        // fused, in place
        let fresh = Tensor::from_vec(x.clone(), (2, rows / 2, h), &dev).unwrap();
        let fused = ln
            .forward_residual(fresh, &residual, Mode::INFERENCE)
            .unwrap();
        assert!(
            worst(&flat(&fused)) < 2e-5,
            "fused: {}",
            worst(&flat(&fused))
        );
        // a view (not its whole storage) and the differentiable mode take the general path
        let big =
            Tensor::from_vec([x.clone(), x.clone()].concat(), (4, rows / 2, h), &dev).unwrap();
        let view = big.narrow(0, 2, 2).unwrap();
        let general = ln
            .forward_residual(view, &residual, Mode::INFERENCE)
            .unwrap();
        assert!(worst(&flat(&general)) < 2e-5);
        assert_eq!(
            flat(&big.narrow(0, 0, 2).unwrap()),
            x,
            "the source is untouched"
        );
        let var = candle_core::Var::from_vec(x.clone(), (2, rows / 2, h), &dev).unwrap();
        let train = ln
            .forward_residual(var.as_tensor().clone(), &residual, Mode::TRAIN)
            .unwrap();
        assert!(worst(&flat(&train)) < 2e-5);
        assert_eq!(flat(var.as_tensor()), x, "a variable is never overwritten");
        assert_eq!(train.dtype(), DType::F32);
    }
}
