//! Semantics laid on a real scan graph: floors, rooms (spatial clusters of viewpoints) with a
//! type, objects at positions, doors where edges cross rooms and steps where edges climb.
//!
//! Everything is a deterministic function of the graph and the seed.
//!
//! - Floors: viewpoints joined by flat edges (height change under [`STEP_RISE`]) form flat
//!   regions; regions whose floor heights lie within [`FLOOR_GAP`] of each other form one floor.
//!   Regions of at most two viewpoints reached only by climbing edges are stair landings and
//!   form staircase rooms.
//! - Rooms: inside each flat region, seeds are chosen by farthest-point sampling (graph distance,
//!   at least [`ROOM_SPACING`] apart) and every viewpoint joins its nearest seed.
//! - Room types from size and shape (long thin rooms are hallways, tiny ones closets,
//!   bathrooms or laundries), the rest drawn from a weighted list, one kitchen per floor.
//! - Doors: one per pair of rooms per doorway, at the middle of a flat edge that joins them.
//! - Steps: at the middle of every climbing edge.
//! - Objects: drawn from the room type's furniture list, placed 0.6-1.5 m from a viewpoint.

use std::collections::{BTreeMap, HashMap};

use super::concepts::{Attribute, ObjectType, RoomType};
use super::rng::SplitMix64;
use crate::graph::ScanGraph;

/// Height change (metres) above which an edge climbs steps.
pub const STEP_RISE: f64 = 0.45;
/// Floor heights closer than this (metres) belong to the same floor.
pub const FLOOR_GAP: f64 = 1.5;
/// Minimum graph distance (metres) between two room seeds.
pub const ROOM_SPACING: f64 = 4.5;

/// A room: a set of viewpoints with a type.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    /// The room's type.
    pub kind: RoomType,
    /// Floor number, 0 the lowest.
    pub floor: usize,
    /// Its viewpoints (graph indices), ascending.
    pub viewpoints: Vec<usize>,
}

/// An object placed in the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// What it is.
    pub kind: ObjectType,
    /// How it looks.
    pub attribute: Attribute,
    /// Position of its visual centre, metres (scan coordinates).
    pub position: [f64; 3],
    /// The room it stands in.
    pub room: usize,
    /// The viewpoint it was placed next to.
    pub anchor: usize,
}

/// A doorway between two rooms.
#[derive(Debug, Clone, PartialEq)]
pub struct Door {
    /// Position of the doorway's centre, metres.
    pub position: [f64; 3],
    /// The two rooms it joins (smaller index first).
    pub rooms: (usize, usize),
    /// The viewpoints of the edge it was placed on.
    pub edge: (usize, usize),
}

/// A flight of steps along one climbing edge.
#[derive(Debug, Clone, PartialEq)]
pub struct Steps {
    /// Position of the middle of the flight, metres.
    pub position: [f64; 3],
    /// The edge's viewpoints, lower first.
    pub edge: (usize, usize),
}

/// The semantic layout of one scan.
#[derive(Debug, Clone)]
pub struct SceneLayout {
    /// The rooms.
    pub rooms: Vec<Room>,
    /// Room of each viewpoint.
    pub room_of: Vec<usize>,
    /// Floor height (camera position minus camera height) of each viewpoint.
    pub floor_z: Vec<f64>,
    /// The objects.
    pub objects: Vec<Object>,
    /// The doors.
    pub doors: Vec<Door>,
    /// The steps.
    pub steps: Vec<Steps>,
    /// Number of floors.
    pub floors: usize,
    door_of_edge: HashMap<(usize, usize), usize>,
}

fn edge_key(a: usize, b: usize) -> (usize, usize) {
    (a.min(b), a.max(b))
}

/// Disjoint-set forest over `n` items.
struct UnionFind(Vec<usize>);

impl UnionFind {
    fn new(n: usize) -> Self {
        Self((0..n).collect())
    }
    fn find(&mut self, mut x: usize) -> usize {
        while self.0[x] != x {
            self.0[x] = self.0[self.0[x]];
            x = self.0[x];
        }
        x
    }
    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            self.0[hi] = lo;
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        0.0
    } else {
        v[v.len() / 2]
    }
}

/// Ratio of the longer to the shorter principal axis of a set of 2-D points (1 for a point).
fn elongation(points: &[[f64; 2]]) -> f64 {
    let n = points.len() as f64;
    if points.len() < 2 {
        return 1.0;
    }
    let mx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let my = points.iter().map(|p| p[1]).sum::<f64>() / n;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    let (sxx, syy, sxy) = (sxx / n, syy / n, sxy / n);
    let tr = sxx + syy;
    let det = sxx * syy - sxy * sxy;
    let disc = (tr * tr / 4.0 - det).max(0.0).sqrt();
    let (l1, l2) = (tr / 2.0 + disc, (tr / 2.0 - disc).max(0.0));
    // 0.25 m of spread is always there (viewpoints are not points of zero extent)
    ((l1 + 0.0625) / (l2 + 0.0625)).sqrt()
}

impl SceneLayout {
    /// Lays semantics on `graph`, deterministically from `seed`.
    pub fn build(graph: &ScanGraph, seed: u64) -> Self {
        let n = graph.len();
        let mut rng = SplitMix64::for_tag(seed, &format!("layout/{}", graph.scan()));
        let vps = graph.viewpoints();
        let floor_z: Vec<f64> = vps.iter().map(|v| v.position[2] - v.height).collect();
        let climbs = |a: usize, b: usize| (floor_z[a] - floor_z[b]).abs() >= STEP_RISE;

        // flat regions
        let mut uf = UnionFind::new(n);
        for a in 0..n {
            for &(b, _) in graph.neighbours(a) {
                if !climbs(a, b) {
                    uf.union(a, b);
                }
            }
        }
        let mut regions: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for v in 0..n {
            let r = uf.find(v);
            regions.entry(r).or_default().push(v);
        }
        let regions: Vec<Vec<usize>> = regions.into_values().collect();
        let is_landing = |members: &[usize]| {
            members.len() <= 2
                && members
                    .iter()
                    .any(|&v| graph.neighbours(v).iter().any(|&(w, _)| climbs(v, w)))
        };

        // floors: cluster the regions' median floor heights (landings excluded)
        let mut region_z: Vec<(f64, usize)> = regions
            .iter()
            .enumerate()
            .filter(|(_, m)| !is_landing(m))
            .map(|(i, m)| {
                (
                    median(&mut m.iter().map(|&v| floor_z[v]).collect::<Vec<_>>()),
                    i,
                )
            })
            .collect();
        region_z.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut floor_of_region = vec![usize::MAX; regions.len()];
        let mut floors = 0;
        let mut last_z = f64::NEG_INFINITY;
        for &(z, i) in &region_z {
            if floors == 0 || z - last_z > FLOOR_GAP {
                floors += 1;
            }
            last_z = z;
            floor_of_region[i] = floors - 1;
        }
        let floors = floors.max(1);

        let mut rooms: Vec<Room> = Vec::new();
        let mut room_of = vec![usize::MAX; n];

        // staircases: landings joined by climbing edges form one staircase room
        let mut stair_uf = UnionFind::new(n);
        let landing_vps: Vec<usize> = regions
            .iter()
            .filter(|m| is_landing(m))
            .flatten()
            .copied()
            .collect();
        let landing_set: std::collections::HashSet<usize> = landing_vps.iter().copied().collect();
        for &v in &landing_vps {
            for &(w, _) in graph.neighbours(v) {
                if landing_set.contains(&w) {
                    stair_uf.union(v, w);
                }
            }
        }
        let mut stair_groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for &v in &landing_vps {
            let r = stair_uf.find(v);
            stair_groups.entry(r).or_default().push(v);
        }

        // rooms inside flat regions: farthest-point seeds, nearest-seed assignment
        for (ri, members) in regions.iter().enumerate() {
            if is_landing(members) {
                continue;
            }
            let first = members[rng.below(members.len())];
            let mut seeds = vec![first];
            let mut best: Vec<f64> = members.iter().map(|&v| graph.distance(v, first)).collect();
            loop {
                let (k, d) =
                    best.iter()
                        .enumerate()
                        .fold(
                            (0, f64::NEG_INFINITY),
                            |acc, (k, &d)| {
                                if d > acc.1 {
                                    (k, d)
                                } else {
                                    acc
                                }
                            },
                        );
                if d < ROOM_SPACING || !d.is_finite() {
                    break;
                }
                let s = members[k];
                seeds.push(s);
                for (j, &v) in members.iter().enumerate() {
                    best[j] = best[j].min(graph.distance(v, s));
                }
            }
            let base = rooms.len();
            for _ in &seeds {
                rooms.push(Room {
                    kind: RoomType::Hallway,
                    floor: floor_of_region[ri],
                    viewpoints: Vec::new(),
                });
            }
            for &v in members {
                let mut pick = 0;
                let mut pick_d = f64::INFINITY;
                for (k, &s) in seeds.iter().enumerate() {
                    let d = graph.distance(v, s);
                    if d < pick_d {
                        pick = k;
                        pick_d = d;
                    }
                }
                room_of[v] = base + pick;
                rooms[base + pick].viewpoints.push(v);
            }
        }
        for members in stair_groups.into_values() {
            let mean_z = members.iter().map(|&v| floor_z[v]).sum::<f64>() / members.len() as f64;
            let floor = region_z
                .iter()
                .filter(|(z, _)| *z <= mean_z + 0.1)
                .map(|(_, i)| floor_of_region[*i])
                .max()
                .unwrap_or(0);
            for &v in &members {
                room_of[v] = rooms.len();
            }
            rooms.push(Room {
                kind: RoomType::Stairs,
                floor,
                viewpoints: members,
            });
        }

        assign_room_types(graph, &mut rooms, floors, &mut rng);

        // doors and steps
        let mut doors: Vec<Door> = Vec::new();
        let mut door_of_edge = HashMap::new();
        let mut steps = Vec::new();
        for a in 0..n {
            for &(b, _) in graph.neighbours(a) {
                if b <= a {
                    continue;
                }
                let (pa, pb) = (vps[a].position, vps[b].position);
                let mid = [
                    (pa[0] + pb[0]) / 2.0,
                    (pa[1] + pb[1]) / 2.0,
                    (floor_z[a] + floor_z[b]) / 2.0,
                ];
                if climbs(a, b) {
                    let edge = if floor_z[a] <= floor_z[b] {
                        (a, b)
                    } else {
                        (b, a)
                    };
                    steps.push(Steps {
                        position: [mid[0], mid[1], mid[2] + 0.4],
                        edge,
                    });
                    continue;
                }
                let (ra, rb) = (room_of[a], room_of[b]);
                if ra == rb
                    || rooms[ra].kind == RoomType::Stairs
                    || rooms[rb].kind == RoomType::Stairs
                {
                    continue;
                }
                let pair = (ra.min(rb), ra.max(rb));
                let position = [mid[0], mid[1], mid[2] + 1.0];
                let near = doors.iter().position(|d| {
                    d.rooms == pair
                        && (d.position[0] - position[0]).hypot(d.position[1] - position[1]) < 1.2
                });
                let id = match near {
                    Some(id) => id,
                    None => {
                        doors.push(Door {
                            position,
                            rooms: pair,
                            edge: (a, b),
                        });
                        doors.len() - 1
                    }
                };
                door_of_edge.insert(edge_key(a, b), id);
            }
        }

        let objects = place_objects(graph, &rooms, &floor_z, &mut rng);
        SceneLayout {
            rooms,
            room_of,
            floor_z,
            objects,
            doors,
            steps,
            floors,
            door_of_edge,
        }
    }

    /// The type of the room viewpoint `v` is in.
    pub fn room_type(&self, v: usize) -> RoomType {
        self.rooms[self.room_of[v]].kind
    }

    /// The door on edge `a`-`b`, if the edge passes through one.
    pub fn door_on_edge(&self, a: usize, b: usize) -> Option<usize> {
        self.door_of_edge.get(&edge_key(a, b)).copied()
    }

    /// Height change of edge `a`-`b` if it climbs steps (positive going up from `a`), else 0.
    pub fn climb(&self, a: usize, b: usize) -> f64 {
        let dz = self.floor_z[b] - self.floor_z[a];
        if dz.abs() >= STEP_RISE {
            dz
        } else {
            0.0
        }
    }
}

/// Types every room that is not a staircase (those are typed when created; the others start as
/// placeholders).
fn assign_room_types(graph: &ScanGraph, rooms: &mut [Room], floors: usize, rng: &mut SplitMix64) {
    use RoomType::*;
    let mut kitchen_on_floor = vec![false; floors];
    let mut entrance_placed = false;
    // larger rooms first, so the kitchen and living rooms go to the big open spaces
    let mut order: Vec<usize> = (0..rooms.len()).collect();
    order.sort_by_key(|&r| (std::cmp::Reverse(rooms[r].viewpoints.len()), r));
    for r in order {
        if rooms[r].kind == Stairs {
            continue;
        }
        let size = rooms[r].viewpoints.len();
        let pts: Vec<[f64; 2]> = rooms[r]
            .viewpoints
            .iter()
            .map(|&v| {
                let p = graph.viewpoint(v).position;
                [p[0], p[1]]
            })
            .collect();
        let floor = rooms[r].floor.min(floors - 1);
        let kind = if size >= 3 && elongation(&pts) > 2.6 {
            Hallway
        } else if size <= 2 {
            let opts = [Closet, Bathroom, Laundry];
            opts[rng.weighted(&[0.4, 0.45, 0.15]).unwrap_or(0)]
        } else {
            let opts = [
                Bedroom, LivingRoom, Kitchen, DiningRoom, Office, Bathroom, Hallway, Entrance, Gym,
                Library, Balcony,
            ];
            let mut w = [3.0, 2.0, 2.5, 1.5, 1.5, 1.2, 1.0, 0.6, 0.4, 0.4, 0.4];
            if kitchen_on_floor[floor] {
                w[2] = 0.0;
            }
            if entrance_placed || floor != 0 {
                w[7] = 0.0;
            }
            opts[rng.weighted(&w).unwrap_or(0)]
        };
        if kind == Kitchen {
            kitchen_on_floor[floor] = true;
        }
        if kind == Entrance {
            entrance_placed = true;
        }
        rooms[r].kind = kind;
    }
}

fn place_objects(
    graph: &ScanGraph,
    rooms: &[Room],
    floor_z: &[f64],
    rng: &mut SplitMix64,
) -> Vec<Object> {
    let mut objects = Vec::new();
    for (r, room) in rooms.iter().enumerate() {
        let furniture = room.kind.furniture();
        let weights: Vec<f64> = furniture.iter().map(|(_, w)| *w).collect();
        let count = (1 + room.viewpoints.len() / 2).min(6);
        let mut used: Vec<ObjectType> = Vec::new();
        for _ in 0..count {
            let Some(k) = rng.weighted(&weights) else {
                break;
            };
            let kind = furniture[k].0;
            // at most two of a kind per room, so "the sofa" usually names one thing
            if used.iter().filter(|u| **u == kind).count() >= 2 {
                continue;
            }
            used.push(kind);
            let anchor = room.viewpoints[rng.below(room.viewpoints.len())];
            let p = graph.viewpoint(anchor).position;
            let angle = rng.range(0.0, std::f64::consts::TAU);
            let dist = rng.range(0.6, 1.5);
            let attribute = Attribute::ALL[rng.below(Attribute::ALL.len())];
            objects.push(Object {
                kind,
                attribute,
                position: [
                    p[0] + dist * angle.sin(),
                    p[1] + dist * angle.cos(),
                    floor_z[anchor] + kind.height(),
                ],
                room: r,
                anchor,
            });
        }
    }
    objects
}
