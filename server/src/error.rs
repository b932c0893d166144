//! The service's error kinds. Every message names the field or id at fault and what was
//! expected; `status.rs` maps each kind to one gRPC code.

use thiserror::Error;

/// Everything a request can fail with.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ServiceError {
    /// A request field is malformed (wrong length, non-finite, out of range, missing).
    #[error("{field}: {message}")]
    InvalidArgument {
        /// The field at fault, e.g. `observation.features`.
        field: String,
        /// What was wrong and what was expected.
        message: String,
    },
    /// The episode does not exist (never started, ended, or evicted).
    #[error("episode {episode_id:?} not found: {reason}")]
    EpisodeNotFound {
        /// The unknown episode id.
        episode_id: String,
        /// Why (unknown, ended, evicted because idle, ...).
        reason: String,
        /// The same for clients to act on (the `vln-episode-state` metadata of the status).
        gone: Gone,
    },
    /// An observation names a viewpoint that the server's feature store does not hold.
    #[error(
        "observation.viewpoint: scan {scan:?} viewpoint {viewpoint_id:?} is not in the server's \
         feature store"
    )]
    ViewpointNotFound {
        /// The scan asked for.
        scan: String,
        /// The viewpoint asked for.
        viewpoint_id: String,
    },
    /// A client-chosen episode id is already in use.
    #[error("episode {episode_id:?} already exists; choose another id or leave it empty")]
    EpisodeExists {
        /// The duplicate id.
        episode_id: String,
    },
    /// The episode cannot take this step now (a step in flight, or its step limit reached).
    #[error("episode {episode_id:?}: {message}")]
    FailedPrecondition {
        /// The episode.
        episode_id: String,
        /// What is in the way.
        message: String,
    },
    /// A well-formed request that this server cannot honour as it is configured (a resume
    /// token from another model, resume tokens disabled).
    #[error("{field}: {message}")]
    Incompatible {
        /// The field at fault, e.g. `resume_token`.
        field: String,
        /// What does not match and what to do.
        message: String,
    },
    /// The episode is not open on this replica and the session store, which may hold it,
    /// could not be asked within `--session-store-timeout-ms` (retries included). Not "not
    /// found": the episode may well exist, and a retry may be answered.
    #[error(
        "episode {episode_id:?}: it is not open on this replica and the session store could \
         not be asked ({cause}); retry"
    )]
    StoreUnavailable {
        /// The episode asked for.
        episode_id: String,
        /// The store error, e.g. `session store load: broken pipe`.
        cause: String,
    },
    /// A capacity limit is reached (sessions, queue, message size).
    #[error("{0}")]
    ResourceExhausted(String),
    /// The server is shutting down or its compute backend has stopped.
    #[error("{0}")]
    Unavailable(String),
    /// The model failed on inputs that passed validation: a bug, not the caller's fault.
    #[error("internal error: {0}")]
    Internal(String),
}

/// What a replica knows of an episode it cannot find, sent with the NOT_FOUND as the
/// `vln-episode-state` metadata ([`vln_api::EPISODE_STATE_KEY`]) so that a client holding a
/// resume token knows whether continuing the episode is right.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gone {
    /// Neither this replica nor its session store knows the episode: never started, or its
    /// replica and its record were both lost. A resume token may continue it.
    Unknown,
    /// It was ended: EndEpisode or a closed stream, here or on another replica.
    Ended,
    /// It was evicted: idle TTL, lifetime, shutdown, a stale copy dropped.
    Evicted,
}

impl Gone {
    /// The metadata value.
    pub fn label(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Ended => "ended",
            Self::Evicted => "evicted",
        }
    }
}

impl ServiceError {
    /// Shorthand for [`ServiceError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    /// A short stable name of the kind, used as a metrics label and in logs.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::InvalidArgument { .. } => "invalid_argument",
            Self::EpisodeNotFound { .. } | Self::ViewpointNotFound { .. } => "not_found",
            Self::EpisodeExists { .. } => "already_exists",
            Self::FailedPrecondition { .. } | Self::Incompatible { .. } => "failed_precondition",
            Self::ResourceExhausted(_) => "resource_exhausted",
            Self::Unavailable(_) | Self::StoreUnavailable { .. } => "unavailable",
            Self::Internal(_) => "internal",
        }
    }
}

/// Result alias for the service.
pub type Result<T, E = ServiceError> = std::result::Result<T, E>;
