//! gRPC `ImageSetService`: the client-streaming upload and the image-set reads, over the same
//! core methods as `POST /v1/image-sets`.

use tonic::{Request, Response, Status, Streaming};

use super::pb::image_set_service_server::ImageSetService;
use super::pb::{self, upload_images_request::Part};
use super::{GrpcApi, status};
use crate::model::{ImageMetadata, ImageRecord, ImageSetMeta, View};
use crate::service::{NameRule, UploadMetadata, UploadedImage, UrsaError, page_request};

fn set_to_pb(m: ImageSetMeta) -> pb::ImageSet {
    let ImageSetMeta {
        id,
        name,
        n_images,
        created_at,
    } = m;
    pb::ImageSet {
        id,
        name,
        n_images: n_images as u64,
        created_at,
    }
}

fn view_from_pb(v: pb::View) -> Option<View> {
    match v.view? {
        pb::view::View::Index(i) => Some(View::Index(i)),
        pb::view::View::Angles(pb::Angles {
            theta_deg,
            phi_deg,
            object_azimuth_deg,
        }) => Some(View::Angles {
            theta_deg,
            phi_deg,
            object_azimuth_deg,
        }),
    }
}

fn view_to_pb(v: View) -> pb::View {
    let view = match v {
        View::Index(i) => pb::view::View::Index(i),
        View::Angles {
            theta_deg,
            phi_deg,
            object_azimuth_deg,
        } => pb::view::View::Angles(pb::Angles {
            theta_deg,
            phi_deg,
            object_azimuth_deg,
        }),
    };
    pb::View { view: Some(view) }
}

/// Metadata of an uploaded picture, as the core takes it.
pub fn metadata_from_pb(m: pb::ImageMetadata) -> ImageMetadata {
    let pb::ImageMetadata {
        object_id,
        view,
        scene,
        condition,
        label,
        sample_id,
        camera,
        kind,
    } = m;
    ImageMetadata {
        object_id,
        view: view.and_then(view_from_pb),
        scene,
        condition,
        label,
        sample_id,
        camera,
        kind,
    }
}

fn metadata_to_pb(m: ImageMetadata) -> pb::ImageMetadata {
    let ImageMetadata {
        object_id,
        view,
        scene,
        condition,
        label,
        sample_id,
        camera,
        kind,
    } = m;
    pb::ImageMetadata {
        object_id,
        view: view.map(view_to_pb),
        scene,
        condition,
        label,
        sample_id,
        camera,
        kind,
    }
}

fn image_to_pb(r: ImageRecord) -> pb::Image {
    let ImageRecord {
        id,
        image_set_id: _,
        position,
        file_name,
        sha256,
        format,
        width,
        height,
        bytes,
        metadata,
    } = r;
    pb::Image {
        id,
        position: position as u64,
        file_name,
        sha256,
        format,
        width,
        height,
        bytes: bytes as u64,
        metadata: Some(metadata_to_pb(metadata)),
    }
}

#[tonic::async_trait]
impl ImageSetService for GrpcApi {
    async fn upload_images(
        &self,
        request: Request<Streaming<pb::UploadImagesRequest>>,
    ) -> Result<Response<pb::ImageSet>, Status> {
        let mut stream = request.into_inner();
        let mut header: Option<pb::UploadHeader> = None;
        let mut files = Vec::new();
        let mut metadata = Vec::new();
        // The whole stream is capped, not only each message: the core's rule, checked as
        // the bytes arrive so that nothing past it is buffered.
        let limits = self.ursa.image_limits();
        let mut total = 0usize;
        while let Some(message) = stream.message().await.map_err(super::stream_status)? {
            match message.part {
                Some(Part::Header(h)) if header.is_none() && files.is_empty() => header = Some(h),
                Some(Part::Header(_)) => {
                    return Err(status(UrsaError::invalid(
                        "header",
                        "must come once, first",
                    )));
                }
                Some(Part::Image(pb::ImageUpload {
                    file_name,
                    data,
                    metadata: m,
                })) => {
                    total = total.saturating_add(data.len());
                    limits.check_upload_total(total).map_err(status)?;
                    files.push(UploadedImage {
                        file_name,
                        bytes: data,
                    });
                    metadata.push(m.map(metadata_from_pb).unwrap_or_default());
                }
                None => {
                    return Err(status(UrsaError::invalid(
                        "part",
                        "each message holds a header or an image",
                    )));
                }
            }
        }
        let pb::UploadHeader {
            image_set_id,
            name,
            label_from_dir,
            object_from_name,
        } = header.ok_or_else(|| status(UrsaError::invalid("header", "is required first")))?;
        let name = (!name.is_empty()).then_some(name);
        let metadata = UploadMetadata {
            given: Some(metadata),
            from_names: NameRule {
                label_from_dir,
                object_from_name: NameRule::check_object_from_name(object_from_name as usize)
                    .map_err(status)?,
            },
        };
        let meta = if image_set_id.is_empty() {
            self.ursa.create_image_set(name, files, metadata).await
        } else {
            self.ursa
                .add_images(&image_set_id, name, files, metadata)
                .await
        }
        .map_err(status)?;
        Ok(Response::new(set_to_pb(meta)))
    }

    async fn get_image_set(
        &self,
        request: Request<pb::GetImageSetRequest>,
    ) -> Result<Response<pb::ImageSetWithImages>, Status> {
        let pb::GetImageSetRequest { id } = request.into_inner();
        let set = self.ursa.get_image_set(&id).await.map_err(status)?;
        Ok(Response::new(pb::ImageSetWithImages {
            image_set: Some(set_to_pb(set.meta)),
            images: set.images.into_iter().map(image_to_pb).collect(),
        }))
    }

    async fn list_image_sets(
        &self,
        request: Request<pb::ListImageSetsRequest>,
    ) -> Result<Response<pb::ListImageSetsResponse>, Status> {
        let pb::ListImageSetsRequest {
            page_size,
            page_token,
        } = request.into_inner();
        let page = page_request(Some(page_size as usize), Some(&page_token)).map_err(status)?;
        let page = self.ursa.list_image_sets(page).await.map_err(status)?;
        Ok(Response::new(pb::ListImageSetsResponse {
            image_sets: page.items.into_iter().map(set_to_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn delete_image_set(
        &self,
        request: Request<pb::DeleteImageSetRequest>,
    ) -> Result<Response<pb::DeleteImageSetResponse>, Status> {
        let pb::DeleteImageSetRequest { id } = request.into_inner();
        self.ursa.delete_image_set(&id).await.map_err(status)?;
        Ok(Response::new(pb::DeleteImageSetResponse {}))
    }
}
