//! The two-stream (PREVALENT, LXMERT-style) backbone's step-pass blocks: the vision encoder
//! and the cross-modal layers, in upstream Recurrent VLN-BERT's names
//! (`vision_encoder.{visn_fc,visn_layer_norm}`, `addlayer.N.*`).
//!
//! One cross-modal layer takes the step's own rows `[state ; candidates + STOP]` through
//! 1. `visual_attention`: the own rows attend to the language rows X[1:] only (X as keys and
//!    values, cached per episode: the seed's insKV), then the output dense, residual and
//!    LayerNorm of a BERT attention block;
//! 2. `visn_self_att`: a full BERT self-attention block over the own rows;
//! 3. `visn_inter` / `visn_output`: the feed-forward block.
//!
//! The language rows never change. The unused language branch of upstream's layers
//! (`lang_self_att`, `lang_inter`, `lang_output`) has no weights here.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::bert::{merge_heads, project_kv, split_heads, CrossLayerOutput, LayerKv};
use crate::config::ModelConfig;
use crate::kernels::PackedPrecision;
use crate::nn::{dropout, softmax_last, LayerNorm, Linear, Mode};

/// Which stacked product an [`AttentionBlock`] packs for inference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fuse {
    /// Query, key and value in one product (the self-attention over the own rows).
    QueryKeyValue,
    /// Key and value in one product (the language cache of the cross-attention).
    KeyValue,
}

/// A BERT attention block: query/key/value projections, then `output.dense`, residual and
/// `output.LayerNorm`. Used as upstream's `BertXAttention` (projections under `att.`) for the
/// language cross-attention and as `BertAttention` (projections under `self.`) for the
/// self-attention over the own rows.
#[derive(Clone, Debug)]
pub struct AttentionBlock {
    query: Linear,
    key: Linear,
    value: Linear,
    output: Linear,
    norm: LayerNorm,
    heads: usize,
    head_size: usize,
    hidden_dropout: f64,
    attention_dropout: f64,
    /// Inference only: query, key and value in one packed product (self-attention).
    fused_qkv: Option<Linear>,
    /// Inference only: key and value in one packed product (the language cache).
    fused_kv: Option<Linear>,
}

impl AttentionBlock {
    /// Loads `<projections>.{query,key,value}` and `output.{dense,LayerNorm}` under `vb`.
    pub fn load(vb: VarBuilder, projections: &str, cfg: &ModelConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        let p = vb.pp(projections);
        let out = vb.pp("output");
        Ok(AttentionBlock {
            query: Linear::load(p.pp("query"), h, h)?,
            key: Linear::load(p.pp("key"), h, h)?,
            value: Linear::load(p.pp("value"), h, h)?,
            output: Linear::load(out.pp("dense"), h, h)?,
            norm: LayerNorm::load(out.pp("LayerNorm"), h, cfg.layer_norm_eps)?,
            heads: cfg.num_attention_heads,
            head_size: cfg.head_size(),
            hidden_dropout: cfg.hidden_dropout_prob,
            attention_dropout: cfg.attention_probs_dropout_prob,
            fused_qkv: None,
            fused_kv: None,
        })
    }

    /// Packs the products for the inference kernel: query and key (the attention scores) at
    /// `scores`, value and output at `precision`; where the two agree, also the stacked
    /// product that `fuse` names (only that one: each block uses one of them).
    pub fn pack_for_inference(
        &mut self,
        precision: PackedPrecision,
        scores: PackedPrecision,
        fuse: Fuse,
    ) -> Result<()> {
        self.query.pack_for_inference_with(scores)?;
        self.key.pack_for_inference_with(scores)?;
        self.value.pack_for_inference_with(precision)?;
        self.output.pack_for_inference_with(precision)?;
        self.fused_qkv = None;
        self.fused_kv = None;
        if precision == scores && self.value.is_packed() {
            let parts = match fuse {
                Fuse::QueryKeyValue => vec![&self.query, &self.key, &self.value],
                Fuse::KeyValue => vec![&self.key, &self.value],
            };
            let mut stacked = Linear::stacked(&parts)?;
            stacked.pack_for_inference_with(precision)?;
            let stacked = stacked.is_packed().then_some(stacked);
            match fuse {
                Fuse::QueryKeyValue => self.fused_qkv = stacked,
                Fuse::KeyValue => self.fused_kv = stacked,
            }
        }
        Ok(())
    }

    fn scale(&self) -> f64 {
        1.0 / (self.head_size as f64).sqrt()
    }

    /// `output.dense`, dropout, residual, `output.LayerNorm`.
    fn finish(&self, context: &Tensor, residual: &Tensor, mode: Mode) -> Result<Tensor> {
        let a = self.output.forward(context)?;
        let a = dropout(&a, self.hidden_dropout, mode)?;
        self.norm.forward_residual(a, residual, mode)
    }

    /// Key/value projections of the language rows `[B, T', H]`, cached per episode.
    pub fn project_kv(&self, x: &Tensor) -> Result<LayerKv> {
        project_kv(
            x,
            self.fused_kv.as_ref(),
            &self.key,
            &self.value,
            self.heads,
            self.head_size,
        )
    }

    /// Cross-attention of `hidden` `[B, Q, H]` over cached language keys/values (additive
    /// `language_mask` `[B, 1, 1, T']`). Returns the block's output and the scores
    /// `[B, heads, Q, T']` (scaled, mask added, before softmax).
    pub fn attend_language(
        &self,
        hidden: &Tensor,
        language: &LayerKv,
        language_mask: &Tensor,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let q = split_heads(&self.query.forward(hidden)?, self.heads, self.head_size)?;
        let scores = (q.matmul(&language.keys_t)? * self.scale())?.broadcast_add(language_mask)?;
        let probs = softmax_last(&scores, mode)?;
        let probs = dropout(&probs, self.attention_dropout, mode)?;
        let context = merge_heads(&probs.matmul(&language.values)?)?;
        Ok((self.finish(&context, hidden, mode)?, scores))
    }

    /// Self-attention of `hidden` `[B, Q, H]` over itself (additive `own_mask`
    /// `[B, 1, 1, Q]`). Returns the block's output and the scores `[B, heads, Q, Q]`.
    pub fn attend_self(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let (heads, hd) = (self.heads, self.head_size);
        let q = split_heads(&self.query.forward(hidden)?, heads, hd)?;
        let k = split_heads(&self.key.forward(hidden)?, heads, hd)?;
        let v = split_heads(&self.value.forward(hidden)?, heads, hd)?;
        let scores = (q.matmul(&k.t()?)? * self.scale())?.broadcast_add(own_mask)?;
        let probs = softmax_last(&scores, mode)?;
        let probs = dropout(&probs, self.attention_dropout, mode)?;
        let context = merge_heads(&probs.matmul(&v)?)?;
        Ok((self.finish(&context, hidden, mode)?, scores))
    }

    /// No-grad [`Self::attend_language`] on the fused attention kernel, reading each episode's
    /// cache in place (`parts` in batch order, as [`crate::bert::BertLayer::forward_cross_episodes`]).
    /// The scores hold only the state query's row, `[B, heads, 1, T']`.
    pub fn attend_language_episodes(
        &self,
        hidden: &Tensor,
        parts: &[&LayerKv],
        language_mask: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let q = self.query.forward(hidden)?;
        let outputs = hidden.dim(1)?;
        let (context, scores) = crate::bert::fused_cached_attention(
            &q,
            None,
            parts,
            language_mask,
            (self.heads, self.head_size, outputs),
            self.scale() as f32,
        )?;
        Ok((self.finish(&context, hidden, Mode::INFERENCE)?, scores))
    }

    /// No-grad [`Self::attend_self`] on the fused attention kernel. The own keys and values
    /// are laid out as the kernel's "language" cache (keys transposed per head), so they go
    /// through its blocked path (4 query rows x 16 keys per register block) rather than one
    /// dot product per (query, key). The scores hold only the state query's row,
    /// `[B, heads, 1, Q]`.
    pub fn attend_self_fused(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (b, nq, _) = hidden.dims3()?;
        let qkv = match &self.fused_qkv {
            Some(f) => f.forward(hidden)?,
            None => Tensor::cat(
                &[
                    self.query.forward(hidden)?,
                    self.key.forward(hidden)?,
                    self.value.forward(hidden)?,
                ],
                2,
            )?,
        };
        let mask = own_mask.reshape((b, nq))?;
        let (context, scores) = crate::bert::fused_self_attention(
            &qkv,
            &mask,
            self.heads,
            self.head_size,
            self.scale() as f32,
        )?;
        Ok((self.finish(&context, hidden, Mode::INFERENCE)?, scores))
    }
}

/// BERT's feed-forward block: `visn_inter.dense`, exact-erf GELU, `visn_output.dense`,
/// dropout, residual, `visn_output.LayerNorm`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    intermediate: Linear,
    output: Linear,
    norm: LayerNorm,
    dropout: f64,
}

impl FeedForward {
    /// Loads `<intermediate>.dense` and `<output>.{dense,LayerNorm}` under `vb`.
    pub fn load(
        vb: VarBuilder,
        intermediate: &str,
        output: &str,
        cfg: &ModelConfig,
    ) -> Result<Self> {
        let h = cfg.hidden_size;
        let out = vb.pp(output);
        Ok(FeedForward {
            intermediate: Linear::load(vb.pp(intermediate).pp("dense"), h, cfg.intermediate_size)?,
            output: Linear::load(out.pp("dense"), cfg.intermediate_size, h)?,
            norm: LayerNorm::load(out.pp("LayerNorm"), h, cfg.layer_norm_eps)?,
            dropout: cfg.hidden_dropout_prob,
        })
    }

    /// Packs both products for the inference kernel.
    pub fn pack_for_inference(&mut self, precision: PackedPrecision) -> Result<()> {
        self.intermediate.pack_for_inference_with(precision)?;
        self.output.pack_for_inference_with(precision)
    }

    /// `[.., H]` -> `[.., H]`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let i = if mode.differentiable {
            self.intermediate.forward(x)?.gelu_erf()?
        } else {
            self.intermediate.forward_gelu(x)?
        };
        let o = self.output.forward(&i)?;
        let o = dropout(&o, self.dropout, mode)?;
        self.norm.forward_residual(o, x, mode)
    }
}

/// One cross-modal layer (`addlayer.N`): language cross-attention, self-attention over the
/// own rows, feed-forward block.
#[derive(Clone, Debug)]
pub struct CrossModalLayer {
    visual_attention: AttentionBlock,
    self_attention: AttentionBlock,
    feed_forward: FeedForward,
}

impl CrossModalLayer {
    /// Loads `visual_attention.{att.*,output.*}`, `visn_self_att.{self.*,output.*}`,
    /// `visn_inter.dense`, `visn_output.*` under `vb`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(CrossModalLayer {
            visual_attention: AttentionBlock::load(vb.pp("visual_attention"), "att", cfg)?,
            self_attention: AttentionBlock::load(vb.pp("visn_self_att"), "self", cfg)?,
            feed_forward: FeedForward::load(vb.clone(), "visn_inter", "visn_output", cfg)?,
        })
    }

    /// Packs every product; the score projections (query/key of both attentions) at `scores`.
    pub fn pack_for_inference(
        &mut self,
        precision: PackedPrecision,
        scores: PackedPrecision,
    ) -> Result<()> {
        self.visual_attention
            .pack_for_inference(precision, scores, Fuse::KeyValue)?;
        self.self_attention
            .pack_for_inference(precision, scores, Fuse::QueryKeyValue)?;
        self.feed_forward.pack_for_inference(precision)
    }

    /// The language rows' keys/values for this layer's cross-attention, cached per episode.
    pub fn project_kv(&self, rows: &Tensor) -> Result<LayerKv> {
        self.visual_attention.project_kv(rows)
    }

    /// The layer over `hidden` `[B, Q, H]`. `scores_language`: the cross-attention scores
    /// `[B, heads, Q, T']`; `scores_own`: the self-attention scores `[B, heads, Q, Q]`.
    pub fn forward(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        language: &LayerKv,
        language_mask: &Tensor,
        mode: Mode,
    ) -> Result<CrossLayerOutput> {
        let (x, scores_language) =
            self.visual_attention
                .attend_language(hidden, language, language_mask, mode)?;
        let (x, scores_own) = self.self_attention.attend_self(&x, own_mask, mode)?;
        Ok(CrossLayerOutput {
            hidden: self.feed_forward.forward(&x, mode)?,
            scores_language,
            scores_own,
        })
    }

    /// No-grad [`Self::forward`] on the fused kernels over caches read in place; the scores
    /// hold only the state query's row.
    pub fn forward_episodes(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        parts: &[&LayerKv],
        language_mask: &Tensor,
    ) -> Result<CrossLayerOutput> {
        let (x, scores_language) =
            self.visual_attention
                .attend_language_episodes(hidden, parts, language_mask)?;
        let (x, scores_own) = self.self_attention.attend_self_fused(&x, own_mask)?;
        Ok(CrossLayerOutput {
            hidden: self.feed_forward.forward(&x, Mode::INFERENCE)?,
            scores_language,
            scores_own,
        })
    }
}

/// The vision encoder: `LayerNorm(visn_fc [f ; angle])`, then dropout (training).
#[derive(Clone, Debug)]
pub struct VisionEncoder {
    visn_fc: Linear,
    visn_layer_norm: LayerNorm,
    dropout: f64,
}

impl VisionEncoder {
    /// Loads `visn_fc` (D + A -> H) and `visn_layer_norm` under `vb` (eps 1e-12 as upstream).
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(VisionEncoder {
            visn_fc: Linear::load(vb.pp("visn_fc"), cfg.candidate_input_size(), h)?,
            visn_layer_norm: LayerNorm::load(vb.pp("visn_layer_norm"), h, 1e-12)?,
            dropout: cfg.hidden_dropout_prob,
        })
    }

    /// Packs the product for the inference kernel.
    pub fn pack_for_inference(&mut self, precision: PackedPrecision) -> Result<()> {
        self.visn_fc.pack_for_inference_with(precision)
    }

    /// True when the product uses the packed kernel.
    pub fn is_packed(&self) -> bool {
        self.visn_fc.is_packed()
    }

    /// `[B, C, D + A]` -> `[B, C, H]`.
    pub fn forward(&self, candidates: &Tensor, mode: Mode) -> Result<Tensor> {
        let x = self.visn_fc.forward(candidates)?;
        let x = self.visn_layer_norm.forward(&x, mode)?;
        dropout(&x, self.dropout, mode)
    }
}
