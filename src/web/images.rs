//! The image-set pages: the list with the upload form, and one set's contact sheet (paged
//! thumbnails with their metadata) with the form that starts a sorting session.

use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, Query, State};
use axum::routing::get;
use maud::html;

use super::{PageQuery, PageResult, first, layout, pager, when};
use crate::http::{HttpState, picture_url, thumbnail_url};

/// Pictures on one page of a contact sheet: a 7,200-picture set sends 60 thumbnails, not
/// 7,200 pictures.
pub const SHEET_PAGE: usize = 60;

/// Side of the contact sheet's thumbnails, pixels (served at twice that for sharp screens).
const THUMB: u32 = 120;

pub(super) fn routes() -> Router<Arc<HttpState>> {
    Router::new()
        .route("/image-sets", get(list))
        .route("/image-sets/{id}", get(sheet))
}

async fn list(State(s): State<Arc<HttpState>>) -> PageResult {
    let sets = s.ursa.list_image_sets(first(200)).await?;
    Ok(layout(
        "Image sets",
        html! {
            h1 { "Image sets" }
            form.card #upload data-upload="/v1/image-sets" {
                h2 { "Upload pictures" }
                label for="upload-name" { "Name" }
                input #upload-name name="name" type="text" placeholder="tools, condition 1";
                span.error role="alert" data-error-of="name" {}
                label for="upload-files" { "Pictures (PNG or JPEG), or a folder of them" }
                input #upload-files name="image" type="file" multiple accept="image/png,image/jpeg";
                label.check { input #upload-folder type="checkbox" name="folder"; " Choose a folder instead of files" }
                span.error role="alert" data-error-of="image" {}
                fieldset {
                    legend { "Metadata from the file names" }
                    label.check { input #upload-label type="checkbox" name="label_from_dir"; " Label = the picture's folder" }
                    span.error role="alert" data-error-of="label_from_dir" {}
                    label for="upload-object" { "Object id = the folder and the first N characters of the file name (empty: none)" }
                    input #upload-object name="object_from_name" type="number" min="1" max="255" placeholder="1";
                    span.error role="alert" data-error-of="object_from_name" {}
                }
                span.error role="alert" data-error-of="metadata" {}
                span.error role="alert" data-error-of="multipart" {}
                button type="submit" { "Upload" }
                span.status role="status" {}
            }
            h2 { "Stored sets" }
            @if sets.items.is_empty() { p.muted { "No image set yet." } }
            table {
                thead { tr { th { "Name" } th { "Pictures" } th { "Created" } } }
                tbody {
                    @for set in &sets.items {
                        tr {
                            td { a href={ "/image-sets/" (set.id) } { (set.name) } }
                            td { (set.n_images) }
                            td { (when(&set.created_at)) }
                        }
                    }
                }
            }
        },
    ))
}

async fn sheet(
    State(s): State<Arc<HttpState>>,
    Path(id): Path<String>,
    q: Query<PageQuery>,
) -> PageResult {
    let set = s
        .ursa
        .image_sheet(&id, q.page.unwrap_or(1), SHEET_PAGE)
        .await?;
    let (page, pages, objects) = (set.page, set.pages, set.n_objects);
    let models = s.ursa.list_models();
    let base = format!("/image-sets/{}", set.meta.id);
    Ok(layout(
        &set.meta.name,
        html! {
            h1 { (set.meta.name) }
            p.muted { (set.meta.n_images) " pictures · " (objects) " objects · created " (when(&set.meta.created_at)) }
            form.card #sort data-sort=(set.meta.id) {
                h2 { "Sort into bins" }
                div.row {
                    div {
                        label for="sort-bins" { "Bins" }
                        input #sort-bins name="bins" type="number" min="1" value="7" required;
                        span.error role="alert" data-error-of="bins" {}
                    }
                    div {
                        label for="sort-method" { "Method" }
                        select #sort-method name="method" {
                            option value="mvec-pictures" selected { "MVEC over each object's pictures" }
                            option value="single-view" { "One picture per object" }
                            option value="mvec-models" { "MVEC over the models" }
                            option value="mvec-all" { "MVEC over pictures and models" }
                            option value="dmvc" { "Deep multi-view clustering" }
                        }
                        span.error role="alert" data-error-of="method" {}
                    }
                    div {
                        label for="sort-model" { "Model" }
                        select #sort-model name="model" {
                            option value="" { "default" }
                            @for m in models.iter().filter(|m| m.status == "ready") { option value=(m.name) { (m.name) } }
                        }
                        span.error role="alert" data-error-of="models" {}
                    }
                    div #sort-deep hidden {
                        label for="sort-variant" { "DMVC variant" }
                        select #sort-variant name="variant" {
                            option value="mvnet" selected { "MVnet (the thesis)" }
                            option value="views" { "Merging over the trained views" }
                            option value="cc" { "Concatenate and cluster" }
                            option value="mvnet-fix" { "MVnet without fine-tuning" }
                        }
                        label { input #sort-retrain name="retrain" type="checkbox"; " retrain on the final bins" }
                        span.error role="alert" data-error-of="variant" {}
                    }
                }
                span.error role="alert" data-error-of="image_set_id" {}
                button type="submit" { "Start sorting" }
                span.status role="status" {}
            }
            (pager(&base, page, pages))
            ul.sheet {
                @for r in &set.images {
                    li {
                        a href=(picture_url(&set.meta.id, &r.id)) {
                            img src=(thumbnail_url(&set.meta.id, &r.id, Some(THUMB * 2)))
                                width=(THUMB) height=(THUMB) loading="lazy"
                                alt={ "picture " (r.position + 1) ": " (r.file_name) (r.metadata.object_id.as_deref().map(|o| format!(", object {o}")).unwrap_or_default()) };
                        }
                        span.caption {
                            (r.file_name)
                            @if let Some(o) = &r.metadata.object_id { br; "object " (o) }
                            @if let Some(l) = &r.metadata.label { br; "label " (l) }
                            @if let Some(c) = &r.metadata.condition { br; "condition " (c) }
                        }
                    }
                }
            }
            (pager(&base, page, pages))
        },
    ))
}
