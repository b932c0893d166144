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
//!
//! A mirrored variant ([`write_mirrored_relayout`], scan ids `<scan>~m<k>`) lays the mirror
//! image of each training graph instead (x negated: left and right swap, lengths stay), so the
//! model also walks floor plans that no training house has, still touching no unseen scan.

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
/// Marks a mirrored variant in a scan id: `<scan>~m<k>`.
pub const MIRROR_MARK: char = 'm';
/// Path ids of mirrored variant `k` start at `MIRROR_ID_BASE + k * RELAYOUT_ID_STRIDE`, above
/// every plain variant's.
pub const MIRROR_ID_BASE: i64 = RELAYOUT_ID_BASE + (MAX_RELAYOUT as i64 + 1) * RELAYOUT_ID_STRIDE;

/// The scan id of variant `variant` of `scan`: `<scan>~<variant>`.
pub fn relayout_scan_id(scan: &str, variant: u32) -> String {
    format!("{scan}{RELAYOUT_SEPARATOR}{variant}")
}

/// The scan id of mirrored variant `variant` of `scan`: `<scan>~m<variant>`.
pub fn mirrored_scan_id(scan: &str, variant: u32) -> String {
    format!("{scan}{RELAYOUT_SEPARATOR}{MIRROR_MARK}{variant}")
}

/// The base scan and variant of a re-laid scan id (`<scan>~<k>`, `k` in 1..=999); `None` for
/// any other id (a mirrored one included: see [`relaid_scan`]).
pub fn relayout_base(id: &str) -> Option<(&str, u32)> {
    relaid_scan(id)
        .filter(|r| !r.mirrored)
        .map(|r| (r.base, r.variant))
}

/// What a re-laid scan id names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RelaidScan<'a> {
    /// The training scan whose graph it is laid on.
    pub base: &'a str,
    /// The variant number, 1..=999.
    pub variant: u32,
    /// Whether the graph is the base's mirror image.
    pub mirrored: bool,
}

/// Parses a plain (`<scan>~<k>`) or mirrored (`<scan>~m<k>`) re-laid scan id, `k` in 1..=999;
/// `None` for any other id.
pub fn relaid_scan(id: &str) -> Option<RelaidScan<'_>> {
    let (base, tail) = id.rsplit_once(RELAYOUT_SEPARATOR)?;
    let (k, mirrored) = match tail.strip_prefix(MIRROR_MARK) {
        Some(k) => (k, true),
        None => (tail, false),
    };
    if base.is_empty() || k.is_empty() || !k.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let variant: u32 = k.parse().ok()?;
    (1..=MAX_RELAYOUT).contains(&variant).then_some(RelaidScan {
        base,
        variant,
        mirrored,
    })
}

/// The split name of variant `variant`'s R2R file: `train_relayout<k>` (trained on with
/// `--train-files train,train_relayout<k>`).
pub fn relayout_file(variant: u32) -> String {
    format!("train_relayout{variant}")
}

/// The split name of mirrored variant `variant`'s R2R file: `train_mirror<k>`.
pub fn mirrored_file(variant: u32) -> String {
    format!("train_mirror{variant}")
}

/// The feature store that goes with the extra training file `R2R_<name>.json` in `dir`:
/// `features.<name>.f16.store`.
pub fn relayout_store(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("features.{name}.f16.store"))
}

/// Adds to `conn` the graph of every re-laid scan id in `scans` whose base scan is loaded (a
/// renamed copy, or the mirror image for a mirrored id); ids already loaded, and any other id,
/// are left alone (a loader then names an unknown one). Returns how many were added.
pub fn add_relayout_graphs<'a>(
    conn: &mut Connectivity,
    scans: impl IntoIterator<Item = &'a str>,
) -> usize {
    let mut added = 0;
    for id in scans {
        if conn.contains(id) {
            continue;
        }
        let Some(relaid) = relaid_scan(id) else {
            continue;
        };
        let Ok(graph) = conn.get(relaid.base) else {
            continue;
        };
        conn.insert(relaid_graph(graph, id, relaid.mirrored));
        added += 1;
    }
    added
}

/// `base` under the re-laid scan id `id`: a renamed copy, or its mirror image.
fn relaid_graph(base: &ScanGraph, id: &str, mirrored: bool) -> ScanGraph {
    if mirrored {
        base.mirrored(id)
    } else {
        base.renamed(id)
    }
}

/// What [`write_relayout`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Relayout {
    /// The variant number.
    pub variant: u32,
    /// Whether the graphs are the training scans' mirror images.
    pub mirrored: bool,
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
    write_relaid(config, variant, paths, name, dir, false)
}

/// As [`write_relayout`], on the mirror images of the training scans' graphs (scan ids
/// `<scan>~m<k>`, path ids from [`MIRROR_ID_BASE`]): floor plans no training house has, laid,
/// walked and described afresh. Mirrored variant `k` is a different house from plain variant `k`.
pub fn write_mirrored_relayout(
    config: &BenchmarkConfig,
    variant: u32,
    paths: usize,
    name: &str,
    dir: &Path,
) -> Result<Relayout> {
    write_relaid(config, variant, paths, name, dir, true)
}

fn write_relaid(
    config: &BenchmarkConfig,
    variant: u32,
    paths: usize,
    name: &str,
    dir: &Path,
    mirrored: bool,
) -> Result<Relayout> {
    let scan_id = |scan: &str| {
        if mirrored {
            mirrored_scan_id(scan, variant)
        } else {
            relayout_scan_id(scan, variant)
        }
    };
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
        .map(|c| relaid_graph(c.graph, &scan_id(c.scan), mirrored))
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
        .map(|(scan, a, b)| (scan_id(&scan), a, b))
        .collect();
    // a mirrored variant plans from its own stream, not plain variant k's
    let stream = u64::from(variant)
        + if mirrored {
            1 + u64::from(MAX_RELAYOUT)
        } else {
            0
        };
    let plan_seed = config
        .seed
        .wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(stream));
    let mut planned = plan_split(
        Split::TrainAug,
        &relaid,
        &[],
        config.plan_sizes(paths),
        &mut exclude,
        plan_seed,
    );
    let id_base = if mirrored {
        MIRROR_ID_BASE
    } else {
        RELAYOUT_ID_BASE
    };
    let first_id = id_base + i64::from(variant) * RELAYOUT_ID_STRIDE;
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
        mirrored,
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
        assert_eq!(mirrored_scan_id("17DRP5sb8fy", 3), "17DRP5sb8fy~m3");
        assert_eq!(
            relayout_base("17DRP5sb8fy~m3"),
            None,
            "a mirrored id is not a plain one"
        );
        assert_eq!(
            relaid_scan("17DRP5sb8fy~m3"),
            Some(RelaidScan {
                base: "17DRP5sb8fy",
                variant: 3,
                mirrored: true
            })
        );
        assert_eq!(
            relaid_scan("17DRP5sb8fy~3").map(|r| r.mirrored),
            Some(false)
        );
        for bad in [
            "17DRP5sb8fy~m",
            "17DRP5sb8fy~m0",
            "17DRP5sb8fy~m1000",
            "17DRP5sb8fy~mm2",
            "~m2",
        ] {
            assert_eq!(relaid_scan(bad), None, "{bad}");
        }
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
