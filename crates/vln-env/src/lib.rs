//! The navigation world of Vision-and-Language Navigation: real Matterport3D connectivity
//! graphs, Room-to-Room (R2R) episodes, 36-view panorama features, the R2R evaluation
//! metrics and submission format, and a synthetic benchmark laid on the real graphs.

pub mod benchmark;
pub mod cli;
pub mod data;
pub mod episodes;
pub mod error;
pub mod features;
pub mod fuzzing;
pub mod graph;
pub mod metrics;
pub mod panorama;
pub mod submission;

pub use data::{bundled_connectivity_dir, read_maybe_gz, repo_data_dir};
pub use episodes::{load_r2r, parse_r2r, write_r2r, Episode, R2rPath};
pub use error::{EnvError, Result};
pub use features::{
    convert_tsv, export_tsv, ChainedFeatures, FeatureSource, FeatureStore, FeatureStoreWriter,
    InMemoryFeatures, StorePrecision,
};
pub use graph::{heading_elevation, normalize_angle, Connectivity, ScanGraph, Viewpoint};
pub use metrics::{score_episode, EpisodeScore, Summary};
pub use panorama::{candidates, closest_view, view_elevation, view_heading, Candidate, VIEWS};
pub use submission::{read_submission, score_submission, write_submission, TrajectoryEntry};
