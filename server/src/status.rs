//! The one table that maps each [`ServiceError`] kind to a gRPC status code.

use tonic::{Code, Status};

use crate::error::ServiceError;

/// The gRPC code for an error kind.
pub fn code(error: &ServiceError) -> Code {
    match error {
        ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
        ServiceError::EpisodeNotFound { .. } | ServiceError::ViewpointNotFound { .. } => {
            Code::NotFound
        }
        ServiceError::EpisodeExists { .. } => Code::AlreadyExists,
        ServiceError::FailedPrecondition { .. } | ServiceError::Incompatible { .. } => {
            Code::FailedPrecondition
        }
        ServiceError::ResourceExhausted(_) => Code::ResourceExhausted,
        ServiceError::Unavailable(_) | ServiceError::StoreUnavailable { .. } => Code::Unavailable,
        ServiceError::Internal(_) => Code::Internal,
    }
}

impl From<ServiceError> for Status {
    fn from(error: ServiceError) -> Self {
        let mut status = Status::new(code(&error), error.to_string());
        if let ServiceError::EpisodeNotFound { gone, .. } = &error {
            status.metadata_mut().insert(
                vln_api::EPISODE_STATE_KEY,
                tonic::metadata::MetadataValue::from_static(gone.label()),
            );
        }
        status
    }
}

/// A short lower-case name of a code, used as a metrics label.
pub fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "ok",
        Code::Cancelled => "cancelled",
        Code::Unknown => "unknown",
        Code::InvalidArgument => "invalid_argument",
        Code::DeadlineExceeded => "deadline_exceeded",
        Code::NotFound => "not_found",
        Code::AlreadyExists => "already_exists",
        Code::PermissionDenied => "permission_denied",
        Code::ResourceExhausted => "resource_exhausted",
        Code::FailedPrecondition => "failed_precondition",
        Code::Aborted => "aborted",
        Code::OutOfRange => "out_of_range",
        Code::Unimplemented => "unimplemented",
        Code::Internal => "internal",
        Code::Unavailable => "unavailable",
        Code::DataLoss => "data_loss",
        Code::Unauthenticated => "unauthenticated",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Gone;

    #[test]
    fn a_not_found_episode_says_what_the_replica_knows_of_it() {
        for (gone, label) in [
            (Gone::Unknown, "unknown"),
            (Gone::Ended, "ended"),
            (Gone::Evicted, "evicted"),
        ] {
            let status = Status::from(ServiceError::EpisodeNotFound {
                episode_id: "e".into(),
                reason: "why".into(),
                gone,
            });
            assert_eq!(status.code(), Code::NotFound);
            let value = status.metadata().get(vln_api::EPISODE_STATE_KEY);
            assert_eq!(value.and_then(|v| v.to_str().ok()), Some(label));
        }
        let other = Status::from(ServiceError::invalid("observation", "required"));
        assert!(other.metadata().get(vln_api::EPISODE_STATE_KEY).is_none());
    }

    #[test]
    fn every_kind_has_the_documented_code() {
        let cases = [
            (
                ServiceError::invalid("observation", "required"),
                Code::InvalidArgument,
            ),
            (
                ServiceError::EpisodeNotFound {
                    episode_id: "e".into(),
                    reason: "unknown".into(),
                    gone: Gone::Unknown,
                },
                Code::NotFound,
            ),
            (
                ServiceError::EpisodeExists {
                    episode_id: "e".into(),
                },
                Code::AlreadyExists,
            ),
            (
                ServiceError::FailedPrecondition {
                    episode_id: "e".into(),
                    message: "busy".into(),
                },
                Code::FailedPrecondition,
            ),
            (
                ServiceError::ResourceExhausted("full".into()),
                Code::ResourceExhausted,
            ),
            (
                ServiceError::Unavailable("closing".into()),
                Code::Unavailable,
            ),
            (
                ServiceError::Incompatible {
                    field: "resume_token".into(),
                    message: "another model".into(),
                },
                Code::FailedPrecondition,
            ),
            (
                ServiceError::ViewpointNotFound {
                    scan: "s".into(),
                    viewpoint_id: "v".into(),
                },
                Code::NotFound,
            ),
            (
                ServiceError::StoreUnavailable {
                    episode_id: "e".into(),
                    cause: "session store load: broken pipe".into(),
                },
                Code::Unavailable,
            ),
            (ServiceError::Internal("bug".into()), Code::Internal),
        ];
        for (error, expected) in cases {
            let status = Status::from(error.clone());
            assert_eq!(status.code(), expected, "{error:?}");
            assert_eq!(status.message(), error.to_string());
        }
    }

    #[test]
    fn messages_name_the_field() {
        let status = Status::from(ServiceError::invalid(
            "observation.features",
            "expected 73728 floats (36 x 2048), got 73727",
        ));
        assert_eq!(
            status.message(),
            "observation.features: expected 73728 floats (36 x 2048), got 73727"
        );
    }

    /// A store that could not be asked is never NOT_FOUND: the episode may exist, and the
    /// client retries UNAVAILABLE. The message names the episode and the store's error.
    #[test]
    fn a_store_that_could_not_be_asked_is_unavailable_not_not_found() {
        let status = Status::from(ServiceError::StoreUnavailable {
            episode_id: "ep-7".into(),
            cause: "session store load: broken pipe".into(),
        });
        assert_eq!(status.code(), Code::Unavailable);
        assert!(
            status.message().contains("\"ep-7\""),
            "{}",
            status.message()
        );
        assert!(
            status.message().contains("session store load: broken pipe"),
            "{}",
            status.message()
        );
        assert!(
            !status.message().contains("not found"),
            "{}",
            status.message()
        );
    }
}
