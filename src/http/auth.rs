//! The HTTP face of authentication: which credential a request presents (a bearer token,
//! or the dashboard's session cookie with its CSRF header) and which scope its route needs;
//! the check itself is the core's ([`Ursa::authorize`]), the same as gRPC's.
//!
//! Open without a token: health, readiness, `/metrics`, the API's description (`/openapi.json`,
//! `/docs`), the dashboard's assets and its login form.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};

use super::{ApiError, HttpState};
use crate::model::Scope;
use crate::service::UrsaError;
use crate::service::auth::{Credential, bearer_token};

/// The dashboard's session cookie (the token, `HttpOnly`) and its CSRF cookie (readable by
/// the pages' script, which sends it back as [`CSRF_HEADER`]).
pub(crate) const SESSION_COOKIE: &str = "ursa_session";
pub(crate) const CSRF_COOKIE: &str = "ursa_csrf";
pub(crate) const CSRF_HEADER: &str = "x-csrf-token";

/// Paths anyone may reach.
fn is_open(path: &str) -> bool {
    matches!(
        path,
        "/healthz" | "/readyz" | "/metrics" | "/openapi.json" | "/login" | "/logout"
    ) || path.starts_with("/docs")
        || path.starts_with("/assets/")
}

/// The scope a request needs: reading needs `read`; creating and running (`POST`) `write`;
/// deleting and managing tokens `admin`.
fn needed(method: &Method, path: &str) -> Scope {
    if path == "/v1/tokens" || path.starts_with("/v1/tokens/") {
        return Scope::Admin;
    }
    match *method {
        Method::GET | Method::HEAD | Method::OPTIONS => Scope::Read,
        Method::DELETE => Scope::Admin,
        _ => Scope::Write,
    }
}

/// The value of cookie `name`. Parsed by hand: a `Cookie` header is `a=b; c=d`, and the
/// dashboard sets its two cookies itself, so a cookie crate would parse nothing more.
pub(crate) fn cookie<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v.trim())
        .filter(|v| !v.is_empty())
}

/// What the request presents: a bearer token wins over the cookie.
fn credential(headers: &HeaderMap) -> Credential<'_> {
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer_token);
    if let Some(token) = bearer {
        return Credential::Bearer(token);
    }
    match cookie(headers, SESSION_COOKIE) {
        Some(token) => Credential::Cookie {
            token,
            csrf: headers.get(CSRF_HEADER).and_then(|v| v.to_str().ok()),
        },
        None => Credential::None,
    }
}

/// Lets a request through when its credential carries the scope its route needs; a
/// person's page without a session goes to the login form instead of a 401.
pub(super) async fn require_token(
    State(state): State<Arc<HttpState>>,
    mut request: Request,
    next: Next,
) -> Response {
    let path = request.uri().path().to_string();
    if is_open(&path) {
        return next.run(request).await;
    }
    let scope = needed(request.method(), &path);
    match state
        .ursa
        .authorize(credential(request.headers()), scope)
        .await
    {
        Ok(principal) => {
            request.extensions_mut().insert(principal);
            next.run(request).await
        }
        Err(UrsaError::Unauthenticated(_))
            if request.method() == Method::GET && !path.starts_with("/v1/") =>
        {
            let query = request
                .uri()
                .query()
                .map(|q| format!("?{q}"))
                .unwrap_or_default();
            let next = form_urlencoded::byte_serialize(format!("{path}{query}").as_bytes())
                .collect::<String>();
            Redirect::to(&format!("/login?next={next}")).into_response()
        }
        Err(e) => {
            let unauthenticated = matches!(e, UrsaError::Unauthenticated(_));
            let mut response = ApiError(e).into_response();
            if unauthenticated {
                response.headers_mut().insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"ursa\""),
                );
            }
            response
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn routes_need_the_scope_of_what_they_do() {
        assert_eq!(needed(&Method::GET, "/v1/jobs"), Scope::Read);
        assert_eq!(needed(&Method::POST, "/v1/jobs"), Scope::Write);
        assert_eq!(needed(&Method::POST, "/v1/jobs/x/cancel"), Scope::Write);
        assert_eq!(needed(&Method::DELETE, "/v1/datasets/x"), Scope::Admin);
        assert_eq!(needed(&Method::GET, "/v1/tokens"), Scope::Admin);
        assert!(is_open("/healthz") && is_open("/metrics") && is_open("/assets/ursa.css"));
        assert!(!is_open("/") && !is_open("/v1/jobs") && !is_open("/jobs"));
    }

    #[test]
    fn credentials_come_from_the_header_or_the_cookie() {
        let mut h = HeaderMap::new();
        assert!(matches!(credential(&h), Credential::None));
        h.insert(
            header::COOKIE,
            "a=1; ursa_session=ursa_x_y; b=2".parse().unwrap(),
        );
        h.insert(CSRF_HEADER, "c".parse().unwrap());
        assert!(matches!(
            credential(&h),
            Credential::Cookie {
                token: "ursa_x_y",
                csrf: Some("c")
            }
        ));
        h.insert(header::AUTHORIZATION, "bearer ursa_p_q".parse().unwrap());
        assert!(matches!(credential(&h), Credential::Bearer("ursa_p_q")));
    }
}
