//! What the HTTP face records of each request: a request id (`x-request-id`, kept when the
//! client sends one, made otherwise) on the response and on every log line of the request
//! (the `request` span), one access-log line (method, route, status, duration, bytes), and
//! the Prometheus counters and latency histogram by route template.

use std::sync::Arc;
use std::time::Instant;

use axum::body::HttpBody;
use axum::extract::{MatchedPath, Request};
use axum::http::{HeaderName, header};
use axum::middleware::Next;
use axum::response::Response;

use crate::telemetry::{HTTP_DURATION, HTTP_REQUESTS, HTTP_RESPONSE_BYTES};

pub(crate) const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The route template a request matched (`/v1/jobs/{id}`), put on its response by a route
/// layer: the outer layer runs before routing, so it reads the template from there.
#[derive(Clone)]
struct RouteTemplate(Arc<str>);

/// Marks the response with the route template (a `route_layer`: matched routes only).
pub(super) async fn tag_route(request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|m| Arc::<str>::from(m.as_str()));
    let mut response = next.run(request).await;
    if let Some(route) = route {
        response.extensions_mut().insert(RouteTemplate(route));
    }
    response
}

/// The request's id, as the request-id layer left it.
pub(crate) fn request_id_of<B>(request: &axum::http::Request<B>) -> String {
    request
        .headers()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("-")
        .to_string()
}

/// The span every log line of a request is written in.
pub(super) fn request_span<B>(request: &axum::http::Request<B>) -> tracing::Span {
    tracing::info_span!(
        "request",
        request_id = %request_id_of(request),
        method = %request.method(),
        path = %request.uri().path(),
    )
}

/// Counts, times and logs one request; the jobs it submits carry its id
/// ([`crate::service::request_context`]).
pub(super) async fn observe(request: Request, next: Next) -> Response {
    let method = request.method().clone();
    let id = request_id_of(&request);
    let started = Instant::now();
    let response = crate::service::request_context::scope(id, next.run(request)).await;
    let seconds = started.elapsed().as_secs_f64();
    let route = response
        .extensions()
        .get::<RouteTemplate>()
        .map_or_else(|| Arc::from("unmatched"), |r| r.0.clone());
    let status = response.status().as_u16();
    // Streams (SSE, downloads of unknown size) count 0 bytes here: their size is not known
    // when the response starts.
    let bytes = response.body().size_hint().exact().or_else(|| {
        response
            .headers()
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
    });
    let labels = [
        ("method", method.to_string()),
        ("route", route.to_string()),
        ("status", status.to_string()),
    ];
    ::metrics::counter!(HTTP_REQUESTS, &labels).increment(1);
    ::metrics::histogram!(HTTP_DURATION, &labels[..2]).record(seconds);
    ::metrics::counter!(HTTP_RESPONSE_BYTES, &labels[1..2]).increment(bytes.unwrap_or(0));
    tracing::info!(
        target: "ursa::access",
        method = %method,
        route = %route,
        status,
        ms = format_args!("{:.2}", seconds * 1e3),
        bytes = bytes.unwrap_or(0),
        "request"
    );
    response
}
