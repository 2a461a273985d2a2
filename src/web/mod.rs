//! The dashboard: server-rendered HTML pages (maud templates) over the same core calls as
//! the API, with a little plain JavaScript for live progress and the forms. Every asset is
//! compiled into the binary (`assets/`); nothing loads from elsewhere, so it works offline.
//! Forms write through the JSON API itself (`fetch` to `/v1/...`), so they share its rules
//! and its field-named errors, which the script shows next to the field.

mod clusterings;
mod images;
mod jobs;
mod login;
mod plot;
mod sorting;
mod sweeps;
mod trajectories;
mod views;

use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use maud::{DOCTYPE, Markup, html};
use serde::Deserialize;

use crate::http::{ApiError, HttpState};
use crate::model::{PageRequest, RunStatus};
use crate::service::{UrsaError, page_request};
use crate::store::{JobFilter, RunFilter};

/// The pages and their assets.
pub fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/", get(overview))
        .route("/models", get(models))
        .route("/assets/ursa.css", get(css))
        .route("/assets/ursa.js", get(js))
        .route("/assets/favicon.svg", get(favicon))
        .merge(clusterings::routes())
        .merge(images::routes())
        .merge(jobs::routes())
        .merge(login::routes())
        .merge(sorting::routes())
        .merge(sweeps::routes())
        .merge(trajectories::routes())
        .merge(views::routes())
}

/// A page, or the error page with the status the API would answer.
type PageResult = Result<Markup, PageError>;

pub struct PageError(UrsaError);

impl From<UrsaError> for PageError {
    fn from(e: UrsaError) -> Self {
        PageError(e)
    }
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        // The API's one mapping of errors to answers: the same status, and an internal
        // error's detail stays in the log.
        let crate::http::Answer {
            status, message, ..
        } = ApiError(self.0).answer();
        let body = layout(
            "Error",
            html! {
                h1 { (status.as_u16()) " " (status.canonical_reason().unwrap_or("")) }
                p.error { (message) }
                p { a href="/" { "Back to the overview" } }
            },
        );
        (status, body).into_response()
    }
}

/// The frame of every page: head, navigation, main.
fn layout(title: &str, body: Markup) -> Markup {
    html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                meta name="color-scheme" content="light dark";
                title { (title) " · ursa" }
                link rel="icon" href="/assets/favicon.svg" type="image/svg+xml";
                link rel="stylesheet" href="/assets/ursa.css";
                script src="/assets/ursa.js" defer {}
            }
            body {
                a.skip href="#main" { "Skip to content" }
                header.top {
                    a.brand href="/" { "ursa" }
                    nav aria-label="Main" {
                        a href="/" { "Overview" }
                        a href="/image-sets" { "Image sets" }
                        a href="/jobs" { "Jobs" }
                        a href="/view-scorers" { "Views" }
                        a href="/models" { "Models" }
                        a href="/docs/" { "API" }
                    }
                }
                main #main { (body) }
            }
        }
    }
}

/// A job's status as a coloured badge.
fn status_badge(status: RunStatus) -> Markup {
    html! { span class={ "badge " (status.as_str()) } { (status.as_str()) } }
}

/// A progress bar with its percentage, updated live by the script for running jobs.
fn progress_bar(job_id: &str, progress: f64, status: RunStatus) -> Markup {
    let pct = (progress.clamp(0.0, 1.0) * 100.0).round();
    html! {
        span.progress data-job=(job_id) data-status=(status.as_str()) {
            progress max="100" value=(pct) aria-label="progress" {}
            " " span.pct { (pct) "%" }
        }
    }
}

/// `2026-12-17T04:03:05.356Z` as `2026-12-17 04:03`.
fn when(rfc3339: &str) -> String {
    rfc3339.get(..16).unwrap_or(rfc3339).replace('T', " ")
}

/// The first page of at most `n` items.
fn first(n: usize) -> PageRequest {
    page_request(Some(n), None).unwrap_or_default()
}

#[derive(Debug, Deserialize)]
pub(super) struct PageQuery {
    page: Option<usize>,
}

async fn overview(State(s): State<Arc<HttpState>>) -> PageResult {
    let u = &s.ursa;
    let active = |status| JobFilter {
        status: Some(status),
        kind: None,
    };
    let running = u.list_jobs(active(RunStatus::Running), first(50)).await?;
    let queued = u.list_jobs(active(RunStatus::Queued), first(50)).await?;
    let sets = u.list_image_sets(first(8)).await?;
    let sessions = u.list_sorting_sessions(None, first(8)).await?;
    let runs = u.list_clusterings(RunFilter::default(), first(8)).await?;
    let recent = u.list_jobs(JobFilter::default(), first(8)).await?;
    let body = html! {
        h1 { "Overview" }
        section.cards {
            div.card { span.big { (running.items.len()) } " running jobs" }
            div.card { span.big { (queued.items.len()) } " queued jobs" }
            div.card { span.big { (sets.items.len()) (if sets.next_page_token.is_some() { "+" } else { "" }) } " image sets" }
            div.card { span.big { (sessions.items.len()) (if sessions.next_page_token.is_some() { "+" } else { "" }) } " sorting sessions" }
        }
        section {
            h2 { "Running and queued jobs" }
            @if running.items.is_empty() && queued.items.is_empty() {
                p.muted { "No job is running." }
            } @else {
                (jobs::table(running.items.iter().chain(&queued.items)))
            }
        }
        div.columns {
            section {
                h2 { "Image sets" }
                @if sets.items.is_empty() {
                    p.muted { "None yet. " a href="/image-sets" { "Upload pictures" } "." }
                }
                ul.list {
                    @for set in &sets.items {
                        li { a href={ "/image-sets/" (set.id) } { (set.name) } " " span.muted { (set.n_images) " pictures · " (when(&set.created_at)) } }
                    }
                }
            }
            section {
                h2 { "Sorting sessions" }
                @if sessions.items.is_empty() { p.muted { "None yet: start one from an image set." } }
                ul.list {
                    @for session in &sessions.items {
                        li {
                            a href={ "/sorting-sessions/" (session.id) } { (session.method) " into " (session.n_bins) " bins" }
                            " " span.muted { (session.objects.len()) " objects · " (when(&session.created_at)) }
                        }
                    }
                }
            }
            section {
                h2 { "Clusterings" }
                @if runs.items.is_empty() { p.muted { "None yet." } }
                ul.list {
                    @for run in &runs.items {
                        li {
                            a href={ "/clusterings/" (run.id) } { (run.algorithm) " k=" (run.k) } " "
                            @if let Some(m) = &run.metrics { span.muted { "NMI " (format!("{:.3}", m.nmi)) " · " } }
                            span.muted { (when(&run.created_at)) }
                        }
                    }
                }
            }
            section {
                h2 { "Recent jobs" }
                ul.list {
                    @for job in &recent.items {
                        li { a href={ "/jobs/" (job.id) } { (job.kind.as_str()) } " " (status_badge(job.status)) " " span.muted { (when(&job.created_at)) } }
                    }
                }
                p { a href="/jobs" { "All jobs" } }
            }
        }
    };
    Ok(layout("Overview", body))
}

async fn models(State(s): State<Arc<HttpState>>) -> PageResult {
    let models = s.ursa.list_models();
    let runtime_error = s.ursa.models_runtime_error();
    Ok(layout(
        "Models",
        html! {
            h1 { "Feature models" }
            @if let Some(e) = runtime_error { p.error { "ONNX Runtime is not loaded: " (e) } }
            @if models.is_empty() { p.muted { "The registry is empty: run " code { "make models" } "." } }
            table {
                thead { tr { th { "Name" } th { "Status" } th { "Input" } th { "Dimension" } th { "Digest" } th { "Size" } } }
                tbody {
                    @for m in &models {
                        tr {
                            td { strong { (m.name) } br; span.muted { (m.description) } }
                            td { span class={ "badge " (m.status) } { (m.status) } @if let Some(e) = &m.error { br; span.error { (e) } } }
                            td { @if let Some(c) = &m.config { (c.input.width) "×" (c.input.height) } }
                            td { @if let Some(d) = m.config.as_ref().and_then(|c| c.feature_dim) { (d) } }
                            td { code { (m.sha256.as_deref().map(|d| &d[..d.len().min(12)]).unwrap_or("")) } }
                            td { (format!("{:.1} MB", m.file_bytes as f64 / 1e6)) }
                        }
                    }
                }
            }
        },
    ))
}

async fn css() -> Response {
    asset("text/css; charset=utf-8", include_str!("assets/ursa.css"))
}

async fn js() -> Response {
    asset(
        "text/javascript; charset=utf-8",
        include_str!("assets/ursa.js"),
    )
}

async fn favicon() -> Response {
    asset("image/svg+xml", include_str!("assets/favicon.svg"))
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        StatusCode::OK,
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// Links to the other pages of a paged list.
fn pager(base: &str, page: usize, pages: usize) -> Markup {
    html! {
        @if pages > 1 {
            nav.pager aria-label="Pages" {
                @if page > 1 { a href={ (base) "?page=" (page - 1) } rel="prev" { "← Previous" } }
                span { "Page " (page) " of " (pages) }
                @if page < pages { a href={ (base) "?page=" (page + 1) } rel="next" { "Next →" } }
            }
        }
    }
}
