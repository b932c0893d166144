//! Instructions: varied templates over a path, grounded in the layout.
//!
//! A path is first reduced to facts ([`PathFacts`]): for every hop the turn relative to the
//! agent's heading, whether it climbs steps or passes a door, the room it enters, and the doors
//! it passes on either side without taking them. Each phrasing then walks the facts, merging
//! hops into clauses (a turn and the straight walk after it, a flight of stairs, a doorway) and
//! choosing words at random from the phrasing's own stream, and ends with where to stop.
//!
//! Counting clauses ("take the second door on your left") are the history-dependent ones: at the
//! first door on the left the local view is the same as at the second, but the right action is
//! to walk on, so an agent must remember how many it has passed. An instruction that uses one is
//! marked `needs_memory`.

use std::collections::BTreeSet;

use super::concepts::RoomType;
use super::layout::SceneLayout;
use super::rng::SplitMix64;
use crate::graph::{heading_elevation, normalize_angle, ScanGraph};

/// One generated instruction.
#[derive(Debug, Clone, PartialEq)]
pub struct Instruction {
    /// The text.
    pub text: String,
    /// Whether following it needs memory of what was passed (a counting clause).
    pub needs_memory: bool,
}

/// A turn, by how far the next hop lies from the agent's heading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// Within 35 degrees.
    Straight,
    /// 35 to 70 degrees to the left.
    SlightLeft,
    /// 35 to 70 degrees to the right.
    SlightRight,
    /// 70 to 145 degrees to the left.
    Left,
    /// 70 to 145 degrees to the right.
    Right,
    /// More than 145 degrees.
    Around,
}

impl Turn {
    /// Classifies a relative heading (radians, positive to the right).
    pub fn of(relative: f64) -> Turn {
        let d = relative.to_degrees();
        let a = d.abs();
        if a < 35.0 {
            Turn::Straight
        } else if a < 70.0 {
            if d < 0.0 {
                Turn::SlightLeft
            } else {
                Turn::SlightRight
            }
        } else if a < 145.0 {
            if d < 0.0 {
                Turn::Left
            } else {
                Turn::Right
            }
        } else {
            Turn::Around
        }
    }
}

/// Left (0) or right (1) of the agent: relative headings 30 to 150 degrees to either side.
pub fn side_of(relative: f64) -> Option<usize> {
    let d = relative.to_degrees();
    if (-150.0..=-30.0).contains(&d) {
        Some(0)
    } else if (30.0..=150.0).contains(&d) {
        Some(1)
    } else {
        None
    }
}

const SIDE: [&str; 2] = ["left", "right"];

/// The facts of one hop of a path.
#[derive(Debug, Clone)]
pub struct Hop {
    /// Viewpoint left.
    pub from: usize,
    /// Viewpoint reached.
    pub to: usize,
    /// Heading of the move relative to the agent's heading at `from`, radians.
    pub turn: f64,
    /// Height climbed (0 for a flat hop).
    pub climb: f64,
    /// The door passed, if any.
    pub door: Option<usize>,
    /// Doors at `from` on the agent's left and right that this hop does not take.
    pub side_doors: [Vec<usize>; 2],
}

impl Hop {
    fn is_straight_walk(&self) -> bool {
        self.climb == 0.0 && self.door.is_none() && Turn::of(self.turn) == Turn::Straight
    }
}

/// A path reduced to what instructions talk about.
#[derive(Debug, Clone)]
pub struct PathFacts<'a> {
    graph: &'a ScanGraph,
    layout: &'a SceneLayout,
    /// The hops, in order.
    pub hops: Vec<Hop>,
    /// The goal viewpoint.
    pub goal: usize,
}

/// Where the counting clause of a run applies: the hop that takes the door, its side, and the
/// number of distinct doors passed on that side before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Ordinal {
    hop: usize,
    side: usize,
    passed: usize,
}

impl<'a> PathFacts<'a> {
    /// Facts of `path` (graph indices, at least two) walked from absolute heading `heading`.
    pub fn new(
        graph: &'a ScanGraph,
        layout: &'a SceneLayout,
        path: &[usize],
        heading: f64,
    ) -> Self {
        let mut hops = Vec::with_capacity(path.len().saturating_sub(1));
        let mut agent = heading;
        for (i, w) in path.windows(2).enumerate() {
            let (a, b) = (w[0], w[1]);
            let here = graph.viewpoint(a).position;
            let (h, _) = heading_elevation(here, graph.viewpoint(b).position);
            let came_from = if i > 0 { Some(path[i - 1]) } else { None };
            let mut side_doors = [Vec::new(), Vec::new()];
            for &(nb, _) in graph.neighbours(a) {
                if nb == b || Some(nb) == came_from {
                    continue;
                }
                let Some(d) = layout.door_on_edge(a, nb) else {
                    continue;
                };
                let (hn, _) = heading_elevation(here, graph.viewpoint(nb).position);
                if let Some(s) = side_of(normalize_angle(hn - agent)) {
                    if !side_doors[s].contains(&d) {
                        side_doors[s].push(d);
                    }
                }
            }
            hops.push(Hop {
                from: a,
                to: b,
                turn: normalize_angle(h - agent),
                climb: layout.climb(a, b),
                door: layout.door_on_edge(a, b),
                side_doors,
            });
            agent = h;
        }
        let goal = path.last().copied().unwrap_or(0);
        Self {
            graph,
            layout,
            hops,
            goal,
        }
    }

    /// A counting clause for the walk `start..j` ending with a door hop `j`, if one applies.
    fn ordinal(&self, count_from: usize, j: usize) -> Option<Ordinal> {
        let hop = self.hops.get(j)?;
        let door = hop.door?;
        if hop.climb != 0.0 {
            return None;
        }
        let side = side_of(hop.turn)?;
        if !hop.side_doors[side].is_empty() {
            return None; // another door on the same side right here: ambiguous
        }
        let passed: BTreeSet<usize> = self.hops[count_from..j]
            .iter()
            .flat_map(|h| h.side_doors[side].iter().copied())
            .filter(|d| *d != door)
            .collect();
        (1..=3).contains(&passed.len()).then_some(Ordinal {
            hop: j,
            side,
            passed: passed.len(),
        })
    }

    /// Whether some phrasing of this path can use a counting clause.
    pub fn has_counting(&self) -> bool {
        let n = self.hops.len();
        let mut i = 0;
        while i < n {
            let h = &self.hops[i];
            if h.climb != 0.0 || h.door.is_some() {
                i += 1;
                continue;
            }
            let turned = Turn::of(h.turn) != Turn::Straight;
            let mut j = i + 1;
            while j < n && self.hops[j].is_straight_walk() {
                j += 1;
            }
            if self.ordinal(i + usize::from(turned), j).is_some() {
                return true;
            }
            i = j;
        }
        false
    }

    fn room_name(&self, v: usize, rng: &mut SplitMix64) -> &'static str {
        room_word(self.layout.room_type(v), rng)
    }

    /// "the sofa" or "the red sofa": an object's name, with its attribute half of the time.
    fn object_words(&self, object: usize, rng: &mut SplitMix64) -> String {
        let o = &self.layout.objects[object];
        let name = pick(rng, o.kind.names());
        if rng.chance(0.5) {
            format!("{} {name}", pick(rng, o.attribute.names()))
        } else {
            name
        }
    }

    /// The nearest landmark object within `radius` metres of viewpoint `v`, in its room.
    fn landmark_near(&self, v: usize, radius: f64) -> Option<usize> {
        let p = self.graph.viewpoint(v).position;
        let room = self.layout.room_of[v];
        self.layout
            .objects
            .iter()
            .enumerate()
            .filter(|(_, o)| o.room == room && o.kind.is_landmark())
            .map(|(k, o)| ((o.position[0] - p[0]).hypot(o.position[1] - p[1]), k))
            .filter(|(d, _)| *d <= radius)
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, k)| k)
    }

    /// Writes phrasing number `k` of the path with its own random stream.
    pub fn describe(&self, rng: &mut SplitMix64) -> Instruction {
        let n = self.hops.len();
        let mut clauses: Vec<String> = Vec::new();
        let mut memory = false;
        let mut i = 0;
        while i < n {
            let h = &self.hops[i];
            let turn = Turn::of(h.turn);
            if h.climb != 0.0 {
                let up = h.climb > 0.0;
                let mut j = i + 1;
                while j < n && (self.hops[j].climb > 0.0) == up && self.hops[j].climb != 0.0 {
                    j += 1;
                }
                clauses.push(self.stairs_clause(turn, up, rng));
                i = j;
                continue;
            }
            if h.door.is_some() {
                clauses.push(self.door_clause(h, rng));
                i += 1;
                continue;
            }
            let turned = turn != Turn::Straight;
            let mut j = i + 1;
            while j < n && self.hops[j].is_straight_walk() {
                j += 1;
            }
            let lead = turned.then(|| self.turn_phrase(turn, Some(h.from), rng));
            if let Some(ord) = self.ordinal(i + usize::from(turned), j) {
                if rng.chance(0.9) {
                    let body = self.ordinal_clause(ord, rng);
                    clauses.push(match lead {
                        Some(t) => format!("{t} and {body}"),
                        None => body,
                    });
                    memory = true;
                    i = ord.hop + 1;
                    continue;
                }
            }
            let body = self.walk_clause(i, j, turned, rng);
            clauses.push(match (lead, body) {
                (Some(t), Some(b)) => format!("{t} and {b}"),
                (Some(t), None) => t,
                (None, Some(b)) => b,
                (None, None) => forward_phrase(rng),
            });
            i = j;
        }
        if let Some(first) = clauses.first_mut() {
            if rng.chance(0.3) {
                let lead = pick(
                    rng,
                    &[
                        "please ",
                        "okay, ",
                        "alright, ",
                        "now ",
                        "first, ",
                        "from here, ",
                        "starting here, ",
                        "to begin, ",
                        "to start, ",
                        "ok, ",
                        "so, ",
                        "from where you are, ",
                    ],
                );
                *first = format!("{lead}{first}");
            }
        }
        let stop = self.stop_clause(rng);
        Instruction {
            text: join(clauses, stop, rng),
            needs_memory: memory,
        }
    }

    fn turn_phrase(&self, turn: Turn, at: Option<usize>, rng: &mut SplitMix64) -> String {
        let side = match turn {
            Turn::Left | Turn::SlightLeft => "left",
            _ => "right",
        };
        let base = match turn {
            Turn::Straight => "go straight".to_string(),
            Turn::Left | Turn::Right => pick(
                rng,
                &[
                    &format!("turn {side}"),
                    &format!("turn {side}"),
                    &format!("make a {side}"),
                    &format!("take a {side}"),
                    &format!("go {side}"),
                    &format!("head {side}"),
                    &format!("turn to your {side}"),
                    &format!("turn to the {side}"),
                    &format!("hang a {side}"),
                    &format!("make a sharp {side}"),
                    &format!("make a {side} turn"),
                    &format!("take a {side} turn"),
                    &format!("swing {side}"),
                ],
            ),
            Turn::SlightLeft | Turn::SlightRight => pick(
                rng,
                &[
                    &format!("bear {side}"),
                    &format!("turn slightly {side}"),
                    &format!("go slightly {side}"),
                    &format!("make a slight {side}"),
                    &format!("take a slight {side}"),
                    &format!("turn a little to the {side}"),
                    &format!("turn a bit to your {side}"),
                    &format!("head slightly {side}"),
                    &format!("curve {side}"),
                ],
            ),
            Turn::Around => {
                return pick(
                    rng,
                    &[
                        "turn around",
                        "turn around",
                        "turn back",
                        "go back",
                        "head back",
                        "make a u turn",
                        "turn all the way around",
                        "spin around",
                        "double back",
                        "reverse direction",
                        "turn to face the other way",
                        "face the opposite direction",
                    ],
                );
            }
        };
        if rng.chance(0.35) {
            if let Some(obj) = at.and_then(|v| self.landmark_near(v, 1.8)) {
                let words = self.object_words(obj, rng);
                if rng.chance(0.3) {
                    let at = pick(rng, &["at", "by", "when you reach", "once you get to"]);
                    return format!("{at} the {words}, {base}");
                }
                let at = pick(
                    rng,
                    &["at", "by", "next to", "near", "beside", "when you reach"],
                );
                return format!("{base} {at} the {words}");
            }
        }
        base
    }

    fn stairs_clause(&self, turn: Turn, up: bool, rng: &mut SplitMix64) -> String {
        let body = if up {
            pick(
                rng,
                &[
                    "go up the stairs",
                    "walk up the stairs",
                    "climb the stairs",
                    "head upstairs",
                    "walk up the steps",
                    "take the stairs up",
                    "go upstairs",
                    "climb up the flight of stairs",
                    "climb the steps",
                    "head up the stairs",
                    "go up the staircase",
                    "walk upstairs",
                    "make your way up the stairs",
                    "take the steps up",
                    "walk up the flight of steps",
                ],
            )
        } else {
            pick(
                rng,
                &[
                    "go down the stairs",
                    "walk down the stairs",
                    "head downstairs",
                    "walk down the steps",
                    "take the stairs down",
                    "go downstairs",
                    "descend the stairs",
                    "descend the steps",
                    "head down the stairs",
                    "go down the staircase",
                    "walk downstairs",
                    "make your way down the stairs",
                    "take the steps down",
                    "climb down the stairs",
                ],
            )
        };
        match turn {
            Turn::Straight => body,
            t => format!("{} and {body}", self.turn_phrase(t, None, rng)),
        }
    }

    fn door_clause(&self, h: &Hop, rng: &mut SplitMix64) -> String {
        let room = self.room_name(h.to, rng);
        let from_room = self.room_name(h.from, rng);
        let same_kind = self.layout.room_type(h.to) == self.layout.room_type(h.from);
        let turn = Turn::of(h.turn);
        let door = pick(rng, &["door", "door", "doorway", "open door"]);
        let through = pick(
            rng,
            &[
                "go through",
                "walk through",
                "pass through",
                "step through",
                "head through",
                "exit through",
                "move through",
                "make your way through",
            ],
        );
        if let Some(s) = side_of(h.turn) {
            let side = SIDE[s];
            let on = on_side(s, rng);
            let mut opts = vec![
                format!("take the {door} {on}"),
                format!("{through} the {door} {on}"),
                format!("turn {side} through the {door}"),
                format!("turn {side} and {through} the {door}"),
                format!("use the {door} {on}"),
            ];
            if !same_kind {
                opts.push(format!("enter the {room} {on}"));
                opts.push(format!("turn {side} into the {room}"));
                opts.push(format!("{through} the {door} {on} into the {room}"));
                opts.push(format!("head into the {room} {on}"));
                opts.push(format!("turn {side} and enter the {room}"));
                opts.push(format!("go into the {room} {on}"));
            }
            return pick_owned(rng, opts);
        }
        let mut opts = vec![
            format!("{through} the {door}"),
            format!("{through} the {door} ahead"),
            "go out the door".to_string(),
        ];
        if !same_kind {
            opts.push(format!("enter the {room}"));
            opts.push(format!("walk into the {room}"));
            opts.push(format!("{through} the {door} into the {room}"));
            opts.push(format!("exit the {from_room}"));
            opts.push(format!("leave the {from_room}"));
            opts.push(format!("step into the {room}"));
            opts.push(format!("head into the {room}"));
            opts.push(format!("go into the {room}"));
            opts.push(format!("make your way into the {room}"));
            opts.push(format!("continue into the {room}"));
            opts.push(format!("move into the {room}"));
        }
        let body = pick_owned(rng, opts);
        match turn {
            Turn::Straight => body,
            t => format!("{} and {body}", self.turn_phrase(t, None, rng)),
        }
    }

    fn ordinal_clause(&self, ord: Ordinal, rng: &mut SplitMix64) -> String {
        const NTH: [&str; 5] = ["first", "second", "third", "fourth", "fifth"];
        const COUNT: [&str; 4] = ["no", "one", "two", "three"];
        let nth = NTH[ord.passed];
        let on = on_side(ord.side, rng);
        let forward = forward_phrase(rng);
        let walk = walk_verb(rng);
        let door = pick(rng, &["door", "doorway"]);
        let mut opts = vec![
            format!("{forward} and take the {nth} {door} {on}"),
            format!("take the {nth} {door} {on}"),
            format!("go through the {nth} {door} {on}"),
            format!("continue until the {nth} {door} {on} and go through it"),
            format!("keep going until you reach the {nth} {door} {on} and go through it"),
            format!("keep going and enter the {nth} {door} {on}"),
            format!("{walk} to the {nth} {door} {on} and go through it"),
        ];
        if ord.passed == 1 {
            opts.push(format!(
                "{walk} past the first {door} {on} and take the next one"
            ));
            opts.push(format!("skip the first {door} {on} and take the next one"));
            opts.push(format!(
                "ignore the first {door} {on} and go through the next one"
            ));
        } else {
            let count = COUNT[ord.passed];
            opts.push(format!("pass {count} doors {on} and take the next one"));
            opts.push(format!(
                "{walk} past {count} doors {on} and take the next one"
            ));
            opts.push(format!(
                "skip {count} doors {on} and go through the next one"
            ));
        }
        let mut text = pick_owned(rng, opts);
        let to = self.hops[ord.hop].to;
        if rng.chance(0.4) {
            let room = self.room_name(to, rng);
            let into = pick(rng, &[" into the", " to enter the", " and enter the"]);
            text.push_str(&format!("{into} {room}"));
        }
        text
    }

    /// The walk over hops `start..end` (the first possibly turned, already said).
    fn walk_clause(
        &self,
        start: usize,
        end: usize,
        turned: bool,
        rng: &mut SplitMix64,
    ) -> Option<String> {
        let len = end - start;
        let mut opts: Vec<(String, f64)> = Vec::new();
        let walk_room = self.layout.room_type(self.hops[start].to);
        // a room passed on one side (a door not taken)
        let count_from = start + usize::from(turned);
        for h in &self.hops[count_from..end] {
            for (doors, side) in h.side_doors.iter().zip(SIDE) {
                if let [d] = doors.as_slice() {
                    let (ra, rb) = self.layout.doors[*d].rooms;
                    let here = self.layout.room_of[h.from];
                    let other = if ra == here { rb } else { ra };
                    let kind = self.layout.rooms[other].kind;
                    if kind != walk_room && kind != RoomType::Stairs {
                        let word = room_word(kind, rng);
                        let past = pick(rng, &["walk past", "go past", "pass", "go by"]);
                        let on = on_side(usize::from(side == "right"), rng);
                        opts.push((format!("{past} the {word} {on}"), 2.0));
                    }
                }
            }
        }
        // an object passed or reached
        for (k, h) in self.hops[start..end].iter().enumerate() {
            if let Some(obj) = self.landmark_near(h.to, 1.6) {
                let obj = self.object_words(obj, rng);
                if k + 1 == len {
                    let forward = forward_phrase(rng);
                    let walk = walk_verb(rng);
                    let reach = pick(
                        rng,
                        &["until you reach", "until you get to", "until you come to"],
                    );
                    opts.push((format!("{forward} {reach} the {obj}"), 1.5));
                    let toward = pick(rng, &["towards", "toward", "to", "over to", "up to"]);
                    opts.push((format!("{walk} {toward} the {obj}"), 1.0));
                    opts.push((format!("approach the {obj}"), 0.5));
                    opts.push((format!("head towards the {obj}"), 0.5));
                } else {
                    let walk = walk_verb(rng);
                    let past = pick(rng, &["past", "by", "past", "beyond"]);
                    opts.push((format!("{walk} {past} the {obj}"), 1.5));
                    opts.push((format!("pass the {obj}"), 0.5));
                }
            }
        }
        let room = room_word(walk_room, rng);
        match walk_room {
            RoomType::Hallway => {
                let walk = walk_verb(rng);
                let along = pick(rng, &["down", "along", "down", "through"]);
                opts.push((format!("{walk} {along} the {room}"), 2.0));
                opts.push((format!("follow the {room}"), 1.0));
                opts.push((format!("go along the {room}"), 0.5));
            }
            RoomType::Stairs => {}
            _ if len >= 2 => {
                let walk = walk_verb(rng);
                let across = pick(rng, &["through", "across", "through"]);
                opts.push((format!("{walk} {across} the {room}"), 1.5));
                opts.push((format!("cross the {room}"), 0.7));
                opts.push((format!("pass through the {room}"), 0.5));
            }
            _ => {}
        }
        if turned {
            if len == 1 {
                return if rng.chance(0.5) {
                    None
                } else {
                    Some(pick(
                        rng,
                        &[
                            "walk forward",
                            "take a step",
                            "walk ahead",
                            "take a step forward",
                            "take one step",
                            "move ahead a little",
                            "take a couple of steps",
                            "walk a short distance",
                            "step forward",
                        ],
                    ))
                };
            }
            opts.push((forward_phrase(rng), 1.0));
            opts.push(("continue".into(), 0.3));
            opts.push(("keep going".into(), 0.3));
            opts.push(("carry on".into(), 0.2));
        } else {
            opts.push((forward_phrase(rng), 3.0));
            opts.push((forward_phrase(rng), 2.0));
        }
        let weights: Vec<f64> = opts.iter().map(|o| o.1).collect();
        rng.weighted(&weights).map(|k| opts.swap_remove(k).0)
    }

    fn stop_clause(&self, rng: &mut SplitMix64) -> String {
        let mut opts: Vec<(String, f64)> = Vec::new();
        if let Some(obj) = self.landmark_near(self.goal, 1.8) {
            let obj = self.object_words(obj, rng);
            let stop = pick(
                rng,
                &["stop", "stop", "wait", "halt", "stand", "come to a stop"],
            );
            let near = pick(
                rng,
                &[
                    "next to",
                    "by",
                    "in front of",
                    "beside",
                    "near",
                    "close to",
                    "right next to",
                    "right by",
                    "directly in front of",
                    "immediately beside",
                    "just in front of",
                ],
            );
            opts.push((format!("{stop} {near} the {obj}"), 5.0));
            let reach = pick(
                rng,
                &[
                    "when you reach",
                    "once you reach",
                    "when you get to",
                    "as soon as you reach",
                    "once you arrive at",
                ],
            );
            opts.push((format!("{stop} {reach} the {obj}"), 1.5));
            opts.push((format!("your destination is next to the {obj}"), 0.5));
            opts.push((format!("the goal is beside the {obj}"), 0.3));
        }
        if let Some(last) = self.hops.last() {
            let room = self.room_name(last.to, rng);
            let stop = pick(rng, &["stop", "stop", "wait", "halt", "stand"]);
            if last.climb != 0.0 {
                let end = if last.climb > 0.0 { "top" } else { "bottom" };
                let stairs = pick(rng, &["stairs", "stairs", "steps", "staircase"]);
                opts.push((format!("{stop} at the {end} of the {stairs}"), 4.0));
                opts.push((format!("wait at the {end} of the {stairs}"), 1.0));
            } else if self.layout.room_of[last.to] != self.layout.room_of[last.from] {
                opts.push((format!("{stop} just inside the {room}"), 2.0));
                opts.push((format!("wait once you enter the {room}"), 1.5));
                let doorway = pick(rng, &["doorway", "door", "entrance"]);
                opts.push((format!("{stop} in the {doorway}"), 1.0));
                opts.push((format!("{stop} as soon as you are in the {room}"), 0.8));
                opts.push((format!("{stop} once you step into the {room}"), 0.6));
            } else {
                opts.push((format!("{stop} in the {room}"), 1.0));
                opts.push((format!("wait inside the {room}"), 0.7));
                opts.push((format!("{stop} there in the {room}"), 0.3));
            }
        }
        opts.push(("stop".into(), 0.4));
        opts.push(("wait there".into(), 0.4));
        opts.push(("halt there".into(), 0.2));
        opts.push(("stop there".into(), 0.2));
        opts.push(("come to a stop".into(), 0.2));
        opts.push(("stand still".into(), 0.1));
        let weights: Vec<f64> = opts.iter().map(|o| o.1).collect();
        let mut text = rng
            .weighted(&weights)
            .map(|k| opts.swap_remove(k).0)
            .unwrap_or_else(|| "stop".into());
        if rng.chance(0.2) {
            let tail = pick(
                rng,
                &[
                    " and wait",
                    " and wait there",
                    ". You are done",
                    ". You have arrived",
                    ". That is your destination",
                    ". This is your goal",
                    ". That is it",
                    ". You have reached your destination",
                    ". Your journey ends here",
                    ". This is the end of your trip",
                    ". That is where you should finish",
                    ". Wait there for further instructions",
                    ". You made it",
                    " and remain there",
                    " and stay there",
                ],
            );
            text.push_str(&tail);
        }
        text
    }
}

/// "on your left", "to the left", ...: where something lies, left (0) or right (1).
fn on_side(side: usize, rng: &mut SplitMix64) -> String {
    let s = SIDE[side];
    pick(
        rng,
        &[
            &format!("on your {s}"),
            &format!("on your {s}"),
            &format!("on the {s}"),
            &format!("to your {s}"),
            &format!("to the {s}"),
            &format!("on your {s} side"),
            &format!("on the {s} side"),
            &format!("on your {s} hand side"),
        ],
    )
}

/// A verb of walking that takes a direction or a preposition after it.
fn walk_verb(rng: &mut SplitMix64) -> String {
    pick(
        rng,
        &[
            "walk",
            "walk",
            "go",
            "head",
            "proceed",
            "move",
            "continue",
            "make your way",
            "keep walking",
            "travel",
            "stroll",
            "advance",
        ],
    )
}

/// "walk forward", "keep going straight ahead", ...: a straight walk.
fn forward_phrase(rng: &mut SplitMix64) -> String {
    let verb = pick(
        rng,
        &[
            "walk",
            "walk",
            "go",
            "head",
            "proceed",
            "move",
            "continue",
            "keep going",
            "keep walking",
            "keep moving",
            "carry on",
        ],
    );
    let dir = pick(
        rng,
        &[
            "forward",
            "forward",
            "straight",
            "ahead",
            "straight ahead",
            "forwards",
            "onward",
            "straight on",
        ],
    );
    format!("{verb} {dir}")
}

fn room_word(kind: RoomType, rng: &mut SplitMix64) -> &'static str {
    rng.choose(kind.names())
        .copied()
        .unwrap_or_else(|| kind.name())
}

fn pick(rng: &mut SplitMix64, opts: &[&str]) -> String {
    rng.choose(opts).copied().unwrap_or_default().to_string()
}

fn pick_owned(rng: &mut SplitMix64, mut opts: Vec<String>) -> String {
    if opts.is_empty() {
        return String::new();
    }
    let k = rng.below(opts.len());
    opts.swap_remove(k)
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

/// Joins clauses into sentences: a connective (", then", " and", ". After that,", ...) or a full
/// stop between clauses.
fn join(clauses: Vec<String>, stop: String, rng: &mut SplitMix64) -> String {
    // (separator, starts a sentence, weight)
    const SEPS: [(&str, bool, f64); 17] = [
        (". ", true, 3.0),
        (". Then ", true, 0.6),
        (". Next, ", true, 0.5),
        (". After that, ", true, 0.5),
        (". From there, ", true, 0.4),
        (". Now ", true, 0.3),
        (". Afterwards, ", true, 0.2),
        (". Once you do that, ", true, 0.2),
        (". Following that, ", true, 0.15),
        (". Subsequently, ", true, 0.1),
        (", then ", false, 2.5),
        (" and ", false, 2.0),
        (" and then ", false, 0.8),
        (", and then ", false, 0.4),
        (", next ", false, 0.2),
        (", after that ", false, 0.2),
        (" then ", false, 0.3),
    ];
    let weights: Vec<f64> = SEPS.iter().map(|s| s.2).collect();
    let mut text = String::new();
    for (k, clause) in clauses.into_iter().chain(std::iter::once(stop)).enumerate() {
        let sentence_start = if k == 0 {
            true
        } else {
            let (sep, starts, _) = SEPS[rng.weighted(&weights).unwrap_or(0)];
            text.push_str(sep);
            starts && sep == ". "
        };
        if sentence_start {
            text.push_str(&capitalise(&clause));
        } else {
            text.push_str(&clause);
        }
    }
    text.push('.');
    text
}
