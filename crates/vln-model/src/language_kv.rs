//! The cached language keys and values of every step layer from one product per weight
//! precision, instead of two (or one fused) per layer.
//!
//! At the end of a language pass each step layer projects the same instruction rows to its
//! keys and values. Per layer that is a small product (80 x 192 x 384 in the default model),
//! whose fixed costs (converting the rows to bf16, the tile set-up, the parallel region, the
//! output buffer) weighed about as much as its arithmetic: the four layers took 0.3 ms of a
//! 1.6 ms pass. Stacked, the rows are converted once and the threads share one wide product.
//! Every output column is the same sum as in its own layer's product (the packed kernels sum
//! each column over k in an order that does not depend on the other columns), so the caches are
//! the per-layer ones bit for bit (`tests/stacked_kv.rs`). It replaces the layers' own fused
//! key/value copies, so the packed weights take no more memory than before.
//!
//! A block whose product is packed bf16 is cached in bf16 (rounded to nearest even as it is
//! laid out): each step reads every cache of every episode, so at batch 32 in bert-base the
//! caches are as many bytes as the weights (189 MB in f32). The attention kernels widen them
//! exactly and keep f32 arithmetic. The last layer's keys stay f32 with its f32 key product
//! (its scores form the new state), and `VLN_MODEL_F32_LANGUAGE_CACHES=1` keeps every cache f32.

use candle_core::{DType, Result, Tensor};

use crate::bert::{BertLayer, LayerKv};
use crate::heads::{head_block_as, HeadLayout};
use crate::kernels::PackedPrecision;
use crate::model::map_layers;
use crate::nn::Linear;

/// Where one layer's keys or values sit in the stacked outputs.
#[derive(Clone, Copy, Debug)]
struct Block {
    group: usize,
    offset: usize,
}

/// The cache dtype of a stacked product: bf16 where it runs on a bf16 kernel, unless
/// `VLN_MODEL_F32_LANGUAGE_CACHES` is set (to anything but `0`); f32 otherwise.
fn cache_dtype(product: &Linear) -> DType {
    let f32_only = std::env::var("VLN_MODEL_F32_LANGUAGE_CACHES").is_ok_and(|v| v != "0");
    if product.computes_in_bf16() && !f32_only {
        DType::BF16
    } else {
        DType::F32
    }
}

/// Every step layer's key and value projections, stacked per weight precision.
#[derive(Clone, Debug)]
pub(crate) struct StackedKv {
    /// One packed product per precision, its columns the blocks that have that precision.
    groups: Vec<Linear>,
    /// Per group, the dtype its blocks are cached in.
    dtypes: Vec<DType>,
    /// Per layer: its keys' block and its values' block.
    blocks: Vec<[Block; 2]>,
    heads: usize,
    head_size: usize,
}

impl StackedKv {
    /// Stacks the layers' keys and values; `key_precision(l)` / `value_precision(l)` are the
    /// precisions layer `l`'s own products were packed with. `None` when the packed kernels
    /// are not in use (nothing to gain) or there are no layers.
    pub(crate) fn build<'a>(
        layers: &'a [BertLayer],
        key_precision: impl Fn(usize) -> PackedPrecision,
        value_precision: impl Fn(usize) -> PackedPrecision,
    ) -> Result<Option<Self>> {
        let Some(first) = layers.first() else {
            return Ok(None);
        };
        if !layers.iter().all(BertLayer::key_value_packed) {
            return Ok(None);
        }
        let (heads, head_size) = first.head_geometry();
        let width = heads * head_size;
        // (precision, parts) per group, in order of first use.
        let mut groups: Vec<(PackedPrecision, Vec<&Linear>)> = Vec::new();
        let mut place = |p: PackedPrecision, part: &'a Linear| -> Block {
            let group = match groups.iter().position(|(q, _)| *q == p) {
                Some(g) => g,
                None => {
                    groups.push((p, Vec::new()));
                    groups.len() - 1
                }
            };
            let offset = groups[group].1.len() * width;
            groups[group].1.push(part);
            Block { group, offset }
        };
        let mut blocks = Vec::with_capacity(layers.len());
        for (l, layer) in layers.iter().enumerate() {
            if layer.head_geometry() != (heads, head_size) {
                return Ok(None);
            }
            let (key, value) = layer.key_value();
            let k = place(key_precision(l), key);
            let v = place(value_precision(l), value);
            blocks.push([k, v]);
        }
        let mut packed = Vec::with_capacity(groups.len());
        for (precision, parts) in &groups {
            let mut stacked = Linear::stacked(parts)?;
            stacked.pack_for_inference_with(*precision)?;
            if !stacked.is_packed() {
                return Ok(None);
            }
            packed.push(stacked);
        }
        Ok(Some(Self {
            dtypes: packed.iter().map(cache_dtype).collect(),
            groups: packed,
            blocks,
            heads,
            head_size,
        }))
    }

    /// Every layer's keys and values of `rows` `[B, T', H]` (no gradient graph), in the
    /// caches' layouts; `parallel`: the groups' products and the layers' re-layouts side by
    /// side on the rayon pool. `None` when `rows` is not a plain f32 CPU tensor.
    pub(crate) fn project(&self, rows: &Tensor, parallel: bool) -> Result<Option<Vec<LayerKv>>> {
        let outputs = map_layers(&self.groups, parallel, |g| g.forward(rows))?;
        let (heads, hd) = (self.heads, self.head_size);
        let lay = |b: &Block, layout| {
            let (out, dtype) = (&outputs[b.group], self.dtypes[b.group]);
            head_block_as(out, b.offset, heads, hd, layout, dtype)
        };
        let layout = |[k, v]: &[Block; 2]| -> Result<Option<LayerKv>> {
            let keys_t = lay(k, HeadLayout::Transposed)?;
            let values = lay(v, HeadLayout::Rows)?;
            Ok(keys_t
                .zip(values)
                .map(|(keys_t, values)| LayerKv { keys_t, values }))
        };
        let laid = map_layers(&self.blocks, parallel, layout)?;
        Ok(laid.into_iter().collect())
    }
}
