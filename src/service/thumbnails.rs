//! Thumbnails of stored pictures (`GET /v1/image-sets/{id}/images/{image_id}/thumbnail`):
//! made on first request under a compute slot, then kept in a bounded in-process cache
//! keyed by the picture's content (SHA-256) and the size, so a contact sheet of a large set
//! sends small pictures and pays the decoding once per picture and size.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use super::{Ursa, UrsaError};
use crate::features::thumbnail::{DEFAULT_SIZE, MAX_SIZE, MIN_SIZE, thumbnail_jpeg};
use crate::work::Cost;

/// Bytes of thumbnails kept (about 2,000 of 256 pixels).
const CACHE_BYTES: usize = 32 << 20;

/// A thumbnail and what a response needs to say of it.
#[derive(Debug, Clone)]
pub struct Thumbnail {
    pub bytes: Arc<Vec<u8>>,
    pub content_type: &'static str,
    /// Content and size: the same tag always means the same bytes.
    pub etag: String,
}

/// Thumbnails by (content, size), the oldest dropped first past [`CACHE_BYTES`].
#[derive(Default)]
pub(crate) struct ThumbnailCache {
    entries: HashMap<(String, u32), Arc<Vec<u8>>>,
    order: VecDeque<(String, u32)>,
    bytes: usize,
}

impl ThumbnailCache {
    fn get(&self, key: &(String, u32)) -> Option<Arc<Vec<u8>>> {
        self.entries.get(key).cloned()
    }

    fn put(&mut self, key: (String, u32), value: Arc<Vec<u8>>) {
        if self.entries.contains_key(&key) {
            return;
        }
        self.bytes += value.len();
        self.entries.insert(key.clone(), value);
        self.order.push_back(key);
        while self.bytes > CACHE_BYTES {
            let Some(old) = self.order.pop_front() else {
                break;
            };
            if let Some(v) = self.entries.remove(&old) {
                self.bytes -= v.len();
            }
        }
    }
}

impl Ursa {
    /// The thumbnail of picture `image_id` of set `set_id`, fitting `size x size` pixels
    /// (default [`DEFAULT_SIZE`], [`MIN_SIZE`] to [`MAX_SIZE`]).
    pub async fn thumbnail(
        &self,
        set_id: &str,
        image_id: &str,
        size: Option<u32>,
    ) -> Result<Thumbnail, UrsaError> {
        let size = size.unwrap_or(DEFAULT_SIZE);
        if !(MIN_SIZE..=MAX_SIZE).contains(&size) {
            return Err(UrsaError::invalid(
                "size",
                format!("must be {MIN_SIZE} to {MAX_SIZE} pixels, got {size}"),
            ));
        }
        let record = self.image_record(set_id, image_id).await?;
        let key = (record.sha256.clone(), size);
        let etag = format!("\"{}-{size}\"", record.sha256);
        let cached = self.thumbnails.lock().expect("thumbnail cache").get(&key);
        let bytes = match cached {
            Some(bytes) => bytes,
            None => {
                // Decoding holds the picture as RGBA once, and its thumbnail.
                let pixels = record.width as f64 * record.height as f64;
                let cost = Cost::values(pixels * 2.0, 4).plus(Cost::flops(pixels * 20.0));
                self.limits.budget.admit(
                    "a thumbnail",
                    cost,
                    |_| "a smaller picture".to_string(),
                    None,
                )?;
                let original = self.picture_bytes(&record).await?;
                let permit = self.compute_permit_for(cost).await?;
                let made = permit
                    .run("thumbnail", move || {
                        thumbnail_jpeg(&original, size).map_err(|e| {
                            UrsaError::Internal(format!("stored picture does not decode: {e}"))
                        })
                    })
                    .await??;
                let made = Arc::new(made);
                self.thumbnails
                    .lock()
                    .expect("thumbnail cache")
                    .put(key, made.clone());
                made
            }
        };
        Ok(Thumbnail {
            bytes,
            content_type: "image/jpeg",
            etag,
        })
    }
}
