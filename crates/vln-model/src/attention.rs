//! Fused no-grad attention of the step pass: the state and candidate queries over the cached
//! language keys/values plus their own keys/values, all heads of all episodes in one parallel
//! loop (candle's batched matmul runs one small GEMM per (episode, head), each with its own
//! thread synchronisation, which dominates at these sizes).

use candle_core::{CpuStorage, Layout, Result, Storage};
use rayon::prelude::*;

/// Sizes of one fused attention call.
#[derive(Clone, Copy, Debug)]
pub struct CrossShapes {
    /// Episodes.
    pub batch: usize,
    /// Query rows per episode (state + candidates + STOP + padding).
    pub queries: usize,
    /// Language rows per episode (padded).
    pub language: usize,
    /// Heads.
    pub heads: usize,
    /// Head size.
    pub head_size: usize,
}

/// The contiguous f32 data of a CPU tensor's storage (from `Tensor::storage_and_layout`).
pub fn f32_slice<'a>(storage: &'a Storage, layout: &Layout) -> Result<&'a [f32]> {
    let data = match storage {
        Storage::Cpu(CpuStorage::F32(v)) => v,
        _ => candle_core::bail!("fused attention: expected an f32 CPU tensor"),
    };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fused attention: expected a contiguous tensor"),
    }
}

struct SendPtr(*mut f32);
// SAFETY: each parallel task writes a disjoint (episode, head) block.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

/// Inputs of [`cross_attention`], all row-major.
pub struct CrossInputs<'a> {
    /// Queries `[B, Q, H]`.
    pub q: &'a [f32],
    /// Own keys `[B, Q, H]`.
    pub k: &'a [f32],
    /// Own values `[B, Q, H]`.
    pub v: &'a [f32],
    /// Cached language keys, transposed, `[B, heads, head_size, T]`.
    pub keys_t: &'a [f32],
    /// Cached language values `[B, heads, T, head_size]`.
    pub values: &'a [f32],
    /// Additive language mask `[B, T]`.
    pub language_mask: &'a [f32],
    /// Additive own mask `[B, Q]`.
    pub own_mask: &'a [f32],
}

/// Computes the attention context `[B, Q, H]` (heads merged) and, for the state query (row 0),
/// the scaled, masked, pre-softmax scores `[B, heads, T + Q]` (language keys, then own keys).
pub fn cross_attention(x: &CrossInputs<'_>, s: CrossShapes, scale: f32) -> (Vec<f32>, Vec<f32>) {
    let h_all = s.heads * s.head_size;
    let width = s.language + s.queries;
    let mut ctx = vec![0f32; s.batch * s.queries * h_all];
    let mut state_scores = vec![0f32; s.batch * s.heads * width];
    let ctx_ptr = SendPtr(ctx.as_mut_ptr());
    let sc_ptr = SendPtr(state_scores.as_mut_ptr());
    #[cfg(target_arch = "x86_64")]
    let avx512 = std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    let avx512 = false;
    (0..s.batch * s.heads).into_par_iter().for_each(|bh| {
        let (ctx_ptr, sc_ptr) = (&ctx_ptr, &sc_ptr);
        // SAFETY: task `bh` writes only its own (episode, head) block of both outputs; the
        // buffers outlive the loop. The AVX-512 variant runs only where the CPU has it.
        unsafe {
            #[cfg(target_arch = "x86_64")]
            if avx512 {
                return head_avx512(x, s, scale, bh, ctx_ptr.0, sc_ptr.0);
            }
            let _ = avx512;
            head_plain(x, s, scale, bh, ctx_ptr.0, sc_ptr.0)
        }
    });
    (ctx, state_scores)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn head_avx512(
    x: &CrossInputs<'_>,
    s: CrossShapes,
    scale: f32,
    bh: usize,
    ctx: *mut f32,
    sc: *mut f32,
) {
    head(x, s, scale, bh, ctx, sc)
}

unsafe fn head_plain(
    x: &CrossInputs<'_>,
    s: CrossShapes,
    scale: f32,
    bh: usize,
    ctx: *mut f32,
    sc: *mut f32,
) {
    head(x, s, scale, bh, ctx, sc)
}

/// One (episode, head): scores, softmax and context for every query row.
#[inline(always)]
unsafe fn head(
    x: &CrossInputs<'_>,
    s: CrossShapes,
    scale: f32,
    bh: usize,
    ctx: *mut f32,
    sc: *mut f32,
) {
    let (b, h) = (bh / s.heads, bh % s.heads);
    let (nq, nt, hd) = (s.queries, s.language, s.head_size);
    let h_all = s.heads * hd;
    let width = nt + nq;
    let kt = &x.keys_t[bh * hd * nt..(bh + 1) * hd * nt];
    let vl = &x.values[bh * nt * hd..(bh + 1) * nt * hd];
    let lmask = &x.language_mask[b * nt..(b + 1) * nt];
    let omask = &x.own_mask[b * nq..(b + 1) * nq];
    // This head's slice of row `r` of a `[B, Q, H]` tensor.
    let row = |r: usize| (b * nq + r) * h_all + h * hd..(b * nq + r) * h_all + (h + 1) * hd;
    let mut scores = vec![0f32; width];
    let mut acc = vec![0f32; hd];
    for r in 0..nq {
        let qr = &x.q[row(r)];
        // Language keys: kt is [hd, T], accumulate over j with T contiguous.
        let (sl, so) = scores.split_at_mut(nt);
        sl.copy_from_slice(lmask);
        for (j, &qj) in qr.iter().enumerate() {
            let qj = qj * scale;
            let krow = &kt[j * nt..(j + 1) * nt];
            for (o, k) in sl.iter_mut().zip(krow) {
                *o += qj * k;
            }
        }
        for (u, o) in so.iter_mut().enumerate() {
            let kr = &x.k[row(u)];
            let d: f32 = qr.iter().zip(kr).map(|(a, b)| a * b).sum();
            *o = d * scale + omask[u];
        }
        if r == 0 {
            std::ptr::copy_nonoverlapping(scores.as_ptr(), sc.add(bh * width), width);
        }
        let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for v in scores.iter_mut() {
            *v = (*v - max).exp();
            sum += *v;
        }
        let inv = 1.0 / sum;
        acc.iter_mut().for_each(|a| *a = 0.0);
        for (t, &p) in scores[..nt].iter().enumerate() {
            let vrow = &vl[t * hd..(t + 1) * hd];
            for (a, v) in acc.iter_mut().zip(vrow) {
                *a += p * v;
            }
        }
        for (u, &p) in scores[nt..].iter().enumerate() {
            let vrow = &x.v[row(u)];
            for (a, v) in acc.iter_mut().zip(vrow) {
                *a += p * v;
            }
        }
        let out = ctx.add((b * nq + r) * h_all + h * hd);
        for (j, a) in acc.iter().enumerate() {
            *out.add(j) = a * inv;
        }
    }
}
