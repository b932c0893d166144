//! `vln-model import-recurrent-vlnbert` on every file layout the reference code ships, written
//! by real `torch.save` (scripts/make_checkpoint_fixtures.py): the imported model directory
//! holds the file's tensors (checked against torch's own float64 checksums in values.json),
//! the report names the format, layout and detected architecture and lists what it ignored.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;
use vln_model::import::map_reference_name;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/checkpoints")
}

fn values() -> Value {
    let text = std::fs::read_to_string(fixtures().join("values.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn import(file: &Path, out: &Path, extra: &[&str]) -> Output {
    let vocab = tiny_vocab(out.parent().unwrap());
    Command::new(env!("CARGO_BIN_EXE_vln-model"))
        .args(["import-recurrent-vlnbert", "--state-dict"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(["--heads", "4", "--state-update", "direct", "--vocab"])
        .arg(&vocab)
        .args(extra)
        .output()
        .unwrap()
}

/// Sum and index-weighted sum in f64, as the fixture script computes them.
fn sums(t: &candle_core::Tensor) -> (f64, f64) {
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let sum = v.iter().map(|x| *x as f64).sum();
    let weighted = v
        .iter()
        .enumerate()
        .map(|(i, x)| *x as f64 * ((i % 13) as f64 + 1.0) / 13.0)
        .sum();
    (sum, weighted)
}

/// A BERT-style vocabulary of the fixtures' 120 tokens.
fn tiny_vocab(dir: &Path) -> PathBuf {
    let lines: Vec<String> = (0..120)
        .map(|i| match i {
            0 => "[PAD]".to_string(),
            100 => "[UNK]".into(),
            101 => "[CLS]".into(),
            102 => "[SEP]".into(),
            _ => format!("w{i}"),
        })
        .collect();
    let p = dir.join("vocab.txt");
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
    p
}

fn check_tensors(
    dir: &Path,
    expected: &serde_json::Map<String, Value>,
    rename: impl Fn(&str) -> String,
) {
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let tensors = vln_model::weights::tensors_from_safetensors(
        Path::new("model"),
        &bytes,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    for (name, want) in expected {
        let project = rename(name);
        let t = tensors
            .get(&project)
            .unwrap_or_else(|| panic!("{name} -> {project}: not imported"));
        let shape: Vec<usize> = serde_json::from_value(want["shape"].clone()).unwrap();
        assert_eq!(t.dims(), shape.as_slice(), "{name}: shape");
        let (sum, weighted) = sums(t);
        for (what, got, key) in [
            ("sum", sum, "sum"),
            ("weighted sum", weighted, "weighted_sum"),
        ] {
            let want = want[key].as_f64().unwrap();
            assert!(
                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "{name}: {what} {got}, torch says {want}"
            );
        }
    }
}

#[test]
fn every_shipped_layout_imports_with_its_tensors() {
    let v = values();
    let model = v["model"].as_object().unwrap();
    let critic = v["critic"].as_object().unwrap();
    let files = v["files"].as_object().unwrap();
    let mut imported = 0;
    for (file, info) in files {
        if info["layout"].is_null() || info["values"] != "model" {
            continue;
        }
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("model");
        let o = import(&fixtures().join(file), &out, &[]);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success(),
            "{file}: import failed: {stdout}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            stdout.contains("architecture single-stream (detected from the names)"),
            "{file}: {stdout}"
        );
        check_tensors(&out, model, |n| {
            map_reference_name(n).unwrap_or_else(|| n.to_string())
        });
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("metadata.json")).unwrap())
                .unwrap();
        let random = meta["randomly_initialised"].as_array().unwrap();
        if info["critic"] == true {
            // The agent checkpoint's critic is imported, not initialised.
            assert!(random.is_empty(), "{file}: {random:?}");
            check_tensors(&out, critic, |n| format!("critic.{n}"));
            assert!(
                stdout.contains("vln_bert.optimizer"),
                "{file}: optimizer not listed: {stdout}"
            );
        } else {
            assert!(!random.is_empty(), "{file}: critic should be initialised");
        }
        assert!(
            stdout.contains("position_ids"),
            "{file}: buffer not listed as ignored: {stdout}"
        );
        imported += 1;
    }
    assert!(imported >= 6, "only {imported} fixtures imported");
}

#[test]
fn unknown_layout_lists_its_top_level_keys() {
    let dir = tempfile::tempdir().unwrap();
    let o = import(
        &fixtures().join("unknown_layout.pt"),
        &dir.path().join("m"),
        &[],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("config") && err.contains("notes"), "{err}");
    assert!(
        !dir.path().join("m").exists(),
        "a failed import wrote a directory"
    );
}

#[test]
fn wrong_architecture_flag_says_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let o = import(
        &fixtures().join("best_val_unseen"),
        &dir.path().join("m"),
        &["--architecture", "two-stream"],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("missing"), "{err}");
}
