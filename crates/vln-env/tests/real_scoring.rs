//! Scoring on the real R2R val_seen split.

use vln_env::data::bundled_r2r_dir;
use vln_env::submission::ground_truth_submission;
use vln_env::{
    load_r2r, read_submission, score_submission, write_submission, Connectivity, TrajectoryEntry,
};

#[test]
fn ground_truth_of_val_seen_scores_perfectly() {
    let conn = Connectivity::load_bundled().unwrap();
    let eps = load_r2r(&bundled_r2r_dir().join("R2R_val_seen.json"), &conn).unwrap();
    let gt = ground_truth_submission(&eps);
    // through the file format too
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("gt.json");
    write_submission(&file, &gt).unwrap();
    let subs = read_submission(&file).unwrap();
    let (summary, per) = score_submission(&eps, &conn, &subs).unwrap();
    assert_eq!(summary.episodes, 1_021);
    assert_eq!(summary.sr, 1.0);
    assert_eq!(summary.osr, 1.0);
    assert_eq!(summary.ne, 0.0);
    assert_eq!(summary.ndtw, 1.0);
    assert_eq!(summary.sdtw, 1.0);
    assert!((summary.spl - 1.0).abs() < 1e-12, "SPL {}", summary.spl);
    // TL of the reference paths is the graph length of each path (not the file's `distance`)
    for ((id, s), e) in per.iter().zip(&eps) {
        assert_eq!(id, &e.instr_id);
        let g = conn.get(&e.scan).unwrap();
        let idx = e.path_indices(g).unwrap();
        let len: f64 = idx.windows(2).map(|w| g.distance(w[0], w[1])).sum();
        assert!((s.tl - len).abs() < 1e-9);
    }
}

#[test]
fn staying_at_the_start_fails_every_far_episode() {
    let conn = Connectivity::load_bundled().unwrap();
    let eps = load_r2r(&bundled_r2r_dir().join("R2R_val_seen.json"), &conn).unwrap();
    let stay: Vec<TrajectoryEntry> = eps
        .iter()
        .map(|e| TrajectoryEntry {
            instr_id: e.instr_id.clone(),
            trajectory: vec![(e.start().to_string(), e.heading, 0.0)],
        })
        .collect();
    let (summary, per) = score_submission(&eps, &conn, &stay).unwrap();
    assert_eq!(summary.tl, 0.0);
    // independent check: success exactly where the start is within 3 m of the goal
    for ((_, s), e) in per.iter().zip(&eps) {
        let g = conn.get(&e.scan).unwrap();
        let d = g.distance(
            g.index_of(e.start()).unwrap(),
            g.index_of(e.goal().unwrap()).unwrap(),
        );
        assert_eq!(s.ne, d);
        assert_eq!(s.sr, if d < 3.0 { 1.0 } else { 0.0 });
    }
    assert!(summary.sr < 0.05, "SR of staying put: {}", summary.sr);
}

/// Random walks on val_seen scored by the library and by a naive, independent computation
/// (Floyd-Warshall distances, full-matrix DTW on the deduplicated walk).
#[test]
fn random_walk_scores_match_a_naive_evaluation() {
    use std::collections::HashMap;
    let conn = Connectivity::load_bundled().unwrap();
    let eps = load_r2r(&bundled_r2r_dir().join("R2R_val_seen.json"), &conn).unwrap();
    let eps: Vec<_> = eps.into_iter().take(150).collect();
    let mut seed = 12345u64;
    let mut next = |m: usize| {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 33) as usize) % m
    };
    let mut subs = Vec::new();
    for e in &eps {
        let g = conn.get(&e.scan).unwrap();
        let mut v = g.index_of(e.start()).unwrap();
        let mut walk = vec![(e.start().to_string(), 0.0, 0.0)];
        for _ in 0..next(9) {
            if next(4) > 0 {
                let n = g.neighbours(v);
                v = n[next(n.len())].0;
            } // else stay (turn in place)
            walk.push((g.viewpoint(v).id.clone(), 0.0, 0.0));
        }
        subs.push(TrajectoryEntry {
            instr_id: e.instr_id.clone(),
            trajectory: walk,
        });
    }
    let (summary, per) = score_submission(&eps, &conn, &subs).unwrap();

    let mut fw_cache: HashMap<&str, (usize, Vec<f64>)> = HashMap::new();
    let mut naive = [0.0f64; 7];
    for (e, s) in eps.iter().zip(&subs) {
        let g = conn.get(&e.scan).unwrap();
        let (n, fw) = fw_cache.entry(e.scan.as_str()).or_insert_with(|| {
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
                    for j in 0..n {
                        let via = fw[i * n + k] + fw[k * n + j];
                        if via < fw[i * n + j] {
                            fw[i * n + j] = via;
                        }
                    }
                }
            }
            (n, fw)
        });
        let d = |a: usize, b: usize| fw[a * *n + b];
        let q: Vec<usize> = s
            .trajectory
            .iter()
            .map(|t| g.index_of(&t.0).unwrap())
            .collect();
        let r = e.path_indices(g).unwrap();
        let goal = *r.last().unwrap();
        let tl: f64 = q.windows(2).map(|w| d(w[0], w[1])).sum();
        let ne = d(*q.last().unwrap(), goal);
        let osr = q.iter().any(|&v| d(v, goal) < 3.0) as u8 as f64;
        let sr = (ne < 3.0) as u8 as f64;
        let l = d(r[0], goal);
        let spl = sr * l / l.max(tl);
        let mut qd = q.clone();
        qd.dedup();
        let mut m = vec![vec![f64::INFINITY; r.len() + 1]; qd.len() + 1];
        m[0][0] = 0.0;
        for i in 1..=qd.len() {
            for j in 1..=r.len() {
                m[i][j] =
                    d(qd[i - 1], r[j - 1]) + m[i - 1][j].min(m[i][j - 1]).min(m[i - 1][j - 1]);
            }
        }
        let ndtw = (-m[qd.len()][r.len()] / (3.0 * r.len() as f64)).exp();
        for (acc, x) in naive
            .iter_mut()
            .zip([tl, ne, osr, sr, spl, ndtw, sr * ndtw])
        {
            *acc += x / eps.len() as f64;
        }
        let got = per.iter().find(|p| p.0 == e.instr_id).unwrap().1;
        assert!((got.tl - tl).abs() < 1e-9 && (got.ne - ne).abs() < 1e-9);
        assert!((got.spl - spl).abs() < 1e-9 && (got.ndtw - ndtw).abs() < 1e-9);
    }
    let lib = [
        summary.tl,
        summary.ne,
        summary.osr,
        summary.sr,
        summary.spl,
        summary.ndtw,
        summary.sdtw,
    ];
    for (a, b) in lib.iter().zip(naive) {
        assert!((a - b).abs() < 1e-9, "{lib:?} vs {naive:?}");
    }
    assert!(summary.sr > 0.0 && summary.sr < 1.0, "SR {}", summary.sr);
}
