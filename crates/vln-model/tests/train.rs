//! The tensor-level network is differentiable over a VarMap (what the trainer uses) and, without
//! dropout, computes what the no-grad path computes.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;
use vln_model::{GrvlnBert, LanguageBatch, Mode, StateUpdate, StepBatch};

fn batch_inputs(cfg: &vln_model::ModelConfig) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor) {
    let dev = Device::Cpu;
    // Two instructions of different lengths, padded with id 0.
    let ids =
        Tensor::from_vec(vec![101u32, 7, 8, 9, 102, 101, 11, 102, 0, 0], (2, 5), &dev).unwrap();
    let valid =
        Tensor::from_vec(vec![1f32, 1., 1., 1., 1., 1., 1., 1., 0., 0.], (2, 5), &dev).unwrap();
    let c = 3;
    let width = cfg.candidate_input_size();
    let mut cand: Vec<f32> = (0..2 * c * width)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    // Episode 0: 2 candidates + STOP; episode 1: 0 candidates + STOP + 2 padding rows.
    for r in [2usize, 3, 4, 5] {
        cand[r * width..(r + 1) * width].fill(0.0);
    }
    let cand = Tensor::from_vec(cand, (2, c, width), &dev).unwrap();
    let cvalid = Tensor::from_vec(vec![1f32, 1., 1., 1., 0., 0.], (2, c), &dev).unwrap();
    let angle =
        vln_model::model::angle_tensor(&[(0.3, 0.0), (-1.0, 0.2)], cfg.angle_feature_size, &dev)
            .unwrap();
    let target = Tensor::from_vec(vec![1u32, 0], 2, &dev).unwrap();
    (ids, valid, cand, cvalid, angle, target)
}

fn loss(model: &GrvlnBert, cfg: &vln_model::ModelConfig, mode: Mode) -> (Tensor, Tensor) {
    let (ids, valid, cand, cvalid, angle, target) = batch_inputs(cfg);
    let lang: LanguageBatch = model.encode_language(&ids, Some(&valid), mode).unwrap();
    let out = model
        .step(
            &StepBatch {
                language: &lang,
                language_parts: None,
                state: &lang.initial_state,
                agent_angle: &angle,
                candidates: &cand,
                candidate_valid: &cvalid,
            },
            mode,
        )
        .unwrap();
    let ce = candle_nn::loss::cross_entropy(&out.logits, &target).unwrap();
    let value = model.critic(&out.state, mode).unwrap().sum_all().unwrap();
    ((ce + value * 0.1).unwrap(), out.probabilities)
}

#[test]
fn gradients_reach_every_part_and_match_finite_differences() {
    let cfg = tiny_config(StateUpdate::Gru);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = GrvlnBert::load(vb, &cfg).unwrap();
    // Larger weights than BERT's init, so gradients stand well above f32 rounding.
    for (name, t) in random_weights(&cfg, 17) {
        varmap.data().lock().unwrap()[&name].set(&t).unwrap();
    }
    let (l, probs) = loss(&model, &cfg, Mode::TRAIN_NO_DROPOUT);
    let p = probs.to_vec2::<f32>().unwrap();
    assert_eq!(
        p[1][1..],
        [0.0, 0.0],
        "padded candidates get zero probability"
    );
    let grads = l.backward().unwrap();
    let data = varmap.data().lock().unwrap();
    for name in [
        "embeddings.word_embeddings.weight",
        "encoder.layer.0.attention.self.query.weight",
        "encoder.layer.1.output.dense.weight",
        "img_projection.weight",
        "action_state_project.weight",
        "state_gru.weight_ih",
        "state_proj.weight",
        "critic.state2value.0.weight",
    ] {
        let g = grads
            .get(data[name].as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            norm > 0.0 && norm.is_finite(),
            "{name}: gradient norm {norm}"
        );
    }
    // Finite difference on one weight of the first layer's query.
    let var = data["encoder.layer.0.attention.self.query.weight"].clone();
    drop(data);
    let g = grads
        .get(var.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let idx = g
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        .unwrap()
        .0;
    let orig = var
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let h = 1e-2f32;
    let eval = |delta: f32| {
        let mut w = orig.clone();
        w[idx] += delta;
        var.set(&Tensor::from_vec(w, var.as_tensor().shape(), &Device::Cpu).unwrap())
            .unwrap();
        loss(&model, &cfg, Mode::TRAIN_NO_DROPOUT)
            .0
            .to_scalar::<f32>()
            .unwrap() as f64
    };
    let fd = (eval(h) - eval(-h)) / (2.0 * h as f64);
    let rel = (fd - g[idx] as f64).abs() / g[idx].abs().max(1e-6) as f64;
    assert!(rel < 0.05, "finite difference {fd} vs gradient {}", g[idx]);
}

#[test]
fn differentiable_mode_without_dropout_equals_inference() {
    let cfg = tiny_config(StateUpdate::Direct);
    let tensors = random_weights(&cfg, 5);
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let model = GrvlnBert::load(vb, &cfg).unwrap();
    let (a, pa) = loss(&model, &cfg, Mode::INFERENCE);
    let (b, pb) = loss(&model, &cfg, Mode::TRAIN_NO_DROPOUT);
    let d = (a - b).unwrap().abs().unwrap().to_scalar::<f32>().unwrap();
    assert!(d <= 1e-5, "loss differs by {d}");
    let d = (pa - pb)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d <= 1e-5, "probabilities differ by {d}");
}
