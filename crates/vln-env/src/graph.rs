//! Matterport3D navigation graphs: loading `<scan>_connectivity.json`, shortest paths, angles.
//!
//! # Shortest paths: lazy, one Dijkstra per source, cached
//!
//! Each [`ScanGraph`] keeps one [`OnceLock`] per viewpoint. The first query that needs distances
//! from (or paths towards) viewpoint `s` runs one Dijkstra from `s` and caches the row: an `f64`
//! distance to every viewpoint and the parent of every viewpoint in the shortest-path tree rooted
//! at `s` (which, the graph being undirected, is each viewpoint's next hop *towards* `s`).
//!
//! Measured with `cargo bench -p vln-env --bench env -- --warm-up-time 1 --measurement-time 3`
//! on the 90 bundled scans (10,567 viewpoints, 21,468 edges, the largest scan 348 viewpoints),
//! on a shared 2-core machine (medians of two runs): loading the graphs alone takes 60-90 ms;
//! filling every row (the all-pairs table: 1,703,207 entries, 19.5 MiB at 12 bytes an entry)
//! costs another 90-105 ms on one core (166-188 ms for load + all-pairs). Lazy rows win: an
//! evaluation or a training run touches only the goals of its episodes (scoring 10,000 val_seen
//! trajectories from cold takes 74-94 ms, rows included, against 14-20 ms warm), tools that never
//! ask for a distance pay nothing, and the memory held grows with the goals used rather than with
//! the square of the scan size.
//! [`ScanGraph::precompute_all`] fills every row for callers that want all-pairs up front.
//! The per-row cells make `ScanGraph` `Send + Sync`: concurrent queries compute a row at most once.

use std::cmp::Ordering;
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::f64::consts::PI;
use std::path::Path;
use std::sync::OnceLock;

use serde::Deserialize;

use crate::data::{bundled_connectivity_dir, read_maybe_gz};
use crate::error::{EnvError, Result};

/// One included viewpoint (panorama location) of a scan.
#[derive(Debug, Clone, PartialEq)]
pub struct Viewpoint {
    /// The Matterport3D `image_id`.
    pub id: String,
    /// Camera position in metres (the pose's translation, indices 3, 7, 11).
    pub position: [f64; 3],
    /// Camera height above the floor in metres (the file's `height`, 0 when absent).
    pub height: f64,
}

/// One entry of a connectivity file.
#[derive(Debug, Deserialize)]
struct RawNode {
    image_id: String,
    pose: Vec<f64>,
    included: bool,
    unobstructed: Vec<bool>,
    #[serde(default)]
    height: Option<f64>,
}

const NO_PARENT: u32 = u32::MAX;

/// The largest coordinate a viewpoint may have, in metres. Real scans span tens of metres;
/// the bound keeps every edge length and every sum of edge lengths finite (a connectivity
/// file with coordinates near `f64::MAX` made edges of infinite length, so viewpoints joined
/// by an edge were "unreachable"; found by the `loaders` fuzz target).
pub const MAX_COORDINATE: f64 = 1e9;

/// Shortest-path tree rooted at one source viewpoint.
#[derive(Debug)]
struct SourceRow {
    dist: Vec<f64>,
    /// `parent[v]`: the neighbour of `v` one step closer to the source (NO_PARENT at the source
    /// and for unreachable viewpoints).
    parent: Vec<u32>,
}

/// The navigation graph of one scan: included viewpoints and undirected edges.
#[derive(Debug)]
pub struct ScanGraph {
    scan: String,
    viewpoints: Vec<Viewpoint>,
    index: HashMap<String, usize>,
    /// Sorted by neighbour index.
    adjacency: Vec<Vec<(usize, f64)>>,
    rows: Vec<OnceLock<SourceRow>>,
}

impl ScanGraph {
    /// Parses a Matterport3D `<scan>_connectivity.json` document.
    ///
    /// Only `included` viewpoints are kept; `i` and `j` are joined by an undirected edge when
    /// both are included and either lists the other as `unobstructed`; the edge weight is the
    /// 3-D Euclidean distance between the two positions.
    pub fn from_connectivity_json(scan: &str, json: &str) -> Result<Self> {
        let raw: Vec<RawNode> = serde_json::from_str(json).map_err(|source| EnvError::Json {
            what: format!("connectivity of scan '{scan}'"),
            source,
        })?;
        let graph_err = |message: String| EnvError::Graph {
            scan: scan.to_string(),
            message,
        };
        let n_raw = raw.len();
        let mut raw_to_idx = vec![usize::MAX; n_raw];
        let mut viewpoints = Vec::new();
        let mut index = HashMap::new();
        for (r, node) in raw.iter().enumerate() {
            if node.unobstructed.len() != n_raw {
                return Err(graph_err(format!(
                    "viewpoint '{}': 'unobstructed' has {} entries, expected {n_raw} (one per viewpoint)",
                    node.image_id,
                    node.unobstructed.len()
                )));
            }
            if node.pose.len() != 16 {
                return Err(graph_err(format!(
                    "viewpoint '{}': 'pose' has {} entries, expected 16 (4x4 row-major)",
                    node.image_id,
                    node.pose.len()
                )));
            }
            if !node.included {
                continue;
            }
            let position = [node.pose[3], node.pose[7], node.pose[11]];
            if position.iter().any(|c| c.abs() > MAX_COORDINATE) {
                return Err(graph_err(format!(
                    "viewpoint '{}': position {position:?} is more than {MAX_COORDINATE:e} m from \
                     the origin (the edge lengths and path sums would overflow)",
                    node.image_id
                )));
            }
            let i = viewpoints.len();
            if index.insert(node.image_id.clone(), i).is_some() {
                return Err(graph_err(format!(
                    "viewpoint '{}' appears twice",
                    node.image_id
                )));
            }
            raw_to_idx[r] = i;
            viewpoints.push(Viewpoint {
                id: node.image_id.clone(),
                position,
                height: node.height.unwrap_or(0.0),
            });
        }
        let n = viewpoints.len();
        let mut adjacency: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
        for (r, node) in raw.iter().enumerate() {
            let a = raw_to_idx[r];
            if a == usize::MAX {
                continue;
            }
            for (s, &open) in node.unobstructed.iter().enumerate() {
                let b = raw_to_idx[s];
                if !open || b == usize::MAX || b == a {
                    continue;
                }
                let d = euclid(viewpoints[a].position, viewpoints[b].position);
                adjacency[a].push((b, d));
                adjacency[b].push((a, d));
            }
        }
        for list in &mut adjacency {
            list.sort_by_key(|&(j, _)| j);
            list.dedup_by_key(|&mut (j, _)| j);
        }
        Ok(ScanGraph {
            scan: scan.to_string(),
            viewpoints,
            index,
            adjacency,
            rows: (0..n).map(|_| OnceLock::new()).collect(),
        })
    }

    /// The same graph under another scan id: what a re-laid house (the benchmark's
    /// [`relayout`](crate::benchmark::relayout_scan_id)) walks on. Shortest-path rows are
    /// computed afresh.
    pub fn renamed(&self, scan: &str) -> ScanGraph {
        ScanGraph {
            scan: scan.to_string(),
            viewpoints: self.viewpoints.clone(),
            index: self.index.clone(),
            adjacency: self.adjacency.clone(),
            rows: (0..self.viewpoints.len())
                .map(|_| OnceLock::new())
                .collect(),
        }
    }

    /// The mirror image of the graph under another scan id: every position's x negated, so
    /// every heading `h` becomes `2 pi - h` (left and right swap) while the viewpoints, edges
    /// and edge lengths stay. What a mirrored re-laid house (the benchmark's
    /// [`mirrored_scan_id`](crate::benchmark::mirrored_scan_id)) walks on: a floor plan no
    /// training house has.
    pub fn mirrored(&self, scan: &str) -> ScanGraph {
        let mut g = self.renamed(scan);
        for v in &mut g.viewpoints {
            v.position[0] = -v.position[0];
        }
        g
    }

    /// The scan id.
    pub fn scan(&self) -> &str {
        &self.scan
    }

    /// Number of included viewpoints.
    pub fn len(&self) -> usize {
        self.viewpoints.len()
    }

    /// True when the scan has no included viewpoint.
    pub fn is_empty(&self) -> bool {
        self.viewpoints.is_empty()
    }

    /// Number of undirected edges.
    pub fn edge_count(&self) -> usize {
        self.adjacency.iter().map(Vec::len).sum::<usize>() / 2
    }

    /// The index of a viewpoint id, if it is an included viewpoint of this scan.
    pub fn index_of(&self, viewpoint_id: &str) -> Option<usize> {
        self.index.get(viewpoint_id).copied()
    }

    /// The viewpoint at index `i` (panics if `i >= len()`, an internal index).
    pub fn viewpoint(&self, i: usize) -> &Viewpoint {
        &self.viewpoints[i]
    }

    /// All included viewpoints, in file order.
    pub fn viewpoints(&self) -> &[Viewpoint] {
        &self.viewpoints
    }

    /// The neighbours of `i` as `(index, edge length in metres)`, sorted by index.
    pub fn neighbours(&self, i: usize) -> &[(usize, f64)] {
        &self.adjacency[i]
    }

    /// True when `a` and `b` are joined by an edge.
    pub fn has_edge(&self, a: usize, b: usize) -> bool {
        self.edge_length(a, b).is_some()
    }

    /// The length of the edge `a`-`b`, if there is one.
    pub fn edge_length(&self, a: usize, b: usize) -> Option<f64> {
        let list = self.adjacency.get(a)?;
        list.binary_search_by_key(&b, |&(j, _)| j)
            .ok()
            .map(|k| list[k].1)
    }

    /// Shortest-path distance in metres; `f64::INFINITY` if `b` cannot be reached from `a`.
    pub fn distance(&self, a: usize, b: usize) -> f64 {
        if a == b {
            return 0.0;
        }
        self.row(b).dist[a]
    }

    /// A shortest path from `a` to `b`, both included; `None` if unreachable.
    pub fn shortest_path(&self, a: usize, b: usize) -> Option<Vec<usize>> {
        let row = self.row(b);
        if !row.dist[a].is_finite() {
            return None;
        }
        let mut path = vec![a];
        let mut v = a;
        while v != b {
            v = row.parent[v] as usize;
            path.push(v);
        }
        Some(path)
    }

    /// The first step of a shortest path from `from` to `goal`; `None` if `from == goal` or
    /// `goal` is unreachable.
    pub fn next_hop(&self, from: usize, goal: usize) -> Option<usize> {
        if from == goal {
            return None;
        }
        let p = self.row(goal).parent[from];
        (p != NO_PARENT).then_some(p as usize)
    }

    /// Computes every shortest-path row now (all-pairs), instead of on first use.
    pub fn precompute_all(&self) {
        for s in 0..self.len() {
            self.row(s);
        }
    }

    /// Number of shortest-path rows computed so far.
    pub fn cached_rows(&self) -> usize {
        self.rows.iter().filter(|r| r.get().is_some()).count()
    }

    fn row(&self, source: usize) -> &SourceRow {
        self.rows[source].get_or_init(|| self.dijkstra(source))
    }

    fn dijkstra(&self, source: usize) -> SourceRow {
        let n = self.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut parent = vec![NO_PARENT; n];
        let mut done = vec![false; n];
        let mut heap = BinaryHeap::new();
        dist[source] = 0.0;
        heap.push(HeapItem(0.0, source));
        while let Some(HeapItem(d, v)) = heap.pop() {
            if done[v] {
                continue;
            }
            done[v] = true;
            for &(w, len) in &self.adjacency[v] {
                let nd = d + len;
                if nd < dist[w] {
                    dist[w] = nd;
                    parent[w] = v as u32;
                    heap.push(HeapItem(nd, w));
                }
            }
        }
        SourceRow { dist, parent }
    }
}

/// Min-heap entry ordered by distance, then index (deterministic ties).
#[derive(PartialEq)]
struct HeapItem(f64, usize);
impl Eq for HeapItem {}
impl Ord for HeapItem {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .0
            .total_cmp(&self.0)
            .then_with(|| other.1.cmp(&self.1))
    }
}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

fn euclid(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dx = b[0] - a[0];
    let dy = b[1] - a[1];
    let dz = b[2] - a[2];
    (dx * dx + dy * dy + dz * dz).sqrt()
}

/// Heading and elevation (radians) of the direction from `from` to `to`, in the Matterport3D
/// simulator's convention: heading 0 looks along +y and grows turning toward +x (clockwise seen
/// from above), in `[0, 2pi)`; elevation is the angle above the horizontal plane (up positive).
pub fn heading_elevation(from: [f64; 3], to: [f64; 3]) -> (f64, f64) {
    let dx = to[0] - from[0];
    let dy = to[1] - from[1];
    let dz = to[2] - from[2];
    let mut heading = dx.atan2(dy);
    if heading < 0.0 {
        heading += 2.0 * PI;
    }
    if heading >= 2.0 * PI {
        heading -= 2.0 * PI;
    }
    let elevation = dz.atan2((dx * dx + dy * dy).sqrt());
    (heading, elevation)
}

/// Wraps an angle to `(-pi, pi]`.
pub fn normalize_angle(a: f64) -> f64 {
    if !a.is_finite() {
        return a;
    }
    let two_pi = 2.0 * PI;
    let mut r = a.rem_euclid(two_pi); // [0, 2pi)
    if r > PI {
        r -= two_pi;
    }
    r
}

/// The connectivity graphs of many scans, keyed by scan id.
#[derive(Debug, Default)]
pub struct Connectivity {
    graphs: BTreeMap<String, ScanGraph>,
}

const CONNECTIVITY_SUFFIX: &str = "_connectivity.json";

impl Connectivity {
    /// Loads every `<scan>_connectivity.json` (or `.json.gz`) file in `dir`.
    pub fn load_dir(dir: &Path) -> Result<Self> {
        let entries = std::fs::read_dir(dir).map_err(|e| EnvError::io(dir, e))?;
        let mut scans = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| EnvError::io(dir, e))?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            let stem = name.strip_suffix(".gz").unwrap_or(name);
            if let Some(scan) = stem.strip_suffix(CONNECTIVITY_SUFFIX) {
                scans.push(scan.to_string());
            }
        }
        scans.sort();
        scans.dedup();
        if scans.is_empty() {
            return Err(EnvError::Invalid(format!(
                "{}: no <scan>{CONNECTIVITY_SUFFIX}[.gz] files found",
                dir.display()
            )));
        }
        let refs: Vec<&str> = scans.iter().map(String::as_str).collect();
        Self::load_scans(dir, &refs)
    }

    /// Loads the named scans from `dir` (`<scan>_connectivity.json` or `.json.gz`).
    ///
    /// Files are parsed on all available cores.
    pub fn load_scans(dir: &Path, scans: &[&str]) -> Result<Self> {
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .clamp(1, scans.len().max(1));
        let chunk = scans.len().div_ceil(threads).max(1);
        let results: Vec<Result<Vec<ScanGraph>>> = std::thread::scope(|s| {
            let handles: Vec<_> = scans
                .chunks(chunk)
                .map(|part| {
                    s.spawn(move || {
                        part.iter()
                            .map(|scan| {
                                let path = dir.join(format!("{scan}{CONNECTIVITY_SUFFIX}"));
                                let json = read_maybe_gz(&path)?;
                                ScanGraph::from_connectivity_json(scan, &json)
                            })
                            .collect::<Result<Vec<_>>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(EnvError::Invalid(
                            "a connectivity loader thread panicked".into(),
                        ))
                    })
                })
                .collect()
        });
        let mut graphs = BTreeMap::new();
        for part in results {
            for g in part? {
                graphs.insert(g.scan.clone(), g);
            }
        }
        Ok(Connectivity { graphs })
    }

    /// Loads the 90 Matterport3D graphs bundled with the repository.
    pub fn load_bundled() -> Result<Self> {
        Self::load_dir(&bundled_connectivity_dir())
    }

    /// Builds a connectivity from graphs made elsewhere (tests, synthetic worlds).
    pub fn from_graphs(graphs: impl IntoIterator<Item = ScanGraph>) -> Self {
        Connectivity {
            graphs: graphs.into_iter().map(|g| (g.scan.clone(), g)).collect(),
        }
    }

    /// Adds (or replaces) a graph under its own scan id.
    pub fn insert(&mut self, graph: ScanGraph) {
        self.graphs.insert(graph.scan.clone(), graph);
    }

    /// True when `scan` is loaded.
    pub fn contains(&self, scan: &str) -> bool {
        self.graphs.contains_key(scan)
    }

    /// The graph of `scan`; the error names the unknown scan.
    pub fn get(&self, scan: &str) -> Result<&ScanGraph> {
        self.graphs.get(scan).ok_or_else(|| EnvError::UnknownScan {
            scan: scan.to_string(),
            known: self.graphs.len(),
        })
    }

    /// The loaded scan ids, sorted.
    pub fn scans(&self) -> impl Iterator<Item = &str> {
        self.graphs.keys().map(String::as_str)
    }

    /// The loaded graphs, sorted by scan id.
    pub fn graphs(&self) -> impl Iterator<Item = &ScanGraph> {
        self.graphs.values()
    }

    /// Number of loaded scans.
    pub fn len(&self) -> usize {
        self.graphs.len()
    }

    /// True when no scan is loaded.
    pub fn is_empty(&self) -> bool {
        self.graphs.is_empty()
    }
}

/// Builds a connectivity JSON document from positions and undirected edges (all included).
///
/// Handy for tests and synthetic worlds; the output parses with
/// [`ScanGraph::from_connectivity_json`].
pub fn connectivity_json(ids: &[&str], positions: &[[f64; 3]], edges: &[(usize, usize)]) -> String {
    let n = ids.len();
    let nodes: Vec<serde_json::Value> = (0..n)
        .map(|i| {
            let p = positions[i];
            let mut unob = vec![false; n];
            for &(a, b) in edges {
                if a == i {
                    unob[b] = true;
                }
                if b == i {
                    unob[a] = true;
                }
            }
            serde_json::json!({
                "image_id": ids[i],
                "pose": [1.0, 0.0, 0.0, p[0], 0.0, 1.0, 0.0, p[1], 0.0, 0.0, 1.0, p[2], 0.0, 0.0, 0.0, 1.0],
                "included": true,
                "unobstructed": unob,
                "visible": vec![false; n],
                "height": 1.5,
            })
        })
        .collect();
    serde_json::Value::Array(nodes).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// a(0,0) - b(3,0) - c(3,4), plus a-d(0,10) and an isolated e; d's unobstructed is one-sided.
    fn tiny() -> ScanGraph {
        let json = connectivity_json(
            &["a", "b", "c", "d", "e"],
            &[
                [0.0, 0.0, 0.0],
                [3.0, 0.0, 0.0],
                [3.0, 4.0, 0.0],
                [0.0, 10.0, 0.0],
                [9.0, 9.0, 0.0],
            ],
            &[(0, 1), (1, 2), (0, 3)],
        );
        ScanGraph::from_connectivity_json("tiny", &json).unwrap()
    }

    #[test]
    fn edges_and_distances() {
        let g = tiny();
        assert_eq!(g.len(), 5);
        assert_eq!(g.edge_count(), 3);
        let (a, b, c, d, e) = (0, 1, 2, 3, 4);
        assert!(g.has_edge(a, b) && g.has_edge(b, a) && !g.has_edge(a, c));
        assert_eq!(g.neighbours(a), &[(b, 3.0), (d, 10.0)]);
        // a -> c = 3 + 4 ; c -> d = 4 + 3 + 10
        assert_eq!(g.distance(a, c), 7.0);
        assert_eq!(g.distance(c, d), 17.0);
        assert_eq!(g.distance(d, d), 0.0);
        assert_eq!(g.distance(a, e), f64::INFINITY);
        assert_eq!(g.shortest_path(c, d), Some(vec![c, b, a, d]));
        assert_eq!(g.shortest_path(a, a), Some(vec![a]));
        assert_eq!(g.shortest_path(a, e), None);
        assert_eq!(g.next_hop(c, d), Some(b));
        assert_eq!(g.next_hop(d, d), None);
        assert_eq!(g.next_hop(e, a), None);
        assert_eq!(g.index_of("c"), Some(c));
        assert_eq!(g.index_of("zz"), None);
    }

    #[test]
    fn a_mirrored_graph_swaps_left_and_right_and_keeps_lengths() {
        // a at the origin, b 1 m east (+x), c 2 m north (+y) and 1 m up; a-b, a-c
        let json = connectivity_json(
            &["a", "b", "c"],
            &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 1.0]],
            &[(0, 1), (0, 2)],
        );
        let g = ScanGraph::from_connectivity_json("s", &json).unwrap();
        let m = g.mirrored("s~m1");
        assert_eq!(m.scan(), "s~m1");
        assert_eq!(m.viewpoint(1).position, [-1.0, 0.0, 0.0]);
        assert_eq!(m.viewpoint(2).position, [0.0, 2.0, 1.0]);
        assert_eq!(m.edge_count(), 2);
        assert_eq!(m.edge_length(0, 1), Some(1.0));
        assert!((m.distance(1, 2) - g.distance(1, 2)).abs() < 1e-12);
        // b was at heading pi/2 (to the right of north); mirrored it is at 3 pi / 2 (left)
        let (h, _) = heading_elevation(g.viewpoint(0).position, g.viewpoint(1).position);
        let (hm, _) = heading_elevation(m.viewpoint(0).position, m.viewpoint(1).position);
        assert!((h - PI / 2.0).abs() < 1e-12 && (hm - 3.0 * PI / 2.0).abs() < 1e-12);
        // straight ahead stays straight ahead, and elevations stay
        let (h, e) = heading_elevation(g.viewpoint(0).position, g.viewpoint(2).position);
        let (hm, em) = heading_elevation(m.viewpoint(0).position, m.viewpoint(2).position);
        assert_eq!((h, e), (hm, em));
        // the original is untouched
        assert_eq!(g.viewpoint(1).position, [1.0, 0.0, 0.0]);
    }

    #[test]
    fn excluded_viewpoints_and_one_sided_edges() {
        // b excluded; a lists c as unobstructed but c does not list a: still one edge.
        let json = r#"[
          {"image_id":"a","pose":[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1],"included":true,"unobstructed":[false,true,true],"height":1.5},
          {"image_id":"b","pose":[1,0,0,1, 0,1,0,0, 0,0,1,0, 0,0,0,1],"included":false,"unobstructed":[true,false,false],"height":1.5},
          {"image_id":"c","pose":[1,0,0,0, 0,1,0,2, 0,0,1,1, 0,0,0,1],"included":true,"unobstructed":[false,false,false],"height":1.5}
        ]"#;
        let g = ScanGraph::from_connectivity_json("s", json).unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!(g.index_of("b"), None);
        assert_eq!(g.viewpoint(1).position, [0.0, 2.0, 1.0]);
        assert_eq!(g.edge_count(), 1);
        assert!((g.distance(0, 1) - 5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn malformed_connectivity_names_the_scan() {
        let err = ScanGraph::from_connectivity_json("bad_scan", "[{").unwrap_err();
        assert!(err.to_string().contains("bad_scan"), "{err}");
        let json = r#"[{"image_id":"a","pose":[1,0,0],"included":true,"unobstructed":[false]}]"#;
        let err = ScanGraph::from_connectivity_json("s2", json).unwrap_err();
        assert!(
            err.to_string().contains("'a'") && err.to_string().contains("pose"),
            "{err}"
        );
    }

    #[test]
    fn positions_whose_distances_would_overflow_are_refused() {
        // Found by the loaders fuzz target: an edge of infinite length between two far points.
        let json = connectivity_json(
            &["a", "b"],
            &[[1e300, 0.0, 0.0], [-1e300, 0.0, 0.0]],
            &[(0, 1)],
        );
        let err = ScanGraph::from_connectivity_json("far", json.as_str()).unwrap_err();
        assert!(
            err.to_string().contains("'a'") && err.to_string().contains("position"),
            "{err}"
        );
        // At the bound, edges and paths stay finite.
        let json = connectivity_json(
            &["a", "b", "c"],
            &[
                [MAX_COORDINATE, 0.0, 0.0],
                [-MAX_COORDINATE, 0.0, 0.0],
                [0.0, -MAX_COORDINATE, 0.0],
            ],
            &[(0, 1), (1, 2)],
        );
        let g = ScanGraph::from_connectivity_json("edge", &json).unwrap();
        assert!(g.distance(0, 2).is_finite());
        assert_eq!(g.shortest_path(0, 2), Some(vec![0, 1, 2]));
    }

    #[test]
    fn angles_follow_matterport_convention() {
        let o = [0.0, 0.0, 0.0];
        let close = |x: f64, y: f64| (x - y).abs() < 1e-12;
        let (h, e) = heading_elevation(o, [0.0, 1.0, 0.0]);
        assert!(close(h, 0.0) && close(e, 0.0));
        let (h, _) = heading_elevation(o, [1.0, 0.0, 0.0]);
        assert!(close(h, PI / 2.0));
        let (h, _) = heading_elevation(o, [0.0, -1.0, 0.0]);
        assert!(close(h, PI));
        let (h, _) = heading_elevation(o, [-1.0, 0.0, 0.0]);
        assert!(close(h, 1.5 * PI));
        let (h, e) = heading_elevation(o, [1.0, 1.0, 2f64.sqrt()]);
        assert!(close(h, PI / 4.0) && close(e, PI / 4.0));
        let (_, e) = heading_elevation(o, [0.0, 1.0, -1.0]);
        assert!(close(e, -PI / 4.0));
    }

    #[test]
    fn normalize_angle_range() {
        let close = |x: f64, y: f64| (x - y).abs() < 1e-12;
        assert!(close(normalize_angle(PI), PI));
        assert!(close(normalize_angle(-PI), PI));
        assert!(close(normalize_angle(3.0 * PI / 2.0), -PI / 2.0));
        assert!(close(normalize_angle(-5.0 * PI / 2.0), -PI / 2.0));
        assert!(close(normalize_angle(0.25), 0.25));
        assert!(close(normalize_angle(2.0 * PI + 0.25), 0.25));
    }

    #[test]
    fn unknown_scan_is_named() {
        let conn = Connectivity::from_graphs([tiny()]);
        let err = conn.get("nope").unwrap_err();
        assert!(err.to_string().contains("'nope'"), "{err}");
        assert_eq!(conn.scans().collect::<Vec<_>>(), vec!["tiny"]);
    }

    #[test]
    fn graph_is_send_sync() {
        fn check<T: Send + Sync>() {}
        check::<ScanGraph>();
        check::<Connectivity>();
    }
}
