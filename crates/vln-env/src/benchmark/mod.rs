//! A learnable benchmark world on the real Matterport3D graphs.
//!
//! Real panorama features are multi-gigabyte downloads, and random features would make every
//! trained number meaningless, so the benchmark lays semantics on each real scan graph
//! ([`layout`]: floors, rooms with types, objects, doors, steps), renders the 36 views of every
//! viewpoint from what lies in each direction ([`render`]), writes instructions grounded in that
//! layout over R2R-like paths ([`language`]), splits it like R2R ([`splits`]) and writes it all
//! in the real formats: `R2R_{train,val_seen,val_unseen}.json`, the augmented training paths
//! `R2R_train_aug.json` (new paths and instructions in the training scans only), one feature store
//! `features.f16.store`, and `benchmark.json` with the statistics and the ids of the
//! instructions that need memory. [`baselines`] scores the classic reference agents on it.
//!
//! Everything is a deterministic function of [`BenchmarkConfig`]; [`ensure_bundled`] rebuilds
//! the cached copy when it is missing or was made by another configuration or generator version.

pub mod baselines;
pub mod concepts;
pub mod language;
pub mod layout;
pub mod relayout;
pub mod render;
pub mod rng;
pub mod splits;
pub mod stats;
mod write;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use baselines::{run_baseline, Baseline};
pub use relayout::{
    add_relayout_graphs, mirrored_file, mirrored_scan_id, relaid_scan, relayout_base,
    relayout_file, relayout_scan_id, relayout_store, write_mirrored_relayout, write_relayout,
    RelaidScan, Relayout, MIRROR_ID_BASE,
};
pub use render::RenderParams;
pub use splits::Split;
pub use stats::{BenchmarkSummary, SplitStats};
pub use write::{generate, write_episodes, write_recapture, Recapture};

use crate::error::{EnvError, Result};

/// Bumped whenever the generator's output for a given configuration changes (3: the augmented
/// training file `R2R_train_aug.json`; the three standard splits are byte-identical to 2's).
pub const GENERATOR_VERSION: u32 = 3;

/// Default size of the augmented training file of the full world, in paths (3 instructions
/// each: 60 000 episodes). At the trainer's default `--aug-ratio 0.5` (half of every batch
/// augmented, as the reference work alternates R2R and augmented batches), a run of 120 000
/// episodes — the shipped default model's 87 200 plus a third — draws 60 000 augmented
/// episodes: each augmented instruction-path pair about once.
pub const DEFAULT_AUG_PATHS: usize = 20_000;

/// Default size of the small world's augmented file, in paths (twice its 150 training paths).
/// Its four training scans hold only about 2 900 start-goal pairs within the path limits, and
/// few of them admit a counting clause, so its augmented file has fewer counting paths than
/// `counting_share` asks (the full world's has the share).
pub const SMALL_AUG_PATHS: usize = 300;

/// Name of the feature store inside a benchmark folder.
pub const FEATURES_FILE: &str = "features.f16.store";
/// Name of the summary inside a benchmark folder.
pub const SUMMARY_FILE: &str = "benchmark.json";

/// The environment variable that overrides [`cache_dir`].
pub const CACHE_DIR_ENV: &str = "VLN_BENCHMARK_DIR";

/// The R2R file of a split inside a benchmark folder.
pub fn split_file(dir: &Path, split: Split) -> PathBuf {
    dir.join(format!("R2R_{}.json", split.name()))
}

/// Everything the generated world depends on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchmarkConfig {
    /// Name of the world (also the folder name under the cache).
    pub name: String,
    /// Seed of every random choice.
    pub seed: u64,
    /// Feature dimension D of one view.
    pub dim: usize,
    /// The scans to use (empty: all bundled scans).
    pub scans: Vec<String>,
    /// Paths of the training split.
    pub train_paths: usize,
    /// Paths of `val_seen`.
    pub val_seen_paths: usize,
    /// Paths of `val_unseen`.
    pub val_unseen_paths: usize,
    /// Paths of the augmented training file `R2R_train_aug.json` (training scans only; 0: no
    /// file). Absent from stamps written before it existed, which read as 0 and so are stale.
    #[serde(default)]
    pub aug_paths: usize,
    /// Instructions (phrasings) per path.
    pub instructions_per_path: usize,
    /// Share of each split's paths drawn so that they admit a counting clause.
    pub counting_share: f64,
    /// Standard deviation of the feature noise.
    pub noise: f32,
    /// Weight of the per-scan decor vector.
    pub style: f32,
}

impl Default for BenchmarkConfig {
    /// The full benchmark: all 90 scans, D = 2048.
    fn default() -> Self {
        let render = RenderParams::default();
        Self {
            name: "benchmark".into(),
            seed: 2021,
            dim: 2048,
            scans: Vec::new(),
            train_paths: 3400,
            val_seen_paths: 300,
            val_unseen_paths: 300,
            aug_paths: DEFAULT_AUG_PATHS,
            instructions_per_path: 3,
            counting_share: 0.25,
            noise: render.noise,
            style: render.style,
        }
    }
}

impl BenchmarkConfig {
    /// A small world for tests and CI: 4 training scans, 2 unseen ones, D = 64.
    pub fn small() -> Self {
        Self {
            name: "benchmark-small".into(),
            dim: 64,
            scans: [
                "17DRP5sb8fy",
                "jh4fc5c5qoQ",
                "JF19kD82Mey",
                "i5noydFURQK",
                "pLe4wQe7qrG",
                "x8F5xyUWy9e",
            ]
            .map(String::from)
            .to_vec(),
            train_paths: 150,
            val_seen_paths: 40,
            val_unseen_paths: 40,
            aug_paths: SMALL_AUG_PATHS,
            ..Self::default()
        }
    }

    /// Checks the settings, naming the one at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(EnvError::Invalid(format!("benchmark config: {m}")));
        if self.dim == 0 {
            return bad("dim must be positive".into());
        }
        if self.instructions_per_path == 0 {
            return bad("instructions_per_path must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.counting_share) {
            return bad(format!(
                "counting_share must be in [0, 1], got {}",
                self.counting_share
            ));
        }
        if !(self.noise >= 0.0 && self.style >= 0.0) {
            return bad("noise and style must be non-negative".into());
        }
        if self.name.is_empty() || self.name.contains(['/', '\\']) || self.name.starts_with('.') {
            return bad(format!("name '{}' must be a plain folder name", self.name));
        }
        Ok(())
    }

    /// What the planner is asked for a split of `paths` paths.
    pub fn plan_sizes(&self, paths: usize) -> splits::PlanSizes {
        splits::PlanSizes {
            paths,
            counting_share: self.counting_share,
        }
    }

    /// The render parameters of this configuration.
    pub fn render_params(&self) -> RenderParams {
        RenderParams {
            noise: self.noise,
            style: self.style,
            capture: 0,
        }
    }
}

/// Where generated worlds are cached: `$VLN_BENCHMARK_DIR` if set, else `<repo>/.cache`.
pub fn cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os(CACHE_DIR_ENV) {
        if !dir.is_empty() {
            return PathBuf::from(dir);
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .and_then(Path::parent)
        .map(|root| root.join(".cache"))
        .unwrap_or_else(|| PathBuf::from(".cache"))
}

/// The default folder of a configuration: `<cache>/<name>`.
pub fn default_dir(config: &BenchmarkConfig) -> PathBuf {
    cache_dir().join(&config.name)
}

/// Whether `dir` holds a complete world generated from `config` by this generator version.
pub fn is_current(dir: &Path, config: &BenchmarkConfig) -> bool {
    let complete = Split::ALL.iter().all(|s| split_file(dir, *s).is_file())
        && (config.aug_paths == 0 || split_file(dir, Split::TrainAug).is_file())
        && dir.join(FEATURES_FILE).is_file();
    complete
        && BenchmarkSummary::read(&dir.join(SUMMARY_FILE))
            .is_ok_and(|s| s.version == GENERATOR_VERSION && s.config == *config)
}

/// The folder of `config`'s world under the cache, generated first if it is missing or stale.
pub fn ensure_bundled(config: &BenchmarkConfig) -> Result<PathBuf> {
    ensure_at(&default_dir(config), config)
}

/// `dir`, holding `config`'s world: generated first if missing or stale.
pub fn ensure_at(dir: &Path, config: &BenchmarkConfig) -> Result<PathBuf> {
    if !is_current(dir, config) {
        generate(config, dir)?;
    }
    Ok(dir.to_path_buf())
}
