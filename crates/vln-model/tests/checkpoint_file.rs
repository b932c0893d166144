//! `checkpoint_file::read_checkpoint` on files written by real `torch.save` (and the
//! safetensors package): scripts/make_checkpoint_fixtures.py wrote
//! tests/fixtures/checkpoints/ and, in `values.json`, per-tensor checksums computed by torch in
//! float64, which the values read here must match.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use serde_json::Value;
use vln_model::checkpoint_file::{
    read_checkpoint, CheckpointContents, CheckpointFormat, CheckpointLayout,
};

const POSITION_IDS: &str = "vln_bert.bert.embeddings.position_ids";

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/checkpoints")
}

fn values() -> Value {
    let text = std::fs::read_to_string(fixtures().join("values.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn format_of(name: &str) -> CheckpointFormat {
    match name {
        "Safetensors" => CheckpointFormat::Safetensors,
        "TorchZip" => CheckpointFormat::TorchZip,
        "TorchLegacy" => CheckpointFormat::TorchLegacy,
        other => panic!("unknown format {other}"),
    }
}

fn layout_of(name: &str) -> CheckpointLayout {
    match name {
        "BareStateDict" => CheckpointLayout::BareStateDict,
        "StateDictKey" => CheckpointLayout::StateDictKey,
        "AgentCheckpoint" => CheckpointLayout::AgentCheckpoint,
        other => panic!("unknown layout {other}"),
    }
}

fn close(got: f64, want: f64, what: &str) {
    let tol = 1e-6 * (1.0 + want.abs());
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got}, torch says {want}"
    );
}

/// The tensors equal torch's: same names, shapes and checksums (sum, position-weighted sum,
/// first values), all f32.
fn check_tensors(file: &str, got: &std::collections::HashMap<String, Tensor>, want: &Value) {
    let want = want.as_object().unwrap();
    let got_names: BTreeSet<&String> = got.keys().collect();
    let want_names: BTreeSet<&String> = want.keys().collect();
    assert_eq!(got_names, want_names, "{file}: tensor names");
    for (name, w) in want {
        let t = &got[name];
        let what = format!("{file}: {name}");
        assert_eq!(t.dtype(), DType::F32, "{what}: dtype");
        let shape: Vec<usize> = w["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(t.dims(), shape.as_slice(), "{what}: shape");
        let x: Vec<f64> = t
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f64::from)
            .collect();
        let sum: f64 = x.iter().sum();
        let weighted: f64 = x
            .iter()
            .enumerate()
            .map(|(i, v)| v * ((i % 13) + 1) as f64 / 13.0)
            .sum();
        close(sum, w["sum"].as_f64().unwrap(), &format!("{what}: sum"));
        close(
            weighted,
            w["weighted_sum"].as_f64().unwrap(),
            &format!("{what}: weighted sum"),
        );
        // Exact in f32 (serde_json's f64 parse may be one f64 ulp off Python's repr).
        for (i, f) in w["first"].as_array().unwrap().iter().enumerate() {
            assert_eq!(
                x[i] as f32,
                f.as_f64().unwrap() as f32,
                "{what}: element {i}"
            );
        }
    }
}

/// The ignored entries a fixture must report, from what the script recorded about it.
fn expected_ignored(file: &str, info: &Value) -> Vec<String> {
    let layout = layout_of(info["layout"].as_str().unwrap());
    let container = match layout {
        CheckpointLayout::BareStateDict => "",
        CheckpointLayout::StateDictKey => "state_dict.",
        CheckpointLayout::AgentCheckpoint => "vln_bert.state_dict.",
    };
    let module = if info["module_prefix"].as_bool().unwrap() {
        "module."
    } else {
        ""
    };
    let mut want = vec![format!(
        "{container}{module}{POSITION_IDS} (I64 tensor [1, 40], not a float: not converted)"
    )];
    for (k, v) in info["entries"].as_object().unwrap() {
        want.push(format!("{k} = {v}"));
    }
    for (k, v) in info["optimizer_tensors"].as_object().unwrap() {
        want.push(format!("{k} ({v} tensors)"));
    }
    want.sort();
    assert!(!want.is_empty(), "{file}");
    want
}

fn read(path: &Path) -> CheckpointContents {
    read_checkpoint(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn every_fixture_reads_with_torchs_names_and_values() {
    let values = values();
    let files = values["files"].as_object().unwrap();
    // Every file the script wrote is covered (but values.json and the unknown layout).
    let on_disk: BTreeSet<String> = std::fs::read_dir(fixtures())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n != "values.json" && n != "unknown_layout.pt")
        .collect();
    let listed: BTreeSet<String> = files.keys().cloned().collect();
    assert_eq!(on_disk, listed);
    assert!(listed.contains("weights.safetensors"));

    for (file, info) in files {
        let c = read(&fixtures().join(file));
        assert_eq!(
            c.format,
            format_of(info["format"].as_str().unwrap()),
            "{file}: format"
        );
        assert_eq!(
            c.layout,
            layout_of(info["layout"].as_str().unwrap()),
            "{file}: layout"
        );
        check_tensors(file, &c.model, &values[info["values"].as_str().unwrap()]);
        if info["critic"].as_bool().unwrap() {
            let critic = c
                .critic
                .as_ref()
                .unwrap_or_else(|| panic!("{file}: critic"));
            check_tensors(&format!("{file} (critic)"), critic, &values["critic"]);
        } else {
            assert!(c.critic.is_none(), "{file}: no critic expected");
        }
        assert_eq!(c.ignored, expected_ignored(file, info), "{file}: ignored");
    }
}

#[test]
fn agent_checkpoint_report_reads_as_documented() {
    let c = read(&fixtures().join("best_val_unseen"));
    assert_eq!(c.format, CheckpointFormat::TorchZip);
    assert_eq!(c.layout, CheckpointLayout::AgentCheckpoint);
    assert_eq!(
        c.ignored,
        [
            "critic.epoch = 5",
            "critic.optimizer (12 tensors)",
            "vln_bert.epoch = 5",
            "vln_bert.optimizer (159 tensors)",
            "vln_bert.state_dict.vln_bert.bert.embeddings.position_ids (I64 tensor [1, 40], not a float: not converted)",
        ]
    );
    let critic: BTreeMap<_, _> = c
        .critic
        .as_ref()
        .unwrap()
        .iter()
        .map(|(k, t)| (k.as_str(), t.dims().to_vec()))
        .collect();
    assert_eq!(
        critic,
        BTreeMap::from([
            ("state2value.0.bias", vec![16]),
            ("state2value.0.weight", vec![16, 32]),
            ("state2value.3.bias", vec![1]),
            ("state2value.3.weight", vec![1, 16]),
        ])
    );
    assert_eq!(
        c.model["action_state_project.0.weight"].dims(),
        &[32, 40],
        "the wrapper's names are kept as they are"
    );
    assert_eq!(c.model.len(), 53);
    assert_eq!(c.format.to_string(), "torch.save zip");
}

#[test]
fn data_parallel_prefixes_are_stripped() {
    let c = read(&fixtures().join("dataparallel.pth"));
    assert!(c.model.keys().all(|k| !k.starts_with("module.")));
    assert!(c.model.contains_key("vln_bert.bert.pooler.dense.weight"));
}

#[test]
fn unknown_layout_lists_its_top_level_keys() {
    let path = fixtures().join("unknown_layout.pt");
    let err = read_checkpoint(&path).unwrap_err().to_string();
    assert!(
        err.contains(
            "expected a state_dict, a dict with `state_dict`, or an agent checkpoint with \
             `vln_bert.state_dict`; found top-level keys: [\"config\", \"notes\"]"
        ),
        "{err}"
    );
    assert!(err.contains("unknown_layout.pt"), "names the file: {err}");
}

fn tried_formats(err: &str) {
    for f in [
        "not a checkpoint",
        "safetensors",
        "torch.save zip",
        "torch.save legacy",
    ] {
        assert!(err.contains(f), "`{f}` missing from: {err}");
    }
}

#[test]
fn non_checkpoints_are_clean_errors() {
    let dir = tempfile::tempdir().unwrap();

    let empty = dir.path().join("empty.pth");
    std::fs::write(&empty, b"").unwrap();
    let err = read_checkpoint(&empty).unwrap_err().to_string();
    tried_formats(&err);
    assert!(err.contains("the file is empty"), "{err}");

    // Seeded pseudo-random bytes (xorshift), first byte fixed so no magic can match.
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let mut bytes = vec![0x42u8];
    for _ in 0..4095 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        bytes.push(x as u8);
    }
    let random = dir.path().join("random.safetensors");
    std::fs::write(&random, &bytes).unwrap();
    let err = read_checkpoint(&random).unwrap_err().to_string();
    tried_formats(&err);
    assert!(err.contains("4096 bytes"), "{err}");
    assert!(err.contains("starts with bytes 42 "), "{err}");

    let text = dir.path().join("notes.pt");
    std::fs::write(&text, "just some text\n").unwrap();
    tried_formats(&read_checkpoint(&text).unwrap_err().to_string());

    // Truncated files of each format fail with the format named, without panicking.
    for (src, name, format) in [
        ("state_dict.pth", "cut.pth", "torch.save zip"),
        ("state_dict_legacy.pt", "cut.pt", "torch.save legacy"),
        ("weights.safetensors", "cut.safetensors", "safetensors"),
    ] {
        let full = std::fs::read(fixtures().join(src)).unwrap();
        let cut = dir.path().join(name);
        std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
        let err = read_checkpoint(&cut).unwrap_err().to_string();
        assert!(err.contains(format), "{src} truncated: {err}");
    }

    let missing = dir.path().join("missing.pth");
    let err = read_checkpoint(&missing).unwrap_err();
    assert!(matches!(err, vln_model::ModelError::Io { .. }), "{err}");
}

#[test]
fn the_extension_does_not_matter() {
    let dir = tempfile::tempdir().unwrap();
    for (src, name, format) in [
        (
            "state_dict.pth",
            "model.safetensors",
            CheckpointFormat::TorchZip,
        ),
        (
            "state_dict_legacy.pt",
            "model.pth",
            CheckpointFormat::TorchLegacy,
        ),
        (
            "weights.safetensors",
            "weights.pt",
            CheckpointFormat::Safetensors,
        ),
        ("best_val_unseen", "agent.bin", CheckpointFormat::TorchZip),
        (
            "best_val_unseen_legacy",
            "no_extension",
            CheckpointFormat::TorchLegacy,
        ),
    ] {
        let dst = dir.path().join(name);
        std::fs::copy(fixtures().join(src), &dst).unwrap();
        let copy = read(&dst);
        let orig = read(&fixtures().join(src));
        assert_eq!(copy.format, format, "{src} as {name}");
        assert_eq!(copy.layout, orig.layout, "{src} as {name}");
        assert_eq!(copy.ignored, orig.ignored, "{src} as {name}");
        for (k, t) in &orig.model {
            let a = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = copy.model[k]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(a, b, "{src} as {name}: {k}");
        }
    }
}
