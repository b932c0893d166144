//! Fused no-grad attention of the step pass: the state and candidate queries over the cached
//! language keys/values plus their own keys/values, all heads of all episodes in one parallel
//! loop (candle's batched matmul runs one small GEMM per (episode, head), each with its own
//! thread synchronisation, which dominates at these sizes).
//!
//! The language keys/values are read in place from each episode's own cache (no batch copy of
//! the caches per step). Padded language positions of shorter instructions are skipped: their
//! additive mask (-10000) makes their softmax weight exactly 0 in f32, so skipping them is exact.
//!
//! Two implementations of one (episode, head): a plain one (the reference, and what runs without
//! AVX-512) and an AVX-512 one that computes four query rows per pass over the keys/values, with
//! a vectorised exp (Cephes' polynomial, about 1 ulp).
//!
//! The language caches are f32 or bf16 ([`CacheSlice`]). A bf16 cache is widened to f32 head by
//! head in the thread's scratch (a shift, exact) before the same f32 arithmetic runs on it, so
//! a bf16 cache gives the bits an f32 cache holding the same values gives: it halves the bytes
//! a step reads from its caches, and the rounding happens once, where the cache is written.

use candle_core::{CpuStorage, Layout, Result, Storage};
use half::bf16;
use rayon::prelude::*;

/// One episode's cached language keys or values as the kernels read them: f32, or bf16 (read
/// as the f32 of the same value).
#[derive(Clone, Copy, Debug)]
pub enum CacheSlice<'a> {
    /// f32 elements.
    F32(&'a [f32]),
    /// bf16 elements.
    Bf16(&'a [bf16]),
}

impl<'a> CacheSlice<'a> {
    /// Elements.
    pub fn len(&self) -> usize {
        match self {
            CacheSlice::F32(s) => s.len(),
            CacheSlice::Bf16(s) => s.len(),
        }
    }

    /// True when it holds no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Elements `range` (which must lie inside it).
    pub fn sub(&self, range: std::ops::Range<usize>) -> CacheSlice<'a> {
        match self {
            CacheSlice::F32(s) => CacheSlice::F32(&s[range]),
            CacheSlice::Bf16(s) => CacheSlice::Bf16(&s[range]),
        }
    }

    /// Start of the elements, and their bytes (for prefetching).
    fn bytes(&self) -> (*const u8, usize) {
        match self {
            CacheSlice::F32(s) => (s.as_ptr().cast(), std::mem::size_of_val(*s)),
            CacheSlice::Bf16(s) => (s.as_ptr().cast(), std::mem::size_of_val(*s)),
        }
    }

    /// The elements as f32: borrowed, or widened into a new vector.
    fn to_f32(self) -> std::borrow::Cow<'a, [f32]> {
        match self {
            CacheSlice::F32(s) => std::borrow::Cow::Borrowed(s),
            CacheSlice::Bf16(s) => std::borrow::Cow::Owned(s.iter().map(|x| x.to_f32()).collect()),
        }
    }
}

impl<'a> From<&'a [f32]> for CacheSlice<'a> {
    fn from(s: &'a [f32]) -> Self {
        CacheSlice::F32(s)
    }
}

impl<'a> From<&'a [bf16]> for CacheSlice<'a> {
    fn from(s: &'a [bf16]) -> Self {
        CacheSlice::Bf16(s)
    }
}

/// The contiguous elements of a CPU tensor's storage that holds a language cache (f32 or bf16).
pub fn cache_slice<'a>(storage: &'a Storage, layout: &Layout) -> Result<CacheSlice<'a>> {
    let Some((a, b)) = layout.contiguous_offsets() else {
        candle_core::bail!("fused attention: expected a contiguous language cache");
    };
    match storage {
        Storage::Cpu(CpuStorage::F32(v)) => Ok(CacheSlice::F32(&v[a..b])),
        Storage::Cpu(CpuStorage::BF16(v)) => Ok(CacheSlice::Bf16(&v[a..b])),
        _ => candle_core::bail!("fused attention: expected an f32 or bf16 CPU language cache"),
    }
}

/// Sizes of one fused attention call.
#[derive(Clone, Copy, Debug)]
pub struct CrossShapes {
    /// Episodes.
    pub batch: usize,
    /// Query rows per episode (state + candidates + STOP + padding).
    pub queries: usize,
    /// Query rows whose context is computed: the first `outputs` of the `queries` (all of
    /// them, or 1 in the last step layer, where only the state row is read on). The own keys
    /// are still all `queries` rows.
    pub outputs: usize,
    /// Language rows per episode in the batch's masks and score outputs (the longest).
    pub language: usize,
    /// Heads.
    pub heads: usize,
    /// Head size.
    pub head_size: usize,
    /// Whether the queries also attend to their own keys/values (`k`, `v`): the step pass.
    /// Without (the language pass's self-attention) only the "language" keys are attended to.
    pub own_keys: bool,
}

impl CrossShapes {
    /// Own keys per episode: `queries`, or 0 without own keys.
    pub fn own(&self) -> usize {
        if self.own_keys {
            self.queries
        } else {
            0
        }
    }
}

/// True when `t` is a contiguous f32 CPU tensor over the whole of its storage and outside any
/// gradient graph (a product's own output, not a view into a larger tensor): what the in-place
/// inference ops (`activation::gelu_erf_fresh`, `nn::LayerNorm::forward_residual`) overwrite.
pub fn owns_whole_f32_storage(t: &candle_core::Tensor) -> bool {
    if t.track_op() {
        return false;
    }
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => layout.contiguous_offsets() == Some((0, v.len())),
        _ => false,
    }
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
    /// Queries `[B, Q, H]`, rows `own_stride` floats apart.
    pub q: &'a [f32],
    /// Own keys `[B, Q, H]`, rows `own_stride` floats apart.
    pub k: &'a [f32],
    /// Own values `[B, Q, H]`, rows `own_stride` floats apart.
    pub v: &'a [f32],
    /// Distance between consecutive rows of `q`, `k` and `v`: `H`, or `3H` when the three
    /// are column blocks of one fused `[B, Q, 3H]` projection.
    pub own_stride: usize,
    /// Per episode, its cached language keys, transposed, `[heads, head_size, T_b]`.
    pub keys_t: Vec<CacheSlice<'a>>,
    /// Per episode, its cached language values `[heads, T_b, head_size]`.
    pub values: Vec<CacheSlice<'a>>,
    /// Per episode, `T_b` (at most `CrossShapes::language`).
    pub language_len: Vec<usize>,
    /// Additive language mask `[B, T]` (`T = CrossShapes::language`).
    pub language_mask: &'a [f32],
    /// Additive own mask `[B, Q]`.
    pub own_mask: &'a [f32],
}

impl CrossInputs<'_> {
    /// Checks every slice against the shapes (a wrong size would read out of bounds).
    pub fn check(&self, s: CrossShapes) -> Result<()> {
        let h_all = s.heads * s.head_size;
        if s.outputs > s.queries || (s.queries > 0 && s.outputs == 0) {
            candle_core::bail!(
                "fused attention: {} output rows of {} queries (expected 1 ..= queries)",
                s.outputs,
                s.queries
            );
        }
        let rows = s.batch * s.queries;
        let need = if rows == 0 {
            0
        } else {
            (rows - 1) * self.own_stride + h_all
        };
        let own_ok = !s.own_keys || (self.k.len() >= need && self.v.len() >= need);
        if self.own_stride < h_all || self.q.len() < need || !own_ok {
            candle_core::bail!("fused attention: query/key/value sizes do not match the shapes");
        }
        if self.keys_t.len() != s.batch
            || self.values.len() != s.batch
            || self.language_len.len() != s.batch
        {
            candle_core::bail!("fused attention: expected one language cache per episode");
        }
        for ((kt, v), &t) in self.keys_t.iter().zip(&self.values).zip(&self.language_len) {
            if t > s.language || kt.len() != h_all * t || v.len() != h_all * t {
                candle_core::bail!("fused attention: a language cache has the wrong size");
            }
        }
        if self.language_mask.len() != s.batch * s.language
            || self.own_mask.len() != s.batch * s.own()
        {
            candle_core::bail!("fused attention: mask sizes do not match the shapes");
        }
        Ok(())
    }
}

/// Which implementation of one (episode, head) to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionKernel {
    /// Plain Rust, one query row at a time (the reference).
    Plain,
    /// AVX-512, four query rows per pass (head sizes that are multiples of 16, up to 64).
    Avx512,
}

impl AttentionKernel {
    /// The fastest kernel this CPU runs for `head_size` (AVX-512F as `CpuFeatures` reports it,
    /// so `VLN_MODEL_DISABLE_CPU_FEATURES=avx512f` selects the plain kernel).
    pub fn best(head_size: usize) -> AttentionKernel {
        #[cfg(target_arch = "x86_64")]
        if crate::cpu_features::CpuFeatures::get().avx512f
            && head_size.is_multiple_of(16)
            && (16..=64).contains(&head_size)
        {
            return AttentionKernel::Avx512;
        }
        let _ = head_size;
        AttentionKernel::Plain
    }
}

/// Computes the attention context `[B, Q, H]` (heads merged) and, for the state query (row 0),
/// the scaled, masked, pre-softmax scores `[B, heads, T + Q]` (language keys, then own keys;
/// padded language positions hold their mask value).
pub fn cross_attention(
    x: &CrossInputs<'_>,
    s: CrossShapes,
    scale: f32,
) -> Result<(Vec<f32>, Vec<f32>)> {
    cross_attention_with(x, s, scale, AttentionKernel::best(s.head_size))
}

/// [`cross_attention`] with a chosen kernel (`Avx512` falls back to `Plain` where the CPU or
/// the head size does not allow it).
pub fn cross_attention_with(
    x: &CrossInputs<'_>,
    s: CrossShapes,
    scale: f32,
    kernel: AttentionKernel,
) -> Result<(Vec<f32>, Vec<f32>)> {
    x.check(s)?;
    let kernel = if kernel == AttentionKernel::Avx512 {
        AttentionKernel::best(s.head_size)
    } else {
        kernel
    };
    let h_all = s.heads * s.head_size;
    let width = s.language + s.own();
    let mut ctx = vec![0f32; s.batch * s.outputs * h_all];
    let mut state_scores = vec![0f32; s.batch * s.heads * width];
    let ctx_ptr = SendPtr(ctx.as_mut_ptr());
    let sc_ptr = SendPtr(state_scores.as_mut_ptr());
    (0..s.batch * s.heads).into_par_iter().for_each(|bh| {
        let (ctx_ptr, sc_ptr) = (&ctx_ptr, &sc_ptr);
        // SAFETY: the sizes were checked above; task `bh` writes only its own (episode, head)
        // block of both outputs, which outlive the loop. The AVX-512 kernel is chosen only
        // where the CPU has it and the head size suits it.
        unsafe {
            match kernel {
                #[cfg(target_arch = "x86_64")]
                AttentionKernel::Avx512 => avx512::head(x, s, scale, bh, ctx_ptr.0, sc_ptr.0),
                _ => head_plain(x, s, scale, bh, ctx_ptr.0, sc_ptr.0),
            }
        }
    });
    Ok((ctx, state_scores))
}

/// One (episode, head)'s slices and sizes, as both kernels read them.
struct HeadView<'a> {
    b: usize,
    h: usize,
    /// This episode's language length `T_b`.
    tb: usize,
    /// Own keys per episode.
    no: usize,
    /// Width of a score row: language positions, then own keys.
    width: usize,
    /// Transposed language keys `[hd, T_b]` of this head.
    kt: CacheSlice<'a>,
    /// Language values `[T_b, hd]` of this head.
    vl: CacheSlice<'a>,
    /// Additive language mask `[T]` of this episode.
    lmask: &'a [f32],
    /// Additive own mask `[no]` of this episode.
    omask: &'a [f32],
}

impl<'a> HeadView<'a> {
    fn new(x: &'a CrossInputs<'_>, s: CrossShapes, bh: usize) -> Self {
        let (b, h) = (bh / s.heads, bh % s.heads);
        let (nt, hd) = (s.language, s.head_size);
        let tb = x.language_len[b];
        let no = s.own();
        HeadView {
            b,
            h,
            tb,
            no,
            width: nt + no,
            kt: x.keys_t[b].sub(h * hd * tb..(h + 1) * hd * tb),
            vl: x.values[b].sub(h * tb * hd..(h + 1) * tb * hd),
            lmask: &x.language_mask[b * nt..(b + 1) * nt],
            omask: &x.own_mask[b * no..(b + 1) * no],
        }
    }

    /// Offset of this head's slice of row `r` of the queries/keys/values.
    fn row(&self, x: &CrossInputs<'_>, s: CrossShapes, r: usize) -> usize {
        (self.b * s.queries + r) * x.own_stride + self.h * s.head_size
    }

    /// Offset of this head's slice of row `r` of the context output (heads merged).
    fn ctx_row(&self, s: CrossShapes, r: usize) -> usize {
        (self.b * s.outputs + r) * s.heads * s.head_size + self.h * s.head_size
    }
}

/// One (episode, head), one query row at a time: scores, softmax and context.
///
/// # Safety
/// `x` must have passed [`CrossInputs::check`]; `ctx` and `sc` must be valid for the outputs of
/// [`cross_attention`] and this block written by no other thread.
unsafe fn head_plain(
    x: &CrossInputs<'_>,
    s: CrossShapes,
    scale: f32,
    bh: usize,
    ctx: *mut f32,
    sc: *mut f32,
) {
    let view = HeadView::new(x, s, bh);
    let (nq, nt, hd) = (s.outputs, s.language, s.head_size);
    let HeadView {
        tb,
        width,
        kt,
        vl,
        lmask,
        omask,
        ..
    } = view;
    let row = |r: usize| view.row(x, s, r)..view.row(x, s, r) + hd;
    let (kt, vl) = (kt.to_f32(), vl.to_f32());
    let mut scores = vec![0f32; width];
    let mut acc = vec![0f32; hd];
    for r in 0..nq {
        let qr = &x.q[row(r)];
        // Language keys: kt is [hd, T_b], accumulate over j with T_b contiguous; padded
        // positions keep their mask value.
        let (sl, so) = scores.split_at_mut(nt);
        sl.copy_from_slice(lmask);
        for (j, &qj) in qr.iter().enumerate() {
            let qj = qj * scale;
            let krow = &kt[j * tb..(j + 1) * tb];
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
        for (t, &p) in scores[..tb].iter().enumerate() {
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
        let out = ctx.add(view.ctx_row(s, r));
        for (j, a) in acc.iter().enumerate() {
            *out.add(j) = a * inv;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{CacheSlice, CrossInputs, CrossShapes, HeadView};
    use half::bf16;
    use std::arch::x86_64::*;

    thread_local! {
        /// Each thread's working buffer of [`head_w`], reused from one (episode, head) to the
        /// next (its contents are rewritten before they are read).
        static SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
    }

    /// e^x for 16 lanes: 2^n * p(r) with n = round(x log2 e), r = x - n ln 2 (two-part ln 2)
    /// and Cephes' expf polynomial; inputs below -127 give exactly 0.
    #[inline]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::excessive_precision)] // Cephes' coefficients, digit for digit
    pub(super) unsafe fn exp16(x: __m512) -> __m512 {
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(-127.0)),
            _mm512_set1_ps(88.5),
        );
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
        let mut p = _mm512_set1_ps(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            1.666_666_5e-1,
            5.000_000_1e-1,
        ] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let y = _mm512_fmadd_ps(
            _mm512_mul_ps(p, r),
            r,
            _mm512_add_ps(r, _mm512_set1_ps(1.0)),
        );
        _mm512_scalef_ps(y, n)
    }

    fn lane_mask(w: usize) -> __mmask16 {
        if w >= 16 {
            0xffff
        } else {
            ((1u32 << w) - 1) as __mmask16
        }
    }

    /// Scaled query rows `[rows, hd]` (rows a whole number of passes).
    struct Queries {
        qs: *const f32,
        hd: usize,
        rows: usize,
    }

    /// Score rows `width` floats apart.
    struct ScoreRows {
        p: *mut f32,
        width: usize,
    }

    /// Scores of every query row over `n` keys stored transposed (`keys[j * stride + t]`),
    /// `RB` rows x 16 keys per register block, each block starting from its additive mask, into
    /// columns `at..at + n` of the score rows.
    ///
    /// # Safety
    /// AVX-512F; the pointers valid for those sizes.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn score_blocks<const RB: usize>(
        q: &Queries,
        keys: *const f32,
        stride: usize,
        n: usize,
        mask: *const f32,
        out: &ScoreRows,
        at: usize,
    ) {
        let hd = q.hd;
        let mut t0 = 0;
        while t0 < n {
            let m = lane_mask(n - t0);
            let lm = _mm512_maskz_loadu_ps(m, mask.add(t0));
            for r0 in (0..q.rows).step_by(RB) {
                let mut acc = [lm; RB];
                let qr = q.qs.add(r0 * hd);
                for j in 0..hd {
                    let kv = _mm512_maskz_loadu_ps(m, keys.add(j * stride + t0));
                    for (i, a) in acc.iter_mut().enumerate() {
                        *a = _mm512_fmadd_ps(_mm512_set1_ps(*qr.add(i * hd + j)), kv, *a);
                    }
                }
                for (i, a) in acc.iter().enumerate() {
                    _mm512_mask_storeu_ps(out.p.add((r0 + i) * out.width + at + t0), m, *a);
                }
            }
            t0 += 16;
        }
    }

    /// One (episode, head), `RB` query rows per pass over the keys and the values.
    ///
    /// # Safety
    /// As `super::head_plain`; the CPU must have AVX-512F and `head_size` be a multiple of 16
    /// up to 64.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn head(
        x: &CrossInputs<'_>,
        s: CrossShapes,
        scale: f32,
        bh: usize,
        ctx: *mut f32,
        sc: *mut f32,
    ) {
        match s.head_size / 16 {
            // Query rows per pass: 8 where the context accumulators (8 x W) fit the registers
            // (more independent FMA chains), 4 otherwise, 1 for the state row alone.
            _ if s.outputs < 4 => match s.head_size / 16 {
                1 => head_w::<1, 1>(x, s, scale, bh, ctx, sc),
                2 => head_w::<2, 1>(x, s, scale, bh, ctx, sc),
                3 => head_w::<3, 1>(x, s, scale, bh, ctx, sc),
                _ => head_w::<4, 1>(x, s, scale, bh, ctx, sc),
            },
            1 if s.outputs >= 8 => head_w::<1, 8>(x, s, scale, bh, ctx, sc),
            2 if s.outputs >= 8 => head_w::<2, 8>(x, s, scale, bh, ctx, sc),
            1 => head_w::<1, 4>(x, s, scale, bh, ctx, sc),
            2 => head_w::<2, 4>(x, s, scale, bh, ctx, sc),
            3 => head_w::<3, 4>(x, s, scale, bh, ctx, sc),
            _ => head_w::<4, 4>(x, s, scale, bh, ctx, sc),
        }
    }

    /// Asks for (episode, head) `bh`'s language keys and values in L2 while this one computes:
    /// rayon hands each thread a contiguous run of heads, so `bh` is usually this thread's next
    /// task. Each block is contiguous but read in an order (keys column by column, 4-16 times
    /// over) the hardware prefetchers do not run ahead of, and once a batch's language caches
    /// outgrow L2 every first read of a head's block waits on memory.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn prefetch_next_head(x: &CrossInputs<'_>, s: CrossShapes, bh: usize) {
        if bh >= s.batch * s.heads {
            return;
        }
        let view = HeadView::new(x, s, bh);
        for block in [view.kt, view.vl] {
            let (p, bytes) = block.bytes();
            let p = p.cast::<i8>();
            for off in (0..bytes).step_by(64) {
                _mm_prefetch::<_MM_HINT_T1>(p.add(off));
            }
        }
    }

    /// The elements of `c` as f32: its own data, or widened into `room` (as long as a bf16 `c`).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn as_f32_ptr(c: CacheSlice<'_>, room: &mut [f32]) -> *const f32 {
        match c {
            CacheSlice::F32(s) => s.as_ptr(),
            CacheSlice::Bf16(s) => {
                widen_bf16(s, room);
                room.as_ptr()
            }
        }
    }

    /// `dst[i] = src[i]` as f32, 16 at a time: a bf16 is the top half of its f32.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn widen_bf16(src: &[bf16], dst: &mut [f32]) {
        let n = src.len().min(dst.len());
        let whole = n / 16 * 16;
        let (s, d) = (src.as_ptr().cast::<__m256i>(), dst.as_mut_ptr());
        for i in (0..whole).step_by(16) {
            let h = _mm256_loadu_si256(s.byte_add(2 * i));
            let w = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h));
            _mm512_storeu_ps(d.add(i), _mm512_castsi512_ps(w));
        }
        for i in whole..n {
            dst[i] = src[i].to_f32();
        }
    }

    /// `W` = head size / 16 (zmm registers per row of the context).
    #[target_feature(enable = "avx512f")]
    unsafe fn head_w<const W: usize, const RB: usize>(
        x: &CrossInputs<'_>,
        s: CrossShapes,
        scale: f32,
        bh: usize,
        ctx: *mut f32,
        sc: *mut f32,
    ) {
        let view = HeadView::new(x, s, bh);
        prefetch_next_head(x, s, bh + 1);
        // Only the output rows are queried; the own keys are all `no` rows.
        let (nq, nt, hd) = (s.outputs, s.language, s.head_size);
        let HeadView {
            tb,
            no,
            width,
            omask,
            ..
        } = view;
        let lmask = view.lmask.as_ptr();
        let row = |r: usize| view.row(x, s, r);
        let nq_pad = nq.div_ceil(RB) * RB;
        // This thread's scratch: scaled query rows (zero rows up to a whole pass), the own keys
        // transposed `[hd, no]`, the scores / probabilities and the row sums' inverses, then
        // room for this head's language keys and values widened to f32 where they are bf16.
        let mut scratch = SCRATCH.with(|c| c.take());
        let (q_len, ko_len, p_len) = (nq_pad * hd, hd * no, nq_pad * width);
        let widened = |c: &CacheSlice<'_>| match c {
            CacheSlice::F32(_) => 0,
            CacheSlice::Bf16(b) => b.len(),
        };
        let (kw_len, vw_len) = (widened(&view.kt), widened(&view.vl));
        scratch.resize(q_len + ko_len + p_len + nq_pad + kw_len + vw_len, 0.0);
        let (qs, rest) = scratch.split_at_mut(q_len);
        let (kto, rest) = rest.split_at_mut(ko_len);
        let (p, rest) = rest.split_at_mut(p_len);
        let (inv, rest) = rest.split_at_mut(nq_pad);
        let (kw, vw) = rest.split_at_mut(kw_len);
        let kt = as_f32_ptr(view.kt, kw);
        let vl = as_f32_ptr(view.vl, vw);
        let sv = _mm512_set1_ps(scale);
        for r in 0..nq_pad {
            for w in 0..W {
                let v = if r < nq {
                    _mm512_mul_ps(_mm512_loadu_ps(x.q.as_ptr().add(row(r) + 16 * w)), sv)
                } else {
                    _mm512_setzero_ps()
                };
                _mm512_storeu_ps(qs.as_mut_ptr().add(r * hd + 16 * w), v);
            }
        }
        for u in 0..no {
            let kr = &x.k[row(u)..row(u) + hd];
            for (j, k) in kr.iter().enumerate() {
                kto[j * no + u] = *k;
            }
        }
        // Scores: 4 rows x 16 keys per register block, over the language keys (`kt`, `T_b`
        // apart) and then the own keys (`kto`, `no` apart), each block starting from its mask.
        let q = Queries {
            qs: qs.as_ptr(),
            hd,
            rows: nq_pad,
        };
        let out = ScoreRows {
            p: p.as_mut_ptr(),
            width,
        };
        score_blocks::<RB>(&q, kt, tb, tb, lmask, &out, 0);
        score_blocks::<RB>(&q, kto.as_ptr(), no, no, omask.as_ptr(), &out, nt);
        for r in 0..nq {
            let pr = &mut p[r * width..(r + 1) * width];
            for (t, o) in pr.iter_mut().enumerate().take(nt).skip(tb) {
                *o = *lmask.add(t);
            }
        }
        std::ptr::copy_nonoverlapping(p.as_ptr(), sc.add(bh * width), width);
        // Softmax per real row; the probabilities stay unnormalised, 1/sum is applied last.
        // Over this episode's own language keys (0..T_b) and its own keys (from nt) only, each
        // range's lanes aligned at its start, and the batch's padding (T_b..nt) left out as
        // zeros: so a row's sums do not depend on the longest instruction in its batch, and an
        // episode's step gives the same bits batched or alone.
        let ranges = [(0usize, tb), (nt, nt + no)];
        for (r, inv_r) in inv.iter_mut().enumerate().take(nq) {
            let pr = p.as_mut_ptr().add(r * width);
            let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
            for &(start, end) in &ranges {
                let mut i = start;
                while i < end {
                    let m = lane_mask(end - i);
                    let v = _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), m, pr.add(i));
                    mx = _mm512_max_ps(mx, v);
                    i += 16;
                }
            }
            let mx = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
            let mut sum = _mm512_setzero_ps();
            for &(start, end) in &ranges {
                let mut i = start;
                while i < end {
                    let m = lane_mask(end - i);
                    let e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, pr.add(i)), mx));
                    let e = _mm512_maskz_mov_ps(m, e);
                    _mm512_mask_storeu_ps(pr.add(i), m, e);
                    sum = _mm512_add_ps(sum, e);
                    i += 16;
                }
            }
            for t in tb..nt {
                *pr.add(t) = 0.0;
            }
            *inv_r = 1.0 / _mm512_reduce_add_ps(sum);
        }
        // Context: 4 rows x head size per register block, over language then own values.
        for r0 in (0..nq_pad).step_by(RB) {
            let mut acc = [[_mm512_setzero_ps(); W]; RB];
            let pr = p.as_ptr().add(r0 * width);
            for t in 0..tb {
                let vrow = vl.add(t * hd);
                let mut v = [_mm512_setzero_ps(); W];
                for (w, vv) in v.iter_mut().enumerate() {
                    *vv = _mm512_loadu_ps(vrow.add(16 * w));
                }
                for (i, a) in acc.iter_mut().enumerate() {
                    let pw = _mm512_set1_ps(*pr.add(i * width + t));
                    for w in 0..W {
                        a[w] = _mm512_fmadd_ps(pw, v[w], a[w]);
                    }
                }
            }
            for u in 0..no {
                let vrow = x.v.as_ptr().add(row(u));
                let mut v = [_mm512_setzero_ps(); W];
                for (w, vv) in v.iter_mut().enumerate() {
                    *vv = _mm512_loadu_ps(vrow.add(16 * w));
                }
                for (i, a) in acc.iter_mut().enumerate() {
                    let pw = _mm512_set1_ps(*pr.add(i * width + nt + u));
                    for w in 0..W {
                        a[w] = _mm512_fmadd_ps(pw, v[w], a[w]);
                    }
                }
            }
            for (i, a) in acc.iter().enumerate() {
                let r = r0 + i;
                if r >= nq {
                    break;
                }
                let out = ctx.add(view.ctx_row(s, r));
                let sv = _mm512_set1_ps(inv[r]);
                for (w, aw) in a.iter().enumerate() {
                    _mm512_storeu_ps(out.add(16 * w), _mm512_mul_ps(*aw, sv));
                }
            }
        }
        SCRATCH.with(|c| c.set(scratch));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::bf16;
    use rand::{Rng, SeedableRng};

    struct Case {
        s: CrossShapes,
        lens: Vec<usize>,
        q: Vec<f32>,
        k: Vec<f32>,
        v: Vec<f32>,
        kt: Vec<Vec<f32>>,
        vl: Vec<Vec<f32>>,
        lmask: Vec<f32>,
        omask: Vec<f32>,
    }

    fn case(heads: usize, hd: usize, queries: usize, lens: &[usize], seed: u64) -> Case {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let batch = lens.len();
        let language = lens.iter().copied().max().unwrap_or(0);
        let h_all = heads * hd;
        let mut r = |n: usize| {
            (0..n)
                .map(|_| rng.random_range(-2.0f32..2.0))
                .collect::<Vec<_>>()
        };
        let (q, k, v) = (
            r(batch * queries * h_all),
            r(batch * queries * h_all),
            r(batch * queries * h_all),
        );
        let kt = lens.iter().map(|&t| r(h_all * t)).collect();
        let vl = lens.iter().map(|&t| r(h_all * t)).collect();
        // Padding beyond each episode's length, one masked real row, and masked own padding.
        let mut lmask = vec![0f32; batch * language];
        for (b, &t) in lens.iter().enumerate() {
            for j in t..language {
                lmask[b * language + j] = -10000.0;
            }
            if t > 2 {
                lmask[b * language + 1] = -10000.0;
            }
        }
        let mut omask = vec![0f32; batch * queries];
        for b in 0..batch {
            omask[b * queries + queries - 1] = -10000.0;
        }
        Case {
            s: CrossShapes {
                batch,
                queries,
                outputs: queries,
                language,
                heads,
                head_size: hd,
                own_keys: true,
            },
            lens: lens.to_vec(),
            q,
            k,
            v,
            kt,
            vl,
            lmask,
            omask,
        }
    }

    fn inputs(c: &Case) -> CrossInputs<'_> {
        CrossInputs {
            q: &c.q,
            k: &c.k,
            v: &c.v,
            own_stride: c.s.heads * c.s.head_size,
            keys_t: c.kt.iter().map(|x| x[..].into()).collect(),
            values: c.vl.iter().map(|x| x[..].into()).collect(),
            language_len: c.lens.clone(),
            language_mask: &c.lmask,
            own_mask: &c.omask,
        }
    }

    /// Softmax attention in f64 with the padded language positions present (zero keys, masked).
    fn naive(c: &Case, scale: f64) -> (Vec<f64>, Vec<f64>) {
        let s = c.s;
        let (nq, nt, hd, h_all) = (s.queries, s.language, s.head_size, s.heads * s.head_size);
        let no = s.own();
        let width = nt + no;
        let mut ctx = vec![0f64; s.batch * nq * h_all];
        let mut state = vec![0f64; s.batch * s.heads * width];
        for b in 0..s.batch {
            let tb = c.lens[b];
            for h in 0..s.heads {
                let at =
                    |m: &[f32], r: usize, j: usize| m[(b * nq + r) * h_all + h * hd + j] as f64;
                for r in 0..nq {
                    let mut sc = vec![0f64; width];
                    for (t, o) in sc.iter_mut().enumerate() {
                        let dot: f64 = if t < nt {
                            (0..hd)
                                .map(|j| {
                                    let kv = if t < tb {
                                        c.kt[b][(h * hd + j) * tb + t] as f64
                                    } else {
                                        0.0
                                    };
                                    at(&c.q, r, j) * kv
                                })
                                .sum()
                        } else {
                            (0..hd).map(|j| at(&c.q, r, j) * at(&c.k, t - nt, j)).sum()
                        };
                        let m = if t < nt {
                            c.lmask[b * nt + t]
                        } else {
                            c.omask[b * no + t - nt]
                        };
                        *o = dot * scale + m as f64;
                    }
                    if r == 0 {
                        state[(b * s.heads + h) * width..][..width].copy_from_slice(&sc);
                    }
                    let mx = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = sc.iter().map(|x| (x - mx).exp()).collect();
                    let sum: f64 = e.iter().sum();
                    for j in 0..hd {
                        let mut a = 0.0;
                        for (t, p) in e.iter().enumerate() {
                            let vv = if t < nt {
                                if t < tb {
                                    c.vl[b][(h * tb + t) * hd + j] as f64
                                } else {
                                    0.0
                                }
                            } else {
                                at(&c.v, t - nt, j)
                            };
                            a += p / sum * vv;
                        }
                        ctx[(b * nq + r) * h_all + h * hd + j] = a;
                    }
                }
            }
        }
        (ctx, state)
    }

    fn worst(a: &[f32], b: &[f64]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(&x, &y)| (x as f64 - y).abs() / (1.0 + y.abs()))
            .fold(0.0, f64::max)
    }

    /// Both kernels against [`naive`] on one case, within 2e-5 (relative to 1 + |value|).
    fn both_kernels_match_naive(c: &Case) {
        let hd = c.s.head_size;
        let scale = 1.0 / (hd as f64).sqrt();
        let (want_ctx, want_sc) = naive(c, scale);
        for kernel in [AttentionKernel::Plain, AttentionKernel::Avx512] {
            let (ctx, sc) =
                cross_attention_with(&inputs(c), c.s, scale as f32, kernel).expect("valid inputs");
            let (ec, es) = (worst(&ctx, &want_ctx), worst(&sc, &want_sc));
            assert!(
                ec < 2e-5 && es < 2e-5,
                "{kernel:?} hd {hd}: ctx {ec}, scores {es}"
            );
        }
    }

    #[test]
    fn both_kernels_match_naive_attention_over_uneven_caches() {
        for (heads, hd, nq, lens) in [
            (2, 16, 5, vec![7, 20, 13]),
            (3, 32, 9, vec![1, 16, 33]),
            (2, 48, 4, vec![17]),
            (4, 64, 16, vec![80, 41, 79, 5]),
            (2, 24, 3, vec![6, 9]), // not a multiple of 16: Avx512 falls back to Plain
        ] {
            let c = case(heads, hd, nq, &lens, hd as u64);
            both_kernels_match_naive(&c);
        }
    }

    #[test]
    fn state_row_only_matches_the_first_row_of_the_full_attention() {
        // The last step layer computes only the state row's context, over every own key.
        for (heads, hd, nq, lens) in [(3, 32, 9, vec![1, 16, 33]), (2, 24, 5, vec![6, 9])] {
            let mut c = case(heads, hd, nq, &lens, 7);
            let scale = 1.0 / (hd as f64).sqrt();
            let (full_ctx, want_sc) = naive(&c, scale);
            let h_all = heads * hd;
            let want_ctx: Vec<f64> = (0..lens.len())
                .flat_map(|b| full_ctx[b * nq * h_all..][..h_all].to_vec())
                .collect();
            c.s.outputs = 1;
            for kernel in [AttentionKernel::Plain, AttentionKernel::Avx512] {
                let (ctx, sc) = cross_attention_with(&inputs(&c), c.s, scale as f32, kernel)
                    .expect("valid inputs");
                let (ec, es) = (worst(&ctx, &want_ctx), worst(&sc, &want_sc));
                assert!(ec < 2e-5 && es < 2e-5, "{kernel:?}: ctx {ec}, scores {es}");
            }
        }
    }

    #[test]
    fn output_rows_outside_one_to_queries_are_errors() {
        let mut c = case(2, 16, 4, &[5], 1);
        for bad in [0, 5] {
            c.s.outputs = bad;
            assert!(
                cross_attention(&inputs(&c), c.s, 0.25).is_err(),
                "outputs {bad}"
            );
        }
    }

    #[test]
    fn without_own_keys_both_kernels_match_naive_self_attention() {
        // The language pass: every token queries the tokens (here the "language" keys) only.
        for (heads, hd, lens) in [(2, 16, vec![11, 5]), (12, 64, vec![80]), (3, 32, vec![33])] {
            let t = lens.iter().copied().max().unwrap_or(0);
            let mut c = case(heads, hd, t, &lens, 3);
            c.s.own_keys = false;
            c.omask.clear();
            both_kernels_match_naive(&c);
        }
    }

    #[test]
    fn fused_projection_layout_gives_the_same_result() {
        let c = case(4, 32, 7, &[9, 30, 17], 5);
        let h_all = c.s.heads * c.s.head_size;
        // One [B, Q, 3H] buffer with q, k, v as column blocks.
        let rows = c.s.batch * c.s.queries;
        let mut fused = vec![0f32; rows * 3 * h_all];
        for r in 0..rows {
            for (j, src) in [&c.q, &c.k, &c.v].iter().enumerate() {
                fused[r * 3 * h_all + j * h_all..][..h_all]
                    .copy_from_slice(&src[r * h_all..(r + 1) * h_all]);
            }
        }
        for kernel in [AttentionKernel::Plain, AttentionKernel::Avx512] {
            let want = cross_attention_with(&inputs(&c), c.s, 0.2, kernel).expect("valid");
            let mut x = inputs(&c);
            x.q = &fused[..];
            x.k = &fused[h_all..];
            x.v = &fused[2 * h_all..];
            x.own_stride = 3 * h_all;
            let got = cross_attention_with(&x, c.s, 0.2, kernel).expect("valid");
            assert_eq!(got, want, "{kernel:?}");
        }
    }

    #[test]
    fn bf16_caches_give_the_bits_of_f32_caches_of_the_same_values() {
        // The kernels widen a bf16 cache exactly, so rounding the caches to bf16 and passing
        // them as bf16 or as f32 must give the same outputs, bit for bit, in both kernels;
        // and those outputs stay within bf16's rounding of the f32 caches' (against naive).
        for (heads, hd, nq, lens, outputs) in [
            (3, 32, 15, vec![80, 37, 61], 15),
            (4, 64, 16, vec![80, 5], 1),
            (2, 16, 5, vec![7, 20, 13], 5),
            (2, 24, 3, vec![6, 9], 3),
        ] {
            let mut c = case(heads, hd, nq, &lens, 11);
            c.s.outputs = outputs;
            let round =
                |v: &Vec<f32>| -> Vec<bf16> { v.iter().map(|&x| bf16::from_f32(x)).collect() };
            let (kb, vb): (Vec<Vec<bf16>>, Vec<Vec<bf16>>) = (
                c.kt.iter().map(round).collect(),
                c.vl.iter().map(round).collect(),
            );
            let widen = |v: &Vec<bf16>| -> Vec<f32> { v.iter().map(|x| x.to_f32()).collect() };
            let mut rounded = case(heads, hd, nq, &lens, 11);
            rounded.s.outputs = outputs;
            rounded.kt = kb.iter().map(widen).collect();
            rounded.vl = vb.iter().map(widen).collect();
            let mut as_bf16 = inputs(&c);
            as_bf16.keys_t = kb.iter().map(|x| x[..].into()).collect();
            as_bf16.values = vb.iter().map(|x| x[..].into()).collect();
            let scale = 1.0 / (hd as f32).sqrt();
            for kernel in [AttentionKernel::Plain, AttentionKernel::Avx512] {
                let want = cross_attention_with(&inputs(&rounded), c.s, scale, kernel).expect("ok");
                let got = cross_attention_with(&as_bf16, c.s, scale, kernel).expect("valid");
                assert!(got == want, "{kernel:?} hd {hd}: bf16 cache differs");
                let (full_ctx, exact_sc) = naive(&c, scale as f64);
                let h_all = heads * hd;
                let exact_ctx: Vec<f64> = (0..lens.len())
                    .flat_map(|b| full_ctx[b * nq * h_all..][..outputs * h_all].to_vec())
                    .collect();
                let (ec, es) = (worst(&got.0, &exact_ctx), worst(&got.1, &exact_sc));
                assert!(
                    ec < 0.05 && es < 0.05,
                    "{kernel:?} hd {hd}: ctx {ec}, scores {es}"
                );
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn widening_bf16_matches_the_scalar_conversion() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        // Every bit pattern, in a length that leaves a remainder after the 16-wide loop.
        let src: Vec<bf16> = (0..=u16::MAX).chain(0..7).map(bf16::from_bits).collect();
        let mut dst = vec![0f32; src.len()];
        // SAFETY: AVX-512F checked above.
        unsafe { avx512::widen_bf16(&src, &mut dst) };
        for (a, b) in src.iter().zip(&dst) {
            if a.is_nan() {
                assert!(b.is_nan(), "{:#06x}", a.to_bits());
            } else {
                assert_eq!(a.to_f32().to_bits(), b.to_bits(), "{:#06x}", a.to_bits());
            }
        }
    }

    #[test]
    fn wrong_cache_sizes_are_errors_not_reads_out_of_bounds() {
        let c = case(2, 16, 3, &[5, 8], 1);
        let mut x = inputs(&c);
        x.language_len[0] = 6;
        assert!(cross_attention(&x, c.s, 0.25).is_err());
        let mut x = inputs(&c);
        x.keys_t.pop();
        assert!(cross_attention(&x, c.s, 0.25).is_err());
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_exp_is_within_two_ulp_and_underflows_to_zero() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("skipped: no AVX-512F on this CPU");
            return;
        }
        use std::arch::x86_64::*;
        let mut worst = 0f64;
        for i in -8700..=8800 {
            let x = i as f32 * 0.01;
            let mut out = [0f32; 16];
            // SAFETY: AVX-512F checked above.
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), avx512::exp16(_mm512_set1_ps(x))) };
            let want = (x as f64).exp();
            if want > 1e-37 {
                worst = worst.max((out[0] as f64 - want).abs() / want);
            }
        }
        assert!(worst < 2.5e-7, "max relative error {worst}");
        let mut out = [1f32; 16];
        // SAFETY: as above.
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), avx512::exp16(_mm512_set1_ps(-10000.0))) };
        assert_eq!(out[0], 0.0);
    }
}
