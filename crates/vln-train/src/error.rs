//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong while training or evaluating. Messages name the file, field or
/// episode at fault and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The navigation world (episodes, graphs, features, metrics) failed.
    #[error(transparent)]
    Env(#[from] vln_env::EnvError),
    /// The model crate failed (config, weights, tokenizer, model directory).
    #[error(transparent)]
    Model(#[from] vln_model::ModelError),
    /// A tensor operation failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// Training data is missing or unusable.
    #[error("data: {0}")]
    Data(String),
    /// The features do not fit the model.
    #[error("features: {0}")]
    Features(String),
    /// A checkpoint does not fit the run (another configuration, missing files).
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// An invalid training setting.
    #[error("config: {0}")]
    Config(String),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The loss became NaN or infinite.
    #[error("iteration {iteration}: the {what} is not finite ({value}); lower the learning rate")]
    NonFinite {
        /// Which iteration.
        iteration: usize,
        /// Which quantity.
        what: String,
        /// Its value.
        value: f64,
    },
    /// A curve file or plot could not be written.
    #[error("curves: {0}")]
    Curves(String),
}

impl TrainError {
    /// An I/O error on a path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::Io {
            path: path.into(),
            source,
        }
    }
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, TrainError>;
