//! Re-laid training houses (`vln-client benchmark relayout`) as training and selection files:
//! the loader registers their renamed graphs and chains their feature store, every episode
//! reads its own house's features, and a run trains on them and picks its checkpoint on a
//! held-out variant.

mod common;

use common::*;
use vln_env::benchmark::{relayout_base, write_relayout, BenchmarkConfig};
use vln_env::{FeatureSource, FeatureStore};
use vln_model::{InstructionTokenizer, StateUpdate};
use vln_train::data::{default_tokenizer, DataSource, Dataset};
use vln_train::trainer::{prepare, train, Init};
use vln_train::TrainConfig;

/// The small world generated into `dir`, its data source and the bundled tokenizer.
fn small_world_at(dir: &std::path::Path) -> (DataSource, InstructionTokenizer) {
    let source = DataSource::Benchmark {
        small: true,
        dir: Some(dir.to_path_buf()),
    };
    let tok = default_tokenizer(80).expect("vocabulary");
    Dataset::load(&source, &tok).expect("world");
    (source, tok)
}

#[test]
fn re_laid_files_load_read_their_own_features_and_train() {
    let tmp = tempfile::tempdir().expect("tmp");
    let world = tmp.path().join("world");
    // the world first, then two variants beside it: one to train on, one held out
    let (source, tok) = small_world_at(&world);
    let config = BenchmarkConfig::small();
    let r1 = write_relayout(&config, 1, 80, "train_relayout1", &world).expect("variant 1");
    write_relayout(&config, 7, 20, "val_relayout", &world).expect("variant 7");
    let names = ["train", "train_relayout1", "val_relayout"].map(String::from);
    let data = Dataset::load_with_files(&source, &tok, &names).expect("with re-laid files");
    assert_eq!(data.splits["train_relayout1"].len(), 240);
    assert_eq!(data.splits["val_relayout"].len(), 60);

    let own = FeatureStore::open(&r1.store).expect("variant store");
    for e in &data.splits["train_relayout1"] {
        let (_, k) = relayout_base(&e.episode.scan).expect("a re-laid scan");
        assert_eq!(k, 1);
        let graph = data.graph(e).expect("graph registered");
        let start = &graph.viewpoint(e.start()).id;
        let via_data = data
            .features
            .view_features(&e.episode.scan, start)
            .expect("chained");
        let direct = own.view_features(&e.episode.scan, start).expect("store");
        assert_eq!(via_data.as_ref(), direct.as_ref());
    }
    // the world's own scans still read from the world's store
    let e = &data.splits["train"][0];
    let g = data.graph(e).expect("graph");
    assert!(data
        .features
        .view_features(&e.episode.scan, &g.viewpoint(e.start()).id)
        .is_ok());

    let cfg = TrainConfig {
        batch_size: 8,
        eval_every: 2,
        eval_episodes: 0,
        train_files: names[..2].to_vec(),
        aug_ratio: 0.5,
        selection_split: "val_relayout".into(),
        ..quick_config(4)
    };
    let prepared = prepare(&Init::Random, &tiny_model(StateUpdate::Gru), 5).expect("model");
    let out = tempfile::tempdir().expect("out");
    let report = train(prepared, &data, &cfg, &run_options(out.path(), 0)).expect("train");
    assert_eq!(report.iterations, 4);
    assert_eq!(report.selection_split.as_deref(), Some("val_relayout"));
    assert!(report
        .best_evaluations
        .iter()
        .any(|ev| ev.split == "val_relayout"));
    // the curves carry the selection split's evaluations
    let curves = vln_train::curves::read_jsonl(&out.path().join("run").join("curves.jsonl"))
        .expect("curves");
    let evals: Vec<usize> = curves
        .iter()
        .filter(|p| p.selection_sr.is_some() && p.selection_spl.is_some())
        .map(|p| p.iteration)
        .collect();
    assert_eq!(evals, vec![2, 4]);
    assert!(curves.iter().all(|p| p.val_seen_sr.is_none()));
}

#[test]
fn a_re_laid_file_without_its_store_names_the_unknown_scan() {
    let tmp = tempfile::tempdir().expect("tmp");
    let world = tmp.path().join("world");
    let (source, tok) = small_world_at(&world);
    let r = write_relayout(&BenchmarkConfig::small(), 3, 10, "train_relayout3", &world)
        .expect("variant 3");
    std::fs::remove_file(&r.store).expect("remove the store");
    let names = ["train", "train_relayout3"].map(String::from);
    let e = Dataset::load_with_files(&source, &tok, &names)
        .expect_err("no graphs for the re-laid scans")
        .to_string();
    assert!(e.contains("~3"), "{e}");
}
