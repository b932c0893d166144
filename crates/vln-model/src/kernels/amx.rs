//! The AMX-BF16 micro-kernel: 32 x 32 output blocks in four f32 tiles (`tmm0..3`), two A tiles
//! of 16 activation rows x 32 bf16 (`tmm4, tmm5`, 1 KiB contiguous each in the tile-blocked
//! activation layout) and two B tiles of 16 pairs x 16 columns (`tmm6, tmm7`) read straight
//! from the packed panels of [`super::bf16`] (128-byte stride). K is cut into slices of 256 so
//! a slice of the weight panel stays in L1 while every row block of the task passes over it;
//! the accumulators go through an f32 scratch between slices.
//!
//! The AMX intrinsics are nightly-only, so the instructions are written with `asm!`. The tile
//! registers are invisible to the compiler (it never allocates or spills them), so their
//! contents live from one `asm!` block to the next; each task configures the tiles with
//! `ldtilecfg` and releases them with `tilerelease` before it returns.

#[cfg(target_arch = "x86_64")]
use super::bf16::{Job, NR};
#[cfg(target_arch = "x86_64")]
use std::arch::asm;

/// Palette 1, all eight tiles 16 rows x 64 bytes.
#[cfg(target_arch = "x86_64")]
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

#[cfg(target_arch = "x86_64")]
impl TileConfig {
    fn all_16x64() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1; // palette
        for t in 0..8 {
            c[16 + 2 * t] = 64; // colsb, little-endian u16
            c[48 + t] = 16; // rows
        }
        TileConfig(c)
    }
}

/// k-blocks (of 32) per slice: a slice of a B panel (8 x 2 KiB) stays in L1 while every row
/// block of the task passes over it.
#[cfg(target_arch = "x86_64")]
const SLICE: usize = 8;

/// Runs the rows `rows` (multiples of 16, padded) of the panels `panels`. `job.xb` is in the
/// tile-blocked layout of [`super::bf16`] (`[m_pad / 16][kpad / 32][16][32]`, each A tile 1 KiB
/// contiguous).
///
/// # Safety
/// AMX-BF16 must be available and permitted (`CpuFeatures::amx_bf16`); `job.out` must be
/// valid and this block of it written by no other task.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn run(
    job: &Job<'_>,
    rows: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
) {
    let cfg = TileConfig::all_16x64();
    asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly));
    let end = rows.end.min(job.m.div_ceil(16) * 16);
    let height = end.saturating_sub(rows.start);
    // f32 accumulators of the task's rows x 32 columns, row stride 128 bytes.
    let mut acc = vec![0f32; height * NR];
    let kblocks = job.kpad / 32;
    for p in panels {
        let panel = job.data.as_ptr().add(p * job.kpad * NR);
        let mut kb0 = 0;
        while kb0 < kblocks {
            let kb1 = (kb0 + SLICE).min(kblocks);
            let mut r = 0;
            while r < height {
                let c = acc.as_mut_ptr().add(r * NR);
                // A tile of row block `rb`, k-block `kb`.
                let a = |rb: usize, kb: usize| job.xb.as_ptr().add((rb * kblocks + kb) * 512);
                let rb = (rows.start + r) / 16;
                // The first slice starts from zeroed tiles (no zero-filled scratch to load).
                let first = kb0 == 0;
                if height - r >= 32 {
                    block32(c, panel, a(rb, 0), a(rb + 1, 0), kb0..kb1, first);
                    r += 32;
                } else {
                    block16(c, panel, a(rb, 0), kb0..kb1, first);
                    r += 16;
                }
            }
            kb0 = kb1;
        }
        let mut r = 0;
        while r < height {
            let n = 32.min(height - r);
            job.store_block(&acc[r * NR..(r + n) * NR], rows.start + r, n, p);
            r += n;
        }
    }
    asm!("tilerelease", options(nostack, nomem));
}

/// C (32 x 32 at `c`, row stride 128 bytes) += A (row blocks at `a0`, `a1`) x B (the panel)
/// over the k-blocks `kbs`; with `first`, C starts from zero instead of its contents.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn block32(
    c: *mut f32,
    panel: *const u16,
    a0: *const u16,
    a1: *const u16,
    kbs: std::ops::Range<usize>,
    first: bool,
) {
    let ldc = NR * 4;
    if first {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
    } else {
        asm!(
            "tileloadd tmm0, [{c0} + {ldc}*1]",
            "tileloadd tmm1, [{c1} + {ldc}*1]",
            "tileloadd tmm2, [{c2} + {ldc}*1]",
            "tileloadd tmm3, [{c3} + {ldc}*1]",
            c0 = in(reg) c,
            c1 = in(reg) c.add(16),
            c2 = in(reg) c.add(16 * NR),
            c3 = in(reg) c.add(16 * NR + 16),
            ldc = in(reg) ldc,
            options(nostack, readonly)
        );
    }
    for kb in kbs {
        // B rows kb*16 .. kb*16+16, 64 bf16 (128 bytes) each; A tiles 1 KiB contiguous.
        let b = panel.add(kb * 16 * 64);
        asm!(
            "tileloadd tmm4, [{a} + {lda}*1]",
            "tileloadd tmm5, [{a2} + {lda}*1]",
            "tileloadd tmm6, [{b} + {ldb}*1]",
            "tileloadd tmm7, [{b2} + {ldb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a = in(reg) a0.add(kb * 512),
            a2 = in(reg) a1.add(kb * 512),
            lda = in(reg) 64usize,
            b = in(reg) b,
            b2 = in(reg) b.add(32),
            ldb = in(reg) 128usize,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{c0} + {ldc}*1], tmm0",
        "tilestored [{c1} + {ldc}*1], tmm1",
        "tilestored [{c2} + {ldc}*1], tmm2",
        "tilestored [{c3} + {ldc}*1], tmm3",
        c0 = in(reg) c,
        c1 = in(reg) c.add(16),
        c2 = in(reg) c.add(16 * NR),
        c3 = in(reg) c.add(16 * NR + 16),
        ldc = in(reg) ldc,
        options(nostack)
    );
}

/// C (16 x 32 at `c`) += A (row block at `a0`) x B (the panel) over the k-blocks `kbs`; with
/// `first`, C starts from zero.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn block16(
    c: *mut f32,
    panel: *const u16,
    a0: *const u16,
    kbs: std::ops::Range<usize>,
    first: bool,
) {
    let ldc = NR * 4;
    if first {
        asm!("tilezero tmm0", "tilezero tmm1", options(nostack, nomem));
    } else {
        asm!(
            "tileloadd tmm0, [{c0} + {ldc}*1]",
            "tileloadd tmm1, [{c1} + {ldc}*1]",
            c0 = in(reg) c,
            c1 = in(reg) c.add(16),
            ldc = in(reg) ldc,
            options(nostack, readonly)
        );
    }
    for kb in kbs {
        let b = panel.add(kb * 16 * 64);
        asm!(
            "tileloadd tmm4, [{a} + {lda}*1]",
            "tileloadd tmm6, [{b} + {ldb}*1]",
            "tileloadd tmm7, [{b2} + {ldb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            a = in(reg) a0.add(kb * 512),
            lda = in(reg) 64usize,
            b = in(reg) b,
            b2 = in(reg) b.add(32),
            ldb = in(reg) 128usize,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{c0} + {ldc}*1], tmm0",
        "tilestored [{c1} + {ldc}*1], tmm1",
        c0 = in(reg) c,
        c1 = in(reg) c.add(16),
        ldc = in(reg) ldc,
        options(nostack)
    );
}
