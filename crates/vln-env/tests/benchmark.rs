//! The small benchmark world: generated files load through the crate's readers, the world is
//! deterministic, features are non-negative, the oracle succeeds and the blind agents do not.

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use vln_env::benchmark::{
    generate, run_baseline, split_file, Baseline, BenchmarkConfig, BenchmarkSummary, Split,
    FEATURES_FILE, SUMMARY_FILE,
};
use vln_env::{load_r2r, read_maybe_gz, repo_data_dir, Connectivity, FeatureSource, FeatureStore};

struct World {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    summary: BenchmarkSummary,
}

fn world() -> &'static World {
    static WORLD: OnceLock<World> = OnceLock::new();
    WORLD.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("temp dir");
        let dir = tmp.path().join("small");
        let summary = generate(&BenchmarkConfig::small(), &dir).expect("generate small world");
        World {
            _tmp: tmp,
            dir,
            summary,
        }
    })
}

fn conn() -> &'static Connectivity {
    static CONN: OnceLock<Connectivity> = OnceLock::new();
    CONN.get_or_init(|| Connectivity::load_bundled().expect("bundled graphs"))
}

fn episodes(split: Split) -> Vec<vln_env::Episode> {
    load_r2r(&split_file(&world().dir, split), conn()).expect("R2R file loads and validates")
}

#[test]
fn files_load_back_through_the_readers() {
    let w = world();
    let store = FeatureStore::open(&w.dir.join(FEATURES_FILE)).expect("store opens");
    assert_eq!(store.dim(), 64);
    let expected: usize = BenchmarkConfig::small()
        .scans
        .iter()
        .map(|s| conn().get(s).map(|g| g.len()).unwrap_or(0))
        .sum();
    assert_eq!(store.len(), expected);
    assert_eq!(w.summary.viewpoints, expected);
    let summary = BenchmarkSummary::read(&w.dir.join(SUMMARY_FILE)).expect("summary reads");
    assert_eq!(summary.config, BenchmarkConfig::small());
    for split in Split::ALL {
        let eps = episodes(split);
        let stats = summary.split(split.name()).expect("stats of every split");
        assert_eq!(eps.len(), stats.instructions, "{}", split.name());
        assert!(!eps.is_empty());
        // every viewpoint of every path has features of the right size
        for e in eps.iter().step_by(7) {
            for vp in &e.path {
                let f = store
                    .view_features(&e.scan, vp)
                    .expect("features of a path viewpoint");
                assert_eq!(f.len(), 36 * 64);
            }
        }
    }
}

#[test]
fn features_are_non_negative_and_not_constant() {
    let store = FeatureStore::open(&world().dir.join(FEATURES_FILE)).expect("store opens");
    let keys: Vec<(String, String)> = store
        .keys()
        .map(|(s, v)| (s.to_string(), v.to_string()))
        .collect();
    let mut zeros = 0usize;
    let mut total = 0usize;
    for (scan, vp) in keys.iter().step_by(5) {
        let f = store.view_features(scan, vp).expect("lookup");
        assert!(f.iter().all(|x| *x >= 0.0 && x.is_finite()), "{scan}/{vp}");
        zeros += f.iter().filter(|x| **x == 0.0).count();
        total += f.len();
    }
    let share = zeros as f64 / total as f64;
    assert!(
        (0.05..0.8).contains(&share),
        "share of zeros after ReLU: {share}"
    );
}

fn read_dir_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = Split::ALL
        .iter()
        .map(|s| {
            let p = split_file(dir, *s);
            (
                p.display().to_string(),
                std::fs::read(&p).expect("read split"),
            )
        })
        .collect();
    let f = dir.join(FEATURES_FILE);
    out.push((FEATURES_FILE.into(), std::fs::read(f).expect("read store")));
    out
}

#[test]
fn generation_is_deterministic_from_the_seed() {
    let tmp = tempfile::tempdir().expect("temp dir");
    let again = tmp.path().join("again");
    generate(&BenchmarkConfig::small(), &again).expect("second generation");
    let a = read_dir_files(&world().dir);
    let b = read_dir_files(&again);
    for ((na, da), (_, db)) in a.iter().zip(&b) {
        assert!(
            da == db,
            "{na} differs between two generations with the same seed"
        );
    }
    // another seed gives another world
    let other = tmp.path().join("other");
    let config = BenchmarkConfig {
        seed: 7,
        ..BenchmarkConfig::small()
    };
    generate(&config, &other).expect("other seed");
    let c = read_dir_files(&other);
    assert_ne!(a[0].1, c[0].1, "train split does not depend on the seed");
    assert_ne!(a[3].1, c[3].1, "features do not depend on the seed");
}

#[test]
fn oracle_succeeds_and_blind_agents_do_not() {
    for split in Split::ALL {
        let eps = episodes(split);
        let oracle = run_baseline(Baseline::Oracle, &eps, conn(), 0).expect("oracle");
        assert_eq!(oracle.sr, 1.0, "{}", split.name());
        assert!(oracle.ne.abs() < 1e-9);
        assert!((oracle.spl - 1.0).abs() < 1e-9);
        for b in [Baseline::RandomWalk, Baseline::Forward] {
            let s = run_baseline(b, &eps, conn(), 0).expect("baseline");
            assert!(s.sr < 0.4, "{} on {}: SR {}", b.name(), split.name(), s.sr);
            assert!(s.ne > 3.0, "{} on {}: NE {}", b.name(), split.name(), s.ne);
        }
    }
}

#[test]
fn splits_follow_the_r2r_scan_rules_and_path_limits() {
    let text = read_maybe_gz(&repo_data_dir().join("r2r/R2R_train.json")).expect("R2R train");
    let train_json: serde_json::Value = serde_json::from_str(&text).expect("json");
    let r2r_train_scans: HashSet<String> = train_json
        .as_array()
        .expect("array")
        .iter()
        .filter_map(|e| e["scan"].as_str().map(String::from))
        .collect();
    let scans = |s: Split| {
        episodes(s)
            .into_iter()
            .map(|e| e.scan)
            .collect::<BTreeSet<_>>()
    };
    assert!(scans(Split::Train)
        .iter()
        .all(|s| r2r_train_scans.contains(s)));
    assert!(scans(Split::ValSeen).is_subset(&scans(Split::Train)));
    assert!(scans(Split::ValUnseen)
        .iter()
        .all(|s| !r2r_train_scans.contains(s)));

    let pairs = |s: Split| {
        episodes(s)
            .into_iter()
            .map(|e| {
                (
                    e.scan.clone(),
                    e.start().to_string(),
                    e.goal().unwrap_or("").to_string(),
                )
            })
            .collect::<HashSet<_>>()
    };
    assert!(pairs(Split::Train).is_disjoint(&pairs(Split::ValSeen)));
    for split in Split::ALL {
        for e in episodes(split) {
            let g = conn().get(&e.scan).expect("scan");
            let hops = e.path.len() - 1;
            assert!((4..=7).contains(&hops), "{}: {hops} hops", e.instr_id);
            let idx = e.path_indices(g).expect("indices");
            let len: f64 = idx
                .windows(2)
                .map(|w| g.edge_length(w[0], w[1]).expect("edge"))
                .sum();
            assert!((5.0..=20.0).contains(&len), "{}: {len} m", e.instr_id);
        }
    }
}

#[test]
fn memory_episodes_are_marked_and_use_counting_words() {
    let w = world();
    let mut total = 0;
    for split in Split::ALL {
        let ids = w.summary.memory_ids(split.name());
        let eps = episodes(split);
        let known: HashSet<&str> = eps.iter().map(|e| e.instr_id.as_str()).collect();
        for id in &ids {
            assert!(
                known.contains(id),
                "memory id {id} is not an episode of {}",
                split.name()
            );
        }
        for e in &eps {
            if ids.contains(e.instr_id.as_str()) {
                let t = e.instruction.to_lowercase();
                assert!(
                    ["second", "third", "fourth", "next one"]
                        .iter()
                        .any(|k| t.contains(k)),
                    "{}: {t}",
                    e.instr_id
                );
            }
        }
        total += ids.len();
    }
    assert!(
        total > 0,
        "no history-dependent instruction in the small world"
    );
}

#[test]
fn every_instruction_word_is_in_the_bert_vocabulary() {
    let vocab_text =
        read_maybe_gz(&repo_data_dir().join("r2r/bert-base-uncased-vocab.txt")).expect("vocab");
    let vocab: HashSet<&str> = vocab_text.lines().collect();
    let missing: Vec<&String> = world()
        .summary
        .vocabulary
        .iter()
        .filter(|w| !vocab.contains(w.as_str()))
        .collect();
    assert!(missing.is_empty(), "not whole BERT tokens: {missing:?}");
}

#[test]
fn ensure_regenerates_only_when_missing_or_stale() {
    use vln_env::benchmark::{ensure_at, is_current};
    let tmp = tempfile::tempdir().expect("temp dir");
    let dir = tmp.path().join("w");
    let config = BenchmarkConfig::small();
    assert!(!is_current(&dir, &config));
    ensure_at(&dir, &config).expect("first ensure generates");
    assert!(is_current(&dir, &config));
    let stamp = |d: &Path| {
        std::fs::metadata(d.join(SUMMARY_FILE))
            .and_then(|m| m.modified())
            .ok()
    };
    let before = stamp(&dir);
    ensure_at(&dir, &config).expect("second ensure is a no-op");
    assert_eq!(stamp(&dir), before, "a current world was regenerated");
    let other = BenchmarkConfig {
        seed: 99,
        ..config.clone()
    };
    assert!(
        !is_current(&dir, &other),
        "a world of another seed counts as current"
    );
    ensure_at(&dir, &other).expect("stale world is regenerated");
    let summary = BenchmarkSummary::read(&dir.join(SUMMARY_FILE)).expect("summary");
    assert_eq!(summary.config.seed, 99);
}
