//! View selection's pages: the trained scorers, and one scorer with its cross-validation
//! table (thesis Tables 6.2/6.3) and, for a reference picture, the candidate poses on the
//! half-sphere coloured by score with the chosen view's picture.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, Query, State};
use axum::routing::get;
use maud::{Markup, html};
use serde::Deserialize;

use super::{PageResult, layout, plot, when};
use crate::http::{ApiError, HttpState, thumbnail_url};
use crate::model::{ImageRecord, View, ViewScorerInfo};
use crate::service::view_selection::{SelectorRow, ViewChoice, scene_of};

/// Reference pictures offered to click on: one per scene of the training set.
const OFFERED_REFERENCES: usize = 24;
/// Poses listed under the half-sphere, best first.
const LISTED_POSES: usize = 10;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/view-scorers", get(list))
        .route("/view-scorers/{name}", get(scorer))
}

async fn list(State(s): State<Arc<HttpState>>) -> PageResult {
    let scorers = s.ursa.list_view_scorers().await?;
    Ok(layout(
        "View scorers",
        html! {
            h1 { "View selection" }
            p.muted { "A view scorer predicts, from one reference picture of an object, which camera poses will show it best for sorting (thesis chapter 6). "
                "Train one with a " code { "view-scorer" } " job (" a href="/docs/#/views" { "POST /v1/view-scorers" } ") on a set whose pictures have a label and a pose." }
            @if scorers.is_empty() { p.muted { "No scorer is trained yet." } }
            @else {
                table {
                    thead { tr { th { "Name" } th { "Kind" } th { "Features" } th { "Categories" } th { "Cross-validated winner" } th { "Trained" } } }
                    tbody {
                        @for sc in &scorers {
                            tr {
                                td { a href={ "/view-scorers/" (sc.name) } { (sc.name) } }
                                td { (sc.kind) }
                                td { (sc.model) }
                                td { (sc.summary["n_categories"].as_u64().map(|n| n.to_string()).unwrap_or_default()) }
                                td { (sc.summary["evaluation"]["winner"].as_str().unwrap_or("")) }
                                td { (when(&sc.created_at)) }
                            }
                        }
                    }
                }
            }
        },
    ))
}

#[derive(Debug, Deserialize)]
struct ChoiceQuery {
    /// The stored reference picture to choose a view for.
    image: Option<String>,
}

async fn scorer(
    State(s): State<Arc<HttpState>>,
    Path(name): Path<String>,
    Query(q): Query<ChoiceQuery>,
) -> PageResult {
    let info = s.ursa.get_view_scorer(&name).await?;
    let set_id = info.summary["image_set_id"].as_str().map(str::to_string);
    // The training set may have been deleted since: then there is nothing to offer.
    let offered = match &set_id {
        Some(id) => s
            .ursa
            .get_image_set(id)
            .await
            .map(|set| one_per_scene(set.images))
            .unwrap_or_default(),
        None => Vec::new(),
    };
    let image = q.image.filter(|i| !i.trim().is_empty());
    let (choice, error) = match &image {
        Some(id) => match s.ursa.choose_view(&name, id.trim()).await {
            Ok(c) => (Some(c), None),
            Err(e) => (None, Some(ApiError(e).answer().message)),
        },
        None => (None, None),
    };
    let rows: Vec<SelectorRow> =
        serde_json::from_value(info.summary["evaluation"]["summary"].clone()).unwrap_or_default();
    let body = html! {
        h1 { "View scorer " (info.name) }
        p.muted { (header_line(&info)) }
        section {
            h2 { "Choose a view" }
            form.inline method="get" action={ "/view-scorers/" (info.name) } {
                label for="image" { "Reference picture id" }
                input #image name="image" value=(image.as_deref().unwrap_or("")) required size="34";
                button type="submit" { "Score its poses" }
            }
            @if let Some(e) = &error { p.error role="alert" { (e) } }
            @if let Some(c) = &choice { (choice_section(c)) }
            @if !offered.is_empty() {
                p.muted.small { "Or pick a reference from the training set (one picture per scene):" }
                ul.sheet.compact {
                    @for im in &offered {
                        li { a href={ "/view-scorers/" (info.name) "?image=" (im.id) } {
                            img src=(thumbnail_url(&im.image_set_id, &im.id, Some(160))) width="80" height="80" loading="lazy" alt=(im.file_name);
                            span.caption { (im.metadata.scene.as_deref().or(im.metadata.object_id.as_deref()).unwrap_or(&im.file_name)) }
                        } }
                    }
                }
            }
        }
        section {
            h2 { "Cross-validation" }
            @if rows.is_empty() { p.muted { "This scorer was stored without an evaluation." } }
            @else { (evaluation_table(&rows)) }
        }
    };
    Ok(layout("View scorer", body))
}

fn header_line(info: &ViewScorerInfo) -> Markup {
    let s = &info.summary;
    html! {
        (info.kind) " over " (info.model) " features"
        @if let Some(set) = s["image_set_id"].as_str() { " · trained on " a href={ "/image-sets/" (set) } { "its image set" } }
        @if let (Some(c), Some(n)) = (s["n_categories"].as_u64(), s["n_scenes"].as_u64()) { " · " (c) " categories, " (n) " scenes" }
        @if let Some(job) = s["job_id"].as_str() { " · " a href={ "/jobs/" (job) } { "the training job" } }
        " · " (when(&info.created_at))
    }
}

/// The reference, the poses on the half-sphere, the chosen view's picture, the best poses.
fn choice_section(c: &ViewChoice) -> Markup {
    let poses: Vec<plot::Pose> = c
        .answer
        .scores
        .iter()
        .map(|p| plot::Pose {
            theta_deg: p.theta_deg,
            phi_deg: p.phi_deg,
            score: p.score,
            best: p.rank == 1,
        })
        .collect();
    let mut order: Vec<usize> = (0..c.answer.scores.len()).collect();
    order.sort_by_key(|&i| c.answer.scores[i].rank);
    let from_scene = c.pictures.iter().any(Option::is_some);
    html! {
        div.choice {
            figure.medoid {
                img src=(thumbnail_url(&c.reference.image_set_id, &c.reference.id, Some(320))) width="160" height="160" alt={ "reference: " (c.reference.file_name) };
                figcaption { "Reference: " (c.reference.file_name) (pose_text(&c.reference)) }
            }
            (plot::half_sphere("candidate poses on the half-sphere, coloured by score", &poses))
            @if let Some(chosen) = c.chosen_picture() {
                figure.medoid.chosen {
                    img src=(thumbnail_url(&chosen.image_set_id, &chosen.id, Some(320))) width="160" height="160" alt={ "chosen view: " (chosen.file_name) };
                    figcaption { "Chosen view: " (chosen.file_name) (pose_text(chosen)) }
                }
            }
        }
        p.muted.small {
            @if from_scene { "The candidates are the " (c.answer.scores.len()) " poses at which this scene was photographed." }
            @else { "The scene has no other posed picture: the candidates are a grid of " (c.answer.scores.len()) " poses over the half-sphere." }
        }
        table.poses {
            thead { tr { th { "Rank" } th { "θ" } th { "φ" } th { "Score" } @if from_scene { th { "Picture" } } } }
            tbody {
                @for &i in order.iter().take(LISTED_POSES) {
                    @let p = &c.answer.scores[i];
                    tr {
                        td { (p.rank) } td { (p.theta_deg) "°" } td { (p.phi_deg) "°" } td { (format!("{:.3}", p.score)) }
                        @if from_scene { td { @if let Some(im) = &c.pictures[i] { (im.file_name) } } }
                    }
                }
            }
        }
    }
}

fn pose_text(im: &ImageRecord) -> String {
    match im.metadata.view {
        Some(View::Angles {
            theta_deg, phi_deg, ..
        }) => format!(" (θ {theta_deg}°, φ {phi_deg}°)"),
        _ => String::new(),
    }
}

/// The first picture of each scene, at most [`OFFERED_REFERENCES`].
fn one_per_scene(images: Vec<ImageRecord>) -> Vec<ImageRecord> {
    let mut seen = std::collections::HashSet::new();
    images
        .into_iter()
        .filter(|im| scene_of(&im.metadata).is_some_and(|sc| seen.insert(sc)))
        .take(OFFERED_REFERENCES)
        .collect()
}

/// Selectors down, (pipeline, metric) across: mean ± 95% interval over the folds.
fn evaluation_table(rows: &[SelectorRow]) -> Markup {
    let mut selectors: Vec<&str> = Vec::new();
    let mut columns: Vec<(&str, &str)> = Vec::new();
    for r in rows {
        if !selectors.contains(&r.selector.as_str()) {
            selectors.push(&r.selector);
        }
        if !columns.contains(&(r.pipeline.as_str(), r.metric.as_str())) {
            columns.push((&r.pipeline, &r.metric));
        }
    }
    let cell = |sel: &str, (pipe, metric): (&str, &str)| {
        rows.iter()
            .find(|r| r.selector == sel && r.pipeline == pipe && r.metric == metric)
    };
    html! {
        p.muted.small { "Each learned scorer against the baselines on categories it never saw: FIXED always takes the reference pose, RAND a random one, OPT_glob and OPT_ind the best by the measured global and individual scores (the oracles). Mean ± 95% interval of each metric over the folds." }
        div.scroll {
            table.evaluation {
                thead { tr { th { "selector" } @for (p, m) in &columns { th { (p) br; (m) } } } }
                tbody {
                    @for sel in &selectors {
                        tr {
                            th { (sel) }
                            @for &col in &columns {
                                td { @if let Some(r) = cell(sel, col) { (format!("{:.3}", r.mean)) span.muted.small { " ±" (format!("{:.3}", r.ci95)) } } }
                            }
                        }
                    }
                }
            }
        }
    }
}
