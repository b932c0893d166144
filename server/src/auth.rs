//! Who may call the navigator: with `--api-key` every `vln.v1.Navigator` call must carry
//! `authorization: Bearer <key>` (else UNAUTHENTICATED); health and reflection stay open so
//! probes and tools work, and metrics are on their own port. The key never appears in
//! `--help`, in logs or in `Debug` output.

use std::fmt;
use std::str::FromStr;

use tonic::{Request, Status};

/// A secret value from the command line or the environment: shown as `<hidden>`.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(String);

impl ApiKey {
    /// The key itself.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ApiKey(<hidden>)")
    }
}

impl fmt::Display for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("<hidden>")
    }
}

impl FromStr for ApiKey {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let key = s.trim();
        if key.len() < 16 {
            return Err(format!(
                "expected at least 16 characters (32 random ones are advised), got {}",
                key.len()
            ));
        }
        if let Some(c) = key.chars().find(|c| !c.is_ascii_graphic()) {
            return Err(format!(
                "expected printable ASCII without spaces (it travels in an HTTP header), found \
                 {c:?}"
            ));
        }
        Ok(Self(key.to_string()))
    }
}

/// Equal in time independent of where the bytes differ (the length may leak, not the key).
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The interceptor in front of the navigator service: checks `authorization: Bearer <key>`.
#[derive(Clone)]
pub struct RequireApiKey {
    key: ApiKey,
}

impl RequireApiKey {
    /// Requires `key`.
    pub fn new(key: ApiKey) -> Self {
        Self { key }
    }
}

impl tonic::service::Interceptor for RequireApiKey {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(value) = request.metadata().get("authorization") else {
            crate::metrics::unauthenticated("missing");
            return Err(Status::unauthenticated(
                "authorization: expected the header `authorization: Bearer <api key>` (this \
                 server was started with --api-key)",
            ));
        };
        let given = value
            .to_str()
            .ok()
            .and_then(|v| {
                v.strip_prefix("Bearer ")
                    .or_else(|| v.strip_prefix("bearer "))
            })
            .map(str::trim);
        match given {
            Some(k) if constant_time_eq(k.as_bytes(), self.key.expose().as_bytes()) => Ok(request),
            Some(_) => {
                crate::metrics::unauthenticated("wrong_key");
                Err(Status::unauthenticated(
                    "authorization: the API key is not the one this server accepts",
                ))
            }
            None => {
                crate::metrics::unauthenticated("malformed");
                Err(Status::unauthenticated(
                    "authorization: expected `Bearer <api key>`",
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    fn request(authorization: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(v) = authorization {
            r.metadata_mut()
                .insert("authorization", v.parse().expect("ascii"));
        }
        r
    }

    #[test]
    fn only_the_right_bearer_key_passes() {
        let key: ApiKey = "k3y-0123456789abcdef".parse().unwrap();
        let mut check = RequireApiKey::new(key);
        assert!(check
            .call(request(Some("Bearer k3y-0123456789abcdef")))
            .is_ok());
        for (header, says) in [
            (
                None,
                "expected the header `authorization: Bearer <api key>`",
            ),
            (
                Some("Bearer k3y-0123456789abcdeX"),
                "not the one this server accepts",
            ),
            (Some("Bearer short"), "not the one this server accepts"),
            (Some("Basic dXNlcjpwYXNz"), "expected `Bearer <api key>`"),
        ] {
            let s = check.call(request(header)).unwrap_err();
            assert_eq!(s.code(), tonic::Code::Unauthenticated, "{header:?}");
            assert!(s.message().contains(says), "{header:?}: {}", s.message());
            assert!(!s.message().contains("0123456789abcdef"), "{}", s.message());
        }
    }

    #[test]
    fn the_key_is_never_shown_and_must_be_long_and_printable() {
        let key: ApiKey = "k3y-0123456789abcdef".parse().unwrap();
        assert_eq!(format!("{key:?} {key}"), "ApiKey(<hidden>) <hidden>");
        assert!("short"
            .parse::<ApiKey>()
            .unwrap_err()
            .contains("at least 16"));
        assert!("has a space in it, long enough"
            .parse::<ApiKey>()
            .unwrap_err()
            .contains("printable ASCII"));
    }
}
