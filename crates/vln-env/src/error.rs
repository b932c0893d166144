//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong while loading or using the navigation world.
///
/// Messages name the file, scan, path, viewpoint or field at fault and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A JSON document did not parse into the expected shape.
    #[error("{what}: invalid JSON: {source}")]
    Json {
        /// The file (or document name) involved.
        what: String,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// A scan that is not among the loaded connectivity graphs.
    #[error("unknown scan '{scan}' (not among the {known} loaded connectivity graphs)")]
    UnknownScan {
        /// The scan asked for.
        scan: String,
        /// How many scans are loaded.
        known: usize,
    },
    /// A connectivity graph file is malformed.
    #[error("connectivity of scan '{scan}': {message}")]
    Graph {
        /// The scan whose graph is at fault.
        scan: String,
        /// What was wrong.
        message: String,
    },
    /// An R2R episode entry failed validation.
    #[error("{file}: path_id {path_id}: {message}")]
    Episode {
        /// The R2R file (or document name).
        file: String,
        /// The offending entry's `path_id`.
        path_id: i64,
        /// What was wrong, naming the offending scan or viewpoint id.
        message: String,
    },
    /// A panorama feature file or lookup failed.
    #[error("features: {0}")]
    Features(String),
    /// A submission (trajectory file) failed validation.
    #[error("submission: {0}")]
    Submission(String),
    /// Any other invalid input.
    #[error("{0}")]
    Invalid(String),
}

impl EnvError {
    /// An [`EnvError::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EnvError::Io {
            path: path.into(),
            source,
        }
    }
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, EnvError>;
