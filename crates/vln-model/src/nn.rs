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

    /// The `[out, in]` weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Applies the layer over the last dimension.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(p) = &self.packed {
            if x.dtype() == candle_core::DType::F32 {
                return x
                    .contiguous()?
                    .apply_op1_no_bwd(&crate::kernels::PackedMatmul(p));
            }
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
