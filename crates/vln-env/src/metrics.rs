//! The R2R evaluation metrics (Anderson et al. 2018) and nDTW / SDTW (Ilharco et al. 2019).
//!
//! Distances are shortest paths on the navigation graph. Per episode, with goal `g` the last
//! viewpoint of the reference path, trajectory `q_0 .. q_T`:
//! - TL: `sum_t d(q_{t-1}, q_t)`, the length walked;
//! - NE: `d(q_T, g)`;
//! - OSR: 1 if `min_t d(q_t, g) < 3`, else 0;
//! - SR: 1 if NE < 3 (strict), else 0;
//! - SPL: `SR * l / max(l, TL)` with `l` the shortest distance from the reference start to the
//!   goal (graph distances rule over an R2R file's `distance` field);
//! - nDTW: `exp(-DTW(R, Q) / (|R| * 3))`, DTW with step cost `d(r_i, q_j)`; consecutive repeats
//!   in the trajectory (turning in place) are collapsed first, as staying is not movement;
//! - SDTW: `SR * nDTW`.
//!
//! Aggregates are plain means over episodes, as the R2R evaluation reports them.

use serde::{Deserialize, Serialize};

use crate::graph::ScanGraph;

/// The success threshold of R2R, in metres.
pub const SUCCESS_DISTANCE: f64 = 3.0;

/// The metrics of one episode (OSR, SR as 0 or 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeScore {
    /// Trajectory length in metres.
    pub tl: f64,
    /// Navigation error: final distance to the goal, metres.
    pub ne: f64,
    /// Oracle success: some visited viewpoint was within 3 m of the goal.
    pub osr: f64,
    /// Success: NE < 3 m.
    pub sr: f64,
    /// Success weighted by (normalised inverse) path length.
    pub spl: f64,
    /// Normalised dynamic time warping against the reference path.
    pub ndtw: f64,
    /// Success-weighted nDTW.
    pub sdtw: f64,
}

impl EpisodeScore {
    /// Field by field `self - other`: one episode's paired difference between two agents.
    pub fn minus(&self, other: &EpisodeScore) -> EpisodeScore {
        EpisodeScore {
            tl: self.tl - other.tl,
            ne: self.ne - other.ne,
            osr: self.osr - other.osr,
            sr: self.sr - other.sr,
            spl: self.spl - other.spl,
            ndtw: self.ndtw - other.ndtw,
            sdtw: self.sdtw - other.sdtw,
        }
    }
}

/// Scores one trajectory against a reference path (indices into `graph`).
///
/// `reference` runs from the start to the goal. An empty `trajectory` is scored as if the agent
/// stayed at the reference start; an empty `reference` (no goal) scores NE = infinity and zero
/// for everything else.
pub fn score_episode(graph: &ScanGraph, reference: &[usize], trajectory: &[usize]) -> EpisodeScore {
    let (Some(&start), Some(&goal)) = (reference.first(), reference.last()) else {
        return EpisodeScore {
            tl: 0.0,
            ne: f64::INFINITY,
            osr: 0.0,
            sr: 0.0,
            spl: 0.0,
            ndtw: 0.0,
            sdtw: 0.0,
        };
    };
    let stay = [start];
    let trajectory = if trajectory.is_empty() {
        &stay[..]
    } else {
        trajectory
    };
    let tl: f64 = trajectory
        .windows(2)
        .map(|w| graph.distance(w[0], w[1]))
        .sum();
    let final_vp = trajectory[trajectory.len() - 1];
    let ne = graph.distance(final_vp, goal);
    let oracle = trajectory
        .iter()
        .map(|&v| graph.distance(v, goal))
        .fold(f64::INFINITY, f64::min);
    let success = ne < SUCCESS_DISTANCE;
    let sr = if success { 1.0 } else { 0.0 };
    let osr = if oracle < SUCCESS_DISTANCE { 1.0 } else { 0.0 };
    let l = graph.distance(start, goal);
    let spl = if !success {
        0.0
    } else if l.max(tl) > 0.0 {
        l / l.max(tl)
    } else {
        1.0 // start is the goal and the agent never moved
    };
    let ndtw = ndtw(graph, reference, trajectory);
    EpisodeScore {
        tl,
        ne,
        osr,
        sr,
        spl,
        ndtw,
        sdtw: sr * ndtw,
    }
}

/// Normalised DTW between a reference and a trajectory (consecutive repeats collapsed).
pub fn ndtw(graph: &ScanGraph, reference: &[usize], trajectory: &[usize]) -> f64 {
    let mut query: Vec<usize> = trajectory.to_vec();
    query.dedup();
    if reference.is_empty() || query.is_empty() {
        return 0.0;
    }
    let d = dtw(reference.len(), query.len(), |i, j| {
        graph.distance(reference[i], query[j])
    });
    (-d / (reference.len() as f64 * SUCCESS_DISTANCE)).exp()
}

/// Classic DTW with steps (1,0), (0,1), (1,1) and cost `cost(i, j)`, in O(n*m) time, O(m) memory.
pub fn dtw(n: usize, m: usize, cost: impl Fn(usize, usize) -> f64) -> f64 {
    let mut prev = vec![f64::INFINITY; m + 1];
    let mut cur = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    for i in 1..=n {
        cur[0] = f64::INFINITY;
        for j in 1..=m {
            let best = prev[j].min(cur[j - 1]).min(prev[j - 1]);
            cur[j] = cost(i - 1, j - 1) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[m]
}

/// Mean metrics over a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Mean trajectory length (m).
    pub tl: f64,
    /// Mean navigation error (m).
    pub ne: f64,
    /// Oracle success rate.
    pub osr: f64,
    /// Success rate.
    pub sr: f64,
    /// Mean SPL.
    pub spl: f64,
    /// Mean nDTW.
    pub ndtw: f64,
    /// Mean SDTW.
    pub sdtw: f64,
    /// Number of episodes scored.
    pub episodes: usize,
}

impl Summary {
    /// Means of the per-episode scores (all zero for no episode).
    pub fn from_scores(scores: &[EpisodeScore]) -> Self {
        let n = scores.len();
        Self::per_metric(n, |f| {
            if n == 0 {
                0.0
            } else {
                scores.iter().map(f).sum::<f64>() / n as f64
            }
        })
    }

    /// The standard error of each mean of [`Self::from_scores`]: the sample standard deviation
    /// (n - 1 in the denominator) over the square root of n; zero for fewer than two episodes.
    /// For a 0/1 metric such as SR this is `sqrt(p (1 - p) / (n - 1))`.
    pub fn standard_errors(scores: &[EpisodeScore]) -> Self {
        let n = scores.len();
        Self::per_metric(n, |f| {
            if n < 2 {
                return 0.0;
            }
            let mean = scores.iter().map(f).sum::<f64>() / n as f64;
            let var = scores.iter().map(|s| (f(s) - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            (var / n as f64).sqrt()
        })
    }

    /// Metric by metric `f(self, other)` (the episode count is `self`'s): e.g. two runs'
    /// standard errors combined into the error of their difference.
    pub fn combine(&self, other: &Summary, f: impl Fn(f64, f64) -> f64) -> Summary {
        Summary {
            tl: f(self.tl, other.tl),
            ne: f(self.ne, other.ne),
            osr: f(self.osr, other.osr),
            sr: f(self.sr, other.sr),
            spl: f(self.spl, other.spl),
            ndtw: f(self.ndtw, other.ndtw),
            sdtw: f(self.sdtw, other.sdtw),
            episodes: self.episodes,
        }
    }

    /// A summary of `episodes` episodes whose every metric is `stat` of that metric's field.
    fn per_metric(episodes: usize, stat: impl Fn(fn(&EpisodeScore) -> f64) -> f64) -> Self {
        Summary {
            tl: stat(|s| s.tl),
            ne: stat(|s| s.ne),
            osr: stat(|s| s.osr),
            sr: stat(|s| s.sr),
            spl: stat(|s| s.spl),
            ndtw: stat(|s| s.ndtw),
            sdtw: stat(|s| s.sdtw),
            episodes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::connectivity_json;

    /// A line a(0) - b(2) - c(4) - d(6) along x, with a spur b - e(2, 3) of length 3.
    fn line() -> ScanGraph {
        let json = connectivity_json(
            &["a", "b", "c", "d", "e"],
            &[
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [4.0, 0.0, 0.0],
                [6.0, 0.0, 0.0],
                [2.0, 3.0, 0.0],
            ],
            &[(0, 1), (1, 2), (2, 3), (1, 4)],
        );
        ScanGraph::from_connectivity_json("line", &json).unwrap()
    }
    const A: usize = 0;
    const B: usize = 1;
    const C: usize = 2;
    const D: usize = 3;
    const E: usize = 4;

    fn close(x: f64, y: f64) -> bool {
        (x - y).abs() < 1e-12
    }

    #[test]
    fn perfect_trajectory() {
        let g = line();
        let s = score_episode(&g, &[A, B, C, D], &[A, B, C, D]);
        // TL = 2 + 2 + 2 = 6, NE = 0, l = 6 -> SPL = 6 / 6, DTW = 0 -> nDTW = 1
        assert_eq!(
            s,
            EpisodeScore {
                tl: 6.0,
                ne: 0.0,
                osr: 1.0,
                sr: 1.0,
                spl: 1.0,
                ndtw: 1.0,
                sdtw: 1.0
            }
        );
    }

    #[test]
    fn detour_then_success() {
        let g = line();
        // a -> b -> e -> b -> c -> d: TL = 2 + 3 + 3 + 2 + 2 = 12, NE = 0, l = 6,
        // SPL = 6 / max(6, 12) = 0.5.
        // DTW: R = [a,b,c,d], Q = [a,b,e,b,c,d]; the best alignment matches a-a, b-b, b-e (3),
        // b-b, c-c, d-d: DTW = 3 -> nDTW = exp(-3 / (4 * 3)) = exp(-0.25).
        let s = score_episode(&g, &[A, B, C, D], &[A, B, E, B, C, D]);
        assert!(close(s.tl, 12.0));
        assert!(close(s.ne, 0.0));
        assert!(close(s.spl, 0.5));
        assert!(close(s.ndtw, (-0.25f64).exp()));
        assert!(close(s.sdtw, (-0.25f64).exp()));
    }

    #[test]
    fn stop_short_and_threshold_is_strict() {
        let g = line();
        // stop at b: NE = d(b, d) = 4 -> fail; oracle min = 4 -> fail; TL = 2.
        let s = score_episode(&g, &[A, B, C, D], &[A, B]);
        assert_eq!(
            (s.tl, s.ne, s.sr, s.osr, s.spl, s.sdtw),
            (2.0, 4.0, 0.0, 0.0, 0.0, 0.0)
        );
        // DTW: R = [a,b,c,d], Q = [a,b]: a-a 0, b-b 0, c-b 2, d-b 4 -> 6; nDTW = exp(-6/12).
        assert!(close(s.ndtw, (-0.5f64).exp()));
        // reference a -> b -> e; staying at a: NE = d(a, e) = 2 + 3 = 5 -> fail
        let s = score_episode(&g, &[A, B, E], &[A]);
        assert_eq!((s.ne, s.sr, s.osr), (5.0, 0.0, 0.0));
        // goal e, stop at b: NE = 3 exactly -> SR = 0 (strict), but OSR also 0
        let s = score_episode(&g, &[B, E], &[B]);
        assert_eq!((s.ne, s.sr, s.osr), (3.0, 0.0, 0.0));
        // one step on to e: NE = 0 -> SR = 1, l = 3 = TL -> SPL = 1
        let s = score_episode(&g, &[B, E], &[B, E]);
        assert_eq!((s.ne, s.sr, s.spl), (0.0, 1.0, 1.0));
    }

    #[test]
    fn oracle_success_and_overshoot() {
        let g = line();
        // reference a -> b -> c (goal c, l = 4); agent a b c d: passes c, stops at d.
        // TL = 6, NE = 2 < 3 -> SR = 1; OSR = 1 (visited c); SPL = 4 / 6.
        // DTW: R = [a,b,c], Q = [a,b,c,d]: a-a, b-b, c-c, c-d (2) -> 2; nDTW = exp(-2/9).
        let s = score_episode(&g, &[A, B, C], &[A, B, C, D]);
        assert!(close(s.tl, 6.0) && close(s.ne, 2.0));
        assert_eq!((s.sr, s.osr), (1.0, 1.0));
        assert!(close(s.spl, 4.0 / 6.0));
        assert!(close(s.ndtw, (-2.0f64 / 9.0).exp()));
        // went past (oracle success) then came back to a: NE = 4 -> SR 0, OSR 1
        let s = score_episode(&g, &[A, B, C], &[A, B, C, B, A]);
        assert_eq!((s.sr, s.osr, s.spl), (0.0, 1.0, 0.0));
        assert!(close(s.tl, 8.0));
    }

    #[test]
    fn staying_in_place_adds_no_length_or_dtw_cost() {
        let g = line();
        let s = score_episode(&g, &[A, B, C], &[A, A, B, B, B, C, C]);
        assert_eq!((s.tl, s.ne, s.spl, s.ndtw), (4.0, 0.0, 1.0, 1.0));
    }

    #[test]
    fn dtw_matches_a_naive_recursion() {
        // naive full-matrix DTW as the independent computation
        fn naive(r: &[f64], q: &[f64]) -> f64 {
            let (n, m) = (r.len(), q.len());
            let mut t = vec![vec![f64::INFINITY; m + 1]; n + 1];
            t[0][0] = 0.0;
            for i in 1..=n {
                for j in 1..=m {
                    let c = (r[i - 1] - q[j - 1]).abs();
                    t[i][j] = c + t[i - 1][j].min(t[i][j - 1]).min(t[i - 1][j - 1]);
                }
            }
            t[n][m]
        }
        let r: [f64; 5] = [0.0, 1.5, 3.0, 2.0, 7.0];
        let q: [f64; 7] = [0.5, 0.5, 4.0, 6.0, 6.5, 7.0, 1.0];
        for n in 1..=r.len() {
            for m in 1..=q.len() {
                let fast = dtw(n, m, |i, j| (r[i] - q[j]).abs());
                assert!(close(fast, naive(&r[..n], &q[..m])), "{n} {m}");
            }
        }
    }

    #[test]
    fn summary_means() {
        let g = line();
        let a = score_episode(&g, &[A, B, C, D], &[A, B, C, D]);
        let b = score_episode(&g, &[A, B, C, D], &[A, B]);
        let s = Summary::from_scores(&[a, b]);
        assert_eq!(s.episodes, 2);
        assert!(close(s.tl, 4.0) && close(s.ne, 2.0) && close(s.sr, 0.5) && close(s.spl, 0.5));
        let json = serde_json::to_value(s).unwrap();
        let keys: Vec<&str> = json
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        let mut keys = keys;
        keys.sort();
        assert_eq!(
            keys,
            ["episodes", "ndtw", "ne", "osr", "sdtw", "spl", "sr", "tl"]
        );
        assert_eq!(Summary::from_scores(&[]).episodes, 0);
    }

    #[test]
    fn standard_errors_by_hand() {
        let ep = |sr: f64, spl: f64, tl: f64| EpisodeScore {
            tl,
            ne: 0.0,
            osr: sr,
            sr,
            spl,
            ndtw: 0.0,
            sdtw: 0.0,
        };
        // SR 1, 0, 1, 0: mean 0.5, squared deviations 4 x 0.25 = 1, variance 1/3, SE sqrt(1/12).
        // SPL 0.8, 0, 0.4, 0: mean 0.3, squared deviations 0.25 + 0.09 + 0.01 + 0.09 = 0.44,
        // variance 0.44/3, SE sqrt(0.44/12). TL all 5: SE 0.
        let scores = [
            ep(1.0, 0.8, 5.0),
            ep(0.0, 0.0, 5.0),
            ep(1.0, 0.4, 5.0),
            ep(0.0, 0.0, 5.0),
        ];
        let se = Summary::standard_errors(&scores);
        assert!(close(se.sr, (1.0f64 / 12.0).sqrt()), "{}", se.sr);
        assert!(close(se.osr, se.sr));
        assert!(close(se.spl, (0.44f64 / 12.0).sqrt()), "{}", se.spl);
        assert_eq!(se.tl, 0.0);
        assert_eq!(se.episodes, 4);
        assert_eq!(Summary::standard_errors(&scores[..1]).sr, 0.0);
        assert_eq!(Summary::standard_errors(&[]).sr, 0.0);
    }
}
