//! bf16 dense products: weights packed once as bf16 "VNNI pairs", activations converted to bf16
//! per call, products accumulated in f32, by the AVX512-BF16 (`vdpbf16ps`) or the AMX
//! (`tdpbf16ps`, the `amx` module) micro-kernel.
//!
//! Layout. `K` is zero-padded to a multiple of 32 (`kpad`) and `N` to whole 32-column panels.
//! A panel holds `kpad / 2` rows of 64 bf16: row `kp` is `[w(2kp, j), w(2kp+1, j)]` for the
//! columns `j = 0..16`, then the same for `j = 16..32`. A 64-byte half-row is one zmm operand of
//! `vdpbf16ps`, and 16 consecutive rows at a 128-byte stride are one AMX B tile (16 pairs x 16
//! columns), so both kernels read the same packed weights. Activations are bf16 with `m_pad` a
//! multiple of 16 (zero rows): row-major `[m_pad, kpad]` for AVX512-BF16, tile-blocked
//! `[m_pad / 16][kpad / 32][16][32]` for AMX (each A tile 1 KiB contiguous).
//!
//! Numerics. Every product of two bf16 is exact in f32; each lane adds the products into an f32
//! accumulator with round-to-nearest-even, and the bias is added after the last product.
//! Subnormal inputs and outputs of the bf16 instructions are flushed to zero.

// Only the x86-64 kernels use the helpers below; elsewhere bf16 panels are never built.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code, unused_imports))]

use rayon::prelude::*;

use crate::cpu_features::CpuFeatures;

/// Columns per panel.
pub(crate) const NR: usize = 32;
/// `K` is padded to a multiple of this (one AMX tile row of bf16).
pub(crate) const K_ALIGN: usize = 32;
/// Rows per AVX512-BF16 register tile.
const MR: usize = 8;

/// A bf16 micro-kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Bf16Kernel {
    /// AMX tiles (`tdpbf16ps`), 32 x 32 blocks.
    Amx,
    /// AVX512-BF16 dot products (`vdpbf16ps`), 8 x 32 register tiles.
    Avx512,
}

impl Bf16Kernel {
    /// True when this machine can run the kernel (CPUID, and for AMX the OS permission).
    pub fn available(self) -> bool {
        let f = CpuFeatures::get();
        match self {
            Bf16Kernel::Amx => f.amx_bf16,
            Bf16Kernel::Avx512 => f.avx512bf16,
        }
    }

    /// The fastest bf16 kernel this machine has, if any.
    pub fn best() -> Option<Bf16Kernel> {
        [Bf16Kernel::Amx, Bf16Kernel::Avx512]
            .into_iter()
            .find(|k| k.available())
    }

    /// `self` where available, else the next one down (AMX -> AVX512-BF16), else `None`.
    pub fn or_fallback(self) -> Option<Bf16Kernel> {
        match self {
            Bf16Kernel::Amx if Bf16Kernel::Amx.available() => Some(Bf16Kernel::Amx),
            _ if Bf16Kernel::Avx512.available() => Some(Bf16Kernel::Avx512),
            _ => None,
        }
    }

    /// Name as shown by the service: `amx-bf16` or `avx512-bf16`.
    pub fn name(self) -> &'static str {
        match self {
            Bf16Kernel::Amx => "amx-bf16",
            Bf16Kernel::Avx512 => "avx512-bf16",
        }
    }
}

/// Round-to-nearest-even f32 -> bf16 bits (NaN stays NaN), as the weights are packed.
pub fn to_bf16_bits(v: f32) -> u16 {
    half::bf16::from_f32(v).to_bits()
}

/// Packed bf16 weights of one layer.
#[derive(Debug)]
pub(crate) struct Bf16Panels {
    pub data: super::huge::WeightBuf<u16>,
    pub kpad: usize,
    pub kernel: Bf16Kernel,
    /// Split (`PackedPrecision::Bf16x3`): the panels hold `[hi(W) | hi(W) | lo(W)]` along k
    /// (3k), and the activations are converted to `[hi(x) | lo(x) | hi(x)]`.
    pub split: bool,
}

impl Bf16Panels {
    /// Packs a row-major `[n, k]` weight (PyTorch layout). `kernel` must be available.
    pub fn pack(weight: &[f32], n: usize, k: usize, kernel: Bf16Kernel) -> Self {
        let kpad = k.div_ceil(K_ALIGN) * K_ALIGN;
        let panels_n = n.div_ceil(NR);
        let mut data = vec![0u16; panels_n * kpad * NR];
        for col in 0..n {
            let (p, j) = (col / NR, col % NR);
            let base = p * kpad * NR + (j / 16) * 32 + (j % 16) * 2;
            for (kk, w) in weight[col * k..(col + 1) * k].iter().enumerate() {
                data[base + (kk / 2) * 64 + kk % 2] = to_bf16_bits(*w);
            }
        }
        Bf16Panels {
            data: super::huge::WeightBuf::copy_of(&data),
            kpad,
            kernel,
            split: false,
        }
    }

    /// Packs `weight` `[n, k]` split in two bf16 parts, `hi = bf16(w)` and `lo = bf16(w - hi)`,
    /// as the `[n, 3 kseg]` weight `[hi | hi | lo]` (each part zero-padded to
    /// [`split_segment`]`(k)` columns, so no tile row straddles two parts): against activations
    /// `[hi | lo | hi]` one product sums `hi·hi + lo·hi + hi·lo`, which leaves out only `lo·lo`
    /// (about 2^-16 of each term).
    pub fn pack_split(weight: &[f32], n: usize, k: usize, kernel: Bf16Kernel) -> Self {
        let kseg = split_segment(k);
        let mut stacked = vec![0f32; n * 3 * kseg];
        for (row, out) in weight
            .chunks_exact(k.max(1))
            .zip(stacked.chunks_exact_mut((3 * kseg).max(1)))
        {
            for (i, &w) in row.iter().enumerate() {
                let hi = bf16_value(w);
                (out[i], out[kseg + i], out[2 * kseg + i]) = (hi, hi, w - hi);
            }
        }
        Self {
            split: true,
            ..Self::pack(&stacked, n, 3 * kseg, kernel)
        }
    }
}

/// Columns of each part of a split product over `k` inputs: `k` rounded up to whole tile rows.
pub(crate) fn split_segment(k: usize) -> usize {
    k.div_ceil(K_ALIGN) * K_ALIGN
}

/// `w` rounded to bf16 (nearest even), as f32.
fn bf16_value(w: f32) -> f32 {
    half::bf16::from_f32(w).to_f32()
}

struct SendPtr<T>(*mut T);
// SAFETY: used only to write disjoint blocks from the parallel tasks below.
unsafe impl<T> Sync for SendPtr<T> {}
unsafe impl<T> Send for SendPtr<T> {}

/// Converts `x` `[m, k]` to bf16 with zero padding, in parallel: row-major `[m_pad, kpad]`, or
/// (`blocked`, for AMX) tile-blocked `[m_pad / 16][kpad / 32][16][32]`.
///
/// # Safety
/// The CPU must have AVX512-BF16.
#[cfg(target_arch = "x86_64")]
unsafe fn convert_activations(
    x: &[f32],
    m: usize,
    k: usize,
    kpad: usize,
    m_pad: usize,
    blocked: bool,
    split: bool,
) -> Vec<u16> {
    // A reused buffer: every element is written below (values or padding zeros), so its old
    // contents never matter and it needs no zero-fill.
    let mut xb = take_scratch(m_pad * kpad);
    // Columns of the converted rows: k, or three padded parts split.
    let kx = if split { 3 * split_segment(k) } else { k };
    if !blocked {
        xb.par_chunks_mut(kpad)
            .enumerate()
            .with_min_len(8)
            .for_each(|(r, dst)| {
                if r < m {
                    // SAFETY: the caller checked AVX512-BF16.
                    unsafe { convert_span(&x[r * k..(r + 1) * k], 0, &mut dst[..kx], split) }
                    dst[kx..].fill(0);
                } else {
                    dst.fill(0);
                }
            });
        return xb;
    }
    xb.par_chunks_mut(16 * kpad)
        .enumerate()
        .for_each(|(rb, dst)| {
            for r in 0..16 {
                let row = rb * 16 + r;
                for kb in 0..kpad / 32 {
                    let at = (kb * 16 + r) * 32;
                    let tile_row = &mut dst[at..at + 32];
                    let k0 = kb * 32;
                    if row >= m || k0 >= kx {
                        tile_row.fill(0);
                        continue;
                    }
                    let w = 32.min(kx - k0);
                    let src = &x[row * k..(row + 1) * k];
                    // SAFETY: the caller checked AVX512-BF16.
                    unsafe { convert_span(src, k0, &mut tile_row[..w], split) }
                    tile_row[w..].fill(0);
                }
            }
        });
    xb
}

thread_local! {
    /// The calling thread's bf16 activation buffer, reused from one product to the next.
    static SCRATCH: std::cell::Cell<Vec<u16>> = const { std::cell::Cell::new(Vec::new()) };
}

/// A buffer of `len` u16 (contents unspecified but initialised), taken from this thread's
/// scratch (so a nested call on the same thread simply allocates its own).
fn take_scratch(len: usize) -> Vec<u16> {
    let mut v = SCRATCH.with(|s| s.take());
    v.resize(len, 0);
    v
}

/// Gives a buffer back to this thread's scratch when dropped (kept if it is the larger one).
struct ScratchGuard(Option<Vec<u16>>);

impl Drop for ScratchGuard {
    fn drop(&mut self) {
        if let Some(v) = self.0.take() {
            SCRATCH.with(|s| {
                let old = s.take();
                s.set(if old.capacity() > v.capacity() {
                    old
                } else {
                    v
                });
            });
        }
    }
}

/// Columns `k0 .. k0 + dst.len()` of the converted row of `src`: `bf16(src)`, or split
/// `[hi | lo | hi]` (each part [`split_segment`] columns, zero past `src.len()`), `hi =
/// bf16(x)`, `lo = bf16(x - hi)`.
///
/// # Safety
/// The CPU must have AVX512-BF16 (with BW and VL, as `CpuFeatures` requires); the columns must
/// lie inside the converted row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn convert_span(src: &[f32], k0: usize, dst: &mut [u16], split: bool) {
    if !split {
        return convert_row(&src[k0..k0 + dst.len()], dst);
    }
    let k = src.len();
    let kseg = split_segment(k);
    let mut at = k0;
    let end = k0 + dst.len();
    while at < end {
        let (segment, i) = (at / kseg, at % kseg);
        let take = (kseg - i).min(end - at);
        let out = &mut dst[at - k0..at - k0 + take];
        let (values, padding) = out.split_at_mut(take.min(k.saturating_sub(i)));
        let src = &src[i.min(k)..i.min(k) + values.len()];
        if segment == 1 {
            convert_row_residual(src, values);
        } else {
            convert_row(src, values);
        }
        padding.fill(0);
        at += take;
    }
}

/// `dst = bf16(x - bf16(x))`: what rounding `x` to bf16 leaves behind, rounded to bf16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn convert_row_residual(src: &[f32], dst: &mut [u16]) {
    convert_row_as::<true>(src, dst)
}

/// `dst = bf16(x)`, rounded to nearest even.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn convert_row(src: &[f32], dst: &mut [u16]) {
    convert_row_as::<false>(src, dst)
}

/// `bf16(x)`, or with `RESIDUAL` `bf16(x - bf16(x))`, 16 lanes at a time (masked at the end).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn convert_row_as<const RESIDUAL: bool>(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let k = src.len();
    let mut i = 0;
    while i < k {
        let left = k - i;
        let mask: u16 = if left >= 16 {
            0xffff
        } else {
            ((1u32 << left) - 1) as u16
        };
        let v = _mm512_maskz_loadu_ps(mask, src.as_ptr().add(i));
        let mut b: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
        if RESIDUAL {
            let hi = _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(b)));
            let lo = _mm512_cvtneps_pbh(_mm512_sub_ps(v, hi));
            b = std::mem::transmute::<__m256bh, __m256i>(lo);
        }
        _mm256_mask_storeu_epi16(dst.as_mut_ptr().add(i).cast(), mask, b);
        i += 16;
    }
}

/// `out[m, n] = x[m, k] W^T + bias` with bf16 weights and activations, f32 accumulation.
/// Every element of `out` is written, none is read.
///
/// # Safety
/// `out` must be valid for writing `m * n` floats.
pub(crate) unsafe fn forward(
    p: &Bf16Panels,
    bias: &[f32],
    x: &[f32],
    (m, k, n): (usize, usize, usize),
    out: *mut f32,
    epilogue: super::Epilogue,
) {
    #[cfg(target_arch = "x86_64")]
    {
        let kpad = p.kpad;
        let m_pad = m.div_ceil(16) * 16;
        // SAFETY: `Bf16Panels` is only built with an available kernel, and both kernels need
        // AVX512-BF16 (see `CpuFeatures::amx_bf16`).
        let blocked = p.kernel == Bf16Kernel::Amx;
        let xb = unsafe { convert_activations(x, m, k, kpad, m_pad, blocked, p.split) };
        let xb = ScratchGuard(Some(xb));
        let panels_n = n.div_ceil(NR);
        // Row chunks keep a chunk of bf16 activations in L2 while it meets every panel.
        let row_chunk = if m_pad <= 256 { m_pad } else { 128 };
        let row_chunks = m_pad.div_ceil(row_chunk);
        let threads = rayon::current_num_threads().max(1);
        let per = (panels_n * row_chunks).div_ceil(threads * 2).max(1);
        let panel_chunk = per.min(panels_n);
        let panel_chunks = panels_n.div_ceil(panel_chunk);
        let out_ptr = SendPtr(out);
        let kernel = p.kernel;
        let xb: &[u16] = xb.0.as_deref().unwrap_or(&[]);
        (0..row_chunks * panel_chunks)
            .into_par_iter()
            .for_each(|task| {
                let out_ptr = &out_ptr;
                let (rc, pc) = (task / panel_chunks, task % panel_chunks);
                let rows = rc * row_chunk..((rc + 1) * row_chunk).min(m_pad);
                let panels = pc * panel_chunk..((pc + 1) * panel_chunk).min(panels_n);
                let job = Job {
                    xb,
                    kpad,
                    m,
                    n,
                    data: &p.data,
                    bias,
                    out: out_ptr.0,
                    gelu: epilogue == super::Epilogue::BiasGelu,
                };
                // SAFETY: the kernel is available (checked when packing); tasks write disjoint
                // (row chunk, panel chunk) blocks of `out`, which outlives the loop.
                unsafe {
                    match kernel {
                        Bf16Kernel::Amx => super::amx::run(&job, rows, panels),
                        Bf16Kernel::Avx512 => avx512_run(&job, rows, panels),
                    }
                }
            });
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (p, bias, x, m, k, n, out, epilogue);
        unreachable!("bf16 panels are only built where a bf16 kernel is available")
    }
}

/// One task's view of a product.
pub(crate) struct Job<'a> {
    /// bf16 activations `[m_pad, kpad]` (AVX512-BF16) or tile-blocked (AMX).
    pub xb: &'a [u16],
    pub kpad: usize,
    /// Valid rows.
    pub m: usize,
    /// Output columns.
    pub n: usize,
    pub data: &'a [u16],
    /// Bias padded to whole panels.
    pub bias: &'a [f32],
    pub out: *mut f32,
    /// GELU each stored row (`Epilogue::BiasGelu`).
    pub gelu: bool,
}

impl Job<'_> {
    /// Writes a `rows x 32` f32 block (`block` row stride 32) at row `m0` of panel `p`, adding
    /// the bias (then GELU with `gelu`) and dropping padded rows and columns.
    ///
    /// # Safety
    /// `out` must be valid for `m x n` floats and no other task may write this block; the CPU
    /// must have AVX-512F (every bf16 kernel needs it).
    pub unsafe fn store_block(&self, block: &[f32], m0: usize, rows: usize, p: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the caller's contract.
        unsafe {
            self.store_block_avx512(block, m0, rows, p)
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (block, m0, rows, p);
            unreachable!("bf16 panels are only built where a bf16 kernel is available")
        }
    }

    /// [`Self::store_block`] in 16-lane masked AVX-512 (compiled for the baseline, the copy was
    /// 4 lanes wide with a scalar remainder: about a fifth of the AMX kernel's time at 640 rows).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn store_block_avx512(&self, block: &[f32], m0: usize, rows: usize, p: usize) {
        use std::arch::x86_64::*;
        let cols = NR.min(self.n - p * NR);
        let bias = self.bias.as_ptr().add(p * NR);
        let mask = |from: usize| -> __mmask16 {
            let w = cols.saturating_sub(from).min(16);
            ((1u32 << w) - 1) as __mmask16
        };
        let (lo, hi) = (mask(0), mask(16));
        let b0 = _mm512_maskz_loadu_ps(lo, bias);
        let b1 = _mm512_maskz_loadu_ps(hi, bias.add(16));
        let src = block.as_ptr();
        for r in 0..rows.min(self.m.saturating_sub(m0)).min(block.len() / NR) {
            let dst = self.out.add((m0 + r) * self.n + p * NR);
            let v0 = _mm512_add_ps(_mm512_loadu_ps(src.add(r * NR)), b0);
            _mm512_mask_storeu_ps(dst, lo, v0);
            if hi != 0 {
                let v1 = _mm512_add_ps(_mm512_loadu_ps(src.add(r * NR + 16)), b1);
                _mm512_mask_storeu_ps(dst.add(16), hi, v1);
            }
            if self.gelu {
                let row = std::slice::from_raw_parts_mut(dst, cols);
                crate::activation::gelu_row_in_place_avx512(row);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn avx512_run(job: &Job<'_>, rows: std::ops::Range<usize>, panels: std::ops::Range<usize>) {
    let mut block = [0f32; MR * NR];
    for p in panels {
        let panel = job.data.as_ptr().add(p * job.kpad * NR);
        let mut m0 = rows.start;
        while m0 < rows.end.min(job.m) {
            let r = MR.min(job.m - m0);
            let xs = job.xb.as_ptr().add(m0 * job.kpad);
            match r {
                8 => avx512_tile::<8>(xs, job.kpad, panel, &mut block),
                7 => avx512_tile::<7>(xs, job.kpad, panel, &mut block),
                6 => avx512_tile::<6>(xs, job.kpad, panel, &mut block),
                5 => avx512_tile::<5>(xs, job.kpad, panel, &mut block),
                4 => avx512_tile::<4>(xs, job.kpad, panel, &mut block),
                3 => avx512_tile::<3>(xs, job.kpad, panel, &mut block),
                2 => avx512_tile::<2>(xs, job.kpad, panel, &mut block),
                _ => avx512_tile::<1>(xs, job.kpad, panel, &mut block),
            }
            job.store_block(&block, m0, r, p);
            m0 += r;
        }
    }
}

/// An `R x 32` register tile over all of `kpad`: 2R zmm accumulators, one `vdpbf16ps` per
/// (row, half-panel, pair of k).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn avx512_tile<const R: usize>(
    xs: *const u16,
    kpad: usize,
    panel: *const u16,
    block: &mut [f32; MR * NR],
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    for kp in 0..kpad / 2 {
        let w0: __m512bh = std::mem::transmute(_mm512_loadu_si512(panel.add(kp * 64).cast()));
        let w1: __m512bh = std::mem::transmute(_mm512_loadu_si512(panel.add(kp * 64 + 32).cast()));
        for (r, a) in acc.iter_mut().enumerate() {
            let pair = xs.add(r * kpad + 2 * kp).cast::<i32>().read_unaligned();
            let xv: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
            a[0] = _mm512_dpbf16_ps(a[0], xv, w0);
            a[1] = _mm512_dpbf16_ps(a[1], xv, w1);
        }
    }
    for (r, a) in acc.iter().enumerate() {
        _mm512_storeu_ps(block.as_mut_ptr().add(r * NR), a[0]);
        _mm512_storeu_ps(block.as_mut_ptr().add(r * NR + 16), a[1]);
    }
}
