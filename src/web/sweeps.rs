//! A trajectory sweep's page: the grid as a heat map (thesis Table 7.1), one row per
//! (sigma_ini, v), one column per (epsilon_ini, alpha); each cell the median iterations of
//! the seeds that converged and the median final distance, coloured by that distance. The
//! grid's shape is the request's from the start; while the sweep runs, the page's script
//! fetches the grid again (`/trajectory-sweeps/{id}/grid`, the same renderer) as the job's
//! events announce finished combinations, so the cells fill in without a reload.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::routing::get;
use maud::html;

use super::{PageResult, layout, progress_bar, status_badge, when};
use crate::http::HttpState;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/trajectory-sweeps/{id}", get(page))
        .route("/trajectory-sweeps/{id}/grid", get(grid_fragment))
}

/// The pairs of two hyperparameters' values, in order: the rows or columns of the grid.
fn pairs(a: &[f64], b: &[f64]) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = a
        .iter()
        .flat_map(|&x| b.iter().map(move |&y| (x, y)))
        .collect();
    out.sort_by(|p, q| p.0.total_cmp(&q.0).then(p.1.total_cmp(&q.1)));
    out.dedup();
    out
}

/// A cell's colour: green for a distance at the tolerance or below, to red at 100 mm and
/// more, on a log scale.
fn colour(final_mm: f64, tolerance_mm: f64) -> String {
    let t = if final_mm.is_finite() && final_mm > 0.0 {
        ((final_mm / tolerance_mm).log10() / (100.0 / tolerance_mm).log10()).clamp(0.0, 1.0)
    } else {
        1.0
    };
    format!("hsl({:.0}, 70%, 45%, 0.55)", 120.0 * (1.0 - t))
}

async fn page(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    let view = s.ursa.get_sweep_job(&id).await?;
    let body = html! {
        h1 { "Trajectory sweep " span data-status-of=(view.id) { (status_badge(view.status)) } }
        p.muted { (view.request.request.robot) " · " code { (view.id) } " · created " (when(&view.created_at))
            " · " a href={ "/jobs/" (view.id) } { "job details and events" } }
        p { (progress_bar(&view.id, view.progress, view.status)) }
        @if !view.status.is_terminal() {
            button.danger type="button" data-cancel=(view.id) { "Cancel this sweep" }
            span.error role="alert" data-error-of="cancel" {}
        }
        @if let Some(e) = &view.error { p.error { (e) } }
        div data-sweep-grid=(view.id) data-live-of=(view.id) data-live-url={ "/trajectory-sweeps/" (view.id) "/grid" }
            data-status=(view.status.as_str()) { (grid(&view)) }
    };
    Ok(layout("Trajectory sweep", body))
}

/// The grid alone, for the page's script.
async fn grid_fragment(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    Ok(grid(&s.ursa.get_sweep_job(&id).await?))
}

fn grid(view: &crate::service::trajectories::SweepJobView) -> maud::Markup {
    let rows = &view.rows;
    let tolerance = view
        .request
        .request
        .params
        .tolerance_mm
        .unwrap_or(1.0)
        .max(1e-12);
    let g = &view.request.grid;
    let y = pairs(&g.sigma_ini, &g.v);
    let x = pairs(&g.epsilon_ini, &g.alpha);
    let cell = |yv: (f64, f64), xv: (f64, f64)| {
        rows.iter()
            .find(|r| (r.sigma_ini, r.v) == yv && (r.epsilon_ini, r.alpha) == xv)
    };
    html! {
        p.muted.small { (rows.len()) " of " (x.len() * y.len()) " combinations done. Each cell: seeds converged / seeds, median iterations of the converged ones, and the median final distance; green at the tolerance ("
            (tolerance) " mm), red at 100 mm or more." }
        div.scroll {
            table.heat {
                thead {
                    tr { th { "σ_ini, v \\ ε_ini, α" } @for (e, a) in &x { th { (e) ", " (format!("{a:e}")) } } }
                }
                tbody {
                    @for yv in &y {
                        tr {
                            th { (yv.0) ", " (yv.1) }
                            @for xv in &x {
                                @if let Some(r) = cell(*yv, *xv) {
                                    td data-cell="" style={ "background:" (colour(r.median_final_mm, tolerance)) }
                                        title={ "σ_ini " (r.sigma_ini) ", v " (r.v) ", ε_ini " (r.epsilon_ini) ", α " (r.alpha) } {
                                        strong { (r.converged) "/" (r.seeds) }
                                        @if let Some(it) = r.median_iterations { " · " (format!("{it:.0}")) " it." }
                                        br;
                                        span.small { (format!("{:.3} mm", r.median_final_mm)) }
                                        @if r.failed > 0 { br; span.error.small { (r.failed) " failed" } }
                                    }
                                } @else {
                                    td.muted { "…" }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
