//! The benchmark's summary file: configuration stamp, statistics per split, vocabulary and the
//! ids of the instructions that need memory.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::BenchmarkConfig;
use crate::data::read_maybe_gz;
use crate::error::{EnvError, Result};

/// Statistics of one split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitStats {
    /// Split name.
    pub split: String,
    /// Scans it uses.
    pub scans: usize,
    /// Paths.
    pub paths: usize,
    /// Paths taken from the real R2R files.
    pub r2r_paths: usize,
    /// Paths drawn because they admit a counting clause.
    pub counting_paths: usize,
    /// Instructions (episodes).
    pub instructions: usize,
    /// Instructions that need memory.
    pub memory_instructions: usize,
    /// `memory_instructions / instructions`.
    pub memory_share: f64,
    /// Mean hops per path.
    pub hops_mean: f64,
    /// Fewest hops.
    pub hops_min: usize,
    /// Most hops.
    pub hops_max: usize,
    /// Mean path length, metres.
    pub length_mean: f64,
    /// Shortest path, metres.
    pub length_min: f64,
    /// Longest path, metres.
    pub length_max: f64,
    /// Mean words per instruction.
    pub words_mean: f64,
}

/// The content of `benchmark.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchmarkSummary {
    /// Generator version that wrote it.
    pub version: u32,
    /// The configuration it was generated from.
    pub config: BenchmarkConfig,
    /// Scans with features.
    pub scans: usize,
    /// Viewpoints with features.
    pub viewpoints: usize,
    /// Rooms laid on the scans.
    pub rooms: usize,
    /// Objects placed.
    pub objects: usize,
    /// Doors placed.
    pub doors: usize,
    /// Statistics per split (the standard three, then `train_aug` when there is one).
    pub splits: Vec<SplitStats>,
    /// Number of distinct words over the instructions of the three standard splits.
    pub vocabulary_size: usize,
    /// Those distinct words, sorted.
    pub vocabulary: Vec<String>,
    /// Words of the augmented training file (`R2R_train_aug.json`) that are not in
    /// `vocabulary`, sorted (the same grammar, so few or none).
    #[serde(default)]
    pub aug_new_words: Vec<String>,
    /// Per split, the instruction ids that need memory (counting clauses).
    pub memory_instr_ids: BTreeMap<String, Vec<String>>,
    /// Wall-clock seconds the generation took.
    pub generation_seconds: f64,
}

impl BenchmarkSummary {
    /// Reads a `benchmark.json`.
    pub fn read(path: &Path) -> Result<Self> {
        let text = read_maybe_gz(path)?;
        serde_json::from_str(&text).map_err(|source| EnvError::Json {
            what: path.display().to_string(),
            source,
        })
    }

    /// The memory-needing instruction ids of `split`.
    pub fn memory_ids(&self, split: &str) -> BTreeSet<&str> {
        self.memory_instr_ids
            .get(split)
            .map(|v| v.iter().map(String::as_str).collect())
            .unwrap_or_default()
    }

    /// The statistics of `split`.
    pub fn split(&self, split: &str) -> Option<&SplitStats> {
        self.splits.iter().find(|s| s.split == split)
    }
}

/// The words of an instruction: lower-cased runs of letters and digits.
pub fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
}
