//! Which scans and paths go into which split.
//!
//! - `train`: the scans of the real `R2R_train.json`; its paths are the real R2R training paths
//!   that fit the benchmark's limits (4 to 7 hops, 5 to 20 m), topped up with sampled shortest
//!   paths where a scan subset has too few.
//! - `val_seen`: the same scans, new paths: the real `R2R_val_seen.json` paths that fit and do
//!   not repeat a training start-goal pair, topped up with sampled ones.
//! - `val_unseen`: the Matterport3D scans in neither R2R file (never used for training), with
//!   sampled shortest paths.
//!
//! - `train_aug`: augmented training data (the counterpart of R2R's speaker-generated
//!   augmented paths): sampled shortest paths in the training scans only, planned after the
//!   three standard splits so that they repeat none of their start-goal pairs and leave them
//!   byte-identical.
//!
//! A share of every split (`counting_share`) is drawn from sampled paths that admit a counting
//! clause, so the history-dependent instructions are not left to chance.

use std::collections::{BTreeMap, HashSet};

use super::language::PathFacts;
use super::layout::SceneLayout;
use super::rng::SplitMix64;
use crate::graph::ScanGraph;

/// Fewest hops of a benchmark path.
pub const MIN_HOPS: usize = 4;
/// Most hops of a benchmark path.
pub const MAX_HOPS: usize = 7;
/// Shortest benchmark path, metres.
pub const MIN_LENGTH: f64 = 5.0;
/// Longest benchmark path, metres.
pub const MAX_LENGTH: f64 = 20.0;

/// A benchmark split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Split {
    /// Training episodes.
    Train,
    /// Validation on the training scans, new paths.
    ValSeen,
    /// Validation on scans never used for training.
    ValUnseen,
    /// Augmented training paths in the training scans (`R2R_train_aug.json`); not one of the
    /// standard splits of [`Split::ALL`].
    TrainAug,
}

impl Split {
    /// The three standard splits (R2R's train / val_seen / val_unseen).
    pub const ALL: [Split; 3] = [Split::Train, Split::ValSeen, Split::ValUnseen];

    /// The standard splits and the augmented training file.
    pub const WITH_AUGMENTED: [Split; 4] = [
        Split::Train,
        Split::ValSeen,
        Split::ValUnseen,
        Split::TrainAug,
    ];

    /// Its name, as in `R2R_<name>.json`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::ValSeen => "val_seen",
            Split::ValUnseen => "val_unseen",
            Split::TrainAug => "train_aug",
        }
    }

    /// The split called `name` (`train_aug` included).
    pub fn from_name(name: &str) -> Option<Split> {
        Split::WITH_AUGMENTED.into_iter().find(|s| s.name() == name)
    }

    /// First path id of the sampled paths of this split (real R2R ids are far below).
    pub fn sampled_id_base(self) -> i64 {
        match self {
            Split::Train => 1_000_000,
            Split::ValSeen => 2_000_000,
            Split::ValUnseen => 3_000_000,
            Split::TrainAug => 4_000_000,
        }
    }
}

/// Where a benchmark path came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathOrigin {
    /// A real R2R path (its `path_id` and `heading` are kept).
    R2r,
    /// A sampled shortest path.
    Sampled,
    /// A sampled shortest path chosen because it admits a counting clause.
    Counting,
}

/// A path of the benchmark, before instructions.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedPath {
    /// The path id.
    pub path_id: i64,
    /// Scan id.
    pub scan: String,
    /// Viewpoint indices in the scan graph.
    pub path: Vec<usize>,
    /// Initial absolute heading, radians.
    pub heading: f64,
    /// Where it came from.
    pub origin: PathOrigin,
}

/// Sum of the edge lengths along `path` (infinite if it is not a walk on the graph).
pub fn path_length(graph: &ScanGraph, path: &[usize]) -> f64 {
    path.windows(2)
        .map(|w| graph.edge_length(w[0], w[1]).unwrap_or(f64::INFINITY))
        .sum()
}

/// Whether `path` is within the benchmark's hop and length limits.
pub fn fits(graph: &ScanGraph, path: &[usize]) -> bool {
    let hops = path.len().saturating_sub(1);
    let len = path_length(graph, path);
    (MIN_HOPS..=MAX_HOPS).contains(&hops) && (MIN_LENGTH..=MAX_LENGTH).contains(&len)
}

/// A random shortest path within the limits, with a random heading (None after `tries`).
pub fn sample_path(
    graph: &ScanGraph,
    rng: &mut SplitMix64,
    tries: usize,
) -> Option<(Vec<usize>, f64)> {
    let n = graph.len();
    if n < 2 {
        return None;
    }
    for _ in 0..tries {
        let a = rng.below(n);
        let b = rng.below(n);
        let d = graph.distance(a, b);
        if !(MIN_LENGTH..=MAX_LENGTH).contains(&d) {
            continue;
        }
        if let Some(p) = graph.shortest_path(a, b) {
            if fits(graph, &p) {
                return Some((p, rng.range(0.0, std::f64::consts::TAU)));
            }
        }
    }
    None
}

/// A real R2R path mapped onto a loaded graph.
#[derive(Debug, Clone)]
pub struct SourcePath {
    /// Its R2R path id.
    pub path_id: i64,
    /// Scan id.
    pub scan: String,
    /// Viewpoint indices.
    pub path: Vec<usize>,
    /// Initial heading.
    pub heading: f64,
}

/// What the planner needs of one scan.
pub struct ScanContext<'a> {
    /// Scan id.
    pub scan: &'a str,
    /// Its graph.
    pub graph: &'a ScanGraph,
    /// Its layout.
    pub layout: &'a SceneLayout,
}

/// Path counts asked of the planner.
#[derive(Debug, Clone, Copy)]
pub struct PlanSizes {
    /// Paths wanted in this split.
    pub paths: usize,
    /// Share of them drawn as counting paths.
    pub counting_share: f64,
}

/// Plans the paths of one split over `scans`: up to `sizes.paths`, first the `counting_share`
/// drawn as counting paths, then the real ones (`real`, shuffled), then sampled ones.
/// Start-goal pairs in `exclude` (scan, start, goal) are skipped, and the chosen ones added.
pub fn plan_split(
    split: Split,
    scans: &[ScanContext<'_>],
    real: &[SourcePath],
    sizes: PlanSizes,
    exclude: &mut HashSet<(String, usize, usize)>,
    seed: u64,
) -> Vec<PlannedPath> {
    let mut rng = SplitMix64::for_tag(seed, &format!("plan/{}", split.name()));
    let mut out = Vec::new();
    let mut next_id = split.sampled_id_base();
    if scans.is_empty() || sizes.paths == 0 {
        return out;
    }
    let by_scan: BTreeMap<&str, &ScanContext<'_>> = scans.iter().map(|s| (s.scan, s)).collect();
    let weights: Vec<f64> = scans.iter().map(|s| s.graph.len() as f64).collect();

    let counting = ((sizes.paths as f64) * sizes.counting_share).round() as usize;
    let mut attempts = 0;
    while out.len() < counting && attempts < counting * 60 {
        attempts += 1;
        let Some(k) = rng.weighted(&weights) else {
            break;
        };
        let ctx = &scans[k];
        let Some((path, heading)) = sample_path(ctx.graph, &mut rng, 50) else {
            continue;
        };
        let key = (ctx.scan.to_string(), path[0], path[path.len() - 1]);
        if exclude.contains(&key) {
            continue;
        }
        if !PathFacts::new(ctx.graph, ctx.layout, &path, heading).has_counting() {
            continue;
        }
        exclude.insert(key);
        out.push(PlannedPath {
            path_id: next_id,
            scan: ctx.scan.to_string(),
            path,
            heading,
            origin: PathOrigin::Counting,
        });
        next_id += 1;
    }

    let mut real: Vec<&SourcePath> = real
        .iter()
        .filter(|p| {
            by_scan
                .get(p.scan.as_str())
                .is_some_and(|c| fits(c.graph, &p.path))
        })
        .collect();
    rng.shuffle(&mut real);
    for p in real {
        if out.len() >= sizes.paths {
            break;
        }
        let key = (p.scan.clone(), p.path[0], p.path[p.path.len() - 1]);
        if exclude.contains(&key) {
            continue;
        }
        exclude.insert(key);
        out.push(PlannedPath {
            path_id: p.path_id,
            scan: p.scan.clone(),
            path: p.path.clone(),
            heading: p.heading,
            origin: PathOrigin::R2r,
        });
    }

    let mut attempts = 0;
    while out.len() < sizes.paths && attempts < sizes.paths * 20 {
        attempts += 1;
        let Some(k) = rng.weighted(&weights) else {
            break;
        };
        let ctx = &scans[k];
        let Some((path, heading)) = sample_path(ctx.graph, &mut rng, 50) else {
            continue;
        };
        let key = (ctx.scan.to_string(), path[0], path[path.len() - 1]);
        if !exclude.insert(key) {
            continue;
        }
        out.push(PlannedPath {
            path_id: next_id,
            scan: ctx.scan.to_string(),
            path,
            heading,
            origin: PathOrigin::Sampled,
        });
        next_id += 1;
    }
    out.sort_by(|a, b| (&a.scan, a.path_id).cmp(&(&b.scan, b.path_id)));
    out
}
