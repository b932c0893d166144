//! The 36-view panorama layout of precomputed-feature files, and navigable candidates.
//!
//! View `12 * level + k` looks at absolute heading `k * 30` degrees and elevation
//! `-30`, `0`, `+30` degrees for level 0, 1, 2 (the Matterport3D simulator's discretised views).

use std::f64::consts::PI;

use crate::graph::{heading_elevation, normalize_angle, ScanGraph};

/// Views per panorama.
pub const VIEWS: usize = 36;
/// Views per elevation level (one every 30 degrees of heading).
pub const VIEWS_PER_LEVEL: usize = 12;
/// Angular step between neighbouring views, in radians (30 degrees).
pub const VIEW_STEP: f64 = PI / 6.0;

/// Absolute heading of a view, in radians: `(view % 12) * 30` degrees.
pub fn view_heading(view: usize) -> f64 {
    (view % VIEWS_PER_LEVEL) as f64 * VIEW_STEP
}

/// Elevation of a view, in radians: -30, 0, +30 degrees for level 0, 1, 2.
pub fn view_elevation(view: usize) -> f64 {
    ((view / VIEWS_PER_LEVEL).min(2) as f64 - 1.0) * VIEW_STEP
}

/// The view whose centre is closest to the direction (absolute heading, elevation):
/// heading rounded to the nearest 30 degrees (any angle accepted), elevation to the nearest
/// level, clamped to the three levels.
pub fn closest_view(abs_heading: f64, elevation: f64) -> usize {
    let h = abs_heading.rem_euclid(2.0 * PI);
    let k = ((h / VIEW_STEP).round() as usize) % VIEWS_PER_LEVEL;
    let level = if elevation.is_finite() {
        ((elevation / VIEW_STEP).round() + 1.0).clamp(0.0, 2.0) as usize
    } else {
        1
    };
    level * VIEWS_PER_LEVEL + k
}

/// A navigable neighbour seen from the agent's viewpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// Index of the neighbour in the scan graph.
    pub viewpoint: usize,
    /// Matterport3D id of the neighbour.
    pub viewpoint_id: String,
    /// The panorama view (0..36) closest to the neighbour's direction.
    pub view_index: usize,
    /// Heading of the neighbour relative to the agent's heading, in `(-pi, pi]`.
    pub heading: f64,
    /// Elevation of the neighbour (up positive), radians.
    pub elevation: f64,
    /// Edge length in metres.
    pub distance: f64,
}

/// Every neighbour of viewpoint `at`, sorted by viewpoint id (deterministic order).
///
/// `agent_heading` is the agent's absolute heading in radians.
pub fn candidates(graph: &ScanGraph, at: usize, agent_heading: f64) -> Vec<Candidate> {
    let here = graph.viewpoint(at).position;
    let mut out: Vec<Candidate> = graph
        .neighbours(at)
        .iter()
        .map(|&(j, distance)| {
            let vp = graph.viewpoint(j);
            let (abs_heading, elevation) = heading_elevation(here, vp.position);
            Candidate {
                viewpoint: j,
                viewpoint_id: vp.id.clone(),
                view_index: closest_view(abs_heading, elevation),
                heading: normalize_angle(abs_heading - agent_heading),
                elevation,
                distance,
            }
        })
        .collect();
    out.sort_by(|a, b| a.viewpoint_id.cmp(&b.viewpoint_id));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::connectivity_json;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    #[test]
    fn view_layout() {
        assert_eq!(view_heading(0), 0.0);
        assert!((view_heading(13) - deg(30.0)).abs() < 1e-12);
        assert!((view_heading(35) - deg(330.0)).abs() < 1e-12);
        assert!((view_elevation(0) + deg(30.0)).abs() < 1e-12);
        assert_eq!(view_elevation(12), 0.0);
        assert!((view_elevation(24) - deg(30.0)).abs() < 1e-12);
        // every view is its own closest view
        for v in 0..VIEWS {
            assert_eq!(closest_view(view_heading(v), view_elevation(v)), v);
        }
    }

    #[test]
    fn closest_view_rounds_and_wraps() {
        assert_eq!(closest_view(deg(14.0), 0.0), 12);
        assert_eq!(closest_view(deg(16.0), 0.0), 13);
        assert_eq!(closest_view(deg(350.0), 0.0), 12); // wraps to heading 0
        assert_eq!(closest_view(deg(-20.0), 0.0), 23); // -20 = 340 -> k = 11
        assert_eq!(closest_view(0.0, deg(-80.0)), 0);
        assert_eq!(closest_view(0.0, deg(20.0)), 24);
        assert_eq!(closest_view(0.0, deg(10.0)), 12);
    }

    #[test]
    fn candidates_relative_to_agent() {
        // centre o, east e (+x), north n (+y, 1 m up), sorted by id: "e" < "n"
        let json = connectivity_json(
            &["o", "n", "e"],
            &[[0.0, 0.0, 0.0], [0.0, 1.0, 1.0], [2.0, 0.0, 0.0]],
            &[(0, 1), (0, 2)],
        );
        let g = ScanGraph::from_connectivity_json("s", &json).unwrap();
        let c = candidates(&g, 0, deg(90.0)); // agent faces east
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].viewpoint_id, "e");
        assert!(c[0].heading.abs() < 1e-12);
        assert_eq!(c[0].view_index, 12 + 3);
        assert_eq!(c[0].distance, 2.0);
        assert_eq!(c[1].viewpoint_id, "n");
        assert!((c[1].heading + deg(90.0)).abs() < 1e-12); // north is 90 deg to the left
        assert!((c[1].elevation - deg(45.0)).abs() < 1e-12);
        assert_eq!(c[1].view_index, 24); // heading 0, elevation 45 -> upper level
        assert!((c[1].distance - 2f64.sqrt()).abs() < 1e-12);
    }
}
