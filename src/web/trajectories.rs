//! A trajectory job's page: the learning curve (distance and cost per iteration) growing
//! live, and once finished the joint trajectory of the learned controller.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::routing::get;
use maud::{Markup, html};

use super::plot::{Series, line_chart};
use super::{PageResult, layout, progress_bar, status_badge, when};
use crate::http::HttpState;
use crate::service::trajectories::TrajectoryJobView;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/trajectory-jobs/{id}", get(page))
        .route("/trajectory-jobs/{id}/curves", get(curves_fragment))
}

const COLOURS: [&str; 7] = [
    "#1a5fb4", "#c64600", "#26a269", "#9141ac", "#a51d2d", "#986a44", "#0e7c86",
];

/// The charts of the job: what the page shows and what the script fetches again as the
/// job learns, so that one renderer draws both.
fn curves(view: &TrajectoryJobView) -> Markup {
    let distance: Vec<(f64, f64)> = view
        .iterations
        .iter()
        .map(|it| (it.iteration as f64, it.distance_mm))
        .collect();
    let cost: Vec<(f64, f64)> = view
        .iterations
        .iter()
        .map(|it| (it.iteration as f64, it.cost))
        .collect();
    html! {
        div.charts {
            (line_chart("distance to the target per iteration",
                &[Series { name: "distance (mm)", points: distance, colour: COLOURS[0] }],
                "iteration", "mm", true))
            (line_chart("mean cost of the samples per iteration",
                &[Series { name: "cost", points: cost, colour: COLOURS[1] }],
                "iteration", "cost", false))
            @if let Some(outcome) = &view.outcome {
                @let joints = outcome.commands_deg.first().map_or(0, Vec::len);
                @let series: Vec<Series> = (0..joints).map(|j| Series {
                    name: ["joint 1", "joint 2", "joint 3", "joint 4", "joint 5", "joint 6", "joint 7"].get(j).copied().unwrap_or("joint"),
                    points: outcome.commands_deg.iter().enumerate().map(|(t, c)| (t as f64, c[j])).collect(),
                    colour: COLOURS[j % COLOURS.len()],
                }).collect();
                (line_chart("the learned joint trajectory", &series, "time step", "degrees", false))
            }
        }
    }
}

async fn page(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    let view = s.ursa.get_trajectory_job(&id).await?;
    let r = &view.request;
    let last = view.iterations.last();
    Ok(layout(
        "Trajectory job",
        html! {
            h1 { "Trajectory learning " (status_badge(view.status)) }
            p.muted { (r.robot) " · " code { (view.id) } " · created " (when(&view.created_at)) " · attempt " (view.attempts)
                " · " a href={ "/jobs/" (view.id) } { "job details and events" } }
            p {
                (progress_bar(&view.id, view.progress, view.status))
                @if let Some(it) = last { " iteration " (it.iteration) ": " (format!("{:.4}", it.distance_mm)) " mm" }
                @if let Some(o) = &view.outcome {
                    " · final distance " strong { (format!("{:.4} mm", o.final_distance_mm)) }
                    (if o.converged { " (converged)" } else { " (not converged)" })
                }
            }
            @if !view.status.is_terminal() {
                button.danger type="button" data-cancel=(view.id) { "Cancel this job" }
                span.error role="alert" data-error-of="cancel" {}
            }
            @if let Some(e) = &view.error { p.error { (e) } }
            div data-curves=(view.id) data-live-of=(view.id) data-live-url={ "/trajectory-jobs/" (view.id) "/curves" }
                data-status=(view.status.as_str()) { (curves(&view)) }
        },
    ))
}

async fn curves_fragment(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    Ok(curves(&s.ursa.get_trajectory_job(&id).await?))
}
