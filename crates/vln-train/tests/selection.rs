//! Honest selection: the best checkpoint is picked on val_seen, never on val_unseen; the
//! periodic evaluations do not look at val_unseen, which is evaluated once, for the picked
//! checkpoint as stored, at the end of the run.

mod common;

use common::*;
use vln_model::StateUpdate;
use vln_train::curves::read_jsonl;
use vln_train::trainer::{prepare, train, Init};
use vln_train::TrainConfig;

fn metadata(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("metadata.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_checkpoint_is_picked_on_val_seen_and_val_unseen_is_evaluated_once_for_it() {
    let data = small_world();
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        eval_every: 2,
        eval_episodes: 0,
        batch_size: 8,
        ..quick_config(8)
    };
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 9).unwrap();
    let opts = run_options(dir.path(), 0);
    let report = train(prepared, data, &cfg, &opts).unwrap();

    // The periodic evaluations: val_seen only.
    let points = read_jsonl(&opts.run_dir.join("curves.jsonl")).unwrap();
    let evals: Vec<_> = points.iter().filter(|p| p.val_seen_spl.is_some()).collect();
    assert_eq!(
        evals.iter().map(|p| p.iteration).collect::<Vec<_>>(),
        vec![2, 4, 6, 8]
    );
    assert!(
        points
            .iter()
            .all(|p| p.val_unseen_sr.is_none() && p.val_unseen_spl.is_none()),
        "val_unseen was looked at during training"
    );
    // The pick: the first evaluation with the highest val_seen SPL.
    let best = evals
        .iter()
        .fold(None::<&&vln_train::curves::CurvePoint>, |b, p| match b {
            Some(b) if b.val_seen_spl >= p.val_seen_spl => Some(b),
            _ => Some(p),
        })
        .unwrap();
    assert_eq!(report.best_iteration, best.iteration);
    assert_eq!(Some(report.best_spl), best.val_seen_spl);
    assert_eq!(report.selection_split.as_deref(), Some("val_seen"));
    // val_unseen once, for the picked checkpoint as stored.
    let splits: Vec<&str> = report
        .best_evaluations
        .iter()
        .map(|e| e.split.as_str())
        .collect();
    assert_eq!(splits, vec!["val_seen", "val_unseen"]);
    assert_eq!(
        report.best_evaluations[1].summary.episodes,
        data.splits["val_unseen"].len()
    );
    let meta = metadata(&opts.out);
    assert_eq!(meta["step"], report.best_iteration);
    assert_eq!(meta["selection"]["split"], "val_seen");
    assert_eq!(meta["selection"]["iteration"], report.best_iteration);
    let unseen = &meta["metrics"]["val_unseen"];
    assert!(
        (unseen["spl"].as_f64().unwrap() - report.best_evaluations[1].summary.spl).abs() < 1e-12
    );
    assert!(meta["metrics"]["val_seen"]["sr"].is_number());
}

#[test]
fn val_unseen_cannot_pick_and_a_run_picked_on_it_restarts_the_selection() {
    let cfg = TrainConfig {
        selection_split: "val_unseen".into(),
        ..quick_config(2)
    };
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("selection-split") && e.contains("val_seen"),
        "{e}"
    );

    // A checkpoint written when the trainer picked on val_unseen: no selection split in its
    // state, and a best SPL no later evaluation reaches.
    let data = small_world();
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        eval_every: 2,
        eval_episodes: 16,
        batch_size: 8,
        ..quick_config(4)
    };
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 2).unwrap();
    let opts = vln_train::trainer::RunOptions {
        stop_after: Some(2),
        ..run_options(dir.path(), 0)
    };
    train(prepared, data, &cfg, &opts).unwrap();
    let last = opts.run_dir.join("last");
    let state_path = last.join("trainer_state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    let m = state.as_object_mut().unwrap();
    m.remove("selection_split");
    m.insert("best_spl".into(), serde_json::json!(2.0));
    std::fs::write(&state_path, serde_json::to_string(&state).unwrap()).unwrap();

    let prepared = prepare(
        &Init::Resume(last.clone(), None),
        &tiny_model(StateUpdate::Gru),
        2,
    )
    .unwrap();
    let opts = vln_train::trainer::RunOptions {
        stop_after: None,
        ..opts
    };
    let report = train(prepared, data, &cfg, &opts).unwrap();
    assert_eq!(
        report.best_iteration, 4,
        "the old val_unseen best kept the selection"
    );
    assert!(report.best_spl < 2.0);
    assert_eq!(metadata(&opts.out)["selection"]["split"], "val_seen");
}
