//! A naive f64 implementation of the two-stream (PREVALENT) GRVLN-BERT, written with plain
//! loops from upstream's description, independent of the model crate: every attention is
//! recomputed from the raw weights (no cache, no batching, no fused kernels).

use super::{angle, NaiveCandidate, NaiveStep, NaiveWeights, StepTail};
use vln_model::ModelConfig;

pub struct NaiveTwoStream<'a> {
    pub w: &'a NaiveWeights,
    pub cfg: &'a ModelConfig,
}

impl NaiveTwoStream<'_> {
    /// Language pass: X (all rows, `[CLS]` first) and s_0 = pooler(X[0]).
    pub fn language(&self, ids: &[u32]) -> (Vec<Vec<f64>>, Vec<f64>) {
        let mut x = self.w.embeddings(self.cfg, ids);
        let all: Vec<usize> = (0..x.len()).collect();
        for l in 0..self.cfg.num_hidden_layers {
            x = self
                .w
                .bert_layer(self.cfg, &format!("lalayer.{l}"), &x, &all)
                .0;
        }
        let s0 = self.pooler(&x[0]);
        (x, s0)
    }

    fn pooler(&self, x: &[f64]) -> Vec<f64> {
        self.w
            .linear("pooler.dense", x)
            .into_iter()
            .map(f64::tanh)
            .collect()
    }

    /// One step: `[state ; candidates + STOP]` through every cross-modal layer.
    pub fn step(
        &self,
        x: &[Vec<f64>],
        s0: &[f64],
        state: &[f64],
        heading: f32,
        elevation: f32,
        cands: &[NaiveCandidate],
    ) -> NaiveStep {
        let cfg = self.cfg;
        let eps = cfg.layer_norm_eps;
        let a = cfg.angle_feature_size;
        let mut sa = state.to_vec();
        sa.extend(angle(heading, elevation, a));
        let st: Vec<f64> = self
            .w
            .linear("action_state_project", &sa)
            .into_iter()
            .map(f64::tanh)
            .collect();
        let st = self.w.layer_norm("action_LayerNorm", &st, eps);
        let mut inputs: Vec<Vec<f64>> = cands
            .iter()
            .map(|c| {
                let mut v: Vec<f64> = c.feature.iter().map(|f| *f as f64).collect();
                v.extend(angle(c.heading, c.elevation, a));
                v
            })
            .collect();
        inputs.push(vec![0.0; cfg.candidate_input_size()]);
        let vis: Vec<Vec<f64>> = inputs
            .iter()
            .map(|v| {
                self.w.layer_norm(
                    "vision_encoder.visn_layer_norm",
                    &self.w.linear("vision_encoder.visn_fc", v),
                    1e-12,
                )
            })
            .collect();
        let lang = &x[1..];
        let mut own: Vec<Vec<f64>> = std::iter::once(st).chain(vis.iter().cloned()).collect();
        let (mut lang_scores, mut own_scores) = (Vec::new(), Vec::new());
        for l in 0..cfg.num_cross_layers {
            let p = format!("addlayer.{l}");
            let (c, ls) = self.w.attention_block(
                self.cfg,
                &format!("{p}.visual_attention.att"),
                &format!("{p}.visual_attention.output"),
                &own,
                lang,
                &vec![0.0; lang.len()],
            );
            let (s, os) = self.w.attention_block(
                self.cfg,
                &format!("{p}.visn_self_att.self"),
                &format!("{p}.visn_self_att.output"),
                &c,
                &c,
                &vec![0.0; c.len()],
            );
            own = s
                .iter()
                .map(|r| {
                    self.w.feed_forward(
                        self.cfg,
                        &format!("{p}.visn_inter"),
                        &format!("{p}.visn_output"),
                        r,
                    )
                })
                .collect();
            lang_scores = ls;
            own_scores = os;
        }
        let heads = cfg.num_attention_heads as f64;
        let head_mean = |rows: &[Vec<f64>], range: std::ops::Range<usize>| -> Vec<f64> {
            range
                .map(|k| rows.iter().map(|h| h[k]).sum::<f64>() / heads)
                .collect()
        };
        let tail = StepTail {
            language: lang,
            language_scores: head_mean(&lang_scores[0], 0..lang.len()),
            candidates: &vis,
            logits: head_mean(&own_scores[0], 1..1 + vis.len()),
            pooled: self.pooler(&own[0]),
        };
        tail.finish(self.w, cfg, state, s0)
    }
}
