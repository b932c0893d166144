//! The GRVLN-BERT network as differentiable tensor code: the language pass over a padded batch of
//! instructions, the cached per-layer language keys/values, and the batched step pass.
//!
//! The same code serves training (build it over a `VarMap`-backed `VarBuilder`, run it with
//! [`Mode::TRAIN`]) and inference ([`crate::Navigator`] wraps it with [`Mode::INFERENCE`]).
//!
//! Weight names (the project's layout, Hugging Face BERT names for the language stream):
//! `embeddings.*`, `pooler.dense`, `action_state_project`, `action_LayerNorm`,
//! `vis_lang_LayerNorm`, `state_proj`, `state_LayerNorm`,
//! `state_gru.{weight_ih,weight_hh,bias_ih,bias_hh}` (gru mode only), `critic.state2value.{0,3}`;
//! then single-stream: `encoder.layer.N.*`, `img_projection`, `cand_LayerNorm`; two-stream
//! (upstream PREVALENT's names without `vln_bert.`): `lalayer.N.*` (BERT layers),
//! `addlayer.N.{visual_attention,visn_self_att,visn_inter,visn_output}.*`,
//! `vision_encoder.{visn_fc,visn_layer_norm}`.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use crate::awake::KeepAwake;
use crate::bert::{
    additive_mask, split_language_layers, BertEmbeddings, BertLayer, BertPooler, CrossLayerOutput,
    LayerKv,
};
use crate::config::{Architecture, ModelConfig, StateUpdate};
use crate::language_kv::StackedKv;
use crate::nn::{dropout, softmax_last, LayerNorm, Linear, Mode};
use crate::pooling::attention_pool;
use crate::state::{Critic, GruCell};
use crate::two_stream::{CrossModalLayer, VisionEncoder};

/// A batch of encoded instructions, everything a step needs from the language side.
/// `T'` is the longest instruction's token count minus one (the `[CLS]` row is replaced by the
/// state in the step pass); shorter instructions are padded and masked.
#[derive(Clone, Debug)]
pub struct LanguageBatch {
    /// Language rows X (tokens after `[CLS]`) `[B, T', H]`, zero or garbage where padded.
    pub rows: Tensor,
    /// 1.0 for real rows, 0.0 for padding, `[B, T']`.
    pub valid: Tensor,
    /// Additive mask of the rows `[B, 1, 1, T']`.
    pub mask: Tensor,
    /// Initial state s_0 = X's `[CLS]` row, `[B, H]`.
    pub initial_state: Tensor,
    /// Per layer, the cached keys/values of the rows.
    pub kv: Vec<LayerKv>,
}

impl LanguageBatch {
    /// Batch size.
    pub fn len(&self) -> usize {
        self.rows.dims().first().copied().unwrap_or(0)
    }

    /// True when the batch holds no instruction.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Concatenates single- or multi-episode batches along the batch dimension, padding the
    /// language rows of shorter ones (padded rows are masked).
    pub fn concat(parts: &[&LanguageBatch]) -> Result<LanguageBatch> {
        Self::join(parts, true)
    }

    /// Like [`Self::concat`] for the rows, masks and initial states, but without copying the
    /// per-layer key/value caches (`kv` is left empty): the no-grad CPU step reads them in
    /// place from `parts`, passed as [`StepBatch::language_parts`].
    pub fn gather(parts: &[&LanguageBatch]) -> Result<LanguageBatch> {
        Self::join(parts, false)
    }

    /// [`Self::concat`] (`with_kv`) or [`Self::gather`].
    fn join(parts: &[&LanguageBatch], with_kv: bool) -> Result<LanguageBatch> {
        if parts.len() == 1 {
            let mut one = parts[0].clone();
            if !with_kv {
                one.kv.clear();
            }
            return Ok(one);
        }
        let t_max = parts
            .iter()
            .map(|p| p.rows.dim(1))
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .max()
            .unwrap_or(0);
        let pad = |t: &Tensor, dim: usize| -> Result<Tensor> {
            let n = t.dim(dim)?;
            if n == t_max {
                Ok(t.clone())
            } else {
                t.pad_with_zeros(dim, 0, t_max - n)
            }
        };
        let rows = parts
            .iter()
            .map(|p| pad(&p.rows, 1))
            .collect::<Result<Vec<_>>>()?;
        let valid = parts
            .iter()
            .map(|p| pad(&p.valid, 1))
            .collect::<Result<Vec<_>>>()?;
        let init: Vec<&Tensor> = parts.iter().map(|p| &p.initial_state).collect();
        let layers = if with_kv {
            parts.iter().map(|p| p.kv.len()).min().unwrap_or(0)
        } else {
            0
        };
        let mut kv = Vec::with_capacity(layers);
        for l in 0..layers {
            let k = parts
                .iter()
                .map(|p| pad(&p.kv[l].keys_t, 3))
                .collect::<Result<Vec<_>>>()?;
            let v = parts
                .iter()
                .map(|p| pad(&p.kv[l].values, 2))
                .collect::<Result<Vec<_>>>()?;
            kv.push(LayerKv {
                keys_t: Tensor::cat(&k, 0)?,
                values: Tensor::cat(&v, 0)?,
            });
        }
        let valid = Tensor::cat(&valid, 0)?;
        Ok(LanguageBatch {
            rows: Tensor::cat(&rows, 0)?,
            mask: additive_mask(&valid)?,
            valid,
            initial_state: Tensor::cat(&init, 0)?,
            kv,
        })
    }
}

/// Inputs of one batched step. `C` counts candidate tokens per episode *including STOP*; an
/// episode with `c` candidates uses rows `0..c` for them, row `c` for STOP (all-zero input), and
/// the rest are padding (`candidate_valid` 0).
#[derive(Clone, Debug)]
pub struct StepBatch<'a> {
    /// The episodes' instructions.
    pub language: &'a LanguageBatch,
    /// When set, the batches `language` was gathered from ([`LanguageBatch::gather`]), in
    /// batch order: the no-grad CPU step reads their key/value caches in place instead of
    /// `language.kv`. Only for inference ([`Mode::INFERENCE`]) on the CPU.
    pub language_parts: Option<&'a [&'a LanguageBatch]>,
    /// Current states s_t `[B, H]`.
    pub state: &'a Tensor,
    /// Angle features of the agents' headings/elevations `[B, A]`.
    pub agent_angle: &'a Tensor,
    /// Candidate inputs `[f_c ; angle_c]` `[B, C, D + A]`, STOP row all zero.
    pub candidates: &'a Tensor,
    /// 1.0 for candidates and STOP, 0.0 for padding `[B, C]`.
    pub candidate_valid: &'a Tensor,
}

/// Outputs of one batched step.
#[derive(Clone, Debug)]
pub struct StepBatchOutput {
    /// Action logits `[B, C]`: head-averaged last-layer scores of the state over the candidate
    /// keys; `-inf` at padded positions.
    pub logits: Tensor,
    /// Softmax of `logits` `[B, C]` (exactly 0 at padded positions).
    pub probabilities: Tensor,
    /// New states s_{t+1} `[B, H]`.
    pub state: Tensor,
    /// s' before the GRU (the `direct` state) `[B, H]`.
    pub direct_state: Tensor,
    /// Head-averaged attention of the state over the language rows, softmax over the rows
    /// `[B, T']` (0 at padding).
    pub language_attention: Tensor,
}

/// The backbone: the layers that differ between the two architectures.
#[derive(Clone, Debug)]
enum Backbone {
    /// `encoder.layer.N` for the language pass and the step; candidates through
    /// `img_projection` + `cand_LayerNorm`.
    Single {
        layers: Vec<BertLayer>,
        img_projection: Linear,
        cand_norm: LayerNorm,
        /// Inference only: every layer's language keys and values in one product per
        /// precision (built by `pack_for_inference`).
        stacked_kv: Option<StackedKv>,
    },
    /// `lalayer.N` for the language pass, `addlayer.N` for the step; candidates through
    /// `vision_encoder`.
    Two {
        language_layers: Vec<BertLayer>,
        cross_layers: Vec<CrossModalLayer>,
        vision: VisionEncoder,
    },
}

/// One step-pass layer's language input: the batch's gathered cache, or each episode's own.
enum LanguageKv<'a> {
    Batch(&'a LayerKv),
    Episodes(Vec<&'a LayerKv>),
}

/// GRVLN-BERT: a BERT language stream plus the step-pass heads, over either backbone
/// ([`crate::Architecture`]).
#[derive(Clone, Debug)]
pub struct GrvlnBert {
    config: ModelConfig,
    embeddings: BertEmbeddings,
    backbone: Backbone,
    pooler: BertPooler,
    action_state_project: Linear,
    action_norm: LayerNorm,
    vis_lang_norm: LayerNorm,
    state_proj: Linear,
    state_norm: LayerNorm,
    gru: Option<GruCell>,
    critic: Critic,
}

impl GrvlnBert {
    /// Loads (or, with a `VarMap`-backed builder, creates) every weight under `vb`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let h = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        let bert_layers = |prefix: VarBuilder, n: usize| {
            (0..n)
                .map(|i| BertLayer::load(prefix.pp(i.to_string()), cfg))
                .collect::<Result<Vec<_>>>()
        };
        let backbone = match cfg.architecture {
            Architecture::SingleStream => Backbone::Single {
                layers: bert_layers(vb.pp("encoder").pp("layer"), cfg.num_hidden_layers)?,
                img_projection: Linear::load(
                    vb.pp("img_projection"),
                    cfg.candidate_input_size(),
                    h,
                )?,
                cand_norm: LayerNorm::load(vb.pp("cand_LayerNorm"), h, eps)?,
                stacked_kv: None,
            },
            Architecture::TwoStream => Backbone::Two {
                language_layers: bert_layers(vb.pp("lalayer"), cfg.num_hidden_layers)?,
                cross_layers: (0..cfg.num_cross_layers)
                    .map(|i| CrossModalLayer::load(vb.pp("addlayer").pp(i.to_string()), cfg))
                    .collect::<Result<Vec<_>>>()?,
                vision: VisionEncoder::load(vb.pp("vision_encoder"), cfg)?,
            },
        };
        let gru = match cfg.state_update {
            StateUpdate::Gru => Some(GruCell::load(vb.pp("state_gru"), h)?),
            _ => None,
        };
        Ok(GrvlnBert {
            config: cfg.clone(),
            embeddings: BertEmbeddings::load(vb.pp("embeddings"), cfg)?,
            backbone,
            pooler: BertPooler::load(vb.pp("pooler"), cfg)?,
            action_state_project: Linear::load(
                vb.pp("action_state_project"),
                h + cfg.angle_feature_size,
                h,
            )?,
            action_norm: LayerNorm::load(vb.pp("action_LayerNorm"), h, eps)?,
            vis_lang_norm: LayerNorm::load(vb.pp("vis_lang_LayerNorm"), h, eps)?,
            state_proj: Linear::load(vb.pp("state_proj"), 2 * h, h)?,
            state_norm: LayerNorm::load(vb.pp("state_LayerNorm"), h, eps)?,
            gru,
            critic: Critic::load(
                vb.pp("critic"),
                h,
                cfg.critic_hidden_size,
                cfg.hidden_dropout_prob,
            )?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Packs every dense layer of the step and language passes for the AVX-512 inference kernel
    /// (a no-op on CPUs without AVX-512). The packed model is not differentiable and does not
    /// see later weight updates: call this only for no-grad inference ([`crate::Navigator`]
    /// does).
    ///
    /// With bf16 packing, the last step layer's query and key projections stay near f32: the
    /// action logits are that layer's attention scores (and the language attention that forms
    /// the new state is the two-stream layer's cross-attention scores), so rounding them to
    /// bf16 would move the logits directly (by more than 1e-2 on a trained model). The visual
    /// projection too: its 2048+ non-negative inputs make the largest bf16 rounding error of
    /// any layer. Both run in f32, or split bf16 ([`crate::kernels::PackedPrecision::Bf16x3`],
    /// within about 2^-16 of f32) where that is faster (see [`exact_precision`]).
    pub fn pack_for_inference(&mut self, precision: crate::kernels::PackedPrecision) -> Result<()> {
        let exact = exact_precision(precision, self.config.hidden_size);
        match &mut self.backbone {
            Backbone::Single {
                layers,
                img_projection,
                stacked_kv,
                ..
            } => {
                let last = layers.len().saturating_sub(1);
                let scores = |i: usize| if i == last { exact } else { precision };
                for (i, l) in layers.iter_mut().enumerate() {
                    l.pack_for_inference_with_scores(precision, scores(i))?;
                }
                img_projection.pack_for_inference_with(exact)?;
                *stacked_kv = StackedKv::build(layers, scores, |_| precision)?;
                // One packed copy of the key/value weights for the language rows is enough.
                if stacked_kv.is_some() {
                    layers.iter_mut().for_each(BertLayer::drop_fused_kv);
                }
            }
            Backbone::Two {
                language_layers,
                cross_layers,
                vision,
            } => {
                for l in language_layers.iter_mut() {
                    l.pack_for_inference(precision)?;
                }
                let last = cross_layers.len().saturating_sub(1);
                for (i, l) in cross_layers.iter_mut().enumerate() {
                    let scores = if i == last { exact } else { precision };
                    l.pack_for_inference(precision, scores)?;
                }
                vision.pack_for_inference(exact)?;
            }
        }
        self.pooler.pack_for_inference(precision)?;
        self.action_state_project
            .pack_for_inference_with(precision)?;
        self.state_proj.pack_for_inference_with(precision)?;
        if let Some(g) = &mut self.gru {
            g.pack_for_inference(precision)?;
        }
        Ok(())
    }

    /// The language stream's transformer layers.
    pub fn layers(&self) -> &[BertLayer] {
        match &self.backbone {
            Backbone::Single { layers, .. } => layers,
            Backbone::Two {
                language_layers, ..
            } => language_layers,
        }
    }

    /// The two-stream backbone's cross-modal layers (empty for single-stream).
    pub fn cross_layers(&self) -> &[CrossModalLayer] {
        match &self.backbone {
            Backbone::Single { .. } => &[],
            Backbone::Two { cross_layers, .. } => cross_layers,
        }
    }

    /// Where a language pass splits its rows over two rayon tasks
    /// ([`crate::bert::split_language_layers`]): only one instruction at inference on the packed
    /// kernels (whose rows are the same sums however many there are: candle's own matmul picks
    /// its blocking by the row count, so there the split would move the caches by rounding
    /// against a one-thread pass), on a pool of more than one thread (a batch of several is
    /// wide enough for the products' own parallel loops). The halves are equal: the larger one
    /// bounds the pass, and no split pads fewer 16-row AMX tiles into it than halving does.
    fn language_split(
        &self,
        batch: usize,
        tokens: usize,
        mode: Mode,
        device: &Device,
    ) -> Option<usize> {
        let eligible = batch == 1
            && self.splits_language_pass(tokens)
            && !mode.differentiable
            && !mode.dropout
            && device.is_cpu()
            && rayon::current_num_threads() > 1;
        eligible.then(|| split_rows(tokens))
    }

    /// Whether one inference pass over an instruction of `tokens` tokens splits over two
    /// threads when it runs on a pool of two or more (what the navigator needs to know to
    /// run it on the shared pool rather than one thread).
    pub fn splits_language_pass(&self, tokens: usize) -> bool {
        tokens >= LANGUAGE_SPLIT_TOKENS && self.is_packed()
    }

    /// True when the dense layers use the packed inference kernel.
    pub fn is_packed(&self) -> bool {
        match &self.backbone {
            Backbone::Single { img_projection, .. } => img_projection.is_packed(),
            Backbone::Two { vision, .. } => vision.is_packed(),
        }
    }

    /// Embedding output followed by every layer's output of the language pass (`L + 1` tensors
    /// `[B, T, H]`). `ids`: `[B, T]` u32; `valid`: `[B, T]` 0/1 (None: all valid).
    pub fn language_hidden_states(
        &self,
        ids: &Tensor,
        valid: Option<&Tensor>,
        mode: Mode,
    ) -> Result<Vec<Tensor>> {
        let (b, t) = ids.dims2()?;
        self.hidden_states(
            ids,
            valid,
            mode,
            self.language_split(b, t, mode, ids.device()),
        )
    }

    /// [`Self::language_hidden_states`] with the rows split at `split` (over two tasks), or
    /// not.
    fn hidden_states(
        &self,
        ids: &Tensor,
        valid: Option<&Tensor>,
        mode: Mode,
        split: Option<usize>,
    ) -> Result<Vec<Tensor>> {
        let (b, t) = ids.dims2()?;
        let valid = match valid {
            Some(v) => v.to_dtype(DType::F32)?,
            None => Tensor::ones((b, t), DType::F32, ids.device())?,
        };
        let mask = additive_mask(&valid)?;
        let mut x = self.embeddings.forward(ids, mode)?;
        let layers = self.layers();
        let mut out = Vec::with_capacity(layers.len() + 1);
        out.push(x.clone());
        if let Some(split) = split {
            out.extend(split_language_layers(layers, &x, &mask, split)?);
            return Ok(out);
        }
        for layer in layers {
            x = layer.forward(&x, &mask, mode)?;
            out.push(x.clone());
        }
        Ok(out)
    }

    /// Language pass over a padded batch: `ids` `[B, T]` (each `[CLS] .. [SEP]`, padded after),
    /// `valid` `[B, T]` 0/1. Returns X's rows after `[CLS]`, s_0 (X's `[CLS]` row, or for the
    /// two-stream model the pooler of it, as upstream's PREVALENT navigator) and every step
    /// layer's cached keys/values of those rows.
    pub fn encode_language(
        &self,
        ids: &Tensor,
        valid: Option<&Tensor>,
        mode: Mode,
    ) -> Result<LanguageBatch> {
        self.encode_language_with(ids, valid, mode, true)
    }

    /// [`Self::encode_language`]; with `allow_split` false, a single instruction's pass never
    /// splits its rows over two tasks (the same sums, so the same caches bit for bit). For a
    /// pass that runs beside others, one per thread: there the halves would run one after the
    /// other on one thread, each streaming every weight.
    pub fn encode_language_with(
        &self,
        ids: &Tensor,
        valid: Option<&Tensor>,
        mode: Mode,
        allow_split: bool,
    ) -> Result<LanguageBatch> {
        let (b, t) = ids.dims2()?;
        if t < 2 {
            candle_core::bail!("language pass needs at least [CLS] and one token, got {t}");
        }
        // A split pass's halves and projections go to the other workers as soon as they are
        // queued, from the first layer on (started here, before the embeddings, so that a
        // sleeping worker has the most time to wake).
        let split = self
            .language_split(b, t, mode, ids.device())
            .filter(|_| allow_split);
        let _awake = split.and_then(|_| KeepAwake::start());
        let valid = match valid {
            Some(v) => v.to_dtype(DType::F32)?,
            None => Tensor::ones((b, t), DType::F32, ids.device())?,
        };
        let x = self
            .hidden_states(ids, Some(&valid), mode, split)?
            .pop()
            .ok_or_else(|| candle_core::Error::Msg("model has no layers".into()))?;
        let cls = x.narrow(1, 0, 1)?.squeeze(1)?;
        let rows = x.narrow(1, 1, t - 1)?.contiguous()?;
        let valid_rows = valid.narrow(1, 1, t - 1)?.contiguous()?;
        // One instruction's projections go a layer per task, as its split pass did.
        let parallel = split.is_some();
        let (initial_state, kv) = match &self.backbone {
            // The non-insKV variant recomputes everything from X at each step: no cache.
            Backbone::Single { .. } if self.config.language_update => (cls, Vec::new()),
            Backbone::Single {
                layers, stacked_kv, ..
            } => {
                let stacked = match stacked_kv {
                    Some(s) if !mode.differentiable && !rows.track_op() => {
                        s.project(&rows, parallel)?
                    }
                    _ => None,
                };
                let kv = match stacked {
                    Some(kv) => kv,
                    None => map_layers(layers, parallel, |l| l.project_kv(&rows))?,
                };
                (cls, kv)
            }
            Backbone::Two { cross_layers, .. } => (
                self.pooler.forward(&cls)?,
                map_layers(cross_layers, parallel, |l| l.project_kv(&rows))?,
            ),
        };
        Ok(LanguageBatch {
            mask: additive_mask(&valid_rows)?,
            valid: valid_rows,
            rows,
            initial_state,
            kv,
        })
    }

    /// The candidate tokens `[B, C, H]` from their inputs `[B, C, D + A]`.
    fn embed_candidates(&self, candidates: &Tensor, mode: Mode) -> Result<Tensor> {
        match &self.backbone {
            Backbone::Single {
                img_projection,
                cand_norm,
                ..
            } => cand_norm.forward(&img_projection.forward(candidates)?, mode),
            Backbone::Two { vision, .. } => vision.forward(candidates, mode),
        }
    }

    /// Step-pass layer `l` over the own rows `hidden` `[B, Q, H]`. With `state_only` (the
    /// last layer of a no-grad single-stream step) the fused path returns the state row alone.
    #[allow(clippy::too_many_arguments)]
    fn step_layer(
        &self,
        l: usize,
        hidden: &Tensor,
        own_mask: &Tensor,
        language: LanguageKv<'_>,
        language_mask: &Tensor,
        mode: Mode,
        state_only: bool,
    ) -> Result<CrossLayerOutput> {
        let missing = || candle_core::Error::Msg(format!("step: model has no step layer {l}"));
        match (&self.backbone, language) {
            (Backbone::Single { layers, .. }, LanguageKv::Batch(kv)) => {
                let layer = layers.get(l).ok_or_else(missing)?;
                if state_only && !mode.differentiable && !mode.dropout && hidden.device().is_cpu() {
                    layer.forward_cross_rows(hidden, own_mask, &[kv], language_mask, true)
                } else {
                    layer.forward_cross(hidden, own_mask, kv, language_mask, mode)
                }
            }
            (Backbone::Single { layers, .. }, LanguageKv::Episodes(kvs)) => layers
                .get(l)
                .ok_or_else(missing)?
                .forward_cross_rows(hidden, own_mask, &kvs, language_mask, state_only),
            (Backbone::Two { cross_layers, .. }, LanguageKv::Batch(kv)) => {
                let layer = cross_layers.get(l).ok_or_else(missing)?;
                if !mode.differentiable && !mode.dropout && hidden.device().is_cpu() {
                    layer.forward_episodes(hidden, own_mask, &[kv], language_mask)
                } else {
                    layer.forward(hidden, own_mask, kv, language_mask, mode)
                }
            }
            (Backbone::Two { cross_layers, .. }, LanguageKv::Episodes(kvs)) => cross_layers
                .get(l)
                .ok_or_else(missing)?
                .forward_episodes(hidden, own_mask, &kvs, language_mask),
        }
    }

    /// The insKV step layers: queries from the own rows, language keys/values from the cache.
    /// Returns the last hidden rows `[B, Q, H]` (on the no-grad fused path of the single-stream
    /// model the state row alone, `[B, 1, H]`: nothing reads the others) and the state row's
    /// head-mean scores over the language rows `[B, T']` and over the candidates `[B, C]`.
    fn step_cached(
        &self,
        mut hidden: Tensor,
        own_mask: &Tensor,
        batch: &StepBatch<'_>,
        mode: Mode,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let lang = batch.language;
        let c = batch.candidates.dim(1)?;
        let no_cache =
            |l: usize| candle_core::Error::Msg(format!("step: no language cache of layer {l}"));
        let mut last = None;
        let layers = self.config.step_layers();
        for l in 0..layers {
            let language = match batch.language_parts {
                Some(parts) => LanguageKv::Episodes(
                    parts
                        .iter()
                        .map(|p| p.kv.get(l))
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| no_cache(l))?,
                ),
                None => LanguageKv::Batch(lang.kv.get(l).ok_or_else(|| no_cache(l))?),
            };
            // Past the last layer only the state row is read (pooler, scores).
            let state_only = l + 1 == layers;
            let out =
                self.step_layer(l, &hidden, own_mask, language, &lang.mask, mode, state_only)?;
            hidden = out.hidden.clone();
            last = Some(out);
        }
        let last = last.ok_or_else(|| candle_core::Error::Msg("model has no layers".into()))?;
        // State query row, averaged over heads.
        let lang_scores = last.scores_language.narrow(2, 0, 1)?.mean(1)?.squeeze(1)?;
        let vis_scores = last
            .scores_own
            .narrow(2, 0, 1)?
            .narrow(3, 1, c)?
            .mean(1)?
            .squeeze(1)?;
        Ok((hidden, lang_scores, vis_scores))
    }

    /// The non-insKV step (the seed's GRVLN-BERT-noninsKV): full self-attention over
    /// `[state ; X[1:] ; candidates]` in every layer, the language rows updated too, starting
    /// from the episode's X. Returns the own rows `[state ; candidates]` of the last layer and
    /// the state row's head-mean scores over the language rows and the candidates.
    fn step_language_update(
        &self,
        state_tok: &Tensor,
        cand_emb: &Tensor,
        own_valid: &Tensor,
        lang: &LanguageBatch,
        mode: Mode,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let layers = match &self.backbone {
            Backbone::Single { layers, .. } => layers,
            Backbone::Two { .. } => {
                candle_core::bail!("language_update: the non-insKV variant is single-stream only")
            }
        };
        let t = lang.rows.dim(1)?;
        let c = cand_emb.dim(1)?;
        let mut seq = Tensor::cat(&[&state_tok.unsqueeze(1)?, &lang.rows, cand_emb], 1)?;
        let valid = Tensor::cat(
            &[
                &own_valid.narrow(1, 0, 1)?,
                &lang.valid.to_dtype(DType::F32)?,
                &own_valid.narrow(1, 1, c)?,
            ],
            1,
        )?;
        let mask = additive_mask(&valid)?;
        let mut scores = None;
        for layer in layers {
            let (out, s) = layer.forward_with_scores(&seq, &mask, mode)?;
            seq = out;
            scores = Some(s);
        }
        let scores = scores.ok_or_else(|| candle_core::Error::Msg("model has no layers".into()))?;
        let state_row = scores.narrow(2, 0, 1)?.mean(1)?.squeeze(1)?; // [B, 1 + T' + C]
        let own = Tensor::cat(&[&seq.narrow(1, 0, 1)?, &seq.narrow(1, 1 + t, c)?], 1)?;
        Ok((
            own,
            state_row.narrow(1, 1, t)?.contiguous()?,
            state_row.narrow(1, 1 + t, c)?.contiguous()?,
        ))
    }

    /// The batched step pass.
    pub fn step(&self, batch: &StepBatch<'_>, mode: Mode) -> Result<StepBatchOutput> {
        let cfg = &self.config;
        let lang = batch.language;
        let (b, c, _) = batch.candidates.dims3()?;
        // State token: LayerNorm(tanh(W_a [s_t ; a_t])).
        let state_in = Tensor::cat(&[batch.state, batch.agent_angle], 1)?;
        let state_tok = self.action_state_project.forward(&state_in)?.tanh()?;
        let state_tok = self.action_norm.forward(&state_tok, mode)?;
        // Candidate tokens; dropout on the visual part of their inputs only.
        let cand_in = if mode.dropout && cfg.feature_dropout_prob > 0.0 {
            let d = cfg.visual_feature_size;
            let vis = dropout(
                &batch.candidates.narrow(2, 0, d)?,
                cfg.feature_dropout_prob,
                mode,
            )?;
            let ang = batch.candidates.narrow(2, d, cfg.angle_feature_size)?;
            Tensor::cat(&[&vis, &ang], 2)?
        } else {
            batch.candidates.clone()
        };
        let cand_emb = self.embed_candidates(&cand_in, mode)?;
        let hidden = Tensor::cat(&[&state_tok.unsqueeze(1)?, &cand_emb], 1)?;
        let own_valid = Tensor::cat(
            &[
                &Tensor::ones((b, 1), DType::F32, batch.state.device())?,
                &batch.candidate_valid.to_dtype(DType::F32)?,
            ],
            1,
        )?;
        let own_mask = additive_mask(&own_valid)?;
        if batch.language_parts.is_some() && (mode.differentiable || mode.dropout) {
            candle_core::bail!("step: language_parts is for the no-grad inference step only");
        }
        let (hidden, lang_scores, vis_scores) = if cfg.language_update {
            self.step_language_update(&state_tok, &cand_emb, &own_valid, lang, mode)?
        } else {
            self.step_cached(hidden, &own_mask, batch, mode)?
        };
        let valid_u8 = batch.candidate_valid.ne(0f32)?;
        let neg_inf = Tensor::full(f32::NEG_INFINITY, (b, c), vis_scores.device())?;
        let logits = valid_u8.where_cond(&vis_scores, &neg_inf)?;
        let probabilities = softmax_last(&logits, mode)?;
        // direct state: LayerNorm(W_s [pool(state_out) ; LayerNorm(lang_att * vis_att)]).
        let (language_attention, attended_lang) =
            attention_pool(&lang_scores, &lang.rows, &lang.valid, mode)?;
        let (_, attended_vis) =
            attention_pool(&vis_scores, &cand_emb, batch.candidate_valid, mode)?;
        let vis_lang = self
            .vis_lang_norm
            .forward(&(attended_lang * attended_vis)?, mode)?;
        let pooled = self.pooler.forward(&hidden.narrow(1, 0, 1)?.squeeze(1)?)?;
        let direct_state = self
            .state_proj
            .forward(&Tensor::cat(&[&pooled, &vis_lang], 1)?)?;
        let direct_state = self.state_norm.forward(&direct_state, mode)?;
        let state = match (&cfg.state_update, &self.gru) {
            (StateUpdate::Gru, Some(gru)) => gru.forward(&direct_state, batch.state)?,
            (StateUpdate::Gru, None) => {
                candle_core::bail!("gru state update without state_gru weights")
            }
            (StateUpdate::Direct, _) => direct_state.clone(),
            (StateUpdate::None, _) => lang.initial_state.clone(),
        };
        Ok(StepBatchOutput {
            logits,
            probabilities,
            state,
            direct_state,
            language_attention,
        })
    }

    /// The critic's value estimate of states `[B, H]` -> `[B]`.
    pub fn critic(&self, state: &Tensor, mode: Mode) -> Result<Tensor> {
        self.critic.forward(state, mode)
    }
}

/// Shortest instruction (tokens) whose batch-1 language pass is split over two threads.
pub const LANGUAGE_SPLIT_TOKENS: usize = 32;

/// The precision of the products a bf16 model keeps near f32 (the last step layer's query and
/// key, the visual projection; all `hidden` outputs wide): split bf16 (`PackedPrecision::Bf16x3`,
/// within about 2^-16 of f32) for outputs of 512 or more, f32 below. The split does three
/// times the bf16 work and converts three times the activations: on AMX it beats the f32
/// kernel at 768 outputs (bert-base: 400-442 against 254-264 GFLOP/s at 544x768 @ 768x768)
/// and not at 192 (the default model's visual projection, 960x2176 @ 2176x192: 232-253 against
/// 274-279), in the bench's kernel table. `VLN_MODEL_BF16X3=1` takes the split at any width,
/// `=0` never. Other precisions are kept as they are.
fn exact_precision(
    precision: crate::kernels::PackedPrecision,
    hidden: usize,
) -> crate::kernels::PackedPrecision {
    use crate::kernels::PackedPrecision;
    let split = match std::env::var("VLN_MODEL_BF16X3").as_deref() {
        Ok("0") => false,
        Ok("1") => true,
        _ => hidden >= 512,
    };
    match precision {
        PackedPrecision::Bf16(k) | PackedPrecision::Bf16x3(k) if split => {
            PackedPrecision::Bf16x3(k)
        }
        PackedPrecision::Bf16(_) | PackedPrecision::Bf16x3(_) => PackedPrecision::F32,
        p => p,
    }
}

/// `f` of every item (layer, product), in order; on rayon's pool when `parallel`.
pub(crate) fn map_layers<L: Sync, R: Send>(
    layers: &[L],
    parallel: bool,
    f: impl Fn(&L) -> Result<R> + Sync + Send,
) -> Result<Vec<R>> {
    use rayon::prelude::*;
    if parallel {
        layers.par_iter().map(f).collect()
    } else {
        layers.iter().map(f).collect()
    }
}

/// The first half's rows of a split over `tokens` (>= 2) rows (measured against a first half
/// rounded up to whole 16-row tiles: no slower in bf16, faster in f32).
fn split_rows(tokens: usize) -> usize {
    tokens / 2
}

/// Builds the angle-feature tensor `[B, A]` for (heading, elevation) pairs.
pub fn angle_tensor(pairs: &[(f32, f32)], size: usize, device: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(pairs.len() * size);
    for &(h, e) in pairs {
        data.extend(crate::nn::angle_feature(h, e, size));
    }
    Tensor::from_vec(data, (pairs.len(), size), device)
}

/// Builds the padded candidate inputs of a batch: `[B, C, D + A]` rows `[f_c ; angle_c]`, then an
/// all-zero STOP row, then zero padding (`C` = most candidates + 1), and the `[B, C]` validity
/// mask (1 for candidates and STOP). Feature lengths must be `visual_size` (checked).
pub fn candidate_tensors(
    episodes: &[&[crate::navigator::CandidateInput<'_>]],
    visual_size: usize,
    angle_size: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let b = episodes.len();
    let c_max = episodes.iter().map(|c| c.len()).max().unwrap_or(0) + 1;
    let width = visual_size + angle_size;
    // Written row by row (no zero-fill of the whole 2176-float-wide matrix first): the
    // candidates, then zero rows for STOP and the padding.
    let mut cand = Vec::with_capacity(b * c_max * width);
    let mut valid = Vec::with_capacity(b * c_max);
    for (i, list) in episodes.iter().enumerate() {
        for (j, c) in list.iter().enumerate() {
            if c.feature.len() != visual_size {
                candle_core::bail!(
                    "episode {i} candidates[{j}].feature: expected {visual_size} floats, got {}",
                    c.feature.len()
                );
            }
            cand.extend_from_slice(c.feature);
            cand.extend_from_slice(&crate::nn::angle_feature(
                c.heading,
                c.elevation,
                angle_size,
            ));
        }
        cand.resize((i + 1) * c_max * width, 0.0);
        valid.extend((0..c_max).map(|j| if j <= list.len() { 1f32 } else { 0.0 }));
    }
    Ok((
        Tensor::from_vec(cand, (b, c_max, width), device)?,
        Tensor::from_vec(valid, (b, c_max), device)?,
    ))
}
