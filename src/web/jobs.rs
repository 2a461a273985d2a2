//! The jobs pages: the list, and one job with its live progress, its events and a cancel
//! button.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::routing::get;
use maud::{Markup, html};

use super::{PageResult, first, layout, progress_bar, status_badge, when};
use crate::http::HttpState;
use crate::model::Job;
use crate::store::JobFilter;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/jobs", get(list))
        .route("/jobs/{id}", get(detail))
}

/// Jobs as a table: kind, status, live progress, message, times.
pub(super) fn table<'a>(jobs: impl IntoIterator<Item = &'a Job>) -> Markup {
    html! {
        table.jobs {
            thead { tr { th { "Job" } th { "Status" } th { "Progress" } th { "Message" } th { "Created" } } }
            tbody {
                @for job in jobs {
                    tr {
                        td { a href={ "/jobs/" (job.id) } { (job.kind.as_str()) } br; code.muted { (job.id[..8.min(job.id.len())]) } }
                        td data-status-of=(job.id) { (status_badge(job.status)) }
                        td { (progress_bar(&job.id, job.progress, job.status)) }
                        td.message data-message-of=(job.id) { (job.message) }
                        td { (when(&job.created_at)) }
                    }
                }
            }
        }
    }
}

async fn list(State(s): State<Arc<HttpState>>) -> PageResult {
    let jobs = s.ursa.list_jobs(JobFilter::default(), first(100)).await?;
    Ok(layout(
        "Jobs",
        html! {
            h1 { "Jobs" }
            @if jobs.items.is_empty() { p.muted { "No job yet." } }
            (table(&jobs.items))
            @if jobs.next_page_token.is_some() { p.muted { "The newest 100 jobs are shown." } }
        },
    ))
}

async fn detail(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    let job = s.ursa.get_job(&id).await?;
    let result = job
        .result
        .as_ref()
        .map(|r| serde_json::to_string_pretty(r).unwrap_or_default());
    let params = serde_json::to_string_pretty(&job.params).unwrap_or_default();
    Ok(layout(
        &format!("Job {}", job.kind.as_str()),
        html! {
            h1 { "Job " (job.kind.as_str()) " " (status_badge(job.status)) }
            p.muted { code { (job.id) } " · created " (when(&job.created_at))
                @if let Some(t) = &job.started_at { " · started " (when(t)) }
                @if let Some(t) = &job.finished_at { " · finished " (when(t)) }
                " · attempt " (job.attempts) }
            p { (progress_bar(&job.id, job.progress, job.status)) " " span data-message-of=(job.id) { (job.message) } }
            @if !job.status.is_terminal() {
                button.danger type="button" data-cancel=(job.id) { "Cancel this job" }
                span.error role="alert" data-error-of="cancel" {}
            }
            @if let Some(e) = &job.error { p.error { (e) } }
            @if job.kind == crate::model::JobKind::Trajectory {
                p { a href={ "/trajectory-jobs/" (job.id) } { "The learning curve" } }
            }
            @if job.kind == crate::model::JobKind::TrajectorySweep {
                p { a href={ "/trajectory-sweeps/" (job.id) } { "The grid as a heat map" } }
            }
            @if let Some(session) = job.result.as_ref().and_then(|r| r["sorting_session_id"].as_str()) {
                p { a href={ "/sorting-sessions/" (session) } { "Open the sorting session" } }
            }
            h2 { "Events" }
            ol.events data-events-of=(job.id) {}
            details { summary { "Parameters" } pre { (params) } }
            @if let Some(r) = result { details { summary { "Result" } pre { (r) } } }
        },
    ))
}
