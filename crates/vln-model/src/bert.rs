//! BERT layers in the Hugging Face layout (`embeddings.*`, `encoder.layer.N.*`, `pooler.dense`):
//! embeddings, one transformer layer with full self-attention (language pass) or with cached
//! language keys/values (step pass), and the pooler.

use candle_core::{DType, Result, Tensor, D};
use candle_nn::{Embedding, VarBuilder};

use crate::config::ModelConfig;
use crate::heads::{head_block, HeadLayout};
use crate::nn::{dropout, softmax_last, LayerNorm, Linear, Mode, BERT_INIT};

/// Value added to the attention scores of masked positions (as in BERT).
pub const MASK_VALUE: f64 = -10000.0;

/// Word + position + token-type (type 0) embeddings followed by LayerNorm.
#[derive(Clone, Debug)]
pub struct BertEmbeddings {
    word: Embedding,
    position: Embedding,
    token_type: Tensor,
    layer_norm: LayerNorm,
    dropout: f64,
}

impl BertEmbeddings {
    /// Loads `word_embeddings`, `position_embeddings`, `token_type_embeddings`, `LayerNorm`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        let word =
            vb.pp("word_embeddings")
                .get_with_hints((cfg.vocab_size, h), "weight", BERT_INIT)?;
        let position = vb.pp("position_embeddings").get_with_hints(
            (cfg.max_position_embeddings, h),
            "weight",
            BERT_INIT,
        )?;
        let token_type = vb.pp("token_type_embeddings").get_with_hints(
            (cfg.type_vocab_size, h),
            "weight",
            BERT_INIT,
        )?;
        Ok(BertEmbeddings {
            word: Embedding::new(word, h),
            position: Embedding::new(position, h),
            token_type,
            layer_norm: LayerNorm::load(vb.pp("LayerNorm"), h, cfg.layer_norm_eps)?,
            dropout: cfg.hidden_dropout_prob,
        })
    }

    /// `ids`: `[B, T]` u32 -> `[B, T, H]` (positions 0..T, token type 0).
    pub fn forward(&self, ids: &Tensor, mode: Mode) -> Result<Tensor> {
        let (_b, t) = ids.dims2()?;
        let words = candle_nn::Module::forward(&self.word, ids)?;
        let positions = Tensor::arange(0u32, t as u32, ids.device())?;
        let pos = candle_nn::Module::forward(&self.position, &positions)?;
        let tt = self.token_type.narrow(0, 0, 1)?;
        let e = words.broadcast_add(&pos)?.broadcast_add(&tt)?;
        let e = self.layer_norm.forward(&e, mode)?;
        dropout(&e, self.dropout, mode)
    }
}

/// One language layer's cached key/value projections of the instruction rows, in head layout:
/// `keys_t` is `[B, heads, head_size, T']` (already transposed for `q @ k^T`), `values` is
/// `[B, heads, T', head_size]`.
#[derive(Clone, Debug)]
pub struct LayerKv {
    /// Transposed keys `[B, heads, head_size, T']`.
    pub keys_t: Tensor,
    /// Values `[B, heads, T', head_size]`.
    pub values: Tensor,
}

/// Output of one step-pass layer.
#[derive(Clone, Debug)]
pub struct CrossLayerOutput {
    /// Updated query rows `[B, Q, H]`.
    pub hidden: Tensor,
    /// Scores (scaled, mask added, before softmax) of the queries over the language keys
    /// `[B, heads, Q, T']` (no-grad inference path: only the state query, `[B, heads, 1, T']`).
    pub scores_language: Tensor,
    /// Scores of the queries over the state and candidate keys `[B, heads, Q, Q]` (inference:
    /// `[B, heads, 1, Q]`).
    pub scores_own: Tensor,
}

/// One BERT layer (`attention.self.{query,key,value}`, `attention.output.{dense,LayerNorm}`,
/// `intermediate.dense`, `output.{dense,LayerNorm}`), exact-erf GELU.
#[derive(Clone, Debug)]
pub struct BertLayer {
    query: Linear,
    key: Linear,
    value: Linear,
    attention_output: Linear,
    attention_norm: LayerNorm,
    intermediate: Linear,
    output: Linear,
    output_norm: LayerNorm,
    heads: usize,
    head_size: usize,
    hidden_dropout: f64,
    attention_dropout: f64,
    /// Inference only: query, key and value stacked into one packed product (when all three
    /// are packed at the same precision), and key and value for the cached language rows.
    fused_qkv: Option<Linear>,
    fused_kv: Option<Linear>,
}

impl BertLayer {
    /// Loads one `encoder.layer.N` block.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        let att = vb.pp("attention");
        let slf = att.pp("self");
        Ok(BertLayer {
            query: Linear::load(slf.pp("query"), h, h)?,
            key: Linear::load(slf.pp("key"), h, h)?,
            value: Linear::load(slf.pp("value"), h, h)?,
            attention_output: Linear::load(att.pp("output").pp("dense"), h, h)?,
            attention_norm: LayerNorm::load(
                att.pp("output").pp("LayerNorm"),
                h,
                cfg.layer_norm_eps,
            )?,
            intermediate: Linear::load(
                vb.pp("intermediate").pp("dense"),
                h,
                cfg.intermediate_size,
            )?,
            output: Linear::load(vb.pp("output").pp("dense"), cfg.intermediate_size, h)?,
            output_norm: LayerNorm::load(vb.pp("output").pp("LayerNorm"), h, cfg.layer_norm_eps)?,
            heads: cfg.num_attention_heads,
            head_size: cfg.head_size(),
            hidden_dropout: cfg.hidden_dropout_prob,
            attention_dropout: cfg.attention_probs_dropout_prob,
            fused_qkv: None,
            fused_kv: None,
        })
    }

    /// Packs every dense layer for the inference kernel (see [`Linear::pack_for_inference`]).
    pub fn pack_for_inference(&mut self, precision: crate::kernels::PackedPrecision) -> Result<()> {
        self.pack_for_inference_with_scores(precision, precision)
    }

    /// Like [`Self::pack_for_inference`], with the query and key projections (the attention
    /// scores) packed at `scores` precision and the other dense layers at `precision`.
    pub fn pack_for_inference_with_scores(
        &mut self,
        precision: crate::kernels::PackedPrecision,
        scores: crate::kernels::PackedPrecision,
    ) -> Result<()> {
        self.query.pack_for_inference_with(scores)?;
        self.key.pack_for_inference_with(scores)?;
        for l in [
            &mut self.value,
            &mut self.attention_output,
            &mut self.intermediate,
            &mut self.output,
        ] {
            l.pack_for_inference_with(precision)?;
        }
        // One product instead of three (one activation conversion, one parallel region) where
        // the precisions agree; under bf16 the last layer keeps query/key in f32 and so
        // projects them separately.
        self.fused_qkv = None;
        self.fused_kv = None;
        if precision == scores && self.value.is_packed() {
            let mut qkv = Linear::stacked(&[&self.query, &self.key, &self.value])?;
            qkv.pack_for_inference_with(precision)?;
            self.fused_qkv = qkv.is_packed().then_some(qkv);
        }
        if self.value.is_packed() && self.key.is_packed() && precision == scores {
            let mut kv = Linear::stacked(&[&self.key, &self.value])?;
            kv.pack_for_inference_with(precision)?;
            self.fused_kv = kv.is_packed().then_some(kv);
        }
        Ok(())
    }

    /// Drops the fused key/value copy of the weights: the model's stacked product
    /// (`language_kv::StackedKv`) projects the language rows instead, and `project_kv` then
    /// takes the separate key and value products (the same sums, bit for bit).
    pub(crate) fn drop_fused_kv(&mut self) {
        self.fused_kv = None;
    }

    /// The key and value projections (the cached language rows' products).
    pub(crate) fn key_value(&self) -> (&Linear, &Linear) {
        (&self.key, &self.value)
    }

    /// True when the key and value projections use the packed inference kernels.
    pub(crate) fn key_value_packed(&self) -> bool {
        self.key.is_packed() && self.value.is_packed()
    }

    /// `(heads, head_size)` of the attention.
    pub(crate) fn head_geometry(&self) -> (usize, usize) {
        (self.heads, self.head_size)
    }

    /// True when this layer projects query, key and value in one fused product.
    pub fn has_fused_qkv(&self) -> bool {
        self.fused_qkv.is_some()
    }

    /// No-grad inference: query, key and value of `x` side by side, `[B, T, 3H]` contiguous
    /// (rows 3H apart): one fused product when packed, three concatenated otherwise.
    fn qkv_rows(&self, x: &Tensor) -> Result<Tensor> {
        match &self.fused_qkv {
            Some(f) => f.forward(x)?.contiguous(),
            None => Tensor::cat(
                &[
                    self.query.forward(x)?,
                    self.key.forward(x)?,
                    self.value.forward(x)?,
                ],
                2,
            )?
            .contiguous(),
        }
    }

    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        split_heads(x, self.heads, self.head_size)
    }

    fn merge_heads(&self, x: &Tensor) -> Result<Tensor> {
        merge_heads(x)
    }

    fn scale(&self) -> f64 {
        1.0 / (self.head_size as f64).sqrt()
    }

    /// Attention output block, feed-forward block, residuals and LayerNorms.
    fn finish(&self, context: &Tensor, residual: &Tensor, mode: Mode) -> Result<Tensor> {
        let a = self.attention_output.forward(context)?;
        let a = dropout(&a, self.hidden_dropout, mode)?;
        let a = self.attention_norm.forward_residual(a, residual, mode)?;
        let i = if mode.differentiable {
            self.intermediate.forward(&a)?.gelu_erf()?
        } else {
            self.intermediate.forward_gelu(&a)?
        };
        let o = self.output.forward(&i)?;
        let o = dropout(&o, self.hidden_dropout, mode)?;
        self.output_norm.forward_residual(o, &a, mode)
    }

    /// Full self-attention layer (language pass). `x`: `[B, T, H]`; `mask`: additive
    /// `[B, 1, 1, T]` (0 or -10000).
    pub fn forward(&self, x: &Tensor, mask: &Tensor, mode: Mode) -> Result<Tensor> {
        if !mode.differentiable && !mode.dropout && x.device().is_cpu() {
            return self.forward_fused(x, mask);
        }
        Ok(self.forward_with_scores(x, mask, mode)?.0)
    }

    /// Full self-attention layer on plain tensor ops, also returning the attention scores
    /// (scaled, mask added, before softmax) `[B, heads, T, T]`: the non-insKV step, and the
    /// language pass off the fused path.
    pub fn forward_with_scores(
        &self,
        x: &Tensor,
        mask: &Tensor,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let q = self.split_heads(&self.query.forward(x)?)?;
        let k = self.split_heads(&self.key.forward(x)?)?;
        let v = self.split_heads(&self.value.forward(x)?)?;
        let scores = (q.matmul(&k.t()?)? * self.scale())?.broadcast_add(mask)?;
        let probs = softmax_last(&scores, mode)?;
        let probs = dropout(&probs, self.attention_dropout, mode)?;
        let context = self.merge_heads(&probs.matmul(&v)?)?;
        Ok((self.finish(&context, x, mode)?, scores))
    }

    /// No-grad language-pass layer: the self-attention runs on the fused attention kernels of
    /// [`crate::attention`] (every token's query over the tokens' keys, no own part), reading
    /// the queries straight from the fused q/k/v product.
    fn forward_fused(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let qkv = self.qkv_rows(x)?;
        let mask = mask.reshape((b, t))?;
        let (context, _) =
            fused_self_attention(&qkv, &mask, self.heads, self.head_size, self.scale() as f32)?;
        self.finish(&context, x, Mode::INFERENCE)
    }

    /// One task's rows of a split layer ([`split_language_layers`]): the attention of rows
    /// `start ..` (as many as `x_rows` holds) over all the layer's keys, then the attention
    /// output and feed-forward blocks with `x_rows` as the residual.
    fn split_rows(
        &self,
        kv: &SplitKv,
        mask: &Tensor,
        x_rows: &Tensor,
        start: usize,
    ) -> Result<Tensor> {
        let range = start..start + x_rows.dims3()?.1;
        let geometry = (self.heads, self.head_size, self.scale() as f32);
        let (context, _) =
            self_attention_rows(&kv.qkv, &kv.keys_t, &kv.values, mask, geometry, range)?;
        self.finish(&context, x_rows, Mode::INFERENCE)
    }

    /// Key/value projections of language rows `[B, T', H]`, cached for the whole episode.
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

    /// Step-pass layer: queries, keys and values of the `Q` own rows (state and candidates) are
    /// computed here; the language rows contribute only their cached keys and values.
    /// `own_mask`: `[B, 1, 1, Q]`, `language_mask`: `[B, 1, 1, T']`, both additive.
    pub fn forward_cross(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        language: &LayerKv,
        language_mask: &Tensor,
        mode: Mode,
    ) -> Result<CrossLayerOutput> {
        if !mode.differentiable && !mode.dropout && hidden.device().is_cpu() {
            return self.forward_cross_fused(hidden, own_mask, language, language_mask);
        }
        let q = self.split_heads(&self.query.forward(hidden)?)?;
        let k = self.split_heads(&self.key.forward(hidden)?)?;
        let v = self.split_heads(&self.value.forward(hidden)?)?;
        let scale = self.scale();
        // A packed bf16 model's caches are bf16; this path computes in the queries' dtype.
        let (keys_t, values) = (
            language.keys_t.to_dtype(q.dtype())?,
            language.values.to_dtype(q.dtype())?,
        );
        let scores_language = (q.matmul(&keys_t)? * scale)?.broadcast_add(language_mask)?;
        let scores_own = (q.matmul(&k.t()?)? * scale)?.broadcast_add(own_mask)?;
        let t_lang = scores_language.dim(D::Minus1)?;
        let q_rows = scores_own.dim(D::Minus1)?;
        let scores = Tensor::cat(&[&scores_language, &scores_own], 3)?;
        let probs = softmax_last(&scores, mode)?;
        let probs = dropout(&probs, self.attention_dropout, mode)?;
        let p_lang = probs.narrow(3, 0, t_lang)?.contiguous()?;
        let p_own = probs.narrow(3, t_lang, q_rows)?.contiguous()?;
        let context = (p_lang.matmul(&values)? + p_own.matmul(&v)?)?;
        let context = self.merge_heads(&context)?;
        let hidden = self.finish(&context, hidden, mode)?;
        Ok(CrossLayerOutput {
            hidden,
            scores_language,
            scores_own,
        })
    }
}

impl BertLayer {
    /// No-grad step-pass layer with the fused attention of [`crate::attention`]. Its
    /// `scores_*` outputs hold only the state query's row (`Q` dimension 1).
    fn forward_cross_fused(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        language: &LayerKv,
        language_mask: &Tensor,
    ) -> Result<CrossLayerOutput> {
        self.forward_cross_episodes(hidden, own_mask, &[language], language_mask)
    }

    /// No-grad step-pass layer over language caches that stay where they are: `parts` hold the
    /// episodes' key/value caches in batch order (each `[b_i, heads, head_size, T_i]` /
    /// `[b_i, heads, T_i, head_size]`, `sum b_i = B`, `T_i <= T'`); `language_mask` is the
    /// batch's `[B, 1, 1, T']`. Its `scores_*` outputs hold only the state query's row.
    pub fn forward_cross_episodes(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        parts: &[&LayerKv],
        language_mask: &Tensor,
    ) -> Result<CrossLayerOutput> {
        self.forward_cross_rows(hidden, own_mask, parts, language_mask, false)
    }

    /// [`Self::forward_cross_episodes`]; with `state_only` the output `hidden` is the state
    /// row alone (`[B, 1, H]`): its context over every key, then the attention output and
    /// feed-forward blocks of that row only. The last step layer needs no more (its other rows
    /// are read by nothing), and each row's products are independent of the others, so the
    /// state row is the one the full layer computes.
    pub fn forward_cross_rows(
        &self,
        hidden: &Tensor,
        own_mask: &Tensor,
        parts: &[&LayerKv],
        language_mask: &Tensor,
        state_only: bool,
    ) -> Result<CrossLayerOutput> {
        let (_, nq, _) = hidden.dims3()?;
        let nt = language_mask.dim(D::Minus1)?;
        // Queries, keys and values as column blocks of one [B, Q, 3H] tensor.
        let qkv = self.qkv_rows(hidden)?;
        let outputs = if state_only { nq.min(1) } else { nq };
        let (context, scores) = fused_cached_attention(
            &qkv,
            Some(own_mask),
            parts,
            language_mask,
            (self.heads, self.head_size, outputs),
            self.scale() as f32,
        )?;
        let residual = if state_only {
            hidden.narrow(1, 0, outputs)?
        } else {
            hidden.clone()
        };
        let hidden = self.finish(&context, &residual, Mode::INFERENCE)?;
        Ok(CrossLayerOutput {
            hidden,
            scores_language: scores.narrow(3, 0, nt)?,
            scores_own: scores.narrow(3, nt, nq)?,
        })
    }
}

/// Attention of the rows over each episode's cached language keys/values, read in place
/// (`parts` in batch order, each `[b_i, heads, head_size, T_i]` / `[b_i, heads, T_i,
/// head_size]`; additive `language_mask` `[B, 1, 1, T']`), on the fused kernel. `rows` is
/// `[B, Q, H]` queries, or with `own_mask` (additive `[B, 1, 1, Q]`) `[B, Q, 3H]` queries, keys
/// and values whose own keys are attended to as well (one softmax). `(heads, head_size,
/// outputs)`: the context is computed for the first `outputs` rows (`Q`, or 1 for the state
/// row alone). Returns the context `[B, outputs, H]` and the state row's scores
/// `[B, heads, 1, T' (+ Q)]`.
pub(crate) fn fused_cached_attention(
    rows: &Tensor,
    own_mask: Option<&Tensor>,
    parts: &[&LayerKv],
    language_mask: &Tensor,
    (heads, head_size, outputs): (usize, usize, usize),
    scale: f32,
) -> Result<(Tensor, Tensor)> {
    use crate::attention::{cross_attention, f32_slice, CrossInputs, CrossShapes};
    let (b, nq, width) = rows.dims3()?;
    let h_all = heads * head_size;
    let nt = language_mask.dim(D::Minus1)?;
    let rows = rows.contiguous()?;
    let kts = parts
        .iter()
        .map(|p| p.keys_t.contiguous())
        .collect::<Result<Vec<_>>>()?;
    let vls = parts
        .iter()
        .map(|p| p.values.contiguous())
        .collect::<Result<Vec<_>>>()?;
    let lm = language_mask.contiguous()?;
    let om = match own_mask {
        Some(m) => m.contiguous()?,
        None => Tensor::zeros(0, DType::F32, rows.device())?,
    };
    let shapes = CrossShapes {
        batch: b,
        queries: nq,
        outputs,
        language: nt,
        heads,
        head_size,
        own_keys: own_mask.is_some(),
    };
    let (ctx, scores) = {
        let (gq, lq) = rows.storage_and_layout();
        let (glm, llm) = lm.storage_and_layout();
        let (gom, lom) = om.storage_and_layout();
        let kt_guards: Vec<_> = kts.iter().map(|t| t.storage_and_layout()).collect();
        let vl_guards: Vec<_> = vls.iter().map(|t| t.storage_and_layout()).collect();
        let (keys_t, values, lens) = episode_slices(&kts, &kt_guards, &vl_guards, h_all)?;
        let q = f32_slice(&gq, lq)?;
        let (k, v): (&[f32], &[f32]) = if own_mask.is_some() {
            (&q[h_all.min(q.len())..], &q[(2 * h_all).min(q.len())..])
        } else {
            (&[], &[])
        };
        let inputs = CrossInputs {
            q,
            k,
            v,
            own_stride: width,
            keys_t,
            values,
            language_len: lens,
            language_mask: f32_slice(&glm, llm)?,
            own_mask: f32_slice(&gom, lom)?,
        };
        cross_attention(&inputs, shapes, scale)?
    };
    let dev = rows.device();
    let own = if own_mask.is_some() { nq } else { 0 };
    Ok((
        Tensor::from_vec(ctx, (b, outputs, h_all), dev)?,
        Tensor::from_vec(scores, (b, heads, 1, nt + own), dev)?,
    ))
}

/// BERT pooler: `tanh(W x + b)` (`pooler.dense`).
#[derive(Clone, Debug)]
pub struct BertPooler {
    dense: Linear,
}

impl BertPooler {
    /// Loads `pooler.dense`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(BertPooler {
            dense: Linear::load(vb.pp("dense"), cfg.hidden_size, cfg.hidden_size)?,
        })
    }

    /// `[B, H]` -> `[B, H]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.dense.forward(x)?.tanh()
    }

    /// Packs the dense layer for the inference kernel.
    pub fn pack_for_inference(&mut self, precision: crate::kernels::PackedPrecision) -> Result<()> {
        self.dense.pack_for_inference_with(precision)
    }
}

/// `[B, T, heads * head_size]` -> `[B, heads, T, head_size]` (contiguous).
pub(crate) fn split_heads(x: &Tensor, heads: usize, head_size: usize) -> Result<Tensor> {
    let (b, t, _) = x.dims3()?;
    x.reshape((b, t, heads, head_size))?
        .transpose(1, 2)?
        .contiguous()
}

/// `[B, heads, T, head_size]` -> `[B, T, heads * head_size]`.
pub(crate) fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, heads, t, hd) = x.dims4()?;
    x.transpose(1, 2)?.contiguous()?.reshape((b, t, heads * hd))
}

/// Key/value projections of language rows `[B, T', H]` in the cache's head layout, through
/// the fused key/value product when there is one.
pub(crate) fn project_kv(
    x: &Tensor,
    fused_kv: Option<&Linear>,
    key: &Linear,
    value: &Linear,
    heads: usize,
    head_size: usize,
) -> Result<LayerKv> {
    let (k, v) = match fused_kv {
        Some(f) => {
            let h = heads * head_size;
            let y = f.forward(x)?;
            // Inference: both blocks straight from the fused output into the cache's layout.
            let keys_t = head_block(&y, 0, heads, head_size, HeadLayout::Transposed)?;
            let values = head_block(&y, h, heads, head_size, HeadLayout::Rows)?;
            if let (Some(keys_t), Some(values)) = (keys_t, values) {
                return Ok(LayerKv { keys_t, values });
            }
            (
                y.narrow(2, 0, h)?.contiguous()?,
                y.narrow(2, h, h)?.contiguous()?,
            )
        }
        None => (key.forward(x)?, value.forward(x)?),
    };
    let k = split_heads(&k, heads, head_size)?;
    let v = split_heads(&v, heads, head_size)?;
    Ok(LayerKv {
        keys_t: k.transpose(2, 3)?.contiguous()?,
        values: v,
    })
}

/// A split layer's queries, keys and values of all rows, and its keys and values in the
/// attention kernel's layouts.
struct SplitKv {
    qkv: Tensor,
    keys_t: Tensor,
    values: Tensor,
}

impl SplitKv {
    /// Both halves' q/k/v rows joined, the keys and values laid out once for both tasks.
    fn join(layer: &BertLayer, top: Tensor, bottom: Tensor) -> Result<Self> {
        let qkv = Tensor::cat(&[top, bottom], 1)?;
        let (keys_t, values) = self_attention_kv(&qkv, layer.heads, layer.head_size)?;
        Ok(Self {
            qkv,
            keys_t,
            values,
        })
    }
}

/// The inference language pass of one instruction (`x` `[1, T, H]`, the embeddings; `mask`
/// additive `[1, 1, 1, T]`) through `layers` on two rayon tasks: rows `..split` and `split..`
/// each run their rows of a layer's attention (over all `T` keys), its feed-forward block and
/// the next layer's q/k/v product on a task of their own, and the halves meet once per layer,
/// to lay out its keys and values. Returns every layer's output, as
/// [`BertLayer::forward`] layer after layer: every row is the same sum.
pub fn split_language_layers(
    layers: &[BertLayer],
    x: &Tensor,
    mask: &Tensor,
    split: usize,
) -> Result<Vec<Tensor>> {
    let (b, t, _) = x.dims3()?;
    if b != 1 || split == 0 || split >= t {
        candle_core::bail!("split language pass: rows {split} of {b} x {t} (batch 1 only)");
    }
    let mask = mask.reshape((b, t))?;
    let x = x.contiguous()?;
    let (mut top, mut bottom) = (x.narrow(1, 0, split)?, x.narrow(1, split, t - split)?);
    let mut out = Vec::with_capacity(layers.len());
    let Some(first) = layers.first() else {
        return Ok(out);
    };
    let (qt, qb) = rayon::join(|| first.qkv_rows(&top), || first.qkv_rows(&bottom));
    let mut kv = SplitKv::join(first, qt?, qb?)?;
    for (l, layer) in layers.iter().enumerate() {
        let next = layers.get(l + 1);
        // This layer's rows, then the next layer's q/k/v of them, on one task per half.
        let task = |rows: &Tensor, start: usize| -> Result<(Tensor, Option<Tensor>)> {
            let y = layer.split_rows(&kv, &mask, rows, start)?;
            let q = next.map(|n| n.qkv_rows(&y)).transpose()?;
            Ok((y, q))
        };
        let (t_out, b_out) = rayon::join(|| task(&top, 0), || task(&bottom, split));
        let ((yt, qt), (yb, qb)) = (t_out?, b_out?);
        out.push(Tensor::cat(&[&yt, &yb], 1)?);
        (top, bottom) = (yt, yb);
        if let (Some(n), Some(qt), Some(qb)) = (next, qt, qb) {
            kv = SplitKv::join(n, qt, qb)?;
        }
    }
    Ok(out)
}

/// Per episode: transposed language keys, values, language length.
pub(crate) type EpisodeSlices<'a> = (
    Vec<crate::attention::CacheSlice<'a>>,
    Vec<crate::attention::CacheSlice<'a>>,
    Vec<usize>,
);

/// Per episode, its transposed language keys and values as slices of the caches `kts` (whose
/// storages `kt_guards` / `vl_guards` hold, each cache `[b_i, heads, head_size, T_i]`), and
/// `T_i`: what the fused attention kernels read in place.
pub(crate) fn episode_slices<'a, G>(
    kts: &[Tensor],
    kt_guards: &'a [(G, &'a candle_core::Layout)],
    vl_guards: &'a [(G, &'a candle_core::Layout)],
    h_all: usize,
) -> Result<EpisodeSlices<'a>>
where
    G: std::ops::Deref<Target = candle_core::Storage>,
{
    use crate::attention::cache_slice;
    let (mut keys_t, mut values, mut lens) = (Vec::new(), Vec::new(), Vec::new());
    for ((kt, (gkt, lkt)), (gvl, lvl)) in kts.iter().zip(kt_guards).zip(vl_guards) {
        let (bi, _, _, ti) = kt.dims4()?;
        let (ks, vs) = (cache_slice(gkt, lkt)?, cache_slice(gvl, lvl)?);
        let per = h_all * ti;
        if ks.len() != bi * per || vs.len() != bi * per {
            candle_core::bail!("step: a language cache does not match the model's shape");
        }
        for i in 0..bi {
            keys_t.push(ks.sub(i * per..(i + 1) * per));
            values.push(vs.sub(i * per..(i + 1) * per));
            lens.push(ti);
        }
    }
    Ok((keys_t, values, lens))
}

/// Self-attention of every row over the rows of its own episode on the fused attention kernel
/// (the rows' keys laid out as the kernel's transposed per-head cache, so they go through its
/// blocked path). `qkv`: `[B, T, 3H]` query, key and value column blocks; `mask`: additive
/// `[B, T]`. Returns the context `[B, T, H]` (heads merged) and the first row's scores
/// `[B, heads, 1, T]` (scaled, mask added, before softmax).
pub(crate) fn fused_self_attention(
    qkv: &Tensor,
    mask: &Tensor,
    heads: usize,
    head_size: usize,
    scale: f32,
) -> Result<(Tensor, Tensor)> {
    let t = qkv.dims3()?.1;
    let qkv = qkv.contiguous()?;
    let (keys_t, values) = self_attention_kv(&qkv, heads, head_size)?;
    self_attention_rows(
        &qkv,
        &keys_t,
        &values,
        mask,
        (heads, head_size, scale),
        0..t,
    )
}

/// The keys of `qkv` `[B, T, 3H]` (contiguous) transposed per head `[B, heads, hd, T]` and its
/// values per head `[B, heads, T, hd]`: the layouts [`self_attention_rows`] reads.
pub(crate) fn self_attention_kv(
    qkv: &Tensor,
    heads: usize,
    head_size: usize,
) -> Result<(Tensor, Tensor)> {
    let (b, t, h3) = qkv.dims3()?;
    let h_all = h3 / 3;
    let keys_t = match head_block(qkv, h_all, heads, head_size, HeadLayout::Transposed)? {
        Some(k) => k,
        None => qkv
            .narrow(2, h_all, h_all)?
            .reshape((b, t, heads, head_size))?
            .permute((0, 2, 3, 1))?
            .contiguous()?,
    };
    let values = match head_block(qkv, 2 * h_all, heads, head_size, HeadLayout::Rows)? {
        Some(v) => v,
        None => qkv
            .narrow(2, 2 * h_all, h_all)?
            .reshape((b, t, heads, head_size))?
            .transpose(1, 2)?
            .contiguous()?,
    };
    Ok((keys_t, values))
}

/// The self-attention context of query rows `rows` (of every episode) over all `T` keys:
/// `[B, rows.len(), H]`, and the first of those rows' scores `[B, heads, 1, T]`. `qkv`
/// `[B, T, 3H]` contiguous, `keys_t`/`values` from [`self_attention_kv`], `mask` additive
/// `[B, T]`. Each row's context is the same sum whichever rows are asked for.
pub(crate) fn self_attention_rows(
    qkv: &Tensor,
    keys_t: &Tensor,
    values: &Tensor,
    mask: &Tensor,
    (heads, head_size, scale): (usize, usize, f32),
    rows: std::ops::Range<usize>,
) -> Result<(Tensor, Tensor)> {
    use crate::attention::{cross_attention, f32_slice, CrossInputs, CrossShapes};
    let (b, t, h3) = qkv.dims3()?;
    let h_all = h3 / 3;
    if rows.start >= rows.end || rows.end > t || (b > 1 && rows.len() != t) {
        candle_core::bail!("self-attention rows {rows:?} of {b} x {t} (a subset only at batch 1)");
    }
    let mask = mask.contiguous()?;
    let shapes = CrossShapes {
        batch: b,
        queries: rows.len(),
        outputs: rows.len(),
        language: t,
        heads,
        head_size,
        own_keys: false,
    };
    let (ctx, scores) = {
        let (gq, lq) = qkv.storage_and_layout();
        let (gk, lk) = keys_t.storage_and_layout();
        let (gv, lv) = values.storage_and_layout();
        let (gm, lm) = mask.storage_and_layout();
        let (ks, vs) = (f32_slice(&gk, lk)?, f32_slice(&gv, lv)?);
        let per = h_all * t;
        let inputs = CrossInputs {
            q: &f32_slice(&gq, lq)?[rows.start * h3..],
            k: &[],
            v: &[],
            own_stride: h3,
            keys_t: (0..b).map(|i| ks[i * per..(i + 1) * per].into()).collect(),
            values: (0..b).map(|i| vs[i * per..(i + 1) * per].into()).collect(),
            language_len: vec![t; b],
            language_mask: f32_slice(&gm, lm)?,
            own_mask: &[],
        };
        cross_attention(&inputs, shapes, scale)?
    };
    let dev = qkv.device();
    Ok((
        Tensor::from_vec(ctx, (b, rows.len(), h_all), dev)?,
        Tensor::from_vec(scores, (b, heads, 1, t), dev)?,
    ))
}

/// Additive attention mask `[B, 1, 1, T]` from a `[B, T]` 0/1 validity mask.
pub fn additive_mask(valid: &Tensor) -> Result<Tensor> {
    let (b, t) = valid.dims2()?;
    let m = ((valid.to_dtype(DType::F32)? - 1.0)? * (-MASK_VALUE))?;
    m.reshape((b, 1, 1, t))
}
