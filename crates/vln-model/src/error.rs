//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in the model crate. Messages name the field, file or tensor
/// that was wrong and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// An input has the wrong length.
    #[error("{field}: expected {expected}, got {got}")]
    Shape {
        /// Which input, e.g. `candidates[3].feature`.
        field: String,
        /// What was expected, e.g. `2048 floats`.
        expected: String,
        /// What was given.
        got: String,
    },
    /// An input holds NaN or an infinity.
    #[error("{field}: expected finite numbers, found {value} at index {index}")]
    NonFinite {
        /// Which input.
        field: String,
        /// Position of the first bad value.
        index: usize,
        /// The bad value.
        value: f32,
    },
    /// Any other invalid input value.
    #[error("{field}: {message}")]
    InvalidInput {
        /// Which input.
        field: String,
        /// What was wrong and what was expected.
        message: String,
    },
    /// The instruction text has no words.
    #[error("instruction: expected at least one word, got an empty instruction")]
    EmptyInstruction,
    /// An invalid model configuration.
    #[error("config: {0}")]
    Config(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A JSON file could not be parsed or written.
    #[error("{path}: invalid JSON: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: serde_json::Error,
    },
    /// The tokenizer could not be built, loaded or run.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// Weights are missing, have the wrong shape, or cannot be mapped.
    #[error("weights {path}: {message}")]
    Weights {
        /// The weights file (or directory).
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// A tensor operation failed (a bug or an inconsistent model).
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, ModelError>;

impl ModelError {
    /// Prefixes the field name of an input error (e.g. with `batch[2].`); other errors pass through.
    pub fn in_field(self, prefix: &str) -> Self {
        match self {
            ModelError::Shape {
                field,
                expected,
                got,
            } => ModelError::Shape {
                field: format!("{prefix}{field}"),
                expected,
                got,
            },
            ModelError::NonFinite {
                field,
                index,
                value,
            } => ModelError::NonFinite {
                field: format!("{prefix}{field}"),
                index,
                value,
            },
            ModelError::InvalidInput { field, message } => ModelError::InvalidInput {
                field: format!("{prefix}{field}"),
                message,
            },
            other => other,
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn weights(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        ModelError::Weights {
            path: path.into(),
            message: message.to_string(),
        }
    }
}
