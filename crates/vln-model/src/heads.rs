//! Head re-layouts of a projection's output without candle's generic strided copy (which walks
//! every element through an index iterator: 10-13% of a small model's language pass).
//!
//! The source is `[B, T, W]` row-major (a fused projection: several `heads * head_size` column
//! blocks side by side); one block at column `offset` becomes either the per-head rows
//! `[B, heads, T, head_size]` or the transposed per-head keys `[B, heads, head_size, T]` the
//! attention kernels read. Only for tensors without a gradient graph: `None` otherwise (or for
//! a non-f32 / non-CPU tensor), and the caller takes candle's differentiable ops.

use candle_core::{DType, Result, Tensor};

use crate::attention::f32_slice;

/// Which layout [`head_block`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum HeadLayout {
    /// `[B, heads, T, head_size]` (values, split heads).
    Rows,
    /// `[B, heads, head_size, T]` (keys, transposed per head).
    Transposed,
}

/// Columns `offset .. offset + heads * head_size` of `src` `[B, T, W]`, in `layout`.
pub(crate) fn head_block(
    src: &Tensor,
    offset: usize,
    heads: usize,
    head_size: usize,
    layout: HeadLayout,
) -> Result<Option<Tensor>> {
    head_block_as(src, offset, heads, head_size, layout, DType::F32)
}

/// [`head_block`], its output in `dtype` (f32, or bf16 rounded to nearest even) in the same
/// pass over the rows.
pub(crate) fn head_block_as(
    src: &Tensor,
    offset: usize,
    heads: usize,
    head_size: usize,
    layout: HeadLayout,
    dtype: DType,
) -> Result<Option<Tensor>> {
    if src.track_op() || !src.device().is_cpu() || src.dtype() != DType::F32 {
        return Ok(None);
    }
    if !matches!(dtype, DType::F32 | DType::BF16) {
        candle_core::bail!("head block: output dtype {dtype:?} (expected f32 or bf16)");
    }
    let (b, t, w) = src.dims3()?;
    let h_all = heads * head_size;
    if offset + h_all > w {
        candle_core::bail!("head block: columns {offset}..{} of {w}", offset + h_all);
    }
    let src = src.contiguous()?;
    let shape = match layout {
        HeadLayout::Rows => (b, heads, t, head_size),
        HeadLayout::Transposed => (b, heads, head_size, t),
    };
    let (guard, l) = src.storage_and_layout();
    let s = f32_slice(&guard, l)?;
    let dims = (b, t, w);
    let out = if dtype == DType::BF16 {
        let v = relayout(
            s,
            dims,
            offset,
            heads,
            head_size,
            layout,
            half::bf16::from_f32,
        );
        Tensor::from_vec(v, shape, src.device())?
    } else {
        let v = relayout(s, dims, offset, heads, head_size, layout, |x| x);
        Tensor::from_vec(v, shape, src.device())?
    };
    Ok(Some(out))
}

fn relayout<T: Copy + Default>(
    s: &[f32],
    (b, t, w): (usize, usize, usize),
    offset: usize,
    heads: usize,
    hd: usize,
    layout: HeadLayout,
    convert: impl Fn(f32) -> T,
) -> Vec<T> {
    let mut out = vec![T::default(); b * heads * t * hd];
    for bi in 0..b {
        for h in 0..heads {
            let dst = &mut out[(bi * heads + h) * t * hd..(bi * heads + h + 1) * t * hd];
            for ti in 0..t {
                let row = &s[(bi * t + ti) * w + offset + h * hd..][..hd];
                match layout {
                    HeadLayout::Rows => {
                        for (o, &x) in dst[ti * hd..(ti + 1) * hd].iter_mut().zip(row) {
                            *o = convert(x);
                        }
                    }
                    HeadLayout::Transposed => {
                        for (d, &x) in row.iter().enumerate() {
                            dst[d * t + ti] = convert(x);
                        }
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn both_layouts_equal_candles_reshape_and_transpose() {
        let (b, t, heads, hd) = (2, 5, 3, 4);
        let w = 3 * heads * hd + 2; // a fused projection with two spare columns
        let data: Vec<f32> = (0..b * t * w).map(|i| i as f32 * 0.5 - 7.0).collect();
        let src = Tensor::from_vec(data, (b, t, w), &Device::Cpu).unwrap();
        for offset in [0, heads * hd, 2 * heads * hd + 1] {
            let block = src
                .narrow(2, offset, heads * hd)
                .unwrap()
                .reshape((b, t, heads, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap();
            let rows = head_block(&src, offset, heads, hd, HeadLayout::Rows)
                .unwrap()
                .expect("an f32 CPU tensor without a graph");
            let keys = head_block(&src, offset, heads, hd, HeadLayout::Transposed)
                .unwrap()
                .unwrap();
            let flat = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(rows.dims(), &[b, heads, t, hd]);
            assert_eq!(flat(&rows), flat(&block.contiguous().unwrap()));
            assert_eq!(keys.dims(), &[b, heads, hd, t]);
            let kt = block.transpose(2, 3).unwrap().contiguous().unwrap();
            assert_eq!(flat(&keys), flat(&kt));
        }
        assert!(head_block(&src, w - 1, heads, hd, HeadLayout::Rows).is_err());
    }

    #[test]
    fn bf16_blocks_are_the_f32_blocks_rounded_by_candle() {
        let (b, t, heads, hd) = (2, 7, 2, 8);
        let w = 2 * heads * hd;
        let data: Vec<f32> = (0..b * t * w)
            .map(|i| (i as f32 * 0.37).sin() * 3.1)
            .collect();
        let src = Tensor::from_vec(data, (b, t, w), &Device::Cpu).unwrap();
        for layout in [HeadLayout::Rows, HeadLayout::Transposed] {
            let f = head_block(&src, heads * hd, heads, hd, layout)
                .unwrap()
                .unwrap();
            let h = head_block_as(&src, heads * hd, heads, hd, layout, DType::BF16)
                .unwrap()
                .unwrap();
            assert_eq!(h.dtype(), DType::BF16);
            assert_eq!(h.dims(), f.dims());
            let bits = |x: &Tensor| {
                let v = x.flatten_all().unwrap().to_vec1::<half::bf16>().unwrap();
                v.iter().map(|e| e.to_bits()).collect::<Vec<_>>()
            };
            assert_eq!(
                bits(&h),
                bits(&f.to_dtype(DType::BF16).unwrap()),
                "{layout:?}"
            );
        }
        assert!(head_block_as(&src, 0, heads, hd, HeadLayout::Rows, DType::F16).is_err());
    }

    #[test]
    fn a_tensor_with_a_gradient_graph_is_left_to_candle() {
        let var = candle_core::Var::new(&[[[1f32, 2.0]]], &Device::Cpu).unwrap();
        let y = (var.as_tensor() * 2.0).unwrap();
        assert!(head_block(&y, 0, 1, 2, HeadLayout::Rows).unwrap().is_none());
    }
}
