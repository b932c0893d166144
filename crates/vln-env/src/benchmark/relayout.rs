//! Re-laid houses: the training scans' graphs with new semantics.
//!
//! What a model trained on the benchmark knows of a training house includes its layout: which
//! rooms, objects and doors lie in which direction from where. It walks a seen house partly from
//! that memory, which no unseen house rewards. A re-laid house keeps a training scan's graph
//! (the same viewpoints and edges) and lays everything else afresh: floors and rooms with new
//! types, objects, doors, decor and sensor noise, all drawn under the scan id `<scan>~<k>`
//! (the layout, render and instruction streams are tagged by scan id), with new paths and
//! instructions grounded in the new layout. Training on them adds houses the model cannot know
//! by heart, and touches no unseen scan.
//!
//! [`write_relayout`] writes variant `k` beside a world's standard files:
//! `R2R_train_relayout<k>.json` and `features.train_relayout<k>.f16.store`. Loaders register the
//! renamed graphs with [`add_relayout_graphs`].

use std::path::{Path, PathBuf};

use super::layout::SceneLayout;
use super::splits::{plan_split, ScanContext, Split};
use super::stats::SplitStats;
use super::write::{io_err, par_map, plan_standard, write_features, write_split, PairSet, Sources};
use super::BenchmarkConfig;
use crate::episodes::write_r2r;
use crate::error::{EnvError, Result};
use crate::graph::{Connectivity, ScanGraph};

/// Joins a scan id and its variant number in a re-laid scan's id.
pub const RELAYOUT_SEPARATOR: char = '~';
/// Path ids of variant `k` start at `RELAYOUT_ID_BASE + k * RELAYOUT_ID_STRIDE`, clear of the
/// standard and augmented splits' ids (below 5 000 000).
pub const RELAYOUT_ID_BASE: i64 = 10_000_000;
/// Path ids reserved per variant.
pub const RELAYOUT_ID_STRIDE: i64 = 1_000_000;
/// The largest variant number.
pub const MAX_RELAYOUT: u32 = 999;

/// The scan id of variant `variant` of `scan`: `<scan>~<variant>`.
pub fn relayout_scan_id(scan: &str, variant: u32) -> String {
    format!("{scan}{RELAYOUT_SEPARATOR}{variant}")
}

/// The base scan and variant of a re-laid scan id (`<scan>~<k>`, `k` in 1..=999); `None` for
/// any other id.
pub fn relayout_base(id: &str) -> Option<(&str, u32)> {
    let (base, k) = id.rsplit_once(RELAYOUT_SEPARATOR)?;
    if base.is_empty() || k.is_empty() || !k.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let k: u32 = k.parse().ok()?;
    (1..=MAX_RELAYOUT).contains(&k).then_some((base, k))
}

/// The split name of variant `variant`'s R2R file: `train_relayout<k>` (trained on with
/// `--train-files train,train_relayout<k>`).
pub fn relayout_file(variant: u32) -> String {
    format!("train_relayout{variant}")
}

/// The feature store that goes with the extra training file `R2R_<name>.json` in `dir`:
/// `features.<name>.f16.store`.
pub fn relayout_store(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("features.{name}.f16.store"))
}

/// Adds to `conn` the graph of every re-laid scan id in `scans` whose base scan is loaded (a
/// renamed copy); ids already loaded, and any other id, are left alone (a loader then names
/// an unknown one). Returns how many were added.
pub fn add_relayout_graphs<'a>(
    conn: &mut Connectivity,
    scans: impl IntoIterator<Item = &'a str>,
) -> usize {
    let mut added = 0;
    for id in scans {
        if conn.contains(id) {
            continue;
        }
        let Some((base, _)) = relayout_base(id) else {
            continue;
        };
        let Ok(graph) = conn.get(base) else {
            continue;
        };
        let renamed = graph.renamed(id);
        conn.insert(renamed);
        added += 1;
    }
    added
}

/// What [`write_relayout`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Relayout {
    /// The variant number.
    pub variant: u32,
    /// The R2R file.
    pub file: PathBuf,
    /// The feature store.
    pub store: PathBuf,
    /// The re-laid scans, in store order.
    pub scans: Vec<String>,
    /// Viewpoints rendered.
    pub viewpoints: usize,
    /// Rooms laid in all re-laid scans.
    pub rooms: usize,
    /// Objects laid.
    pub objects: usize,
    /// Doors laid.
    pub doors: usize,
    /// The file's statistics (its `split` is the file's name).
    pub stats: SplitStats,
}

/// Writes variant `variant` (1..=999) of the re-laid training houses of `config`'s world into
/// `dir` under the split name `name` ([`relayout_file`] for training files; a held-out variant
/// picks checkpoints under a name such as `val_relayout`): `paths` new paths (3 instructions
/// each, the generator's full grammar and counting share) in `R2R_<name>.json`, and the re-laid
/// scans' features in `features.<name>.f16.store`.
///
/// Only R2R's training scans are re-laid (never an unseen one), and no path joins the start
/// and goal of a standard split's path in its base scan. The standard files are not touched:
/// a standard split's name is refused.
pub fn write_relayout(
    config: &BenchmarkConfig,
    variant: u32,
    paths: usize,
    name: &str,
    dir: &Path,
) -> Result<Relayout> {
    let plain = !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
    if !plain || Split::ALL.iter().any(|s| s.name() == name) || name == Split::TrainAug.name() {
        return Err(EnvError::Invalid(format!(
            "name: expected a split name of lower-case letters, digits and '_' that is not a \
             standard split's (train, val_seen, val_unseen, train_aug), got {name:?}"
        )));
    }
    if !(1..=MAX_RELAYOUT).contains(&variant) {
        return Err(EnvError::Invalid(format!(
            "variant: expected 1..={MAX_RELAYOUT} (0 is the world's own layout), got {variant}"
        )));
    }
    if paths == 0 || paths as i64 >= RELAYOUT_ID_STRIDE {
        return Err(EnvError::Invalid(format!(
            "paths: expected 1..{RELAYOUT_ID_STRIDE}, got {paths}"
        )));
    }
    let src = Sources::load(config)?;
    let contexts = src.contexts()?;
    let (_, standard) = plan_standard(config, &src, &contexts)?;
    let graphs: Vec<ScanGraph> = src
        .seen(&contexts)
        .iter()
        .map(|c| c.graph.renamed(&relayout_scan_id(c.scan, variant)))
        .collect();
    let layouts: Vec<SceneLayout> = par_map(&graphs, |g| SceneLayout::build(g, config.seed));
    let relaid: Vec<ScanContext<'_>> = graphs
        .iter()
        .zip(&layouts)
        .map(|(graph, layout)| ScanContext {
            scan: graph.scan(),
            graph,
            layout,
        })
        .collect();
    // a standard pair of a base scan is excluded in each of its variants
    let mut exclude: PairSet = standard
        .into_iter()
        .map(|(scan, a, b)| (relayout_scan_id(&scan, variant), a, b))
        .collect();
    let plan_seed = config
        .seed
        .wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(u64::from(variant)));
    let mut planned = plan_split(
        Split::TrainAug,
        &relaid,
        &[],
        config.plan_sizes(paths),
        &mut exclude,
        plan_seed,
    );
    let first_id = RELAYOUT_ID_BASE + i64::from(variant) * RELAYOUT_ID_STRIDE;
    for p in &mut planned {
        p.path_id = first_id + (p.path_id - Split::TrainAug.sampled_id_base());
    }
    let by_scan = relaid
        .iter()
        .map(|c| (c.scan, super::write::copy_context(c)))
        .collect();
    let mut out = write_split(Split::TrainAug, &planned, &by_scan, config);
    out.stats.split = name.to_string();

    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let file = dir.join(format!("R2R_{name}.json"));
    write_r2r(&file, &out.entries)?;
    let store = relayout_store(dir, name);
    let viewpoints = write_features(&store, &relaid, config, config.render_params())?;
    Ok(Relayout {
        variant,
        file,
        store,
        scans: relaid.iter().map(|c| c.scan.to_string()).collect(),
        viewpoints,
        rooms: layouts.iter().map(|l| l.rooms.len()).sum(),
        objects: layouts.iter().map(|l| l.objects.len()).sum(),
        doors: layouts.iter().map(|l| l.doors.len()).sum(),
        stats: out.stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_and_reject_other_forms() {
        assert_eq!(relayout_scan_id("17DRP5sb8fy", 3), "17DRP5sb8fy~3");
        assert_eq!(relayout_base("17DRP5sb8fy~3"), Some(("17DRP5sb8fy", 3)));
        assert_eq!(relayout_base("17DRP5sb8fy~999"), Some(("17DRP5sb8fy", 999)));
        for bad in [
            "17DRP5sb8fy",
            "17DRP5sb8fy~0",
            "17DRP5sb8fy~1000",
            "17DRP5sb8fy~",
            "~2",
            "17DRP5sb8fy~+2",
            "17DRP5sb8fy~2x",
        ] {
            assert_eq!(relayout_base(bad), None, "{bad}");
        }
    }
}
