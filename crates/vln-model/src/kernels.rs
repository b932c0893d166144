//! A packed f32 linear layer for no-grad inference with an AVX-512 micro-kernel.
//!
//! Skinny products (a step at batch 1 multiplies 16 rows by each weight matrix) are memory
//! bound: the weights should be streamed once, without the packing copy a general GEMM makes on
//! every call. [`PackedLinear`] packs `W^T` once, at load time, into column panels of 32
//! (`[K, 32]` each, contiguous), and multiplies with an 8 x 32 register tile (16 zmm
//! accumulators, broadcast-FMA over K) on as many threads as rayon has. The kernel is selected at
//! run time with `is_x86_feature_detected!("avx512f")`; without AVX-512 [`PackedLinear::supported`]
//! is false and callers keep the plain candle matmul.
//!
//! With [`PackedPrecision::Bf16`] the weights are packed as bf16 instead and multiplied by the
//! AMX or the AVX512-BF16 micro-kernel ([`bf16`], and the private `amx` module): activations are converted to bf16
//! per call, products are accumulated in f32.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape};
use rayon::prelude::*;

mod amx;
pub mod bf16;
pub mod huge;

pub use bf16::Bf16Kernel;

/// Columns per panel (two 16-lane vectors).
const NR: usize = 32;
/// Rows per register tile.
const MR: usize = 8;

/// `y = x W^T + b` with `W^T` packed into panels of 32 columns.
#[derive(Debug)]
pub struct PackedLinear {
    k: usize,
    n: usize,
    panels: Panels,
    bias: Vec<f32>,
}

/// Packed weight storage: f32, or f16 (half the bytes to stream; widened to f32 in registers,
/// products and sums stay f32).
#[derive(Debug)]
enum Panels {
    F32(huge::WeightBuf<f32>),
    F16(huge::WeightBuf<u16>),
    Bf16(bf16::Bf16Panels),
}

impl Panels {
    /// Bytes of packed weights.
    fn bytes(&self) -> usize {
        match self {
            Panels::F32(w) => w.len() * 4,
            Panels::F16(w) => w.len() * 2,
            Panels::Bf16(p) => p.data.len() * 2,
        }
    }
}

/// Precision of packed weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PackedPrecision {
    /// f32 weights (exact).
    #[default]
    F32,
    /// f16 weights, f32 arithmetic (weights rounded to f16).
    F16,
    /// bf16 weights and activations, f32 accumulation, on the given kernel. Where the kernel is
    /// not available, packing falls back to the next one (AMX -> AVX512-BF16 -> f32); see
    /// [`PackedLinear::kernel_name`].
    Bf16(Bf16Kernel),
    /// Weights and activations each split in two bf16 parts (`hi = bf16(v)`, `lo = bf16(v -
    /// hi)`) and three bf16 products summed in f32 (`hi·hi + lo·hi + hi·lo`) on the given
    /// kernel: within about 2^-16 of f32 per term, exact for f16 weights and f16 inputs up to
    /// the `lo·lo` term, at a third of the bf16 kernel's rate (on AMX faster than the f32
    /// kernel at wide outputs, not at narrow ones: see the model README's kernel table). For
    /// the products whose rounding would move the logits. Without a bf16 kernel it packs f32.
    Bf16x3(Bf16Kernel),
}

impl PackedLinear {
    /// True when this machine has the AVX-512 kernel.
    /// (`crate::cpu_features::CpuFeatures`, which `VLN_MODEL_DISABLE_CPU_FEATURES` can hide.)
    pub fn supported() -> bool {
        crate::cpu_features::CpuFeatures::get().avx512f
    }

    /// Packs a PyTorch-layout weight `[n, k]` (row-major) and an optional bias `[n]`.
    pub fn pack(weight: &[f32], bias: Option<&[f32]>, n: usize, k: usize) -> Self {
        Self::pack_with(weight, bias, n, k, PackedPrecision::F32)
    }

    /// Packs with a chosen weight precision.
    pub fn pack_with(
        weight: &[f32],
        bias: Option<&[f32]>,
        n: usize,
        k: usize,
        precision: PackedPrecision,
    ) -> Self {
        let panels_n = n.div_ceil(NR);
        let mut b = vec![0f32; panels_n * NR];
        if let Some(bias) = bias {
            b[..n].copy_from_slice(bias);
        }
        if let PackedPrecision::Bf16(kernel) | PackedPrecision::Bf16x3(kernel) = precision {
            if let Some(kernel) = kernel.or_fallback() {
                let panels = if matches!(precision, PackedPrecision::Bf16x3(_)) {
                    bf16::Bf16Panels::pack_split(weight, n, k, kernel)
                } else {
                    bf16::Bf16Panels::pack(weight, n, k, kernel)
                };
                return PackedLinear {
                    k,
                    n,
                    panels: Panels::Bf16(panels),
                    bias: b,
                };
            }
            tracing::warn!("bf16 requested but this CPU has no bf16 kernel: packing f32");
        }
        let mut panels = vec![0f32; panels_n * k * NR];
        for p in 0..panels_n {
            let base = p * k * NR;
            for j in 0..NR.min(n - p * NR) {
                let row = &weight[(p * NR + j) * k..(p * NR + j + 1) * k];
                for (kk, w) in row.iter().enumerate() {
                    panels[base + kk * NR + j] = *w;
                }
            }
        }
        let panels = match precision {
            PackedPrecision::F32 | PackedPrecision::Bf16(_) | PackedPrecision::Bf16x3(_) => {
                Panels::F32(huge::WeightBuf::copy_of(&panels))
            }
            PackedPrecision::F16 => {
                let half: Vec<u16> = panels
                    .into_iter()
                    .map(|v| half::f16::from_f32(v).to_bits())
                    .collect();
                Panels::F16(huge::WeightBuf::copy_of(&half))
            }
        };
        PackedLinear {
            k,
            n,
            panels,
            bias: b,
        }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.k
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.n
    }

    /// Bytes of packed weights (what one product streams).
    pub fn weight_bytes(&self) -> usize {
        self.panels.bytes()
    }

    /// True when it runs a bf16 kernel on inputs and weights rounded to bf16 (not split).
    pub fn is_bf16(&self) -> bool {
        matches!(&self.panels, Panels::Bf16(p) if !p.split)
    }

    /// The kernel this layer runs: `amx-bf16`, `avx512-bf16`, `avx512-f32` or `avx512-f16w`
    /// (f16 weights, f32 arithmetic); split bf16 (`PackedPrecision::Bf16x3`): `amx-bf16x3`,
    /// `avx512-bf16x3`.
    pub fn kernel_name(&self) -> &'static str {
        match &self.panels {
            Panels::F32(_) => "avx512-f32",
            Panels::F16(_) => "avx512-f16w",
            Panels::Bf16(p) => match (p.kernel, p.split) {
                (Bf16Kernel::Amx, true) => "amx-bf16x3",
                (Bf16Kernel::Avx512, true) => "avx512-bf16x3",
                (kernel, false) => kernel.name(),
            },
        }
    }

    /// `out[m, n] = x[m, k] W^T + b`; `x` row-major `[m, k]`, `out` `[m, n]`.
    pub fn forward(&self, x: &[f32], m: usize, out: &mut [f32]) {
        self.forward_with(x, m, out, Epilogue::Bias)
    }

    /// [`Self::forward`] with a chosen epilogue.
    pub fn forward_with(&self, x: &[f32], m: usize, out: &mut [f32], epilogue: Epilogue) {
        assert_eq!(out.len(), m * self.n, "packed linear: output size");
        // SAFETY: `out` is valid for `m * n` floats (checked above).
        unsafe { self.forward_raw(x, m, out.as_mut_ptr(), epilogue) }
    }

    /// Like [`Self::forward_with`] into a new vector, without zero-filling it first (every
    /// element is written by the kernels before the vector is returned).
    pub fn forward_vec(&self, x: &[f32], m: usize, epilogue: Epilogue) -> Vec<f32> {
        let len = m * self.n;
        let mut out = Vec::<f32>::with_capacity(len);
        // SAFETY: the capacity holds `len` floats; `forward_raw` writes every one of them
        // (each (row, column) of the output belongs to exactly one stored tile), and only then
        // is the length set.
        unsafe {
            self.forward_raw(x, m, out.as_mut_ptr(), epilogue);
            out.set_len(len);
        }
        out
    }

    /// # Safety
    /// `out` must be valid for writing `m * n` floats, which the call writes all of and never
    /// reads.
    unsafe fn forward_raw(&self, x: &[f32], m: usize, out: *mut f32, epilogue: Epilogue) {
        assert_eq!(x.len(), m * self.k, "packed linear: input size");
        if let Panels::Bf16(p) = &self.panels {
            return bf16::forward(p, &self.bias, x, (m, self.k, self.n), out, epilogue);
        }
        let panels_n = self.n.div_ceil(NR);
        let threads = rayon::current_num_threads().max(1);
        let (row_chunk, chunk) = task_shape(m, panels_n, threads, self.panels.bytes());
        let row_chunks = m.div_ceil(row_chunk);
        let panel_chunks = panels_n.div_ceil(chunk);
        let out_ptr = SendPtr(out);
        (0..row_chunks * panel_chunks)
            .into_par_iter()
            .for_each(|t| {
                let out_ptr = &out_ptr;
                let (rc, c) = (t / panel_chunks, t % panel_chunks);
                let (r0, r1) = (rc * row_chunk, ((rc + 1) * row_chunk).min(m));
                for p in c * chunk..((c + 1) * chunk).min(panels_n) {
                    let range = p * self.k * NR..(p + 1) * self.k * NR;
                    let bias = &self.bias[p * NR..(p + 1) * NR];
                    let cols = NR.min(self.n - p * NR);
                    // The panel's weights, and the kernel for their precision.
                    let (run, panel): (Kernel, *const u8) = match &self.panels {
                        Panels::F32(w) => (kernel::<false>, w[range].as_ptr().cast()),
                        Panels::F16(w) => (kernel::<true>, w[range].as_ptr().cast()),
                        Panels::Bf16(_) => unreachable!("handled above"),
                    };
                    let mut m0 = r0;
                    while m0 < r1 {
                        let rows = MR.min(r1 - m0);
                        // SAFETY: the feature was checked by `supported()` before packing was used
                        // (see `Linear::pack_for_inference`); tiles write disjoint (row, panel)
                        // blocks of `out`, which outlives the parallel loop.
                        unsafe {
                            let xs = &x[m0 * self.k..(m0 + rows) * self.k];
                            let o = out_ptr.0.add(m0 * self.n + p * NR);
                            run(xs, self.k, rows, panel, bias, o, self.n, cols);
                            if epilogue == Epilogue::BiasGelu {
                                for r in 0..rows {
                                    let row =
                                        std::slice::from_raw_parts_mut(o.add(r * self.n), cols);
                                    crate::activation::gelu_row_in_place_avx512(row);
                                }
                            }
                        }
                        m0 += rows;
                    }
                }
            });
    }
}

/// What a packed product does to its sums as it stores them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Epilogue {
    /// `+ bias`.
    #[default]
    Bias,
    /// `gelu(+ bias)` (exact-erf GELU, `activation::gelu`): applied to each stored row while it
    /// is still in L1, instead of a separate pass over the whole output (BERT's intermediate
    /// product); the same bits as the product followed by `activation::gelu_slice`.
    BiasGelu,
}

/// The f32 micro-kernel's signature, for f32 (`kernel::<false>`) or f16 (`kernel::<true>`)
/// panels: `x` rows, `k`, rows, panel, bias, output, output stride, columns.
type Kernel = unsafe fn(&[f32], usize, usize, *const u8, &[f32], *mut f32, usize, usize);

/// How the f32 kernel splits a product into tasks: `(rows per task, panels per task)`.
///
/// Small weights (the default model's, up to its 2176 x 192 visual projection) with many rows:
/// row chunks of 32-128 (a multiple of the tile height) over all panels, so a chunk of
/// activations stays in L2 while every panel passes over it and both threads get equal
/// shares (split by panels alone, a 192-column layer is 6 panels: 3 tasks, one thread doing
/// two of them). Large weights or few rows: whole panels per task, each weight streamed once.
fn task_shape(m: usize, panels_n: usize, threads: usize, weight_bytes: usize) -> (usize, usize) {
    const SMALL_WEIGHTS: usize = 4 << 20;
    if m > 64 && weight_bytes <= SMALL_WEIGHTS {
        let rows = m.div_ceil(4 * threads).div_ceil(MR) * MR;
        return (rows.clamp(32, 128), panels_n.max(1));
    }
    (m.max(1), panels_n.div_ceil(threads * 2).max(1))
}

struct SendPtr(*mut f32);
// SAFETY: used only to write disjoint blocks from the parallel tiles above.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn kernel<const HALF: bool>(
    x: &[f32],
    k: usize,
    rows: usize,
    panel: *const u8,
    bias: &[f32],
    out: *mut f32,
    ldo: usize,
    cols: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    let b0 = _mm512_loadu_ps(bias.as_ptr());
    let b1 = _mm512_loadu_ps(bias.as_ptr().add(16));
    for a in acc.iter_mut() {
        a[0] = b0;
        a[1] = b1;
    }
    let xp = x.as_ptr();
    // Loads 16 weights at element offset `i` of the panel.
    macro_rules! load {
        ($i:expr) => {
            if HALF {
                _mm512_cvtph_ps(_mm256_loadu_si256(panel.cast::<u16>().add($i).cast()))
            } else {
                _mm512_loadu_ps(panel.cast::<f32>().add($i))
            }
        };
    }
    macro_rules! tile {
        ($r:expr) => {{
            for kk in 0..k {
                let w0 = load!(kk * NR);
                let w1 = load!(kk * NR + 16);
                for r in 0..$r {
                    let xv = _mm512_set1_ps(*xp.add(r * k + kk));
                    acc[r][0] = _mm512_fmadd_ps(xv, w0, acc[r][0]);
                    acc[r][1] = _mm512_fmadd_ps(xv, w1, acc[r][1]);
                }
            }
        }};
    }
    match rows {
        8 => tile!(8),
        7 => tile!(7),
        6 => tile!(6),
        5 => tile!(5),
        4 => tile!(4),
        3 => tile!(3),
        2 => tile!(2),
        _ => tile!(1),
    }
    let lo = if cols >= 16 {
        0xffffu16
    } else {
        (1u32 << cols) as u16 - 1
    };
    let hi = if cols >= 32 {
        0xffffu16
    } else if cols > 16 {
        (1u32 << (cols - 16)) as u16 - 1
    } else {
        0
    };
    for (r, a) in acc.iter().enumerate().take(rows) {
        let o = out.add(r * ldo);
        _mm512_mask_storeu_ps(o, lo, a[0]);
        if hi != 0 {
            _mm512_mask_storeu_ps(o.add(16), hi, a[1]);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel<const HALF: bool>(
    _x: &[f32],
    _k: usize,
    _rows: usize,
    _panel: *const u8,
    _bias: &[f32],
    _out: *mut f32,
    _ldo: usize,
    _cols: usize,
) {
    unreachable!("PackedLinear is only used where PackedLinear::supported() is true")
}

/// [`PackedLinear`] and its epilogue as a candle op (no backward: inference only). Input
/// `[.., k]` contiguous; output `[.., n]`.
pub struct PackedMatmul<'a>(pub &'a PackedLinear, pub Epilogue);

impl CustomOp1 for PackedMatmul<'_> {
    fn name(&self) -> &'static str {
        "packed-linear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = match storage {
            CpuStorage::F32(v) => v,
            _ => candle_core::bail!("packed linear: expected f32 input"),
        };
        let dims = layout.shape().dims();
        let k = dims[dims.len() - 1];
        if k != self.0.k {
            candle_core::bail!("packed linear: expected input width {}, got {k}", self.0.k);
        }
        let m = layout.shape().elem_count() / k.max(1);
        let xs: &[f32] = match layout.contiguous_offsets() {
            Some((a, b)) => &x[a..b],
            None => candle_core::bail!("packed linear: expected a contiguous input"),
        };
        let out = self.0.forward_vec(xs, m, self.1);
        let mut out_dims = dims.to_vec();
        let last = out_dims.len() - 1;
        out_dims[last] = self.0.n;
        Ok((CpuStorage::F32(out), Shape::from(out_dims)))
    }
}
