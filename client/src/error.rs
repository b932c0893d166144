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
    /// The server could not be reached (the message gives the whole chain of causes, e.g. the
    /// TLS handshake's).
    #[error("connecting to {url}: {}", chain(source))]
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
        // A status made on this side from a broken connection carries its cause (e.g. the TLS
        // alert): keep it in the message.
        let message = match std::error::Error::source(&status) {
            Some(cause) => format!("{}: {}", status.message(), chain(cause)),
            None => status.message().to_string(),
        };
        Self::Rpc {
            call: call.into(),
            code: status.code(),
            message,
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

/// An error and its causes, `: `-separated.
fn chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

/// Result alias of the client library.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;
