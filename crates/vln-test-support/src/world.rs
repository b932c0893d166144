//! The real R2R val_seen episodes over their real graphs, with hashed features.

use std::sync::Arc;

use vln_client::sim::World;
use vln_env::Episode;

use crate::HashFeatures;

/// Every bundled val_seen episode and a world over all 90 graphs whose features are
/// [`HashFeatures`] of `dim` floats per view. Tests pick their episodes with `step_by`.
pub fn val_seen(dim: usize) -> (World, Vec<Episode>) {
    let data = vln_env::repo_data_dir().join("r2r");
    let text =
        vln_env::read_maybe_gz(&data.join("R2R_val_seen.json")).expect("val_seen is bundled");
    let all = vln_env::Connectivity::load_bundled().expect("the bundled graphs load");
    let episodes = vln_env::parse_r2r("R2R_val_seen.json", &text, &all).expect("val_seen parses");
    let world = World {
        connectivity: Arc::new(all),
        features: Arc::new(HashFeatures::new(dim)),
    };
    (world, episodes)
}
