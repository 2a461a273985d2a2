//! What the gRPC face records of each call: its request id (`x-request-id` metadata, kept
//! when the client sends one, made otherwise, and sent back in the response headers), the
//! `request` span every log line of the call is written in, one access-log line, and the
//! Prometheus counter and latency histogram by service, method and gRPC status.
//!
//! The status is read from the response, not from HTTP's 200: from the headers of a
//! trailers-only answer (errors), else from the trailers at the end of the body, so a
//! stream that fails after its first messages counts as failed. A body dropped before its
//! trailers (the client went away) counts as CANCELLED.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Instant;

use http_body::{Body, Frame};
use tonic::codegen::http;
use tracing::Instrument;

use crate::telemetry::{GRPC_DURATION, GRPC_REQUESTS};

#[derive(Clone, Default)]
pub struct ObserveLayer;

impl<S> tower::Layer<S> for ObserveLayer {
    type Service = Observed<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Observed { inner }
    }
}

#[derive(Clone)]
pub struct Observed<S> {
    inner: S,
}

/// One call being answered: recorded once, when its status is known.
struct Call {
    service: String,
    method: String,
    started: Instant,
    span: tracing::Span,
}

impl Call {
    fn record(self, code: &str) {
        let seconds = self.started.elapsed().as_secs_f64();
        let name = tonic::Code::from_i32(code.parse().unwrap_or(2));
        ::metrics::counter!(
            GRPC_REQUESTS,
            "service" => self.service.clone(),
            "method" => self.method.clone(),
            "code" => format!("{name:?}"),
        )
        .increment(1);
        ::metrics::histogram!(GRPC_DURATION, "service" => self.service.clone(), "method" => self.method.clone())
            .record(seconds);
        let _in = self.span.enter();
        tracing::info!(
            target: "ursa::access",
            service = %self.service,
            method = %self.method,
            code = ?name,
            ms = format_args!("{:.2}", seconds * 1e3),
            "call"
        );
    }
}

impl<S, B> tower::Service<http::Request<B>> for Observed<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let id = request
            .headers()
            .get("x-request-id")
            .and_then(|v| v.to_str().ok())
            .filter(|v| !v.is_empty() && v.len() <= 200)
            .map(str::to_string)
            .unwrap_or_else(|| uuid::Uuid::new_v4().to_string());
        if let Ok(v) = http::HeaderValue::from_str(&id) {
            request.headers_mut().insert("x-request-id", v);
        }
        let path = request.uri().path().trim_start_matches('/').to_string();
        let (service, method) = path.split_once('/').unwrap_or((&path, ""));
        let span = tracing::info_span!("request", request_id = %id, rpc = %path);
        let call = Call {
            service: service.to_string(),
            method: method.to_string(),
            started: Instant::now(),
            span: span.clone(),
        };
        Box::pin(
            async move {
                let response =
                    crate::service::request_context::scope(id.clone(), inner.call(request)).await?;
                let (mut parts, body) = response.into_parts();
                if let Ok(v) = http::HeaderValue::from_str(&id) {
                    parts.headers.insert("x-request-id", v);
                }
                let body = match parts
                    .headers
                    .get("grpc-status")
                    .and_then(|v| v.to_str().ok())
                {
                    // Trailers-only: the status is already known.
                    Some(code) => {
                        call.record(code);
                        body
                    }
                    None => tonic::body::Body::new(Watched {
                        inner: body,
                        call: Some(call),
                    }),
                };
                Ok(http::Response::from_parts(parts, body))
            }
            .instrument(span),
        )
    }
}

/// A response body that records its call when the trailers (with `grpc-status`) pass.
struct Watched {
    inner: tonic::body::Body,
    call: Option<Call>,
}

impl Body for Watched {
    type Data = <tonic::body::Body as Body>::Data;
    type Error = <tonic::body::Body as Body>::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(code) = frame
                    .trailers_ref()
                    .and_then(|t| t.get("grpc-status"))
                    .and_then(|v| v.to_str().ok())
                    && let Some(call) = self.call.take()
                {
                    call.record(code);
                }
            }
            Poll::Ready(Some(Err(_))) => {
                if let Some(call) = self.call.take() {
                    call.record("13");
                }
            }
            Poll::Ready(None) => {
                // Ended without trailers: a broken answer (UNKNOWN).
                if let Some(call) = self.call.take() {
                    call.record("2");
                }
            }
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        if let Some(call) = self.call.take() {
            call.record("1");
        }
    }
}
