//! The body of the loaders fuzz target (`fuzz/fuzz_targets/loaders.rs`), a plain function so
//! that its committed corpus replays on stable as an ordinary test (`tests/fuzz_corpus.rs`).

use std::sync::OnceLock;

use crate::episodes::{parse_r2r, parse_r2r_paths};
use crate::graph::{connectivity_json, Connectivity, ScanGraph};

/// The scan the R2R documents of the target are checked against.
pub const SCAN: &str = "fuzzscan";

/// A five-viewpoint scan `a`-`b`-`c`-`d` plus an isolated `e`.
fn world() -> &'static Connectivity {
    static WORLD: OnceLock<Connectivity> = OnceLock::new();
    WORLD.get_or_init(|| {
        let json = connectivity_json(
            &["a", "b", "c", "d", "e"],
            &[
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [2.0, 3.0, 0.0],
                [2.0, 3.0, 4.0],
                [9.0, 9.0, 0.0],
            ],
            &[(0, 1), (1, 2), (2, 3)],
        );
        let graph = ScanGraph::from_connectivity_json(SCAN, &json)
            .unwrap_or_else(|e| panic!("the fuzz world: {e}"));
        Connectivity::from_graphs([graph])
    })
}

/// Arbitrary bytes as a connectivity file and as an R2R file: never a panic; a graph that
/// loads has finite, symmetric edge lengths and shortest paths that are walks on its edges,
/// as long as the distance says; R2R episodes that load are walks of the world's scan.
pub fn loaders(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(graph) = ScanGraph::from_connectivity_json(SCAN, text) {
        check_graph(&graph);
    }
    let _ = parse_r2r_paths("fuzz.json", text);
    if let Ok(episodes) = parse_r2r("fuzz.json", text, world()) {
        let graph = world().get(SCAN).unwrap_or_else(|e| panic!("{e}"));
        for e in &episodes {
            let path = e
                .path_indices(graph)
                .unwrap_or_else(|| panic!("{}: a viewpoint outside the scan", e.instr_id));
            assert!(!path.is_empty(), "{}: empty path", e.instr_id);
            assert!(
                path.windows(2).all(|w| graph.has_edge(w[0], w[1])),
                "{}: not a walk",
                e.instr_id
            );
            assert!(e.heading.is_finite(), "{}: heading", e.instr_id);
        }
    }
}

/// The invariants of a loaded graph, on its first viewpoints (each row is one Dijkstra).
fn check_graph(graph: &ScanGraph) {
    let n = graph.len().min(6);
    for a in 0..graph.len() {
        for &(b, len) in graph.neighbours(a) {
            assert!(
                len.is_finite() && len >= 0.0,
                "edge {a}-{b} has length {len}"
            );
            assert_eq!(graph.edge_length(b, a), Some(len), "edge {a}-{b} one-sided");
        }
    }
    for a in 0..n {
        for b in 0..n {
            let d = graph.distance(a, b);
            match graph.shortest_path(a, b) {
                None => assert!(d.is_infinite(), "{a}->{b}: no path at distance {d}"),
                Some(p) => {
                    assert_eq!(
                        (p.first(), p.last()),
                        (Some(&a), Some(&b)),
                        "{a}->{b}: {p:?}"
                    );
                    let mut walked = 0.0;
                    for w in p.windows(2) {
                        let len = graph.edge_length(w[0], w[1]);
                        walked += len.unwrap_or_else(|| panic!("{a}->{b}: {p:?} leaves the edges"));
                    }
                    assert!(
                        (walked - d).abs() <= 1e-9 * d.max(1.0),
                        "{a}->{b}: walked {walked}, distance {d}"
                    );
                }
            }
            if a != b && d.is_finite() {
                let hop = graph.next_hop(a, b);
                assert!(
                    hop.is_some_and(|h| graph.has_edge(a, h)),
                    "{a}->{b}: next hop {hop:?}"
                );
            }
        }
    }
}
