//! Reference agents: a random walk, the always-forward heuristic and the shortest-path oracle.
//!
//! The random walk and the forward heuristic take [`BASELINE_STEPS`] steps (about the mean
//! number of hops of an R2R path) and stop; the oracle walks a shortest path to the goal.

use crate::episodes::Episode;
use crate::error::{EnvError, Result};
use crate::graph::{heading_elevation, Connectivity, ScanGraph};
use crate::metrics::{score_episode, EpisodeScore, Summary};
use crate::panorama::candidates;

use super::rng::SplitMix64;

/// Steps taken by the random walk and the forward heuristic.
pub const BASELINE_STEPS: usize = 5;

/// A reference agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    /// A uniformly random neighbour at every step.
    RandomWalk,
    /// The neighbour closest to straight ahead at every step (stops when none is in front).
    Forward,
    /// A shortest path to the goal.
    Oracle,
}

impl Baseline {
    /// Every baseline.
    pub const ALL: [Baseline; 3] = [Baseline::RandomWalk, Baseline::Forward, Baseline::Oracle];

    /// Its name in tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::RandomWalk => "random",
            Baseline::Forward => "forward",
            Baseline::Oracle => "oracle",
        }
    }

    /// The trajectory (viewpoint indices, starting at `start`) this agent walks.
    pub fn walk(
        self,
        graph: &ScanGraph,
        start: usize,
        goal: usize,
        heading: f64,
        seed: u64,
    ) -> Vec<usize> {
        match self {
            Baseline::Oracle => graph
                .shortest_path(start, goal)
                .unwrap_or_else(|| vec![start]),
            Baseline::RandomWalk => {
                let mut rng = SplitMix64::new(seed);
                let mut traj = vec![start];
                let mut at = start;
                for _ in 0..BASELINE_STEPS {
                    let Some(&(next, _)) = rng.choose(graph.neighbours(at)) else {
                        break;
                    };
                    traj.push(next);
                    at = next;
                }
                traj
            }
            Baseline::Forward => {
                let mut traj = vec![start];
                let (mut at, mut heading) = (start, heading);
                for _ in 0..BASELINE_STEPS {
                    let best = candidates(graph, at, heading)
                        .into_iter()
                        .filter(|c| c.heading.abs() < std::f64::consts::FRAC_PI_2)
                        .min_by(|a, b| a.heading.abs().total_cmp(&b.heading.abs()));
                    let Some(c) = best else { break };
                    heading = heading_elevation(
                        graph.viewpoint(at).position,
                        graph.viewpoint(c.viewpoint).position,
                    )
                    .0;
                    at = c.viewpoint;
                    traj.push(at);
                }
                traj
            }
        }
    }
}

/// Scores `baseline` on `episodes` (each needs a goal); `seed` drives the random walk.
pub fn run_baseline(
    baseline: Baseline,
    episodes: &[Episode],
    conn: &Connectivity,
    seed: u64,
) -> Result<Summary> {
    let mut scores: Vec<EpisodeScore> = Vec::with_capacity(episodes.len());
    for e in episodes {
        let graph = conn.get(&e.scan)?;
        let reference = e.path_indices(graph).ok_or_else(|| {
            EnvError::Invalid(format!(
                "episode {}: a path viewpoint is not in scan '{}'",
                e.instr_id, e.scan
            ))
        })?;
        if reference.len() < 2 {
            return Err(EnvError::Invalid(format!(
                "episode {}: baselines need a goal (the path has only its start)",
                e.instr_id
            )));
        }
        let (start, goal) = (reference[0], reference[reference.len() - 1]);
        let walk_seed = super::rng::derive_seed(seed, &e.instr_id);
        let traj = baseline.walk(graph, start, goal, e.heading, walk_seed);
        scores.push(score_episode(graph, &reference, &traj));
    }
    Ok(Summary::from_scores(&scores))
}
