//! Which web pages may talk to the API: CORS for the origins named by `--cors-origin` (none
//! by default), and a refusal of writes that a browser sends from any other origin.
//!
//! CORS alone does not stop cross-site writes: a page on another origin can send a "simple"
//! request (a form's multipart POST) without a preflight, and only its reading of the answer
//! is blocked, after the upload or the deletion happened. So a request that changes
//! something (any method but GET, HEAD and OPTIONS) and carries an `Origin` header (browsers
//! add it to such requests) is refused unless that origin is the server's own (the `Host`
//! it was sent to) or an allowed one. Clients that are not browsers send no `Origin` and are
//! not concerned.

use axum::extract::Request;
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde_json::json;
use tower_http::cors::{AllowOrigin, Any, CorsLayer};

/// The origins allowed besides the server's own: `*` for any.
#[derive(Debug, Clone, Default)]
pub struct Origins {
    any: bool,
    listed: Vec<HeaderValue>,
}

impl Origins {
    /// From the `--cors-origin` values: `*`, or origins `scheme://host[:port]`.
    pub fn parse(values: &[String]) -> Result<Origins, String> {
        let mut out = Origins::default();
        for v in values.iter().map(|v| v.trim().trim_end_matches('/')) {
            if v == "*" {
                out.any = true;
                continue;
            }
            let url = reqwest::Url::parse(v).map_err(|e| format!("--cors-origin {v}: {e}"))?;
            if !matches!(url.scheme(), "http" | "https")
                || url.path() != "/"
                || url.host().is_none()
            {
                return Err(format!(
                    "--cors-origin {v}: expected *, or an origin such as https://dash.example:8443"
                ));
            }
            out.listed
                .push(HeaderValue::from_str(v).map_err(|e| format!("--cors-origin {v}: {e}"))?);
        }
        Ok(out)
    }

    /// The CORS layer of these origins, none when no origin is allowed.
    pub fn cors(&self) -> Option<CorsLayer> {
        let allow = if self.any {
            AllowOrigin::any()
        } else if self.listed.is_empty() {
            return None;
        } else {
            AllowOrigin::list(self.listed.clone())
        };
        Some(
            CorsLayer::new()
                .allow_origin(allow)
                .allow_methods(Any)
                .allow_headers(Any),
        )
    }

    fn allows(&self, origin: &HeaderValue) -> bool {
        self.any || self.listed.iter().any(|o| o == origin)
    }
}

/// Whether `origin` (`scheme://host[:port]`) names the `host` header's server.
fn same_origin(origin: &str, host: Option<&str>) -> bool {
    let Some(host) = host else { return false };
    origin
        .split_once("://")
        .is_some_and(|(_, rest)| rest.eq_ignore_ascii_case(host))
}

/// The middleware: refuses cross-origin writes (403, naming the flag that allows them).
pub async fn refuse_foreign_writes(origins: Origins, req: Request, next: Next) -> Response {
    let reads = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if let (false, Some(origin)) = (reads, req.headers().get(header::ORIGIN)) {
        let host = req
            .headers()
            .get(header::HOST)
            .and_then(|h| h.to_str().ok());
        let own = origin.to_str().is_ok_and(|o| same_origin(o, host));
        if !own && !origins.allows(origin) {
            let origin = origin.to_str().unwrap_or("?");
            return (
                StatusCode::FORBIDDEN,
                axum::Json(json!({"error": {
                    "code": "permission_denied",
                    "field": null,
                    "message": format!(
                        "a write from the web page of origin {origin} is refused; start ursa \
                         with --cors-origin {origin} to allow that origin"
                    ),
                }})),
            )
                .into_response();
        }
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origins_parse_and_compare() {
        assert!(Origins::parse(&["*".into()]).unwrap().any);
        let o = Origins::parse(&["https://dash.lab:8443/".into()]).unwrap();
        assert!(o.allows(&HeaderValue::from_static("https://dash.lab:8443")));
        assert!(!o.allows(&HeaderValue::from_static("https://evil.example")));
        assert!(Origins::parse(&["dash.lab".into()]).is_err());
        assert!(Origins::parse(&["https://dash.lab/path".into()]).is_err());
        assert!(Origins::default().cors().is_none());
        assert!(same_origin("http://127.0.0.1:8080", Some("127.0.0.1:8080")));
        assert!(!same_origin(
            "http://127.0.0.1:9000",
            Some("127.0.0.1:8080")
        ));
        assert!(!same_origin("null", Some("127.0.0.1:8080")));
    }
}
