//! The bundled Matterport3D graphs and R2R files load and validate.

use std::collections::HashSet;

use vln_env::data::bundled_r2r_dir;
use vln_env::{candidates, load_r2r, Connectivity};

#[test]
fn all_bundled_graphs_load_with_expected_counts() {
    let conn = Connectivity::load_bundled().unwrap();
    assert_eq!(conn.len(), 90);
    let viewpoints: usize = conn.graphs().map(|g| g.len()).sum();
    let edges: usize = conn.graphs().map(|g| g.edge_count()).sum();
    assert_eq!(viewpoints, 10_567);
    assert_eq!(edges, 21_468);
    // edges are symmetric with equal lengths, and shortest distances never exceed an edge
    for g in conn.graphs() {
        for a in 0..g.len() {
            for &(b, len) in g.neighbours(a) {
                assert!(g.neighbours(b).iter().any(|&(c, l)| c == a && l == len));
                assert!(len > 0.0 && len < 20.0, "{}: edge length {len}", g.scan());
            }
        }
    }
}

#[test]
fn r2r_train_and_val_seen_load_and_validate() {
    let conn = Connectivity::load_bundled().unwrap();
    let dir = bundled_r2r_dir();
    let train = load_r2r(&dir.join("R2R_train.json"), &conn).unwrap();
    assert_eq!(train.len(), 14_039);
    let paths: HashSet<i64> = train.iter().map(|e| e.path_id).collect();
    assert_eq!(paths.len(), 4_675);
    let val = load_r2r(&dir.join("R2R_val_seen.json"), &conn).unwrap();
    assert_eq!(val.len(), 1_021);
    let ids: HashSet<&str> = val.iter().map(|e| e.instr_id.as_str()).collect();
    assert_eq!(ids.len(), val.len());
    let val_train_seen = load_r2r(&dir.join("R2R_val_train_seen.json"), &conn).unwrap();
    assert!(!val_train_seen.is_empty());

    // every reference path is a shortest-ish walk: its length is within 1 cm of the stated
    // distance except for the one known val_seen path whose `distance` field disagrees
    let mut disagree = 0;
    for e in &val {
        let g = conn.get(&e.scan).unwrap();
        let idx = e.path_indices(g).unwrap();
        let walked: f64 = idx
            .windows(2)
            .map(|w| g.neighbours(w[0]).iter().find(|n| n.0 == w[1]).unwrap().1)
            .sum();
        if (walked - e.distance.unwrap()).abs() > 0.01 {
            disagree += 1;
        }
        // the goal is reachable and not farther than the walk
        let l = g.distance(idx[0], *idx.last().unwrap());
        assert!(l <= walked + 1e-9);
        // every step of the path is a candidate of the previous viewpoint
        for w in idx.windows(2) {
            assert!(candidates(g, w[0], e.heading)
                .iter()
                .any(|c| c.viewpoint == w[1]));
        }
    }
    let paths_disagreeing = disagree / 3; // three instructions per path
    assert_eq!(
        paths_disagreeing, 1,
        "paths whose stated distance disagrees with the graph"
    );
}

#[test]
fn shortest_paths_agree_with_floyd_warshall_on_real_scans() {
    let conn = Connectivity::load_bundled().unwrap();
    // a few scans, small to large, against an independent all-pairs computation
    let mut scans: Vec<_> = conn.graphs().collect();
    scans.sort_by_key(|g| g.len());
    let picked = [scans[0], scans[scans.len() / 2], scans[scans.len() - 1]];
    for g in picked {
        let n = g.len();
        let mut fw = vec![f64::INFINITY; n * n];
        for a in 0..n {
            fw[a * n + a] = 0.0;
            for &(b, len) in g.neighbours(a) {
                fw[a * n + b] = len;
            }
        }
        for k in 0..n {
            for i in 0..n {
                let ik = fw[i * n + k];
                if !ik.is_finite() {
                    continue;
                }
                for j in 0..n {
                    let via = ik + fw[k * n + j];
                    if via < fw[i * n + j] {
                        fw[i * n + j] = via;
                    }
                }
            }
        }
        for a in (0..n).step_by(7) {
            for b in 0..n {
                let d = g.distance(a, b);
                let want = fw[a * n + b];
                assert!(
                    (d - want).abs() < 1e-9 || (d.is_infinite() && want.is_infinite()),
                    "{} {a}->{b}: {d} vs {want}",
                    g.scan()
                );
                match g.shortest_path(a, b) {
                    Some(p) => {
                        assert_eq!((p[0], *p.last().unwrap()), (a, b));
                        let len: f64 = p
                            .windows(2)
                            .map(|w| g.edge_length(w[0], w[1]).expect("path steps are edges"))
                            .sum();
                        assert!((len - want).abs() < 1e-9);
                        assert_eq!(g.next_hop(a, b), p.get(1).copied());
                    }
                    None => assert!(want.is_infinite()),
                }
            }
        }
    }
}
