//! Walks that do not depend on the model, so their observations can be sent to any server.

use vln_api::Observation;
use vln_client::sim::{Walker, World};
use vln_env::Episode;

/// Up to `steps` observations of `episode`, moving to the first candidate after each one
/// (the walk ends early at a viewpoint without candidates or at the episode's goal).
pub fn first_candidate_walk(world: &World, episode: &Episode, steps: usize) -> Vec<Observation> {
    let mut walker = Walker::start(world, episode).expect("the episode's start is in the world");
    let mut out = Vec::new();
    while out.len() < steps {
        let o = walker.observation().expect("an observation");
        let stop = o.candidates.is_empty();
        out.push(o);
        if stop || walker.apply(0).expect("a move along an edge") {
            break;
        }
    }
    out
}
