//! The dashboard's login: a token typed once becomes an `HttpOnly`, `SameSite=Strict`
//! session cookie, with the CSRF cookie the pages' script sends back on every write
//! ([`crate::service::auth`]). Logging out clears both.

use std::sync::Arc;

use axum::extract::{Query, State};
use axum::http::{HeaderMap, header};
use axum::response::{AppendHeaders, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Form, Router};
use maud::{Markup, html};
use serde::Deserialize;

use super::layout;
use crate::http::auth::{CSRF_COOKIE, SESSION_COOKIE, cookie};
use crate::http::{ApiError, HttpState};
use crate::model::Scope;
use crate::service::auth::{Credential, csrf_token};

/// How long a dashboard session lasts.
const SESSION_SECONDS: u64 = 12 * 3600;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/login", get(form).post(login))
        .route("/logout", post(logout))
}

#[derive(Debug, Deserialize)]
struct NextQuery {
    next: Option<String>,
}

#[derive(Debug, Deserialize)]
struct LoginForm {
    token: String,
    next: Option<String>,
}

/// Only a path of this site: `next` must not send the browser elsewhere.
fn local_path(next: Option<&str>) -> &str {
    match next {
        Some(n) if n.starts_with('/') && !n.starts_with("//") && !n.contains('\\') => n,
        _ => "/",
    }
}

fn page(next: &str, error: Option<&str>, who: Option<String>) -> Markup {
    layout(
        "Log in",
        html! {
            h1 { "Log in" }
            @if let Some(who) = who {
                p { "Logged in as " strong { (who) } "." }
                form method="post" action="/logout" { button.danger type="submit" { "Log out" } }
            }
            p.muted { "Paste an API token (" code { "ursa tokens create --scope read --name you" } " makes one). It is kept in a cookie this site's scripts cannot read, for 12 hours." }
            form.card method="post" action="/login" {
                input type="hidden" name="next" value=(next);
                label for="token" { "API token" }
                input #token name="token" type="password" autocomplete="current-password" required size="50" aria-describedby="token-error";
                span.error #token-error role="alert" data-error-of="token" { @if let Some(e) = error { (e) } }
                button type="submit" { "Log in" }
            }
        },
    )
}

async fn form(
    State(s): State<Arc<HttpState>>,
    headers: HeaderMap,
    Query(q): Query<NextQuery>,
) -> Markup {
    let who = match cookie(&headers, SESSION_COOKIE) {
        Some(token) => s
            .ursa
            .authorize(Credential::Bearer(token), Scope::Read)
            .await
            .ok()
            .and_then(|p| p.token)
            .map(|t| format!("{} ({})", t.name, t.scope.as_str())),
        None => None,
    };
    page(local_path(q.next.as_deref()), None, who)
}

/// The session and CSRF cookies (two `Set-Cookie` headers, appended: a plain header array
/// would keep only the last).
fn cookies(
    s: &HttpState,
    token: &str,
    max_age: u64,
) -> AppendHeaders<[(header::HeaderName, String); 2]> {
    let secure = if s.secure_cookies { "; Secure" } else { "" };
    let csrf = if token.is_empty() {
        String::new()
    } else {
        csrf_token(token)
    };
    AppendHeaders([
        (
            header::SET_COOKIE,
            format!(
                "{SESSION_COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict; Max-Age={max_age}{secure}"
            ),
        ),
        (
            header::SET_COOKIE,
            format!("{CSRF_COOKIE}={csrf}; Path=/; SameSite=Strict; Max-Age={max_age}{secure}"),
        ),
    ])
}

async fn login(State(s): State<Arc<HttpState>>, Form(f): Form<LoginForm>) -> Response {
    let next = local_path(f.next.as_deref()).to_string();
    let token = f.token.trim();
    match s
        .ursa
        .authorize(Credential::Bearer(token), Scope::Read)
        .await
    {
        Ok(_) => (cookies(&s, token, SESSION_SECONDS), Redirect::to(&next)).into_response(),
        Err(e) => {
            let answer = ApiError(e).answer();
            (answer.status, page(&next, Some(&answer.message), None)).into_response()
        }
    }
}

async fn logout(State(s): State<Arc<HttpState>>) -> Response {
    (cookies(&s, "", 0), Redirect::to("/login")).into_response()
}

#[cfg(test)]
mod tests {
    use super::local_path;

    #[test]
    fn the_next_page_stays_on_this_site() {
        assert_eq!(local_path(Some("/jobs?page=2")), "/jobs?page=2");
        for away in ["//evil.example", "https://evil.example", "/\\evil", "jobs"] {
            assert_eq!(local_path(Some(away)), "/", "{away}");
        }
        assert_eq!(local_path(None), "/");
    }
}
