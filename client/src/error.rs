//! The client library's error type.

use thiserror::Error;

/// What can go wrong in the client.
#[derive(Debug, Error)]
pub enum ClientError {
    /// Loading graphs, episodes or features failed.
    #[error(transparent)]
    Env(#[from] vln_env::EnvError),
    /// The server answered with an error status.
    #[error("{call}: {code:?}: {message}")]
    Rpc {
        /// The call, e.g. `Step` of episode X.
        call: String,
        /// The gRPC code.
        code: tonic::Code,
        /// The server's message.
        message: String,
    },
    /// The server could not be reached.
    #[error("connecting to {url}: {source}")]
    Connect {
        /// The server URL.
        url: String,
        /// The cause.
        #[source]
        source: tonic::transport::Error,
    },
    /// An input or an answer is not usable.
    #[error("{0}")]
    Invalid(String),
    /// A file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}

impl ClientError {
    /// Wraps a status of `call`.
    pub fn rpc(call: impl Into<String>, status: tonic::Status) -> Self {
        Self::Rpc {
            call: call.into(),
            code: status.code(),
            message: status.message().to_string(),
        }
    }

    /// The gRPC code, when the server answered with one.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            Self::Rpc { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// Result alias of the client library.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;
