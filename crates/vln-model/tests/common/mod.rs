//! Test helpers: a tiny random model and an independent, naive f64 implementation of the whole
//! GRVLN-BERT forward pass written with plain loops (full attention over
//! `[state; X; candidates]` recomputed in every layer, no caching, no batching).

#![allow(dead_code)]

pub mod naive_two_stream;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use vln_model::weights::weight_shapes;
use vln_model::{InstructionTokenizer, ModelConfig, ModelMetadata, Navigator, StateUpdate};

/// A small configuration that still exercises every code path.
pub fn tiny_config(state_update: StateUpdate) -> ModelConfig {
    ModelConfig {
        hidden_size: 32,
        num_attention_heads: 4,
        num_hidden_layers: 2,
        intermediate_size: 64,
        vocab_size: 120,
        max_position_embeddings: 40,
        type_vocab_size: 2,
        visual_feature_size: 16,
        angle_feature_size: 8,
        max_instruction_tokens: 20,
        state_update,
        critic_hidden_size: 16,
        ..ModelConfig::default()
    }
}

/// The two-stream version of [`tiny_config`]: 2 language layers, 2 cross-modal layers.
pub fn tiny_two_stream_config(state_update: StateUpdate) -> ModelConfig {
    ModelConfig {
        architecture: vln_model::Architecture::TwoStream,
        num_cross_layers: 2,
        ..tiny_config(state_update)
    }
}

/// Random weights large enough to make attention far from uniform.
pub fn random_weights(cfg: &ModelConfig, seed: u64) -> HashMap<String, Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = HashMap::new();
    for (name, shape) in weight_shapes(cfg).unwrap() {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if vln_model::weights::is_layer_norm_weight(&name) {
            (0..n).map(|_| 1.0 + rng.random_range(-0.2..0.2)).collect()
        } else {
            let fan_in = *shape.last().unwrap() as f32;
            let s = if shape.len() == 2 {
                1.5 / fan_in.sqrt()
            } else {
                0.2
            };
            (0..n).map(|_| rng.random_range(-s..s)).collect()
        };
        out.insert(name, Tensor::from_vec(data, shape, &Device::Cpu).unwrap());
    }
    out
}

/// A vocabulary file of `n` tokens with the BERT specials at their usual low ids.
pub fn write_tiny_vocab(dir: &Path, n: usize) -> std::path::PathBuf {
    let mut lines = vec!["[PAD]".to_string()];
    for i in 1..n {
        lines.push(match i {
            100 => "[UNK]".into(),
            101 => "[CLS]".into(),
            102 => "[SEP]".into(),
            _ => format!("w{i}"),
        });
    }
    let p = dir.join("vocab.txt");
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
    p
}

pub fn tiny_navigator(cfg: &ModelConfig, seed: u64) -> Navigator {
    let dir = tempfile::tempdir().unwrap();
    let vocab = write_tiny_vocab(dir.path(), cfg.vocab_size);
    let tok = InstructionTokenizer::from_vocab(&vocab, cfg.max_instruction_tokens).unwrap();
    let meta = ModelMetadata {
        name: "tiny".into(),
        version: "0".into(),
        trained: false,
        extra: Default::default(),
    };
    Navigator::from_parts(
        cfg.clone(),
        tok,
        meta,
        random_weights(cfg, seed),
        "none".into(),
    )
    .unwrap()
}

/// `[CLS]`, `n - 2` token ids spread over the vocabulary, `[SEP]`.
pub fn instruction(n: usize) -> Vec<u32> {
    let mut ids = vec![101u32];
    ids.extend((0..n - 2).map(|i| 1000 + (i as u32 * 53) % 9000));
    ids.push(102);
    ids
}

/// The bits of every value of an f32 tensor, or of a bf16 tensor's values widened to f32
/// (exact), for bit-for-bit comparisons.
pub fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_dtype(candle_core::DType::F32)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|x| x.to_bits())
        .collect()
}

pub fn random_vec(rng: &mut impl Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

pub fn max_abs_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - y).abs())
        .fold(0.0, f64::max)
}

// ---------------------------------------------------------------------------------------------
// Naive reference implementation.

/// Weights as f64 matrices, looked up by the project's names through `resolve`.
pub struct NaiveWeights {
    pub tensors: HashMap<String, (Vec<usize>, Vec<f64>)>,
}

impl NaiveWeights {
    pub fn from_tensors(t: &HashMap<String, Tensor>, rename: impl Fn(&str) -> String) -> Self {
        let tensors = t
            .iter()
            .map(|(k, v)| {
                let data: Vec<f64> = v
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .into_iter()
                    .map(|x| x as f64)
                    .collect();
                (rename(k), (v.dims().to_vec(), data))
            })
            .collect();
        NaiveWeights { tensors }
    }

    fn get(&self, name: &str) -> &(Vec<usize>, Vec<f64>) {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("naive model: no tensor {name}"))
    }

    fn vec(&self, name: &str) -> &[f64] {
        &self.get(name).1
    }

    /// Row `r` of a 2-D tensor.
    fn row(&self, name: &str, r: usize) -> &[f64] {
        let (shape, data) = self.get(name);
        &data[r * shape[1]..(r + 1) * shape[1]]
    }

    /// `W x + b` with PyTorch layout.
    fn linear(&self, prefix: &str, x: &[f64]) -> Vec<f64> {
        let (shape, w) = self.get(&format!("{prefix}.weight"));
        let b = self.vec(&format!("{prefix}.bias"));
        assert_eq!(shape[1], x.len(), "{prefix}: input size");
        (0..shape[0])
            .map(|o| {
                b[o] + (0..shape[1])
                    .map(|i| w[o * shape[1] + i] * x[i])
                    .sum::<f64>()
            })
            .collect()
    }

    fn layer_norm(&self, prefix: &str, x: &[f64], eps: f64) -> Vec<f64> {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        let w = self.vec(&format!("{prefix}.weight"));
        let b = self.vec(&format!("{prefix}.bias"));
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - mean) / (var + eps).sqrt() * w[i] + b[i])
            .collect()
    }
}

impl NaiveWeights {
    /// A BERT attention block: queries from `queries` (`{proj}.query`), keys and values from
    /// `context` (`{proj}.key`, `{proj}.value`), then `{out}.dense`, the residual (the query
    /// row) and `{out}.LayerNorm`; `mask` is added to each key's score. Also returns the scores
    /// `[query][head][key]` (scaled, mask added, before softmax).
    pub fn attention_block(
        &self,
        cfg: &ModelConfig,
        proj: &str,
        out: &str,
        queries: &[Vec<f64>],
        context: &[Vec<f64>],
        mask: &[f64],
    ) -> (Vec<Vec<f64>>, Vec<Vec<Vec<f64>>>) {
        let heads = cfg.num_attention_heads;
        let hs = cfg.head_size();
        let k: Vec<Vec<f64>> = context
            .iter()
            .map(|x| self.linear(&format!("{proj}.key"), x))
            .collect();
        let v: Vec<Vec<f64>> = context
            .iter()
            .map(|x| self.linear(&format!("{proj}.value"), x))
            .collect();
        let mut outs = Vec::new();
        let mut all = Vec::new();
        for x in queries {
            let q = self.linear(&format!("{proj}.query"), x);
            let mut ctx = vec![0.0; heads * hs];
            let mut per_head = Vec::new();
            for h in 0..heads {
                let scores: Vec<f64> = k
                    .iter()
                    .zip(mask)
                    .map(|(kr, m)| {
                        (0..hs).map(|j| q[h * hs + j] * kr[h * hs + j]).sum::<f64>()
                            / (hs as f64).sqrt()
                            + m
                    })
                    .collect();
                let p = softmax(&scores);
                for (kj, pv) in p.iter().enumerate() {
                    for j in 0..hs {
                        ctx[h * hs + j] += pv * v[kj][h * hs + j];
                    }
                }
                per_head.push(scores);
            }
            all.push(per_head);
            let a = self.linear(&format!("{out}.dense"), &ctx);
            let a: Vec<f64> = a.iter().zip(x).map(|(p, r)| p + r).collect();
            outs.push(self.layer_norm(&format!("{out}.LayerNorm"), &a, cfg.layer_norm_eps));
        }
        (outs, all)
    }

    /// BERT embeddings (word + position + token type 0, LayerNorm) of `ids`.
    pub fn embeddings(&self, cfg: &ModelConfig, ids: &[u32]) -> Vec<Vec<f64>> {
        ids.iter()
            .enumerate()
            .map(|(i, &id)| {
                let w = self.row("embeddings.word_embeddings.weight", id as usize);
                let p = self.row("embeddings.position_embeddings.weight", i);
                let t = self.row("embeddings.token_type_embeddings.weight", 0);
                let e: Vec<f64> = (0..w.len()).map(|j| w[j] + p[j] + t[j]).collect();
                self.layer_norm("embeddings.LayerNorm", &e, cfg.layer_norm_eps)
            })
            .collect()
    }

    /// One BERT layer under `prefix` (`attention.*`, `intermediate`, `output`): the rows in
    /// `query_rows` attend to every row, then the feed-forward block. Also returns the scores.
    pub fn bert_layer(
        &self,
        cfg: &ModelConfig,
        prefix: &str,
        seq: &[Vec<f64>],
        query_rows: &[usize],
    ) -> (Vec<Vec<f64>>, Vec<Vec<Vec<f64>>>) {
        let queries: Vec<Vec<f64>> = query_rows.iter().map(|&r| seq[r].clone()).collect();
        let (a, scores) = self.attention_block(
            cfg,
            &format!("{prefix}.attention.self"),
            &format!("{prefix}.attention.output"),
            &queries,
            seq,
            &vec![0.0; seq.len()],
        );
        let out = a
            .iter()
            .map(|x| {
                self.feed_forward(
                    cfg,
                    &format!("{prefix}.intermediate"),
                    &format!("{prefix}.output"),
                    x,
                )
            })
            .collect();
        (out, scores)
    }

    /// BERT's feed-forward block (`{inter}.dense`, exact GELU, `{out}.dense`), residual and
    /// `{out}.LayerNorm`.
    pub fn feed_forward(&self, cfg: &ModelConfig, inter: &str, out: &str, x: &[f64]) -> Vec<f64> {
        let i: Vec<f64> = self
            .linear(&format!("{inter}.dense"), x)
            .into_iter()
            .map(gelu)
            .collect();
        let o = self.linear(&format!("{out}.dense"), &i);
        let o: Vec<f64> = o.iter().zip(x).map(|(a, b)| a + b).collect();
        self.layer_norm(&format!("{out}.LayerNorm"), &o, cfg.layer_norm_eps)
    }
}

/// erf in f64: Taylor series below 3, asymptotic erfc expansion above.
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    let r = if a < 3.0 {
        let mut term = a;
        let mut sum = a;
        for n in 1..200 {
            term *= -a * a / n as f64;
            let t = term / (2 * n + 1) as f64;
            sum += t;
            if t.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        let z = 1.0 / (2.0 * a * a);
        let series = 1.0 - z + 3.0 * z * z - 15.0 * z.powi(3) + 105.0 * z.powi(4);
        1.0 - (-a * a).exp() / (a * std::f64::consts::PI.sqrt()) * series
    };
    r.copysign(x)
}

fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))
}

fn softmax(x: &[f64]) -> Vec<f64> {
    let m = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = x.iter().map(|v| (v - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

fn angle(h: f32, e: f32, size: usize) -> Vec<f64> {
    let (h, e) = (h as f64, e as f64);
    let q = [h.sin(), h.cos(), e.sin(), e.cos()];
    (0..size).map(|i| q[i % 4] as f32 as f64).collect()
}

/// A naive episode input.
pub struct NaiveCandidate {
    pub feature: Vec<f32>,
    pub heading: f32,
    pub elevation: f32,
}

/// The model's candidate inputs borrowing the naive ones.
pub fn candidate_inputs(c: &[NaiveCandidate]) -> Vec<vln_model::CandidateInput<'_>> {
    c.iter()
        .map(|c| vln_model::CandidateInput {
            feature: &c.feature,
            heading: c.heading,
            elevation: c.elevation,
        })
        .collect()
}

pub struct NaiveStep {
    pub logits: Vec<f64>,
    pub probabilities: Vec<f64>,
    pub state: Vec<f64>,
    /// Over the language rows (tokens after [CLS]).
    pub language_attention: Vec<f64>,
}

pub struct Naive<'a> {
    pub w: &'a NaiveWeights,
    pub cfg: &'a ModelConfig,
}

impl Naive<'_> {
    /// One transformer layer; queries are the rows in `query_rows`, keys/values all rows.
    fn layer(
        &self,
        l: usize,
        seq: &[Vec<f64>],
        query_rows: &[usize],
    ) -> (Vec<Vec<f64>>, Vec<Vec<Vec<f64>>>) {
        self.w
            .bert_layer(self.cfg, &format!("encoder.layer.{l}"), seq, query_rows)
    }

    /// Language pass: X (all rows, [CLS] first).
    pub fn language(&self, ids: &[u32]) -> Vec<Vec<f64>> {
        let mut x = self.w.embeddings(self.cfg, ids);
        let all: Vec<usize> = (0..x.len()).collect();
        for l in 0..self.cfg.num_hidden_layers {
            x = self.layer(l, &x, &all).0;
        }
        x
    }

    /// One step with full attention over `[state; X[1:]; candidates + STOP]`.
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
        let mut sa: Vec<f64> = state.to_vec();
        sa.extend(angle(heading, elevation, a));
        let st: Vec<f64> = self
            .w
            .linear("action_state_project", &sa)
            .into_iter()
            .map(f64::tanh)
            .collect();
        let st = self.w.layer_norm("action_LayerNorm", &st, eps);
        let mut cand_emb = Vec::new();
        for c in cands {
            let mut inp: Vec<f64> = c.feature.iter().map(|v| *v as f64).collect();
            inp.extend(angle(c.heading, c.elevation, a));
            cand_emb.push(self.w.layer_norm(
                "cand_LayerNorm",
                &self.w.linear("img_projection", &inp),
                eps,
            ));
        }
        let stop = vec![0.0; cfg.candidate_input_size()];
        cand_emb.push(self.w.layer_norm(
            "cand_LayerNorm",
            &self.w.linear("img_projection", &stop),
            eps,
        ));
        let lang = &x[1..];
        let nl = lang.len();
        let nc = cand_emb.len();
        let mut seq: Vec<Vec<f64>> = vec![st];
        seq.extend(lang.iter().cloned());
        seq.extend(cand_emb.iter().cloned());
        // insKV: only the state and candidates are queries; non-insKV (`language_update`): every
        // row is, and the language rows change too.
        let queries: Vec<usize> = if cfg.language_update {
            (0..seq.len()).collect()
        } else {
            std::iter::once(0).chain(1 + nl..1 + nl + nc).collect()
        };
        let mut last_scores = Vec::new();
        for l in 0..cfg.num_hidden_layers {
            let (out, scores) = self.layer(l, &seq, &queries);
            for (qi, &r) in queries.iter().enumerate() {
                seq[r] = out[qi].clone();
            }
            last_scores = scores;
        }
        let heads = cfg.num_attention_heads as f64;
        let state_scores = &last_scores[0];
        let mean = |range: std::ops::Range<usize>| -> Vec<f64> {
            range
                .map(|k| state_scores.iter().map(|h| h[k]).sum::<f64>() / heads)
                .collect()
        };
        let lang_scores = mean(1..1 + nl);
        let logits = mean(1 + nl..1 + nl + nc);
        let pooled: Vec<f64> = self
            .w
            .linear("pooler.dense", &seq[0])
            .into_iter()
            .map(f64::tanh)
            .collect();
        let tail = StepTail {
            language: lang,
            language_scores: lang_scores,
            candidates: &cand_emb,
            logits,
            pooled,
        };
        tail.finish(self.w, cfg, state, s0)
    }
}

/// What both naive models' steps end with: the state row's head-mean scores over the language
/// rows and the candidates, the rows they weight, and the pooled state output.
pub struct StepTail<'a> {
    pub language: &'a [Vec<f64>],
    pub language_scores: Vec<f64>,
    pub candidates: &'a [Vec<f64>],
    pub logits: Vec<f64>,
    pub pooled: Vec<f64>,
}

impl StepTail<'_> {
    /// The direct state `LayerNorm(W_s [pooled ; LayerNorm(att_lang * att_vis)])`, the state
    /// update and the probabilities.
    pub fn finish(
        self,
        w: &NaiveWeights,
        cfg: &ModelConfig,
        state: &[f64],
        s0: &[f64],
    ) -> NaiveStep {
        let eps = cfg.layer_norm_eps;
        let lang_att = softmax(&self.language_scores);
        let vis_att = softmax(&self.logits);
        let h = cfg.hidden_size;
        let weighted = |rows: &[Vec<f64>], p: &[f64]| -> Vec<f64> {
            (0..h)
                .map(|j| rows.iter().zip(p).map(|(r, p)| p * r[j]).sum())
                .collect()
        };
        let att_lang = weighted(self.language, &lang_att);
        let att_vis = weighted(self.candidates, &vis_att);
        let prod: Vec<f64> = att_lang.iter().zip(&att_vis).map(|(a, b)| a * b).collect();
        let mut cat = self.pooled;
        cat.extend(w.layer_norm("vis_lang_LayerNorm", &prod, eps));
        let s_prime = w.layer_norm("state_LayerNorm", &w.linear("state_proj", &cat), eps);
        let new_state = match cfg.state_update {
            StateUpdate::Direct => s_prime,
            StateUpdate::None => s0.to_vec(),
            StateUpdate::Gru => gru_reference(w, "state_gru", &s_prime, state),
        };
        NaiveStep {
            probabilities: softmax(&self.logits),
            logits: self.logits,
            state: new_state,
            language_attention: lang_att,
        }
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// PyTorch GRUCell written out gate by gate (order r, z, n).
pub fn gru_reference(w: &NaiveWeights, prefix: &str, x: &[f64], h: &[f64]) -> Vec<f64> {
    let n = h.len();
    let (_, wih) = w.get(&format!("{prefix}.weight_ih"));
    let (_, whh) = w.get(&format!("{prefix}.weight_hh"));
    let bih = w.vec(&format!("{prefix}.bias_ih"));
    let bhh = w.vec(&format!("{prefix}.bias_hh"));
    let dot =
        |m: &[f64], row: usize, v: &[f64]| -> f64 { (0..n).map(|j| m[row * n + j] * v[j]).sum() };
    (0..n)
        .map(|i| {
            let r = sigmoid(dot(wih, i, x) + bih[i] + dot(whh, i, h) + bhh[i]);
            let z = sigmoid(dot(wih, n + i, x) + bih[n + i] + dot(whh, n + i, h) + bhh[n + i]);
            let nn = (dot(wih, 2 * n + i, x)
                + bih[2 * n + i]
                + r * (dot(whh, 2 * n + i, h) + bhh[2 * n + i]))
                .tanh();
            (1.0 - z) * nn + z * h[i]
        })
        .collect()
}
