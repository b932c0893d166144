//! The reward of the reference work: +1 / -1 for getting closer to / farther from the goal with
//! each move, and at STOP +2 within 3 m of the goal, -2 otherwise; optionally shaped by nDTW.

use vln_env::metrics::{ndtw, SUCCESS_DISTANCE};
use vln_env::ScanGraph;

/// Reward of a move that changed the distance to the goal from `before` to `after`.
pub fn move_reward(before: f64, after: f64) -> f64 {
    if after < before {
        1.0
    } else if after > before {
        -1.0
    } else {
        0.0
    }
}

/// Reward of STOP at distance `distance` from the goal.
pub fn stop_reward(distance: f64) -> f64 {
    if distance < SUCCESS_DISTANCE {
        2.0
    } else {
        -2.0
    }
}

/// The rewards of every action of one agent's walk. `path` is the visited viewpoints (start
/// first), `stopped` whether its last action was STOP, `reference` the reference path.
/// With `ndtw_shaping`, each move also earns the change in nDTW of the walk so far, and a
/// successful STOP earns `2 * nDTW` more.
pub fn episode_rewards(
    graph: &ScanGraph,
    reference: &[usize],
    path: &[usize],
    actions: usize,
    stopped: bool,
    ndtw_shaping: bool,
) -> Vec<f64> {
    let goal = reference[reference.len() - 1];
    let mut out = Vec::with_capacity(actions);
    let mut last_ndtw = if ndtw_shaping {
        ndtw(graph, reference, &path[..1])
    } else {
        0.0
    };
    for t in 0..actions {
        let is_stop = stopped && t + 1 == actions;
        if is_stop {
            let d = graph.distance(path[path.len() - 1], goal);
            let mut r = stop_reward(d);
            if ndtw_shaping && d < SUCCESS_DISTANCE {
                r += 2.0 * last_ndtw;
            }
            out.push(r);
        } else {
            let before = graph.distance(path[t], goal);
            let after = graph.distance(path[t + 1], goal);
            let mut r = move_reward(before, after);
            if ndtw_shaping {
                let now = ndtw(graph, reference, &path[..t + 2]);
                r += now - last_ndtw;
                last_ndtw = now;
            }
            out.push(r);
        }
    }
    out
}

/// Generalised advantage estimation over one agent's rewards and values (`values[t]` is the
/// critic's estimate at decision `t`); the walk ends after the last decision (bootstrap 0).
/// Returns `(advantages, returns)` with `returns = advantages + values`.
pub fn gae(rewards: &[f64], values: &[f64], gamma: f64, lambda: f64) -> (Vec<f64>, Vec<f64>) {
    let n = rewards.len();
    let mut adv = vec![0.0; n];
    let mut next_adv = 0.0;
    for t in (0..n).rev() {
        let next_value = if t + 1 < n { values[t + 1] } else { 0.0 };
        let delta = rewards[t] + gamma * next_value - values[t];
        next_adv = delta + gamma * lambda * next_adv;
        adv[t] = next_adv;
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vln_env::graph::connectivity_json;

    /// a(0) - b(2) - c(4) - d(6) on a line.
    fn line() -> ScanGraph {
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
        ScanGraph::from_connectivity_json("line", &json).unwrap()
    }

    #[test]
    fn rewards_follow_the_reference_work() {
        let g = line();
        // Reference a -> d. Walk a, b, a, b, c then STOP at c (2 m from d: success).
        let r = episode_rewards(&g, &[0, 1, 2, 3], &[0, 1, 0, 1, 2], 5, true, false);
        assert_eq!(r, vec![1.0, -1.0, 1.0, 1.0, 2.0]);
        // Walk a, b then STOP at b (4 m: failure).
        let r = episode_rewards(&g, &[0, 1, 2, 3], &[0, 1], 2, true, false);
        assert_eq!(r, vec![1.0, -2.0]);
        // Ran out of steps without stopping: no STOP reward.
        let r = episode_rewards(&g, &[0, 1, 2, 3], &[0, 1, 2], 2, false, false);
        assert_eq!(r, vec![1.0, 1.0]);
    }

    #[test]
    fn gae_matches_a_hand_computation() {
        // gamma 0.5, lambda 0.5; rewards [1, 2], values [0.5, 1.0].
        // delta1 = 2 - 1 = 1; A1 = 1.
        // delta0 = 1 + 0.5 * 1.0 - 0.5 = 1; A0 = 1 + 0.25 * 1 = 1.25.
        let (a, r) = gae(&[1.0, 2.0], &[0.5, 1.0], 0.5, 0.5);
        assert!((a[0] - 1.25).abs() < 1e-12 && (a[1] - 1.0).abs() < 1e-12);
        assert!((r[0] - 1.75).abs() < 1e-12 && (r[1] - 2.0).abs() < 1e-12);
        // lambda 1, gamma 1: advantages are returns-to-go minus values.
        let (a, _) = gae(&[1.0, 1.0, 1.0], &[0.0, 0.0, 0.0], 1.0, 1.0);
        assert_eq!(a, vec![3.0, 2.0, 1.0]);
    }
}
