//! Oversized request messages get RESOURCE_EXHAUSTED. tonic rejects a message above
//! `--max-message-bytes` with OUT_OF_RANGE; this rewrites that one status (for unary calls a
//! response layer rewrites the trailers-only reply, for streams [`map_status`] is applied to
//! the stream's receive error).

use std::task::{Context, Poll};

use tonic::codegen::http::{HeaderValue, Response};
use tonic::{Code, Status};

const TOO_LARGE: &str = "message length too large";
const TOO_LARGE_ENCODED: &str = "message%20length%20too%20large";

fn message() -> String {
    "request message larger than the server accepts (--max-message-bytes); one observation \
     of 36 x D floats needs about 144 x D bytes"
        .to_string()
}

/// Maps tonic's "message too large" OUT_OF_RANGE to RESOURCE_EXHAUSTED; other statuses pass.
pub fn map_status(status: Status) -> Status {
    if status.code() == Code::OutOfRange && status.message().contains(TOO_LARGE) {
        Status::resource_exhausted(format!("{} ({})", message(), status.message()))
    } else {
        status
    }
}

/// Tower layer applying [`map_status`] to trailers-only gRPC replies.
#[derive(Debug, Clone, Copy, Default)]
pub struct SizeLimitLayer;

impl<S> tower::Layer<S> for SizeLimitLayer {
    type Service = SizeLimit<S>;
    fn layer(&self, inner: S) -> Self::Service {
        SizeLimit { inner }
    }
}

/// The service of [`SizeLimitLayer`].
#[derive(Debug, Clone)]
pub struct SizeLimit<S> {
    inner: S,
}

impl<S, Req, B> tower::Service<Req> for SizeLimit<S>
where
    S: tower::Service<Req, Response = Response<B>>,
    S::Future: Send + 'static,
{
    type Response = Response<B>;
    type Error = S::Error;
    type Future =
        std::pin::Pin<Box<dyn std::future::Future<Output = Result<Response<B>, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Req) -> Self::Future {
        let fut = self.inner.call(req);
        Box::pin(async move {
            let mut response = fut.await?;
            rewrite(&mut response);
            Ok(response)
        })
    }
}

fn rewrite<B>(response: &mut Response<B>) {
    let headers = response.headers_mut();
    let out_of_range = headers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim() == (Code::OutOfRange as i32).to_string());
    if !out_of_range {
        return;
    }
    let too_large = headers
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|m| m.contains(TOO_LARGE) || m.contains(TOO_LARGE_ENCODED));
    if too_large {
        headers.insert(
            "grpc-status",
            HeaderValue::from(Code::ResourceExhausted as i32),
        );
        if let Ok(v) = HeaderValue::from_str(&message().replace(' ', "%20")) {
            headers.insert("grpc-message", v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rewrites_only_the_size_error() {
        let s = map_status(Status::out_of_range(
            "Error, decoded message length too large: found 5000000 bytes, the limit is: 4194304 bytes",
        ));
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(s.message().contains("--max-message-bytes"));
        assert_eq!(
            map_status(Status::out_of_range("step 7 out of range")).code(),
            Code::OutOfRange
        );

        let mut r = Response::new(());
        r.headers_mut()
            .insert("grpc-status", HeaderValue::from_static("11"));
        r.headers_mut().insert(
            "grpc-message",
            HeaderValue::from_static("Error,%20decoded%20message%20length%20too%20large:%20found"),
        );
        rewrite(&mut r);
        assert_eq!(r.headers()["grpc-status"], "8");
    }
}
