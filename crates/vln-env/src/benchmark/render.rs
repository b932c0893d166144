//! View features: what lies in the direction of each of the 36 views, and how near.
//!
//! For a viewpoint, every nearby thing (objects, doors, steps, the rooms of the other viewpoints,
//! the open floor towards each navigable neighbour) adds weight to the concepts of the views
//! that look at it: `strength * visibility * exp(-distance / FALLOFF) * exp(KAPPA * (cos - 1))`,
//! where `cos` is the cosine between the view's centre and the thing's direction (a von
//! Mises-Fisher kernel: 0.32 at 30 degrees off centre, 0.01 at 60). Every view also shows the
//! room it stands in, walls where nothing is walkable, and the ceiling or floor by level.
//!
//! The feature of a view is `ReLU(sum_c w_c E_c + STYLE * s_scan + noise)`, with `E_c` the fixed
//! random concept embeddings ([`ConceptEmbeddings`]), `s_scan` a random per-scan "decor" vector
//! (it makes unseen houses look a little different) and Gaussian-like noise.
//!
//! Visibility stands in for walls: a thing anchored at viewpoint `a` is fully visible from `x`
//! when both are in the same room, or when the straight-line distance is close to the walking
//! distance (nothing in the way), and fades out as walking gets much longer than the straight
//! line (it is behind a wall).

use super::concepts::{Concept, ConceptEmbeddings};
use super::layout::SceneLayout;
use super::rng::SplitMix64;
use crate::graph::ScanGraph;
use crate::panorama::{view_elevation, view_heading, VIEWS};

/// Sharpness of the angular kernel.
pub const KAPPA: f64 = 8.5;
/// Distance falloff of a thing's weight, metres.
pub const FALLOFF: f64 = 3.0;
/// Things further than this (metres) are not seen.
pub const RANGE: f64 = 10.0;
/// Weights below this are dropped.
const MIN_WEIGHT: f32 = 1e-3;

/// Noise and decor levels of the rendered features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderParams {
    /// Standard deviation of the per-value noise.
    pub noise: f32,
    /// Weight of the per-scan decor vector.
    pub style: f32,
    /// Which draw of the per-value noise: 0 is the world's own features; `k > 0` renders the
    /// same houses, objects and decor through another draw of the sensor noise (a recapture:
    /// the house photographed again), for training-time augmentation.
    pub capture: u32,
}

impl Default for RenderParams {
    fn default() -> Self {
        Self {
            noise: 0.3,
            style: 0.3,
            capture: 0,
        }
    }
}

#[derive(Debug, Clone)]
struct Entity {
    concept: usize,
    position: [f64; 3],
    anchors: [usize; 2],
    strength: f64,
}

/// Unit vector of a view direction (heading 0 = +y, clockwise toward +x; elevation up).
pub fn direction(heading: f64, elevation: f64) -> [f64; 3] {
    [
        heading.sin() * elevation.cos(),
        heading.cos() * elevation.cos(),
        elevation.sin(),
    ]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn smoothstep(lo: f64, hi: f64, x: f64) -> f64 {
    let t = ((x - lo) / (hi - lo)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Renders the view features of one scan.
#[derive(Debug)]
pub struct SceneRenderer<'a> {
    graph: &'a ScanGraph,
    layout: &'a SceneLayout,
    embeddings: &'a ConceptEmbeddings,
    params: RenderParams,
    entities: Vec<Entity>,
    style: Vec<f32>,
    view_dirs: [[f64; 3]; VIEWS],
    seed: u64,
}

impl<'a> SceneRenderer<'a> {
    /// A renderer for `graph` with its `layout`.
    pub fn new(
        graph: &'a ScanGraph,
        layout: &'a SceneLayout,
        embeddings: &'a ConceptEmbeddings,
        params: RenderParams,
        seed: u64,
    ) -> Self {
        let mut entities = Vec::new();
        for o in &layout.objects {
            entities.push(Entity {
                concept: Concept::Object(o.kind).index(),
                position: o.position,
                anchors: [o.anchor, o.anchor],
                strength: o.kind.salience(),
            });
            entities.push(Entity {
                concept: Concept::Attribute(o.attribute).index(),
                position: o.position,
                anchors: [o.anchor, o.anchor],
                strength: 0.6 * o.kind.salience(),
            });
        }
        for d in &layout.doors {
            entities.push(Entity {
                concept: Concept::Door.index(),
                position: d.position,
                anchors: [d.edge.0, d.edge.1],
                strength: 1.3,
            });
        }
        for s in &layout.steps {
            entities.push(Entity {
                concept: Concept::Steps.index(),
                position: s.position,
                anchors: [s.edge.0, s.edge.1],
                strength: 1.4,
            });
        }
        for (v, vp) in graph.viewpoints().iter().enumerate() {
            let p = vp.position;
            entities.push(Entity {
                concept: Concept::Room(layout.room_type(v)).index(),
                position: [p[0], p[1], layout.floor_z[v] + 1.0],
                anchors: [v, v],
                strength: 0.45,
            });
        }
        let mut rng = SplitMix64::for_tag(seed, &format!("style/{}", graph.scan()));
        let style = (0..embeddings.dim()).map(|_| rng.normal() as f32).collect();
        let mut view_dirs = [[0.0; 3]; VIEWS];
        for (v, d) in view_dirs.iter_mut().enumerate() {
            *d = direction(view_heading(v), view_elevation(v));
        }
        Self {
            graph,
            layout,
            embeddings,
            params,
            entities,
            style,
            view_dirs,
            seed,
        }
    }

    /// How visible a thing anchored at `anchor` is from viewpoint `x`, in [0, 1].
    fn visibility(&self, x: usize, anchor: usize) -> f64 {
        if x == anchor || self.layout.room_of[x] == self.layout.room_of[anchor] {
            return 1.0;
        }
        let straight = norm(sub(
            self.graph.viewpoint(anchor).position,
            self.graph.viewpoint(x).position,
        ));
        let walk = self.graph.distance(x, anchor);
        if !walk.is_finite() || walk <= 0.0 {
            return 0.0;
        }
        smoothstep(0.55, 0.9, straight / walk)
    }

    /// Adds a thing at `position` to the concept weights of every view that sees it.
    fn splat(
        &self,
        weights: &mut [f32],
        cam: [f64; 3],
        position: [f64; 3],
        concept: usize,
        w: f64,
    ) {
        let rel = sub(position, cam);
        let dist = norm(rel).max(0.3);
        let u = [rel[0] / dist, rel[1] / dist, rel[2] / dist];
        let near = w * (-dist / FALLOFF).exp();
        // very close things fill a wider part of the panorama
        let kappa = KAPPA * dist.clamp(0.5, 1.0);
        for (v, d) in self.view_dirs.iter().enumerate() {
            let cos = d[0] * u[0] + d[1] * u[1] + d[2] * u[2];
            if cos < 0.3 {
                continue;
            }
            let k = near * (kappa * (cos - 1.0)).exp();
            weights[v * Concept::COUNT + concept] += k as f32;
        }
    }

    /// The concept weights of the 36 views of viewpoint `x`: `36 * Concept::COUNT` values,
    /// view-major.
    pub fn view_weights(&self, x: usize) -> Vec<f32> {
        let c = Concept::COUNT;
        let mut w = vec![0f32; VIEWS * c];
        let cam = self.graph.viewpoint(x).position;
        for e in &self.entities {
            if e.anchors[0] == x && e.anchors[1] == x && self.is_room_entity(e) {
                continue; // the viewpoint's own room presence is the ambient term below
            }
            let rel = sub(e.position, cam);
            if norm(rel) > RANGE {
                continue;
            }
            let vis = self
                .visibility(x, e.anchors[0])
                .max(self.visibility(x, e.anchors[1]));
            if vis <= 0.0 {
                continue;
            }
            self.splat(&mut w, cam, e.position, e.concept, e.strength * vis);
        }
        // open floor towards each navigable neighbour (camera to camera, like the candidates)
        let open = Concept::OpenFloor.index();
        for &(nb, _) in self.graph.neighbours(x) {
            let p = self.graph.viewpoint(nb).position;
            self.splat(&mut w, cam, p, open, 1.6);
        }
        let ambient = Concept::Room(self.layout.room_type(x)).index();
        for v in 0..VIEWS {
            let row = &mut w[v * c..(v + 1) * c];
            row[ambient] += 0.4;
            let level = v / 12;
            if level < 2 {
                row[Concept::Wall.index()] += 0.8 * (1.0 - (2.0 * row[open]).min(1.0));
            }
            match level {
                0 => row[Concept::Ground.index()] += 0.6,
                2 => row[Concept::Ceiling.index()] += 0.6,
                _ => {}
            }
        }
        w
    }

    fn is_room_entity(&self, e: &Entity) -> bool {
        e.concept < super::concepts::RoomType::ALL.len()
    }

    /// Renders the `36 * dim` features of viewpoint `x` into `out` (view-major).
    pub fn render(&self, x: usize, out: &mut [f32]) {
        let dim = self.embeddings.dim();
        let c = Concept::COUNT;
        let weights = self.view_weights(x);
        let (scan, id) = (self.graph.scan(), &self.graph.viewpoint(x).id);
        // capture 0 keeps the original tag, so the world's own features are unchanged
        let tag = match self.params.capture {
            0 => format!("noise/{scan}/{id}"),
            k => format!("noise/{k}/{scan}/{id}"),
        };
        let mut rng = SplitMix64::for_tag(self.seed, &tag);
        rng.fill_noise(out, self.params.noise);
        for v in 0..VIEWS {
            let row = &mut out[v * dim..(v + 1) * dim];
            let style = self.params.style;
            for (o, s) in row.iter_mut().zip(&self.style) {
                *o += style * s;
            }
            for (k, &wk) in weights[v * c..(v + 1) * c].iter().enumerate() {
                if wk < MIN_WEIGHT {
                    continue;
                }
                for (o, e) in row.iter_mut().zip(self.embeddings.get(k)) {
                    *o += wk * e;
                }
            }
            for o in row.iter_mut() {
                *o = o.max(0.0);
            }
        }
    }
}
