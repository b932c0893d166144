//! The augmented training file `R2R_train_aug.json`: the standard splits stay byte-identical
//! to what the generator wrote before the file existed, and the augmented paths lie only in the
//! training scans, repeat no standard path, and carry the usual share of counting episodes.

use std::collections::{BTreeSet, HashSet};
use std::path::Path;
use std::sync::OnceLock;

use sha2::{Digest, Sha256};
use vln_env::benchmark::{
    generate, split_file, write_episodes, BenchmarkConfig, BenchmarkSummary, Split, SplitStats,
    DEFAULT_AUG_PATHS, FEATURES_FILE, SMALL_AUG_PATHS,
};
use vln_env::{load_r2r, read_maybe_gz, repo_data_dir, Connectivity, Episode};

/// sha256 of the small world's files as generator version 2 (commit a9d63b0, before the
/// augmented file existed) wrote them: `vln-client benchmark generate --small --out DIR` built
/// at that commit, then `sha256sum DIR/R2R_*.json DIR/features.f16.store`.
const SMALL_V2_SHA256: [(&str, &str); 4] = [
    (
        "R2R_train.json",
        "1d06484fc4dc5c021e27077800978846b1810e53bcdab8c048dac92c5c779b72",
    ),
    (
        "R2R_val_seen.json",
        "ba2285266b11b252611a72aad5ec32fa2c8d97a7fb9c81ac456be319ef9a4e52",
    ),
    (
        "R2R_val_unseen.json",
        "87ecf8873f92306bfbfd43ecd0382f700d0d6f0e5f8cdad7f0618fcfc55575a2",
    ),
    (
        "features.f16.store",
        "6dd7f143c408e2c79923cf4c3d3b2ecb752627d9c5c8f3ac46a8cc8a0ba6247b",
    ),
];

/// The same for the full world (`vln-client benchmark generate --out DIR` at commit a9d63b0);
/// its feature store (1.56 GB) had sha256
/// 468333da6f85cdc03ea62bbd124c43843c1095e60421acb94f10fef1d8b3c982, not rendered here.
const FULL_V2_SHA256: [(&str, &str); 3] = [
    (
        "R2R_train.json",
        "36ac4d965ceeed4e3c6083ceda9e93126ea38626ec559794496fcb08b2be4bed",
    ),
    (
        "R2R_val_seen.json",
        "a8bae6948487ff43585e7127813709116ee03c9242618143f3f6dc64936f8dcb",
    ),
    (
        "R2R_val_unseen.json",
        "81b1d1c2c4ccceadc6b3ba86c6e3c9a45467229a23b4e27c86e995774e6a45fe",
    ),
];

struct World {
    _tmp: tempfile::TempDir,
    small: std::path::PathBuf,
    summary: BenchmarkSummary,
    full: std::path::PathBuf,
    full_stats: Vec<SplitStats>,
}

/// The small world generated in full, and the full world's episode files (no rendering).
fn world() -> &'static World {
    static WORLD: OnceLock<World> = OnceLock::new();
    WORLD.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("temp dir");
        let small = tmp.path().join("small");
        let summary = generate(&BenchmarkConfig::small(), &small).expect("small world");
        let full = tmp.path().join("full");
        let full_stats =
            write_episodes(&BenchmarkConfig::default(), &full).expect("full world's episodes");
        World {
            _tmp: tmp,
            small,
            summary,
            full,
            full_stats,
        }
    })
}

fn conn() -> &'static Connectivity {
    static CONN: OnceLock<Connectivity> = OnceLock::new();
    CONN.get_or_init(|| Connectivity::load_bundled().expect("bundled graphs"))
}

fn sha256(path: &Path) -> String {
    hex::encode(Sha256::digest(std::fs::read(path).expect("read file")))
}

fn episodes(dir: &Path, split: Split) -> Vec<Episode> {
    load_r2r(&split_file(dir, split), conn()).expect("R2R file loads and validates")
}

#[test]
fn standard_splits_are_byte_identical_to_the_generator_before_augmentation() {
    let w = world();
    for (dir, expected) in [
        (&w.small, &SMALL_V2_SHA256[..]),
        (&w.full, &FULL_V2_SHA256[..]),
    ] {
        for (file, sha) in expected {
            assert_eq!(
                sha256(&dir.join(file)),
                *sha,
                "{} changed",
                dir.join(file).display()
            );
        }
        assert!(
            split_file(dir, Split::TrainAug).is_file(),
            "no R2R_train_aug.json"
        );
    }
    // Without augmented paths: the same standard files, and no augmented file.
    let tmp = tempfile::tempdir().expect("temp dir");
    let config = BenchmarkConfig {
        aug_paths: 0,
        ..BenchmarkConfig::small()
    };
    write_episodes(&config, tmp.path()).expect("episodes");
    for (file, sha) in &SMALL_V2_SHA256[..3] {
        assert_eq!(sha256(&tmp.path().join(file)), *sha, "{file}");
    }
    assert!(!split_file(tmp.path(), Split::TrainAug).exists());
    assert!(!tmp.path().join(FEATURES_FILE).exists());
}

/// (scan, start, goal) of every episode.
fn pairs(eps: &[Episode]) -> HashSet<(String, String, String)> {
    eps.iter()
        .map(|e| {
            (
                e.scan.clone(),
                e.start().to_string(),
                e.goal().unwrap_or("").to_string(),
            )
        })
        .collect()
}

fn r2r_train_scans() -> HashSet<String> {
    let text = read_maybe_gz(&repo_data_dir().join("r2r/R2R_train.json")).expect("R2R train");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    v.as_array()
        .expect("array")
        .iter()
        .filter_map(|e| e["scan"].as_str().map(String::from))
        .collect()
}

#[test]
fn augmented_paths_lie_in_training_scans_and_repeat_no_standard_path() {
    let w = world();
    let train_scans = r2r_train_scans();
    for (dir, wanted) in [(&w.small, SMALL_AUG_PATHS), (&w.full, DEFAULT_AUG_PATHS)] {
        let aug = episodes(dir, Split::TrainAug);
        let train = episodes(dir, Split::Train);
        let seen = episodes(dir, Split::ValSeen);
        let unseen = episodes(dir, Split::ValUnseen);
        let paths: BTreeSet<i64> = aug.iter().map(|e| e.path_id).collect();
        assert_eq!(paths.len(), wanted, "{}: augmented paths", dir.display());
        assert_eq!(aug.len(), 3 * wanted);
        let unseen_scans: HashSet<&str> = unseen.iter().map(|e| e.scan.as_str()).collect();
        let aug_scans: HashSet<&str> = aug.iter().map(|e| e.scan.as_str()).collect();
        for s in &aug_scans {
            assert!(train_scans.contains(*s), "{s} is not an R2R training scan");
            assert!(!unseen_scans.contains(s), "{s} is a val_unseen scan");
        }
        // spread over the training houses, not piled into a few
        let train_houses: HashSet<&str> = train.iter().map(|e| e.scan.as_str()).collect();
        assert_eq!(aug_scans.len(), train_houses.len(), "{}", dir.display());
        let aug_pairs = pairs(&aug);
        for (name, other) in [
            ("train", &train),
            ("val_seen", &seen),
            ("val_unseen", &unseen),
        ] {
            assert!(
                aug_pairs.is_disjoint(&pairs(other)),
                "an augmented path repeats a {name} start-goal pair"
            );
            let sequences: HashSet<(&str, &[String])> = other
                .iter()
                .map(|e| (e.scan.as_str(), e.path.as_slice()))
                .collect();
            assert!(
                aug.iter()
                    .all(|e| !sequences.contains(&(e.scan.as_str(), e.path.as_slice()))),
                "an augmented path repeats a {name} path"
            );
        }
        let train_ids: HashSet<&str> = train.iter().map(|e| e.instr_id.as_str()).collect();
        assert!(aug.iter().all(|e| !train_ids.contains(e.instr_id.as_str())));
        for e in aug.iter().step_by(11) {
            let g = conn().get(&e.scan).expect("scan");
            let idx = e.path_indices(g).expect("indices");
            assert!((4..=7).contains(&(idx.len() - 1)), "{}", e.instr_id);
            // a shortest path
            let len: f64 = idx
                .windows(2)
                .map(|p| g.edge_length(p[0], p[1]).expect("edge"))
                .sum();
            assert!((5.0..=20.0).contains(&len), "{}: {len} m", e.instr_id);
            assert!((len - g.distance(idx[0], idx[idx.len() - 1])).abs() < 1e-6);
        }
    }
}

#[test]
fn augmented_file_has_the_grammar_and_the_counting_share_of_the_training_split() {
    let w = world();
    let s = &w.summary;
    // The full world: counting paths at the usual share (counting_share of the paths) and a
    // share of history-dependent instructions like the training split's.
    let stat = |name: &str| {
        w.full_stats
            .iter()
            .find(|x| x.split == name)
            .expect("statistics")
    };
    let (aug, train) = (stat("train_aug"), stat("train"));
    assert_eq!(aug.paths, DEFAULT_AUG_PATHS);
    assert_eq!(aug.r2r_paths, 0);
    let share = s.config.counting_share;
    assert_eq!(
        aug.counting_paths,
        (DEFAULT_AUG_PATHS as f64 * share).round() as usize
    );
    assert!(
        (aug.memory_share - train.memory_share).abs() < 0.05,
        "memory share {} (train {})",
        aug.memory_share,
        train.memory_share
    );
    // The small world runs out of counting start-goal pairs (see SMALL_AUG_PATHS) but has some.
    let small = s.split("train_aug").expect("train_aug statistics");
    assert_eq!(small.paths, SMALL_AUG_PATHS);
    assert!(small.counting_paths > 0);
    assert!(small.counting_paths <= (SMALL_AUG_PATHS as f64 * share).round() as usize);
    // the memory ids are augmented episodes that use counting words
    let ids = s.memory_ids("train_aug");
    assert_eq!(ids.len(), small.memory_instructions);
    let eps = episodes(&w.small, Split::TrainAug);
    let by_id: std::collections::HashMap<&str, &Episode> =
        eps.iter().map(|e| (e.instr_id.as_str(), e)).collect();
    for id in &ids {
        let t = by_id
            .get(id)
            .expect("memory id is an episode")
            .instruction
            .to_lowercase();
        assert!(
            ["second", "third", "fourth", "next one"]
                .iter()
                .any(|k| t.contains(k)),
            "{id}: {t}"
        );
    }
    // the same grammar: the words are the standard splits' (or whole BERT tokens)
    let vocab_text =
        read_maybe_gz(&repo_data_dir().join("r2r/bert-base-uncased-vocab.txt")).expect("vocab");
    let vocab: HashSet<&str> = vocab_text.lines().collect();
    assert!(s.aug_new_words.iter().all(|w| vocab.contains(w.as_str())));
    // The full world's augmented file speaks the standard splits' vocabulary (the small
    // world's adds words of the grammar its few standard paths did not happen to use).
    let vocabulary = |dir: &Path, splits: &[Split]| -> BTreeSet<String> {
        splits
            .iter()
            .flat_map(|sp| episodes(dir, *sp))
            .flat_map(|e| vln_env::benchmark::stats::words(&e.instruction).collect::<Vec<_>>())
            .collect()
    };
    let standard = vocabulary(&w.full, &Split::ALL);
    let new: Vec<String> = vocabulary(&w.full, &[Split::TrainAug])
        .difference(&standard)
        .cloned()
        .collect();
    eprintln!(
        "full world: {} standard words, augmented adds {new:?}",
        standard.len()
    );
    assert!(
        new.is_empty(),
        "words outside the standard vocabulary: {new:?}"
    );
    assert!(new.iter().all(|w| vocab.contains(w.as_str())));
    // three phrasings per path, like the other splits
    let mut per_path = std::collections::BTreeMap::<i64, usize>::new();
    for e in &eps {
        *per_path.entry(e.path_id).or_default() += 1;
    }
    assert!(per_path.values().all(|&n| n == 3));
    assert!(per_path.keys().all(|&id| id >= 4_000_000));
}
