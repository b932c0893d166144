//! Import of a Recurrent VLN-BERT state_dict: a synthetic state_dict written under the reference
//! names; the imported model's step must equal the naive step computed from the raw tensors.

mod common;

use std::collections::HashMap;
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use common::*;
use rand::{Rng, SeedableRng};
use vln_model::{CandidateInput, Navigator, StateUpdate, StepInput};

const H: usize = 32;
const LAYERS: usize = 2;
const INTER: usize = 64;
const VOCAB: usize = 120;
const POS: usize = 40;
const D: usize = 16;
const A: usize = 8;

/// The reference model's parameter names and shapes, written out by hand.
fn reference_shapes(with_gru: bool) -> Vec<(String, Vec<usize>)> {
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let lin = |v: &mut Vec<(String, Vec<usize>)>, p: &str, i: usize, o: usize| {
        v.push((format!("{p}.weight"), vec![o, i]));
        v.push((format!("{p}.bias"), vec![o]));
    };
    let ln = |v: &mut Vec<(String, Vec<usize>)>, p: &str| {
        v.push((format!("{p}.weight"), vec![H]));
        v.push((format!("{p}.bias"), vec![H]));
    };
    let e = "vln_bert.bert.embeddings";
    v.push((format!("{e}.word_embeddings.weight"), vec![VOCAB, H]));
    v.push((format!("{e}.position_embeddings.weight"), vec![POS, H]));
    v.push((format!("{e}.token_type_embeddings.weight"), vec![2, H]));
    ln(&mut v, &format!("{e}.LayerNorm"));
    for l in 0..LAYERS {
        let p = format!("vln_bert.bert.encoder.layer.{l}");
        for n in ["query", "key", "value"] {
            lin(&mut v, &format!("{p}.attention.self.{n}"), H, H);
        }
        lin(&mut v, &format!("{p}.attention.output.dense"), H, H);
        ln(&mut v, &format!("{p}.attention.output.LayerNorm"));
        lin(&mut v, &format!("{p}.intermediate.dense"), H, INTER);
        lin(&mut v, &format!("{p}.output.dense"), INTER, H);
        ln(&mut v, &format!("{p}.output.LayerNorm"));
    }
    lin(&mut v, "vln_bert.bert.pooler.dense", H, H);
    lin(&mut v, "vln_bert.state_proj", 2 * H, H);
    ln(&mut v, "vln_bert.vis_lang_LayerNorm");
    ln(&mut v, "vln_bert.state_LayerNorm");
    lin(&mut v, "action_state_project.0", H + A, H);
    ln(&mut v, "action_LayerNorm");
    lin(&mut v, "img_projection", D + A, H);
    ln(&mut v, "cand_LayerNorm");
    if with_gru {
        v.push(("state_gru.weight_ih".into(), vec![3 * H, H]));
        v.push(("state_gru.weight_hh".into(), vec![3 * H, H]));
        v.push(("state_gru.bias_ih".into(), vec![3 * H]));
        v.push(("state_gru.bias_hh".into(), vec![3 * H]));
    }
    v
}

/// The reference name -> project name mapping, restated independently of the importer.
fn to_project(name: &str) -> String {
    name.replace("vln_bert.bert.", "")
        .replace("vln_bert.", "")
        .replace("action_state_project.0.", "action_state_project.")
}

fn write_state_dict(path: &std::path::Path, with_gru: bool) -> HashMap<String, Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let mut map = HashMap::new();
    for (name, shape) in reference_shapes(with_gru) {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.ends_with("LayerNorm.weight") {
            (0..n).map(|_| 1.0 + rng.random_range(-0.2..0.2)).collect()
        } else {
            let s = if shape.len() == 2 {
                1.5 / (shape[1] as f32).sqrt()
            } else {
                0.2
            };
            (0..n).map(|_| rng.random_range(-s..s)).collect()
        };
        map.insert(name, Tensor::from_vec(data, shape, &Device::Cpu).unwrap());
    }
    let mut file = map.clone();
    // A buffer and an unrelated entry the importer must skip.
    file.insert(
        "vln_bert.bert.embeddings.position_ids".into(),
        Tensor::arange(0i64, POS as i64, &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap(),
    );
    file.insert(
        "vln_bert.unrelated.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&file, path).unwrap();
    map
}

fn check_import(update: StateUpdate, flag: &str) {
    let dir = tempfile::tempdir().unwrap();
    let sd = dir.path().join("recurrent_vlnbert.safetensors");
    let raw = write_state_dict(&sd, update == StateUpdate::Gru);
    let vocab = write_tiny_vocab(dir.path(), VOCAB);
    let out = dir.path().join("imported");
    let status = Command::new(env!("CARGO_BIN_EXE_vln-model"))
        .args([
            "import-recurrent-vlnbert",
            "--heads",
            "4",
            "--state-update",
            flag,
        ])
        .arg("--state-dict")
        .arg(&sd)
        .arg("--out")
        .arg(&out)
        .arg("--vocab")
        .arg(&vocab)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "import failed: {}",
        String::from_utf8_lossy(&status.stderr)
    );
    let stdout = String::from_utf8_lossy(&status.stdout);
    assert!(
        stdout.contains("vln_bert.unrelated.weight"),
        "unused entries are reported: {stdout}"
    );
    let nav = Navigator::load(&out).unwrap();
    let cfg = nav.config().clone();
    assert_eq!(
        (
            cfg.hidden_size,
            cfg.num_hidden_layers,
            cfg.intermediate_size,
            cfg.vocab_size
        ),
        (H, LAYERS, INTER, VOCAB)
    );
    assert_eq!(
        (
            cfg.visual_feature_size,
            cfg.angle_feature_size,
            cfg.max_position_embeddings
        ),
        (D, A, POS)
    );
    assert_eq!(cfg.state_update, update);

    let w = NaiveWeights::from_tensors(&raw, to_project);
    let naive = Naive { w: &w, cfg: &cfg };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let ids: Vec<u32> = std::iter::once(101)
        .chain((0..9).map(|_| rng.random_range(103..VOCAB as u32)))
        .chain(std::iter::once(102))
        .collect();
    let cands: Vec<NaiveCandidate> = (0..4)
        .map(|_| NaiveCandidate {
            feature: random_vec(&mut rng, D, 2.0),
            heading: rng.random_range(-3.0..3.0),
            elevation: rng.random_range(-0.5..0.5),
        })
        .collect();
    let cache = nav.encode_instruction(&ids).unwrap();
    let x = naive.language(&ids);
    let inputs: Vec<CandidateInput> = cands
        .iter()
        .map(|c| CandidateInput {
            feature: &c.feature,
            heading: c.heading,
            elevation: c.elevation,
        })
        .collect();
    // Two steps: the second starts from the first's state.
    let mut state = cache.initial_state();
    let mut naive_state: Vec<f64> = x[0].clone();
    for t in 0..2 {
        let got = nav
            .step(&[StepInput {
                instruction: &cache,
                state: &state,
                heading: 0.4 * t as f32,
                elevation: 0.1,
                candidates: &inputs,
            }])
            .unwrap()
            .remove(0);
        let want = naive.step(&x, &x[0], &naive_state, 0.4 * t as f32, 0.1, &cands);
        for (name, a, b) in [
            ("logits", &got.logits, &want.logits),
            ("probabilities", &got.probabilities, &want.probabilities),
            ("state", &got.state, &want.state),
        ] {
            let d = max_abs_diff(a, b);
            assert!(
                d <= 1e-5,
                "{flag} step {t}: imported {name} differs from the raw-tensor step by {d}"
            );
        }
        state = got.state;
        naive_state = want.state;
    }
}

#[test]
fn imported_direct_model_steps_like_the_raw_state_dict() {
    check_import(StateUpdate::Direct, "direct");
}

#[test]
fn imported_gru_model_steps_like_the_raw_state_dict() {
    check_import(StateUpdate::Gru, "gru");
}

#[test]
fn gru_import_without_gru_tensors_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let sd = dir.path().join("sd.safetensors");
    write_state_dict(&sd, false);
    let err =
        vln_model::import::import_recurrent_vlnbert(&sd, None, StateUpdate::Gru, 4).unwrap_err();
    assert!(err.to_string().contains("state_gru."), "{err}");
}

#[test]
fn reference_names_map_onto_project_names() {
    use vln_model::import::map_reference_name as m;
    assert_eq!(
        m("module.vln_bert.bert.encoder.layer.3.attention.self.query.weight").as_deref(),
        Some("encoder.layer.3.attention.self.query.weight")
    );
    assert_eq!(
        m("action_state_project.0.bias").as_deref(),
        Some("action_state_project.bias")
    );
    assert_eq!(
        m("vln_bert.bert.embeddings.LayerNorm.gamma").as_deref(),
        Some("embeddings.LayerNorm.weight")
    );
    assert_eq!(m("vln_bert.bert.embeddings.position_ids"), None);
    assert_eq!(m("optimizer.state"), None);
}
