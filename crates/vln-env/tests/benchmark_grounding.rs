//! The rendered features carry what the instructions talk about, in the view a candidate lies
//! in (doors on door edges), and the renderer is exactly ReLU of the weighted concept sum.

use vln_env::benchmark::concepts::{Concept, ConceptEmbeddings};
use vln_env::benchmark::layout::SceneLayout;
use vln_env::benchmark::render::{RenderParams, SceneRenderer};
use vln_env::panorama::VIEWS;
use vln_env::{candidates, Connectivity};

const SCANS: [&str; 2] = ["17DRP5sb8fy", "jh4fc5c5qoQ"];
const DIM: usize = 256;
const SEED: u64 = 11;

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(*x) * f64::from(*y))
        .sum()
}

#[test]
fn render_equals_relu_of_the_weighted_concept_sum() {
    let conn =
        Connectivity::load_scans(&vln_env::bundled_connectivity_dir(), &SCANS).expect("graphs");
    let g = conn.get(SCANS[0]).expect("scan");
    let layout = SceneLayout::build(g, SEED);
    let emb = ConceptEmbeddings::new(SEED, DIM);
    let quiet = RenderParams {
        noise: 0.0,
        style: 0.0,
        capture: 0,
    };
    let r = SceneRenderer::new(g, &layout, &emb, quiet, SEED);
    for v in [0, g.len() / 2, g.len() - 1] {
        let w = r.view_weights(v);
        let mut out = vec![0f32; VIEWS * DIM];
        r.render(v, &mut out);
        for view in 0..VIEWS {
            for d in (0..DIM).step_by(17) {
                // naive: sum over every concept, then ReLU
                let s: f64 = (0..Concept::COUNT)
                    .filter(|c| w[view * Concept::COUNT + c] >= 1e-3)
                    .map(|c| f64::from(w[view * Concept::COUNT + c]) * f64::from(emb.get(c)[d]))
                    .sum();
                let want = s.max(0.0) as f32;
                let got = out[view * DIM + d];
                assert!(
                    (got - want).abs() < 1e-4,
                    "vp {v} view {view} dim {d}: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn doors_show_in_the_candidate_view() {
    let conn =
        Connectivity::load_scans(&vln_env::bundled_connectivity_dir(), &SCANS).expect("graphs");
    let emb = ConceptEmbeddings::new(SEED, DIM);
    let door = emb.get(Concept::Door.index()).to_vec();
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for scan in SCANS {
        let g = conn.get(scan).expect("scan");
        let layout = SceneLayout::build(g, SEED);
        let r = SceneRenderer::new(g, &layout, &emb, RenderParams::default(), SEED);
        let mut out = vec![0f32; VIEWS * DIM];
        for v in 0..g.len() {
            r.render(v, &mut out);
            for c in candidates(g, v, 0.0) {
                let f = &out[c.view_index * DIM..(c.view_index + 1) * DIM];
                let score = dot(f, &door) / DIM as f64;
                if layout.door_on_edge(v, c.viewpoint).is_some() {
                    with.push(score);
                } else if layout.climb(v, c.viewpoint) == 0.0 {
                    without.push(score);
                }
            }
        }
    }
    assert!(
        with.len() > 20 && without.len() > 20,
        "{} {}",
        with.len(),
        without.len()
    );
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (a, b) = (mean(&with), mean(&without));
    assert!(
        a > b + 0.1,
        "door projection through doors {a:.3} vs elsewhere {b:.3}"
    );
}

#[test]
fn layout_partitions_viewpoints_and_doors_join_different_rooms() {
    let conn =
        Connectivity::load_scans(&vln_env::bundled_connectivity_dir(), &SCANS).expect("graphs");
    for scan in SCANS {
        let g = conn.get(scan).expect("scan");
        let layout = SceneLayout::build(g, SEED);
        let mut seen = vec![0usize; g.len()];
        for (r, room) in layout.rooms.iter().enumerate() {
            for &v in &room.viewpoints {
                seen[v] += 1;
                assert_eq!(layout.room_of[v], r);
            }
        }
        assert!(
            seen.iter().all(|c| *c == 1),
            "{scan}: rooms do not partition the viewpoints"
        );
        for a in 0..g.len() {
            for &(b, _) in g.neighbours(a) {
                if layout.door_on_edge(a, b).is_some() {
                    assert_ne!(
                        layout.room_of[a], layout.room_of[b],
                        "{scan}: door inside a room"
                    );
                }
                let dz = layout.floor_z[b] - layout.floor_z[a];
                assert_eq!(layout.climb(a, b) != 0.0, dz.abs() >= 0.45);
            }
        }
        // same seed, same layout
        let again = SceneLayout::build(g, SEED);
        assert_eq!(again.rooms, layout.rooms);
        assert_eq!(again.objects, layout.objects);
    }
}
