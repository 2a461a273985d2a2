//! A clustering run's page: its metrics, the confusion matrix against the labels, and the
//! pictures grouped by cluster with the doubtful ones (low local Fowlkes-Mallows) marked,
//! and a deep clustering run's learned embedding as a scatter.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::routing::get;
use maud::html;

use super::{PageResult, layout, plot, when};
use crate::http::{HttpState, thumbnail_url};
use crate::service::review::{ClusteringReview, DOUBTFUL_LOCAL_FM};

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new().route("/clusterings/{id}", get(page))
}

async fn page(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    let r = s.ursa.review_clustering(&id).await?;
    let run = &r.run;
    // One row per cluster, labels or not.
    let clusters = r.confusion.len();
    let doubtful = r
        .local_fm
        .iter()
        .filter(|&&f| f < DOUBTFUL_LOCAL_FM)
        .count();
    let source = match (&run.image_set_id, &run.dataset_id) {
        (Some(set), _) => html! { "image set " a href={ "/image-sets/" (set) } { code { (set) } } },
        (None, Some(d)) => html! { "dataset " code { (d) } },
        (None, None) => html! { "?" },
    };
    let body = html! {
        h1 { "Clustering: " (run.algorithm) ", k = " (run.k) }
        p.muted { (source) " · " (run.assignments.len()) " items · " (when(&run.created_at))
            @if let Some(f) = &run.features { " · features " (f.model) " (" (f.dim) " dimensions)" } }
        @if let Some(m) = &run.metrics {
            p { "NMI " strong { (format!("{:.3}", m.nmi)) } " · purity " strong { (format!("{:.3}", m.purity)) }
                " · Fowlkes-Mallows " strong { (format!("{:.3}", m.fmi)) } " · ARI " strong { (format!("{:.3}", m.ari)) } }
        }
        @if !r.classes.is_empty() {
            h2 { "Clusters against the labels" }
            p.muted.small { (doubtful) " items have a local Fowlkes-Mallows score below " (DOUBTFUL_LOCAL_FM)
                " (thesis eq. 6.9: how well the pairs an item is in agree between its cluster and its class); they are outlined below." }
            div.scroll {
                table.confusion {
                    thead { tr { th { "cluster" } @for c in &r.classes { th { (c) } } th { "total" } } }
                    tbody {
                        @for (k, row) in r.confusion.iter().enumerate() {
                            @let total: usize = row.iter().sum();
                            tr {
                                th { (k + 1) }
                                @for &v in row {
                                    td style={ "background: rgba(26, 95, 180, " (format!("{:.2}", if total == 0 { 0.0 } else { v as f64 / total as f64 * 0.6 })) ")" } {
                                        @if v > 0 { (v) }
                                    }
                                }
                                td { (total) }
                            }
                        }
                    }
                }
            }
        }
        @if let Some(plane) = &r.embedding_plane {
            h2 { "The learned embedding" }
            p.muted.small { "Each item on the two principal axes of the space the network learned, coloured by cluster"
                @if !r.local_fm.is_empty() { "; the doubtful items are ringed" } "." }
            (plot::scatter("the learned embedding on its principal plane", &dots(&r, plane), "first principal axis", "second principal axis", |k| format!("cluster {}", k + 1)))
        }
        @if let Some(pictures) = &r.pictures {
            @for k in 0..clusters {
                @let members: Vec<usize> = run.assignments.iter().enumerate().filter(|&(_, &a)| a == k).map(|(i, _)| i).collect();
                section.cluster {
                    h2 { "Cluster " (k + 1) " " span.muted { "· " (members.len()) " pictures" } }
                    ul.sheet.compact {
                        @for &i in &members {
                            @let p = &pictures[i];
                            @let fm = r.local_fm.get(i).copied();
                            @let doubt = fm.is_some_and(|f| f < DOUBTFUL_LOCAL_FM);
                            li class=[doubt.then_some("doubtful")] {
                                img src=(thumbnail_url(&p.image_set_id, &p.id, Some(160)))
                                    width="80" height="80" loading="lazy"
                                    alt={ (p.file_name) (r.labels.as_ref().map(|l| format!(", label {}", l[i])).unwrap_or_default()) };
                                span.caption {
                                    @if let Some(l) = &r.labels { (l[i]) }
                                    @if let Some(f) = fm { " · FM " (format!("{f:.2}")) }
                                }
                            }
                        }
                    }
                }
            }
        } @else if run.image_set_id.is_some() {
            p.muted { "The image set has been deleted or changed since this run: its pictures cannot be shown." }
        }
    };
    Ok(layout("Clustering", body))
}

/// The scatter's points: each item's cluster, and its name, label and local score as the
/// tooltip.
fn dots(r: &ClusteringReview, plane: &[[f64; 2]]) -> Vec<plot::Dot> {
    plane
        .iter()
        .enumerate()
        .map(|(i, &xy)| {
            let group = r.run.assignments.get(i).copied().unwrap_or(0);
            let fm = r.local_fm.get(i).copied();
            let mut title = match &r.pictures {
                Some(p) => p[i].file_name.clone(),
                None => format!("item {i}"),
            };
            title.push_str(&format!(" · cluster {}", group + 1));
            if let Some(l) = &r.labels {
                title.push_str(&format!(" · label {}", l[i]));
            }
            if let Some(f) = fm {
                title.push_str(&format!(" · FM {f:.2}"));
            }
            plot::Dot {
                xy,
                group,
                title,
                flagged: fm.is_some_and(|f| f < DOUBTFUL_LOCAL_FM),
            }
        })
        .collect()
}
