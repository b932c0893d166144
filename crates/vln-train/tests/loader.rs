//! The loader tokenizes and maps episodes on several threads: every episode keeps its own
//! tokens and reference path in file order, and a bad episode is reported as the first one in
//! file order, by split and instruction id.

use std::borrow::Cow;
use std::collections::BTreeMap;

use vln_env::{Connectivity, Episode, FeatureSource};
use vln_train::data::{default_tokenizer, Dataset};

/// Features are never read while loading.
struct NoFeatures;

impl FeatureSource for NoFeatures {
    fn dim(&self) -> usize {
        4
    }
    fn view_features(&self, scan: &str, viewpoint: &str) -> vln_env::Result<Cow<'_, [f32]>> {
        panic!("the loader read features of {scan}/{viewpoint}")
    }
}

/// The bundled graphs and val_seen episodes (2 000+ of them: enough to spread over threads).
fn bundled() -> (Connectivity, Vec<Episode>) {
    let text = vln_env::read_maybe_gz(&vln_env::repo_data_dir().join("r2r/R2R_val_seen.json"))
        .expect("val_seen is bundled");
    let all = Connectivity::load_bundled().expect("the bundled graphs load");
    let episodes = vln_env::parse_r2r("R2R_val_seen.json", &text, &all).expect("val_seen parses");
    (all, episodes)
}

fn load(connectivity: Connectivity, episodes: Vec<Episode>) -> vln_train::error::Result<Dataset> {
    let tok = default_tokenizer(80).expect("vocabulary");
    let splits = BTreeMap::from([("train".to_string(), episodes)]);
    Dataset::from_parts(
        connectivity,
        Box::new(NoFeatures),
        splits,
        BTreeMap::new(),
        &tok,
        "bundled val_seen".into(),
    )
}

#[test]
fn every_episode_keeps_its_own_tokens_and_path_in_file_order() {
    let (all, episodes) = bundled();
    assert!(episodes.len() > 1000);
    // the reference: one episode at a time, on this thread
    let tok = default_tokenizer(80).expect("vocabulary");
    let expected: Vec<(String, Vec<u32>, Vec<usize>)> = episodes
        .iter()
        .map(|e| {
            let graph = all.get(&e.scan).expect("graph");
            (
                e.instr_id.clone(),
                tok.encode(&e.instruction).expect("tokens").ids,
                e.path_indices(graph).expect("path"),
            )
        })
        .collect();
    let data = load(all, episodes).expect("loads");
    let got = &data.splits["train"];
    assert_eq!(got.len(), expected.len());
    for (e, (id, tokens, path)) in got.iter().zip(&expected) {
        assert_eq!(&e.episode.instr_id, id);
        assert_eq!(&e.tokens, tokens, "{id}");
        assert_eq!(&e.reference, path, "{id}");
    }
}

#[test]
fn the_first_bad_episode_in_file_order_is_reported() {
    let (all, mut episodes) = bundled();
    let n = episodes.len();
    // two bad episodes far apart: the earlier one is named, whichever thread meets it last
    episodes[n - 5].path[1] = "no-such-viewpoint".into();
    episodes[n / 3].path[1] = "no-such-viewpoint".into();
    let first = episodes[n / 3].instr_id.clone();
    let err = load(all, episodes)
        .expect_err("a bad viewpoint")
        .to_string();
    assert!(
        err.contains(&format!(
            "train: episode {first}: a path viewpoint is not in scan"
        )),
        "{err}"
    );
}

#[test]
fn an_episode_without_a_goal_is_refused_by_id() {
    let (all, mut episodes) = bundled();
    let one = episodes.len() / 2;
    episodes[one].path.truncate(1);
    let id = episodes[one].instr_id.clone();
    let err = load(all, episodes).expect_err("no goal").to_string();
    assert!(
        err.contains(&format!("train: episode {id} has no goal")),
        "{err}"
    );
}
