//! The episodes a run trains and evaluates on: the benchmark world (default) or real R2R files
//! with a user's own feature store, each episode tokenized once and mapped onto its graph.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use vln_env::benchmark::{self, BenchmarkConfig, BenchmarkSummary, Split};
use vln_env::{
    load_r2r, ChainedFeatures, Connectivity, Episode, FeatureSource, FeatureStore, ScanGraph,
};

use vln_model::InstructionTokenizer;

use crate::error::{Result, TrainError};

/// The split names a run looks for, training first.
pub const SPLITS: [&str; 4] = ["train", "val_seen", "val_unseen", "val_train_seen"];

/// Where episodes and features come from.
#[derive(Clone, Debug, PartialEq)]
pub enum DataSource {
    /// The project's benchmark world, generated into the cache when missing.
    Benchmark {
        /// The small world of tests and CI (6 scans, D = 64) instead of the full one.
        small: bool,
        /// Use (or generate) the world in this folder instead of the cache.
        dir: Option<PathBuf>,
    },
    /// Real R2R files `R2R_<split>.json[.gz]` in `dir` and a feature store (`.store`) or
    /// precomputed-feature TSV (`.tsv`, converted once to a store beside it).
    R2r {
        /// The folder of the R2R files.
        dir: PathBuf,
        /// The features.
        features: PathBuf,
    },
}

impl DataSource {
    /// A short description for checkpoint metadata.
    pub fn describe(&self) -> String {
        match self {
            DataSource::Benchmark { small: true, .. } => "benchmark-small".into(),
            DataSource::Benchmark { small: false, .. } => "benchmark".into(),
            DataSource::R2r { dir, features } => format!(
                "r2r:{} features:{}",
                dir.file_name()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                features
                    .file_name()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default()
            ),
        }
    }
}

/// One episode, ready for the trainer.
#[derive(Clone, Debug)]
pub struct EpisodeData {
    /// The R2R episode.
    pub episode: Episode,
    /// Its tokenized instruction (`[CLS] .. [SEP]`).
    pub tokens: Vec<u32>,
    /// The reference path as graph indices.
    pub reference: Vec<usize>,
}

impl EpisodeData {
    /// Start viewpoint index.
    pub fn start(&self) -> usize {
        self.reference[0]
    }

    /// Goal viewpoint index.
    pub fn goal(&self) -> usize {
        self.reference[self.reference.len() - 1]
    }
}

/// Graphs, features and tokenized splits.
pub struct Dataset {
    /// The navigation graphs.
    pub connectivity: Connectivity,
    /// The panorama features.
    pub features: Box<dyn FeatureSource>,
    /// Episodes per split name.
    pub splits: BTreeMap<String, Vec<EpisodeData>>,
    /// Per split, the ids of the history-dependent (memory) episodes, when known.
    pub memory_ids: BTreeMap<String, BTreeSet<String>>,
    /// Where the data came from.
    pub description: String,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let sizes: BTreeMap<&str, usize> = self
            .splits
            .iter()
            .map(|(k, v)| (k.as_str(), v.len()))
            .collect();
        f.debug_struct("Dataset")
            .field("description", &self.description)
            .field("splits", &sizes)
            .field("feature_dim", &self.features.dim())
            .finish()
    }
}

impl Dataset {
    /// Loads a data source, tokenizing with `tokenizer`. `train` must exist; the validation
    /// splits are optional.
    pub fn load(source: &DataSource, tokenizer: &InstructionTokenizer) -> Result<Self> {
        Self::load_with_files(source, tokenizer, &[])
    }

    /// [`Self::load`], and also the R2R files `R2R_<name>.json[.gz]` of the data folder for
    /// every name in `files` that is not a standard split (e.g. `train_aug`, the benchmark's
    /// augmented training paths); a named file that is missing is an error.
    pub fn load_with_files(
        source: &DataSource,
        tokenizer: &InstructionTokenizer,
        files: &[String],
    ) -> Result<Self> {
        // The extra files, and the feature store beside any of them that brings its own
        // scans (a re-laid house's `features.<name>.f16.store`), whose graphs are registered.
        let extra = |dir: &Path,
                     connectivity: &mut Connectivity,
                     splits: &mut BTreeMap<String, Vec<Episode>>|
         -> Result<Vec<FeatureStore>> {
            let mut stores = Vec::new();
            for name in files {
                if splits.contains_key(name) {
                    continue;
                }
                let path = dir.join(format!("R2R_{name}.json"));
                let gz = dir.join(format!("R2R_{name}.json.gz"));
                if !(path.is_file() || gz.is_file()) {
                    return Err(TrainError::Data(format!(
                        "{}: no R2R_{name}.json (or .json.gz) for the training file {name:?}{}",
                        dir.display(),
                        if name == "train_aug" {
                            "; `vln-client benchmark generate` writes it (--aug-paths N)"
                        } else if name.starts_with("train_relayout") {
                            "; `vln-client benchmark relayout --variant K` writes it"
                        } else if name.starts_with("train_mirror") {
                            "; `vln-client benchmark relayout --mirror --variant K` writes it"
                        } else {
                            ""
                        }
                    )));
                }
                let store_path = benchmark::relayout_store(dir, name);
                if store_path.is_file() {
                    let store = FeatureStore::open(&store_path)?;
                    benchmark::add_relayout_graphs(connectivity, store.scans());
                    stores.push(store);
                }
                splits.insert(name.clone(), load_r2r(&path, connectivity)?);
            }
            Ok(stores)
        };
        // The source's own store, chained with the extra files' stores when there are any.
        let chain =
            |own: FeatureStore, extra: Vec<FeatureStore>| -> Result<Box<dyn FeatureSource>> {
                if extra.is_empty() {
                    return Ok(Box::new(own));
                }
                let mut stores = vec![own];
                stores.extend(extra);
                Ok(Box::new(ChainedFeatures::new(stores)?))
            };
        match source {
            DataSource::Benchmark { small, dir } => {
                let config = if *small {
                    BenchmarkConfig::small()
                } else {
                    BenchmarkConfig::default()
                };
                let dir = match dir {
                    Some(d) => benchmark::ensure_at(d, &config)?,
                    None => benchmark::ensure_bundled(&config)?,
                };
                let mut connectivity = if config.scans.is_empty() {
                    Connectivity::load_bundled()?
                } else {
                    let scans: Vec<&str> = config.scans.iter().map(String::as_str).collect();
                    Connectivity::load_scans(&vln_env::bundled_connectivity_dir(), &scans)?
                };
                let features = FeatureStore::open(&dir.join(benchmark::FEATURES_FILE))?;
                let mut splits = BTreeMap::new();
                for split in Split::ALL {
                    let episodes = load_r2r(&benchmark::split_file(&dir, split), &connectivity)?;
                    splits.insert(split.name().to_string(), episodes);
                }
                let extra_stores = extra(&dir, &mut connectivity, &mut splits)?;
                let summary = BenchmarkSummary::read(&dir.join(benchmark::SUMMARY_FILE))?;
                let memory_ids = summary
                    .memory_instr_ids
                    .iter()
                    .map(|(k, v)| (k.clone(), v.iter().cloned().collect()))
                    .collect();
                Self::from_parts(
                    connectivity,
                    chain(features, extra_stores)?,
                    splits,
                    memory_ids,
                    tokenizer,
                    source.describe(),
                )
            }
            DataSource::R2r { dir, features } => {
                let mut connectivity = Connectivity::load_bundled()?;
                let store = open_features(features)?;
                let mut splits = BTreeMap::new();
                for name in SPLITS {
                    let path = dir.join(format!("R2R_{name}.json"));
                    let gz = dir.join(format!("R2R_{name}.json.gz"));
                    if path.is_file() || gz.is_file() {
                        splits.insert(name.to_string(), load_r2r(&path, &connectivity)?);
                    }
                }
                let extra_stores = extra(dir, &mut connectivity, &mut splits)?;
                if !splits.contains_key("train") {
                    return Err(TrainError::Data(format!(
                        "{}: no R2R_train.json (or .json.gz); expected R2R_<split>.json files \
                         for the splits {}",
                        dir.display(),
                        SPLITS.join(", ")
                    )));
                }
                Self::from_parts(
                    connectivity,
                    chain(store, extra_stores)?,
                    splits,
                    BTreeMap::new(),
                    tokenizer,
                    source.describe(),
                )
            }
        }
    }

    /// Builds a dataset from loaded parts, tokenizing and mapping every episode. Episodes
    /// without a goal (test-style) are an error: they cannot be trained or scored.
    pub fn from_parts(
        connectivity: Connectivity,
        features: Box<dyn FeatureSource>,
        episodes: BTreeMap<String, Vec<Episode>>,
        memory_ids: BTreeMap<String, BTreeSet<String>>,
        tokenizer: &InstructionTokenizer,
        description: String,
    ) -> Result<Self> {
        let pool = loader_pool();
        let mut splits = BTreeMap::new();
        for (name, eps) in episodes {
            // Tokenizing is most of a large load (1.8 M episodes): spread it over every core.
            // The order is kept, and the first bad episode in file order is reported.
            let map_all = || -> Vec<Result<EpisodeData>> {
                eps.into_par_iter()
                    .map(|episode| map_episode(&name, &connectivity, tokenizer, episode))
                    .collect()
            };
            let mapped = match &pool {
                Some(pool) => pool.install(map_all),
                None => map_all(),
            };
            let out = mapped.into_iter().collect::<Result<Vec<_>>>()?;
            splits.insert(name, out);
        }
        if splits.get("train").is_none_or(|t| t.is_empty()) {
            return Err(TrainError::Data(format!(
                "{description}: the train split is missing or empty"
            )));
        }
        Ok(Dataset {
            connectivity,
            features,
            splits,
            memory_ids,
            description,
        })
    }

    /// The episodes of a split, or an error naming the splits there are.
    pub fn split(&self, name: &str) -> Result<&[EpisodeData]> {
        self.splits.get(name).map(Vec::as_slice).ok_or_else(|| {
            TrainError::Data(format!(
                "split {name:?} is not in {} (it has {})",
                self.description,
                self.splits.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }

    /// The graph of an episode.
    pub fn graph(&self, episode: &EpisodeData) -> Result<&ScanGraph> {
        Ok(self.connectivity.get(&episode.episode.scan)?)
    }

    /// Checks that the features have the dimension the model expects.
    pub fn check_feature_dim(&self, expected: usize) -> Result<()> {
        let dim = self.features.dim();
        if dim != expected {
            return Err(TrainError::Features(format!(
                "{}: views have {dim} floats, but the model's visual_feature_size is {expected}; \
                 pass --visual-feature-size {dim} (or features of the right size)",
                self.description
            )));
        }
        Ok(())
    }

    /// The split that selects the best checkpoint: `preferred` (the configuration's
    /// `selection_split`, `val_seen` by default) when the data has it, else none (the latest
    /// evaluation is kept). Never `val_unseen`: the configuration refuses it.
    pub fn selection_split(&self, preferred: &str) -> Option<String> {
        (preferred != "val_unseen" && self.splits.get(preferred).is_some_and(|v| !v.is_empty()))
            .then(|| preferred.to_string())
    }
}

/// A pool of one thread per core for loading: the trainer's global pool has one thread (its
/// parallelism is the data-parallel workers'), which would make the load serial. `None` (the
/// global pool) when the system refuses the threads.
fn loader_pool() -> Option<rayon::ThreadPool> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    rayon::ThreadPoolBuilder::new()
        .num_threads(cores)
        .thread_name(|i| format!("vln-load-{i}"))
        .build()
        .ok()
}

/// One episode of split `name` tokenized and mapped onto its graph.
fn map_episode(
    name: &str,
    connectivity: &Connectivity,
    tokenizer: &InstructionTokenizer,
    episode: Episode,
) -> Result<EpisodeData> {
    let graph = connectivity.get(&episode.scan)?;
    let reference = episode.path_indices(graph).ok_or_else(|| {
        TrainError::Data(format!(
            "{name}: episode {}: a path viewpoint is not in scan {}",
            episode.instr_id, episode.scan
        ))
    })?;
    if reference.len() < 2 {
        return Err(TrainError::Data(format!(
            "{name}: episode {} has no goal (test-style file); training and \
             offline evaluation need the full reference path",
            episode.instr_id
        )));
    }
    let tokens = tokenizer
        .encode(&episode.instruction)
        .map_err(|e| TrainError::Data(format!("{name}: episode {}: {e}", episode.instr_id)))?
        .ids;
    Ok(EpisodeData {
        episode,
        tokens,
        reference,
    })
}

/// Indices of the training episodes kept for a share of the data, chosen by path (all of a
/// kept path's instructions stay) with a seeded shuffle; sorted.
pub fn subset_by_path(episodes: &[EpisodeData], fraction: f64, seed: u64) -> Vec<usize> {
    if fraction >= 1.0 {
        return (0..episodes.len()).collect();
    }
    let mut paths: Vec<i64> = episodes
        .iter()
        .map(|e| e.episode.path_id)
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5ca1_ab1e);
    paths.shuffle(&mut rng);
    let keep = ((paths.len() as f64 * fraction).ceil() as usize).clamp(1, paths.len().max(1));
    let kept: BTreeSet<i64> = paths.into_iter().take(keep).collect();
    episodes
        .iter()
        .enumerate()
        .filter(|(_, e)| kept.contains(&e.episode.path_id))
        .map(|(i, _)| i)
        .collect()
}

/// Opens a feature store, converting a `.tsv` once into a `.store` beside it.
pub fn open_features(path: &Path) -> Result<FeatureStore> {
    if !path.exists() {
        return Err(TrainError::Data(format!(
            "{}: feature file not found; pass a feature store (.store) or the precomputed \
             ResNet-152 TSV (.tsv)",
            path.display()
        )));
    }
    if path.extension().is_some_and(|e| e == "tsv") {
        let store = path.with_extension("f16.store");
        if !store.exists() {
            vln_env::convert_tsv(path, &store, vln_env::StorePrecision::F16)?;
        }
        return Ok(FeatureStore::open(&store)?);
    }
    Ok(FeatureStore::open(path)?)
}

/// The tokenizer of runs from scratch: BERT uncased WordPiece from the bundled vocabulary.
pub fn default_tokenizer(max_tokens: usize) -> Result<InstructionTokenizer> {
    let path = vln_env::data::bundled_r2r_dir().join("bert-base-uncased-vocab.txt.gz");
    Ok(InstructionTokenizer::from_vocab(&path, max_tokens)?)
}
