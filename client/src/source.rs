//! Where episodes and the world come from: real R2R files plus a feature store, or by
//! default the bundled benchmark (generated into the cache on first use).

use std::path::PathBuf;

use clap::Args;
use vln_env::benchmark::{self, BenchmarkConfig, Split};
use vln_env::{data, load_r2r, Episode};

use crate::error::{ClientError, Result};
use crate::sim::World;

/// Episode set and world flags shared by `replay`, `episode` and `load`.
#[derive(Debug, Clone, Args)]
pub struct SourceArgs {
    /// R2R-format episode file (.json or .json.gz) [default: the bundled benchmark's split].
    #[arg(long, env = "VLN_EPISODES")]
    pub episodes: Option<PathBuf>,

    /// Folder of `<scan>_connectivity.json[.gz]` graphs [default: the bundled graphs].
    #[arg(long, env = "VLN_CONNECTIVITY")]
    pub connectivity: Option<PathBuf>,

    /// Feature store (36 x D per viewpoint) [default: the bundled benchmark's store].
    #[arg(long, env = "VLN_FEATURES")]
    pub features: Option<PathBuf>,

    /// Split of the bundled benchmark used when --episodes is not given.
    #[arg(long, default_value = "val_unseen")]
    pub split: String,
}

/// Episodes plus the world they are walked in.
pub struct Loaded {
    /// The world.
    pub world: World,
    /// The episodes.
    pub episodes: Vec<Episode>,
    /// Where the episodes came from.
    pub episodes_path: PathBuf,
}

impl SourceArgs {
    /// Loads the episodes and the world (generating the bundled benchmark if needed).
    pub fn load(&self) -> Result<Loaded> {
        let connectivity = self
            .connectivity
            .clone()
            .unwrap_or_else(data::bundled_connectivity_dir);
        let (episodes_path, features) = match (&self.episodes, &self.features) {
            (Some(e), Some(f)) => (e.clone(), f.clone()),
            (e, f) => {
                let split = Split::ALL
                    .into_iter()
                    .find(|s| s.name() == self.split)
                    .ok_or_else(|| {
                        ClientError::Invalid(format!(
                            "--split: expected train, val_seen or val_unseen, got {:?}",
                            self.split
                        ))
                    })?;
                let dir = benchmark::ensure_bundled(&BenchmarkConfig::default())?;
                (
                    e.clone()
                        .unwrap_or_else(|| benchmark::split_file(&dir, split)),
                    f.clone()
                        .unwrap_or_else(|| dir.join(benchmark::FEATURES_FILE)),
                )
            }
        };
        let world = World::open(&connectivity, &features)?;
        let episodes = load_r2r(&episodes_path, &world.connectivity)?;
        Ok(Loaded {
            world,
            episodes,
            episodes_path,
        })
    }
}
