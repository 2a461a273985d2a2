//! A trajectory sweep's page: the grid as a heat map (thesis Table 7.1), one row per
//! (sigma_ini, v), one column per (epsilon_ini, alpha); each cell the median iterations of
//! the seeds that converged and the median final distance, coloured by that distance.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::routing::get;
use maud::html;

use super::{PageResult, layout, progress_bar, status_badge, when};
use crate::http::HttpState;
use crate::trajopt::sweep::SweepRow;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new().route("/trajectory-sweeps/{id}", get(page))
}

/// Distinct values of one hyperparameter over the rows, in order.
fn values(rows: &[SweepRow], of: impl Fn(&SweepRow) -> (f64, f64)) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::new();
    for r in rows {
        let v = of(r);
        if !out.contains(&v) {
            out.push(v);
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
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
    let rows = &view.rows;
    let tolerance = view
        .request
        .request
        .params
        .tolerance_mm
        .unwrap_or(1.0)
        .max(1e-12);
    let y = values(rows, |r| (r.sigma_ini, r.v));
    let x = values(rows, |r| (r.epsilon_ini, r.alpha));
    let cell = |yv: (f64, f64), xv: (f64, f64)| {
        rows.iter()
            .find(|r| (r.sigma_ini, r.v) == yv && (r.epsilon_ini, r.alpha) == xv)
    };
    let body = html! {
        h1 { "Trajectory sweep " (status_badge(view.status)) }
        p.muted { (view.request.request.robot) " · " code { (view.id) } " · created " (when(&view.created_at))
            " · " (rows.len()) " combinations done · " a href={ "/jobs/" (view.id) } { "job details and events" } }
        p { (progress_bar(&view.id, view.progress, view.status)) }
        @if !view.status.is_terminal() {
            button.danger type="button" data-cancel=(view.id) { "Cancel this sweep" }
            span.error role="alert" data-error-of="cancel" {}
        }
        @if let Some(e) = &view.error { p.error { (e) } }
        p.muted.small { "Each cell: seeds converged / seeds, median iterations of the converged ones, and the median final distance; green at the tolerance ("
            (tolerance) " mm), red at 100 mm or more. Reload to see the combinations finished since." }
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
    };
    Ok(layout("Trajectory sweep", body))
}
