//! `vln-train table`: the ablation tables' rows, mean ± standard error from a run folder's
//! evaluations.json and the seconds per 1000 episodes from its speed.json.

use std::path::Path;
use std::process::Command;

/// `vln-train table DIRS...`.
fn table(dirs: &[&Path]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_vln-train"))
        .arg("table")
        .args(dirs)
        .output()
        .unwrap()
}

fn write(dir: &Path, file: &str, text: &str) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(file), text).unwrap();
}

fn summary(sr: f64, spl: f64, tl: f64) -> String {
    format!(
        r#"{{"tl": {tl}, "ne": 4.25, "osr": 0.7, "sr": {sr}, "spl": {spl}, "ndtw": 0.5, "sdtw": 0.4, "episodes": 900}}"#
    )
}

/// Standard errors of a summary, with NE's and OSR's own.
fn errors(sr: f64, spl: f64, tl: f64) -> String {
    format!(
        r#"{{"tl": {tl}, "ne": 0.11, "osr": 0.015, "sr": {sr}, "spl": {spl}, "ndtw": 0.01, "sdtw": 0.01, "episodes": 900}}"#
    )
}

#[test]
fn rows_give_mean_and_standard_error_and_the_cost() {
    let root = tempfile::tempdir().unwrap();
    let with_errors = root.path().join("gru");
    let evals = format!(
        r#"{{"val_seen": {{"summary": {}, "standard_error": {}, "memory": {}, "memory_standard_error": {}}},
            "val_unseen": {{"summary": {}, "standard_error": {}}}}}"#,
        summary(0.81, 0.751, 13.7),
        errors(0.0131, 0.0125, 0.2),
        summary(0.822, 0.79, 14.9),
        errors(0.0262, 0.03, 0.4),
        summary(0.6311, 0.5906, 16.388),
        errors(0.0161, 0.0152, 0.3),
    );
    write(&with_errors, "evaluations.json", &evals);
    write(
        &with_errors,
        "speed.json",
        r#"{"seconds_per_1000_episodes": 74.6}"#,
    );
    // A run of an older trainer: no standard errors, no speed.json, no history episodes.
    let old = root.path().join("old");
    write(
        &old,
        "evaluations.json",
        &format!(
            r#"{{"val_seen": {{"summary": {}}}}}"#,
            summary(0.5, 0.4, 10.0)
        ),
    );
    let out = table(&[&with_errors, &old]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert!(
        lines[0].starts_with("| run | s / 1000 episodes | val_seen SR |"),
        "{text}"
    );
    assert_eq!(
        lines[2],
        "| gru | 75 | 0.810 ± 0.013 | 0.751 ± 0.013 | 16.39 ± 0.30 | 4.25 ± 0.11 \
         | 0.700 ± 0.015 | 0.631 ± 0.016 | 0.591 ± 0.015 | 0.822 ± 0.026 | - |"
    );
    assert_eq!(
        lines[3],
        "| old | - | 0.500 | 0.400 | - | - | - | - | - | - | - |"
    );

    // A folder without evaluations.json is named in the error.
    let missing = root.path().join("missing");
    std::fs::create_dir_all(&missing).unwrap();
    let out = table(&[&missing]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("missing") && err.contains("evaluations.json"),
        "{err}"
    );
}

#[test]
fn a_trained_run_folder_gives_a_row_with_errors_and_its_cost() {
    let root = tempfile::tempdir().unwrap();
    let run = root.path().join("tiny");
    let out = Command::new(env!("CARGO_BIN_EXE_vln-train"))
        .args([
            "train",
            "--small",
            "--hidden-size",
            "16",
            "--layers",
            "1",
            "--heads",
            "2",
        ])
        .args([
            "--intermediate-size",
            "32",
            "--iterations",
            "3",
            "--batch-size",
            "4",
        ])
        .args([
            "--warmup",
            "1",
            "--eval-every",
            "0",
            "--no-progress",
            "--seed",
            "1",
        ])
        .arg("--out")
        .arg(run.join("model"))
        .arg("--run-dir")
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let speed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("speed.json")).unwrap()).unwrap();
    assert_eq!(speed["episodes"], 12);
    let eps = speed["episodes_per_second"].as_f64().unwrap();
    let per_1000 = speed["seconds_per_1000_episodes"].as_f64().unwrap();
    assert!(
        eps > 0.0 && (per_1000 * eps - 1000.0).abs() < 1e-6,
        "{speed}"
    );
    let evals: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("evaluations.json")).unwrap())
            .unwrap();
    for split in ["val_seen", "val_unseen"] {
        // SR is 0/1 per episode: its standard error is sqrt(p (1 - p) / (n - 1)).
        let p = evals[split]["summary"]["sr"].as_f64().unwrap();
        let n = evals[split]["summary"]["episodes"].as_f64().unwrap();
        let se = evals[split]["standard_error"]["sr"].as_f64().unwrap();
        assert!(
            (se - (p * (1.0 - p) / (n - 1.0)).sqrt()).abs() < 1e-12,
            "{split}: {se}"
        );
    }
    let out = table(&[&run]);
    let text = String::from_utf8(out.stdout).unwrap();
    let row = text.lines().nth(2).unwrap();
    assert!(
        row.starts_with(&format!("| tiny | {per_1000:.0} | ")),
        "{text}"
    );
    assert!(row.matches(" ± ").count() >= 7, "{row}");

    // The same model through `eval --scores` and `compare` against itself.
    let vln_train = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_vln-train"))
            .args(["--threads", "2"])
            .args(args)
            .arg("--small")
            .output()
            .unwrap()
    };
    let model = run.join("model");
    let model = model.to_str().unwrap();
    let scores = root.path().join("scores.jsonl");
    let out = vln_train(&[
        "eval",
        "--model",
        model,
        "--split",
        "val_unseen",
        "--scores",
        scores.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&scores)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let n = evals["val_unseen"]["summary"]["episodes"].as_u64().unwrap() as usize;
    assert_eq!(lines.len(), n);
    assert!(lines.iter().all(|l| l["instr_id"].is_string()));
    let mean_spl = lines
        .iter()
        .map(|l| l["spl"].as_f64().unwrap())
        .sum::<f64>()
        / n as f64;
    let spl = evals["val_unseen"]["summary"]["spl"].as_f64().unwrap();
    assert!((mean_spl - spl).abs() < 1e-9, "{mean_spl} vs {spl}");
    let out = vln_train(&["eval", "--model", model, "--feature-dropout", "1.5"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--feature-dropout"));
    let out = vln_train(&["compare", "--model", model, "--against", model, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(c["episodes"].as_u64().unwrap() as usize, n);
    assert_eq!(c["difference"]["sr"], 0.0);
    assert_eq!(c["paired_standard_error"]["spl"], 0.0);
    assert_eq!(c["success_only_a"], 0);
}

/// `vln-train table DIR | head` with the reader gone: the process ends on SIGPIPE like other
/// Unix tools, not with `println!`'s panic on the broken pipe.
#[cfg(unix)]
#[test]
fn a_closed_stdout_ends_the_process_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let root = tempfile::tempdir().unwrap();
    let run = root.path().join("run");
    write(
        &run,
        "evaluations.json",
        &format!(
            r#"{{"val_seen": {{"summary": {}}}}}"#,
            summary(0.5, 0.4, 10.0)
        ),
    );
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_vln-train"))
        .arg("table")
        .arg(&run)
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    // 13: SIGPIPE on Linux and macOS
    assert_eq!(out.status.signal(), Some(13), "{:?}: {err}", out.status);
}
