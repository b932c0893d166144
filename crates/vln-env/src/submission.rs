//! The R2R submission format and offline scoring of a submission against episodes.
//!
//! A submission is `[{"instr_id": "...", "trajectory": [[viewpoint, heading, elevation], ...]}]`.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::data::{read_maybe_gz, resolve_maybe_gz};
use crate::episodes::{write_json, Episode};
use crate::error::{EnvError, Result};
use crate::graph::Connectivity;
use crate::metrics::{score_episode, EpisodeScore, Summary};

/// How many missing instruction ids an error lists.
const MISSING_SHOWN: usize = 5;

/// The trajectory an agent took for one instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryEntry {
    /// The episode's `<path_id>_<k>`.
    pub instr_id: String,
    /// `(viewpoint id, heading, elevation)` per step, starting at the episode's start.
    pub trajectory: Vec<(String, f64, f64)>,
}

/// Reads a submission file (`.json` or `.json.gz`).
pub fn read_submission(path: &Path) -> Result<Vec<TrajectoryEntry>> {
    let text = read_maybe_gz(path)?;
    serde_json::from_str(&text).map_err(|source| EnvError::Json {
        what: format!(
            "{} (expected [{{\"instr_id\": .., \"trajectory\": [[viewpoint, heading, elevation], ..]}}])",
            resolve_maybe_gz(path).display()
        ),
        source,
    })
}

/// Writes a submission file (gzipped when `path` ends in `.gz`).
pub fn write_submission(path: &Path, entries: &[TrajectoryEntry]) -> Result<()> {
    write_json(path, entries)
}

/// Scores every episode against its trajectory, the way the R2R evaluation does.
///
/// Each trajectory must start at its episode's start and move only along graph edges (staying
/// in place is allowed); every episode needs a goal and a trajectory. Trajectories for
/// instruction ids not among `episodes` are ignored. Returns the summary and the per-episode
/// scores in episode order.
pub fn score_submission(
    episodes: &[Episode],
    conn: &Connectivity,
    subs: &[TrajectoryEntry],
) -> Result<(Summary, Vec<(String, EpisodeScore)>)> {
    let mut by_id: HashMap<&str, &TrajectoryEntry> = HashMap::with_capacity(subs.len());
    for s in subs {
        if by_id.insert(s.instr_id.as_str(), s).is_some() {
            return Err(EnvError::Submission(format!(
                "instr_id {} has more than one trajectory",
                s.instr_id
            )));
        }
    }
    let missing: Vec<&str> = episodes
        .iter()
        .filter(|e| !by_id.contains_key(e.instr_id.as_str()))
        .map(|e| e.instr_id.as_str())
        .collect();
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(MISSING_SHOWN).copied().collect();
        return Err(EnvError::Submission(format!(
            "{} of {} episodes have no trajectory (e.g. {}{})",
            missing.len(),
            episodes.len(),
            shown.join(", "),
            if missing.len() > shown.len() {
                ", ..."
            } else {
                ""
            }
        )));
    }
    let mut scores = Vec::with_capacity(episodes.len());
    let mut reference = Vec::new();
    let mut walked = Vec::new();
    for ep in episodes {
        let entry = by_id[ep.instr_id.as_str()];
        let bad = |msg: String| EnvError::Submission(format!("instr_id {}: {msg}", ep.instr_id));
        let graph = conn.get(&ep.scan)?;
        if ep.goal().is_none() {
            return Err(bad(
                "the episode has no goal (test-style file); it cannot be scored offline".into(),
            ));
        }
        reference.clear();
        for id in &ep.path {
            reference.push(graph.index_of(id).ok_or_else(|| {
                bad(format!(
                    "reference viewpoint '{id}' is not in scan '{}'",
                    ep.scan
                ))
            })?);
        }
        walked.clear();
        for (t, (id, _, _)) in entry.trajectory.iter().enumerate() {
            let v = graph.index_of(id).ok_or_else(|| {
                bad(format!(
                    "step {t}: viewpoint '{id}' is not in scan '{}'",
                    ep.scan
                ))
            })?;
            if let Some(&prev) = walked.last() {
                if prev != v && !graph.has_edge(prev, v) {
                    return Err(bad(format!(
                        "step {t}: moves from '{}' to '{id}', which are not connected",
                        graph.viewpoint(prev).id
                    )));
                }
            } else if id != ep.start() {
                return Err(bad(format!(
                    "trajectory starts at '{id}', expected the episode's start '{}'",
                    ep.start()
                )));
            }
            walked.push(v);
        }
        if walked.is_empty() {
            return Err(bad("empty trajectory".into()));
        }
        scores.push((
            ep.instr_id.clone(),
            score_episode(graph, &reference, &walked),
        ));
    }
    let only: Vec<EpisodeScore> = scores.iter().map(|(_, s)| *s).collect();
    Ok((Summary::from_scores(&only), scores))
}

/// The reference paths of `episodes` as a submission (scores SR = 1, NE = 0, nDTW = 1).
pub fn ground_truth_submission(episodes: &[Episode]) -> Vec<TrajectoryEntry> {
    episodes
        .iter()
        .map(|e| TrajectoryEntry {
            instr_id: e.instr_id.clone(),
            trajectory: e.path.iter().map(|v| (v.clone(), e.heading, 0.0)).collect(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::parse_r2r;
    use crate::graph::{connectivity_json, ScanGraph};

    fn world() -> (Connectivity, Vec<Episode>) {
        // a(0,0) - b(2,0) - c(4,0) - d(6,0)
        let json = connectivity_json(
            &["a", "b", "c", "d"],
            &[
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [4.0, 0.0, 0.0],
                [6.0, 0.0, 0.0],
            ],
            &[(0, 1), (1, 2), (2, 3)],
        );
        let conn =
            Connectivity::from_graphs([ScanGraph::from_connectivity_json("s", &json).unwrap()]);
        let r2r = r#"[{"distance": 6.0, "scan": "s", "path_id": 1, "path": ["a","b","c","d"],
                       "heading": 0.0, "instructions": ["go to d", "walk to the end"]}]"#;
        let eps = parse_r2r("t.json", r2r, &conn).unwrap();
        (conn, eps)
    }

    fn entry(id: &str, vps: &[&str]) -> TrajectoryEntry {
        TrajectoryEntry {
            instr_id: id.into(),
            trajectory: vps.iter().map(|v| (v.to_string(), 0.0, 0.0)).collect(),
        }
    }

    #[test]
    fn scores_and_aggregates() {
        let (conn, eps) = world();
        // 1_0 perfect (SR 1, SPL 1, TL 6); 1_1 turns in place at a, stops at b (NE 4, TL 2)
        let subs = [
            entry("1_0", &["a", "b", "c", "d"]),
            entry("1_1", &["a", "a", "b"]),
            entry("9_9", &["x"]),
        ];
        let (summary, per) = score_submission(&eps, &conn, &subs).unwrap();
        assert_eq!(per.len(), 2);
        assert_eq!(per[1].0, "1_1");
        assert_eq!(summary.episodes, 2);
        assert_eq!(
            (summary.sr, summary.spl, summary.tl, summary.ne),
            (0.5, 0.5, 4.0, 2.0)
        );
    }

    #[test]
    fn rejects_bad_trajectories() {
        let (conn, eps) = world();
        let both = |t0: TrajectoryEntry| score_submission(&eps, &conn, &[t0, entry("1_1", &["a"])]);
        let e = both(entry("1_0", &["b", "c"])).unwrap_err().to_string();
        assert!(
            e.contains("1_0") && e.contains("starts at 'b'") && e.contains("'a'"),
            "{e}"
        );
        let e = both(entry("1_0", &["a", "c"])).unwrap_err().to_string();
        assert!(e.contains("1_0") && e.contains("from 'a' to 'c'"), "{e}");
        let e = both(entry("1_0", &["a", "zz"])).unwrap_err().to_string();
        assert!(e.contains("'zz'"), "{e}");
        let e = both(entry("1_0", &[])).unwrap_err().to_string();
        assert!(e.contains("empty trajectory"), "{e}");
        let e = score_submission(&eps, &conn, &[entry("1_1", &["a"])])
            .unwrap_err()
            .to_string();
        assert!(e.contains("1 of 2 episodes") && e.contains("1_0"), "{e}");
        let dup = [
            entry("1_0", &["a"]),
            entry("1_0", &["a"]),
            entry("1_1", &["a"]),
        ];
        let e = score_submission(&eps, &conn, &dup).unwrap_err().to_string();
        assert!(e.contains("more than one"), "{e}");
    }

    #[test]
    fn file_round_trip_uses_the_r2r_shape() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub.json");
        let subs = vec![entry("1_0", &["a", "b"])];
        write_submission(&path, &subs).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text,
            r#"[{"instr_id":"1_0","trajectory":[["a",0.0,0.0],["b",0.0,0.0]]}]"#
        );
        assert_eq!(read_submission(&path).unwrap(), subs);
        std::fs::write(&path, "[{\"instr_id\": 3}]").unwrap();
        let e = read_submission(&path).unwrap_err().to_string();
        assert!(e.contains("sub.json"), "{e}");
    }
}
