//! The GRVLN-BERT network as differentiable tensor code: the language pass over a padded batch of
//! instructions, the cached per-layer language keys/values, and the batched step pass.
//!
//! The same code serves training (build it over a `VarMap`-backed `VarBuilder`, run it with
//! [`Mode::TRAIN`]) and inference ([`crate::Navigator`] wraps it with [`Mode::INFERENCE`]).
//!
//! Weight names (the project's layout, Hugging Face BERT names for the language stream):
//! `embeddings.*`, `encoder.layer.N.*`, `pooler.dense`, `action_state_project`,
//! `action_LayerNorm`, `img_projection`, `cand_LayerNorm`, `vis_lang_LayerNorm`, `state_proj`,
//! `state_LayerNorm`, `state_gru.{weight_ih,weight_hh,bias_ih,bias_hh}` (gru mode only),
//! `critic.state2value.{0,3}`.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use crate::bert::{additive_mask, BertEmbeddings, BertLayer, BertPooler, LayerKv};
use crate::config::{ModelConfig, StateUpdate};
use crate::nn::{dropout, softmax_last, LayerNorm, Linear, Mode};
use crate::state::{Critic, GruCell};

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

/// GRVLN-BERT: a BERT language stream plus the step-pass heads.
#[derive(Clone, Debug)]
pub struct GrvlnBert {
    config: ModelConfig,
    embeddings: BertEmbeddings,
    layers: Vec<BertLayer>,
    pooler: BertPooler,
    action_state_project: Linear,
    action_norm: LayerNorm,
    img_projection: Linear,
    cand_norm: LayerNorm,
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
        let enc = vb.pp("encoder").pp("layer");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| BertLayer::load(enc.pp(i.to_string()), cfg))
            .collect::<Result<Vec<_>>>()?;
        let gru = match cfg.state_update {
            StateUpdate::Gru => Some(GruCell::load(vb.pp("state_gru"), h)?),
            _ => None,
        };
        Ok(GrvlnBert {
            config: cfg.clone(),
            embeddings: BertEmbeddings::load(vb.pp("embeddings"), cfg)?,
            layers,
            pooler: BertPooler::load(vb.pp("pooler"), cfg)?,
            action_state_project: Linear::load(
                vb.pp("action_state_project"),
                h + cfg.angle_feature_size,
                h,
            )?,
            action_norm: LayerNorm::load(vb.pp("action_LayerNorm"), h, eps)?,
            img_projection: Linear::load(vb.pp("img_projection"), cfg.candidate_input_size(), h)?,
            cand_norm: LayerNorm::load(vb.pp("cand_LayerNorm"), h, eps)?,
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
    /// With bf16 packing, the last layer's query and key projections stay f32: the action
    /// logits are that layer's attention scores, so rounding them to bf16 would move the
    /// logits directly (by more than 1e-2 on a trained model), while they are only 2 of the
    /// model's 6L + 5 dense layers.
    pub fn pack_for_inference(&mut self, precision: crate::kernels::PackedPrecision) -> Result<()> {
        let last = self.layers.len().saturating_sub(1);
        for (i, l) in self.layers.iter_mut().enumerate() {
            let scores = match precision {
                crate::kernels::PackedPrecision::Bf16(_) if i == last => {
                    crate::kernels::PackedPrecision::F32
                }
                p => p,
            };
            l.pack_for_inference_with_scores(precision, scores)?;
        }
        self.pooler.pack_for_inference(precision)?;
        self.action_state_project
            .pack_for_inference_with(precision)?;
        // The visual projection stays f32 too: its 2048+ non-negative inputs make the largest
        // bf16 rounding error of any layer, and it is a small share of the work.
        let visual = match precision {
            crate::kernels::PackedPrecision::Bf16(_) => crate::kernels::PackedPrecision::F32,
            p => p,
        };
        self.img_projection.pack_for_inference_with(visual)?;
        self.state_proj.pack_for_inference_with(precision)?;
        if let Some(g) = &mut self.gru {
            g.pack_for_inference(precision)?;
        }
        Ok(())
    }

    /// The language stream's transformer layers.
    pub fn layers(&self) -> &[BertLayer] {
        &self.layers
    }

    /// True when the dense layers use the packed inference kernel.
    pub fn is_packed(&self) -> bool {
        self.img_projection.is_packed()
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
        let valid = match valid {
            Some(v) => v.to_dtype(DType::F32)?,
            None => Tensor::ones((b, t), DType::F32, ids.device())?,
        };
        let mask = additive_mask(&valid)?;
        let mut x = self.embeddings.forward(ids, mode)?;
        let mut out = Vec::with_capacity(self.layers.len() + 1);
        out.push(x.clone());
        for layer in &self.layers {
            x = layer.forward(&x, &mask, mode)?;
            out.push(x.clone());
        }
        Ok(out)
    }

    /// Language pass over a padded batch: `ids` `[B, T]` (each `[CLS] .. [SEP]`, padded after),
    /// `valid` `[B, T]` 0/1. Returns X's rows after `[CLS]`, s_0 and every layer's cached
    /// keys/values of those rows.
    pub fn encode_language(
        &self,
        ids: &Tensor,
        valid: Option<&Tensor>,
        mode: Mode,
    ) -> Result<LanguageBatch> {
        let (b, t) = ids.dims2()?;
        if t < 2 {
            candle_core::bail!("language pass needs at least [CLS] and one token, got {t}");
        }
        let valid = match valid {
            Some(v) => v.to_dtype(DType::F32)?,
            None => Tensor::ones((b, t), DType::F32, ids.device())?,
        };
        let x = self
            .language_hidden_states(ids, Some(&valid), mode)?
            .pop()
            .ok_or_else(|| candle_core::Error::Msg("model has no layers".into()))?;
        let initial_state = x.narrow(1, 0, 1)?.squeeze(1)?;
        let rows = x.narrow(1, 1, t - 1)?.contiguous()?;
        let valid_rows = valid.narrow(1, 1, t - 1)?.contiguous()?;
        let kv = self
            .layers
            .iter()
            .map(|l| l.project_kv(&rows))
            .collect::<Result<Vec<_>>>()?;
        Ok(LanguageBatch {
            mask: additive_mask(&valid_rows)?,
            valid: valid_rows,
            rows,
            initial_state,
            kv,
        })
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
        // Candidate tokens: LayerNorm(W_e [f_c ; angle_c] + b_e); dropout on the visual part only.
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
        let cand_emb = self.img_projection.forward(&cand_in)?;
        let cand_emb = self.cand_norm.forward(&cand_emb, mode)?;
        let mut hidden = Tensor::cat(&[&state_tok.unsqueeze(1)?, &cand_emb], 1)?;
        let own_valid = Tensor::cat(
            &[
                &Tensor::ones((b, 1), DType::F32, batch.state.device())?,
                &batch.candidate_valid.to_dtype(DType::F32)?,
            ],
            1,
        )?;
        let own_mask = additive_mask(&own_valid)?;
        let mut last = None;
        if batch.language_parts.is_some() && (mode.differentiable || mode.dropout) {
            candle_core::bail!("step: language_parts is for the no-grad inference step only");
        }
        for (l, layer) in self.layers.iter().enumerate() {
            let out = match batch.language_parts {
                Some(parts) => {
                    let kvs = parts
                        .iter()
                        .map(|p| p.kv.get(l))
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| {
                            candle_core::Error::Msg(format!("step: no language cache of layer {l}"))
                        })?;
                    layer.forward_cross_episodes(&hidden, &own_mask, &kvs, &lang.mask)?
                }
                None => {
                    let kv = lang.kv.get(l).ok_or_else(|| {
                        candle_core::Error::Msg(format!("step: no language cache of layer {l}"))
                    })?;
                    layer.forward_cross(&hidden, &own_mask, kv, &lang.mask, mode)?
                }
            };
            hidden = out.hidden.clone();
            last = Some(out);
        }
        let last = last.ok_or_else(|| candle_core::Error::Msg("model has no layers".into()))?;
        // State query row, averaged over heads.
        let lang_scores = last.scores_language.narrow(2, 0, 1)?.mean(1)?.squeeze(1)?; // [B, T']
        let vis_scores = last
            .scores_own
            .narrow(2, 0, 1)?
            .narrow(3, 1, c)?
            .mean(1)?
            .squeeze(1)?; // [B, C]
        let valid_u8 = batch.candidate_valid.ne(0f32)?;
        let neg_inf = Tensor::full(f32::NEG_INFINITY, (b, c), vis_scores.device())?;
        let logits = valid_u8.where_cond(&vis_scores, &neg_inf)?;
        let probabilities = softmax_last(&logits, mode)?;
        let language_attention = softmax_last(&lang_scores, mode)?;
        let vis_attention = softmax_last(&vis_scores, mode)?;
        // direct state: LayerNorm(W_s [pool(state_out) ; LayerNorm(lang_att * vis_att)]).
        let attended_lang = language_attention
            .unsqueeze(1)?
            .matmul(&lang.rows)?
            .squeeze(1)?;
        let attended_vis = vis_attention.unsqueeze(1)?.matmul(&cand_emb)?.squeeze(1)?;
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
    let mut cand = vec![0f32; b * c_max * width];
    let mut valid = vec![0f32; b * c_max];
    for (i, list) in episodes.iter().enumerate() {
        for (j, c) in list.iter().enumerate() {
            if c.feature.len() != visual_size {
                candle_core::bail!(
                    "episode {i} candidates[{j}].feature: expected {visual_size} floats, got {}",
                    c.feature.len()
                );
            }
            let row = &mut cand[(i * c_max + j) * width..(i * c_max + j + 1) * width];
            row[..visual_size].copy_from_slice(c.feature);
            row[visual_size..].copy_from_slice(&crate::nn::angle_feature(
                c.heading,
                c.elevation,
                angle_size,
            ));
        }
        for v in &mut valid[i * c_max..i * c_max + list.len() + 1] {
            *v = 1.0;
        }
    }
    Ok((
        Tensor::from_vec(cand, (b, c_max, width), device)?,
        Tensor::from_vec(valid, (b, c_max), device)?,
    ))
}
