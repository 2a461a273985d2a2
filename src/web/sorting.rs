//! A sorting session's page: one column per bin with its medoid picture, each object with
//! its pictures, how sure ursa is of it, and the doubtful ones flagged.

use std::collections::HashMap;
use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::routing::get;
use maud::html;

use super::{PageResult, layout, when};
use crate::http::{HttpState, thumbnail_url};
use crate::model::ImageRecord;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new().route("/sorting-sessions/{id}", get(session))
}

async fn session(State(s): State<Arc<HttpState>>, Path(id): Path<String>) -> PageResult {
    let session = s.ursa.get_sorting_session(&id).await?;
    let set = s.ursa.get_image_set(&session.image_set_id).await?;
    let mut pictures: HashMap<&str, Vec<&ImageRecord>> = HashMap::new();
    for r in &set.images {
        let object = r.metadata.object_id.as_deref().unwrap_or(&r.id);
        pictures.entry(object).or_default().push(r);
    }
    let thumb = |r: &ImageRecord, side: u32| thumbnail_url(&set.meta.id, &r.id, Some(side * 2));
    let by_id: HashMap<&str, &ImageRecord> =
        set.images.iter().map(|r| (r.id.as_str(), r)).collect();
    let flagged = session.objects.iter().filter(|o| o.ambiguous).count();
    let body = html! {
        h1 { "Sorting of " a href={ "/image-sets/" (set.meta.id) } { (set.meta.name) } }
        p.muted {
            (session.method) " · " (session.n_bins) " bins · " (session.objects.len()) " objects · "
            (flagged) " flagged as doubtful · " (when(&session.created_at))
        }
        @if let Some(m) = &session.metrics {
            p { "Against the labels: NMI " strong { (format!("{:.3}", m.nmi)) } ", purity " strong { (format!("{:.3}", m.purity)) } }
        }
        p.muted.small { "Confidence: how much more often, over the ensemble's draws, the object was with its bin mates than with the most competing bin (1: always; 0: no more than with the other bin). Below 0.5 it changes bins often and is flagged as doubtful." }
        div.bins {
            @for bin in &session.bins {
                section.bin aria-label={ "bin " (bin.bin + 1) } {
                    h2 { "Bin " (bin.bin + 1) @if let Some(l) = &bin.majority_label { " " span.muted { "· mostly " (l) } } }
                    @if let Some(medoid) = by_id.get(bin.medoid_image_id.as_str()) {
                        figure.medoid {
                            img src=(thumb(medoid, 160)) width="160" height="160" alt={ "medoid of bin " (bin.bin + 1) ": " (medoid.file_name) };
                            figcaption { "medoid" }
                        }
                    }
                    ul.objects {
                        @for object in session.objects.iter().filter(|o| o.bin == bin.bin) {
                            li class={ "object" @if object.ambiguous { " ambiguous" } } {
                                div.head {
                                    strong { (object.object_id) }
                                    @if let Some(l) = &object.label { " " span.muted { (l) } }
                                    @if object.ambiguous { " " span.flag title="doubtful: check this object" { "doubtful" } }
                                }
                                div.confidence title={ "confidence " (format!("{:.2}", object.confidence)) } {
                                    meter min="0" max="1" low="0.5" optimum="1" value=(format!("{:.3}", object.confidence)) aria-label="confidence" {}
                                    span { (format!("{:.2}", object.confidence)) }
                                }
                                div.pics {
                                    @for r in pictures.get(object.object_id.as_str()).map(Vec::as_slice).unwrap_or_default() {
                                        img src=(thumb(r, 56)) width="56" height="56" loading="lazy" alt={ "object " (object.object_id) ": " (r.file_name) };
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    };
    Ok(layout("Sorting session", body))
}
