//! Features of image sets: the model registry's networks run over the stored pictures, with a
//! cache per (picture content, model) so that clustering a set again runs no inference.

use std::time::Instant;

use super::{JobContext, UploadedImage, Ursa, UrsaError};
use crate::features::ModelInfo;
use crate::features::onnx::Picture;
use crate::model::{FeatureSummary, ImageRecord};

/// Pictures per inference call: large enough to amortise the call, small enough that the
/// input tensor of the largest default model (260 x 260) stays around 13 MB.
pub const EXTRACTION_BATCH: usize = 16;

/// Pictures extracted between two cache writes (and progress reports): a job interrupted
/// by a restart loses at most this much work.
pub const EXTRACTION_CHUNK: usize = 4 * EXTRACTION_BATCH;

/// Features of the pictures of a set, row-major in set order, as f64 for the clustering core.
pub struct SetFeatures {
    pub data: Vec<f64>,
    pub n: usize,
    pub dim: usize,
    pub summary: FeatureSummary,
    pub extract_ms: f64,
}

impl Ursa {
    /// The feature width a model declares in its config, for cost estimates before any
    /// extraction (1280, the widest default model's, when it declares none).
    pub(crate) fn declared_dim(&self, model: &str) -> Result<usize, UrsaError> {
        Ok(self
            .models
            .info(model)?
            .config
            .as_ref()
            .and_then(|c| c.feature_dim)
            .unwrap_or(1280))
    }

    pub fn list_models(&self) -> Vec<ModelInfo> {
        self.models.list()
    }

    /// Why feature extraction is unavailable (ONNX Runtime not loaded), if it is.
    pub fn models_runtime_error(&self) -> Option<String> {
        self.models.runtime_error().map(str::to_string)
    }

    pub fn get_model(&self, name: &str) -> Result<ModelInfo, UrsaError> {
        self.models
            .info(name)
            .cloned()
            .map_err(|_| UrsaError::not_found("model", name))
    }

    /// Features of every picture of `images` under `model`: cached ones read back, the others
    /// extracted (on the blocking pool, holding a compute permit) and cached.
    pub async fn features_of(
        &self,
        images: &[ImageRecord],
        model: &str,
    ) -> Result<SetFeatures, UrsaError> {
        self.features_with_progress(images, model, &JobContext::detached())
            .await
    }

    /// [`Ursa::features_of`], extracting chunk by chunk: each chunk is cached at once, its
    /// progress reported to `ctx`, and the work stops between chunks when `ctx` asks.
    pub async fn features_with_progress(
        &self,
        images: &[ImageRecord],
        model: &str,
        ctx: &JobContext,
    ) -> Result<SetFeatures, UrsaError> {
        let started = Instant::now();
        let info = self.models.info(model)?.clone();
        let key = info.cache_key();
        let mut unique: Vec<String> = images.iter().map(|im| im.sha256.clone()).collect();
        unique.sort();
        unique.dedup();
        let mut known = self.store.cached_features(&key, &unique).await?;
        let n_cached = images
            .iter()
            .filter(|im| known.contains_key(&im.sha256))
            .count();
        count_cache_lookups(n_cached, images.len() - n_cached);
        let missing: Vec<&ImageRecord> = {
            let mut seen = std::collections::HashSet::new();
            images
                .iter()
                .filter(|im| !known.contains_key(&im.sha256) && seen.insert(im.sha256.clone()))
                .collect()
        };
        let mut images_per_s = None;
        let mut seconds = 0.0;
        for (i, chunk) in missing.chunks(EXTRACTION_CHUNK).enumerate() {
            if ctx.should_stop() {
                return Err(UrsaError::Cancelled);
            }
            let fresh = self.extract(&info, chunk).await?;
            seconds += fresh.1;
            self.store.cache_features(&key, &fresh.0).await?;
            known.extend(fresh.0);
            let done = (i * EXTRACTION_CHUNK + chunk.len()).min(missing.len());
            let rate = done as f64 / seconds.max(1e-9);
            images_per_s = Some(rate);
            // Progress counts the distinct pictures with features, cached ones included, so
            // that a job resumed after a crash goes on from where it was instead of from 0.
            let have = unique.len() - missing.len() + done;
            ctx.report(
                have as f64 / unique.len() as f64,
                format!(
                    "{have}/{} pictures through {model} ({done} extracted now, {rate:.1} images/s)",
                    unique.len()
                ),
            );
        }
        let dim = known.values().next().map_or(0, Vec::len);
        let mut data = Vec::with_capacity(images.len() * dim);
        for im in images {
            let v = &known[&im.sha256];
            if v.len() != dim {
                return Err(UrsaError::Internal(format!(
                    "cached features of {} have {} values, expected {dim}",
                    im.sha256,
                    v.len()
                )));
            }
            data.extend(v.iter().map(|&x| x as f64));
        }
        Ok(SetFeatures {
            data,
            n: images.len(),
            dim,
            summary: FeatureSummary {
                model: info.name.clone(),
                model_key: key,
                dim,
                n_cached,
                n_extracted: images.len() - n_cached,
                images_per_s,
            },
            extract_ms: started.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Features of one uploaded picture (checked like an upload, errors under `field`),
    /// read from the cache when the same bytes were seen before, cached otherwise.
    pub async fn features_of_upload(
        &self,
        file: UploadedImage,
        model: &str,
        field: &str,
    ) -> Result<Vec<f32>, UrsaError> {
        let limits = self.decode_limits();
        let checked = tokio::task::spawn_blocking(move || {
            super::images::check_images("", vec![file], Default::default(), limits)
        })
        .await
        .map_err(|e| UrsaError::Internal(format!("image check failed: {e}")))?
        .map_err(|e| match e {
            UrsaError::InvalidArgument { message, .. } => UrsaError::invalid(field, message),
            other => other,
        })?;
        let picture = checked
            .into_iter()
            .next()
            .ok_or_else(|| UrsaError::invalid(field, "no picture"))?;
        let info = self.models.info(model)?.clone();
        let key = info.cache_key();
        let sha = picture.record.sha256.clone();
        if let Some(v) = self
            .store
            .cached_features(&key, std::slice::from_ref(&sha))
            .await?
            .remove(&sha)
        {
            count_cache_lookups(1, 0);
            return Ok(v);
        }
        count_cache_lookups(0, 1);
        let loaded = self.models.load(model)?;
        let _permit = self.compute_permit().await?;
        let bytes = picture.bytes;
        let vector = tokio::task::spawn_blocking(move || {
            let pictures = [Picture {
                name: "reference",
                bytes: &bytes,
            }];
            loaded
                .extract(&pictures, 1, &mut |_| true)
                .map(|out| out.features)
        })
        .await
        .map_err(|e| UrsaError::Internal(format!("extraction task failed: {e}")))??;
        self.store
            .cache_features(&key, &[(sha, vector.clone())])
            .await?;
        Ok(vector)
    }

    /// Runs the network over `images` (distinct contents); returns `(sha256, vector)` pairs
    /// and the seconds spent from decoding to features.
    async fn extract(
        &self,
        info: &ModelInfo,
        images: &[&ImageRecord],
    ) -> Result<(Vec<(String, Vec<f32>)>, f64), UrsaError> {
        let model = self.models.load(&info.name)?;
        let mut blobs = Vec::with_capacity(images.len());
        for im in images {
            let bytes = self
                .blobs
                .get(&im.sha256)
                .await
                .map_err(|e| UrsaError::Internal(format!("blob store: {e}")))?
                .ok_or_else(|| UrsaError::Internal(format!("blob {} is missing", im.sha256)))?;
            blobs.push((im.file_name.clone(), im.sha256.clone(), bytes));
        }
        let _permit = self.compute_permit().await?;
        tokio::task::spawn_blocking(move || {
            let t = Instant::now();
            let pictures: Vec<Picture> = blobs
                .iter()
                .map(|(name, _, bytes)| Picture { name, bytes })
                .collect();
            let out = model.extract(&pictures, EXTRACTION_BATCH, &mut |_| true)?;
            let seconds = t.elapsed().as_secs_f64();
            tracing::info!(model = %model.name, n = pictures.len(), seconds, "features extracted");
            count_extraction(&model.name, pictures.len(), seconds);
            let vectors = out
                .features
                .chunks_exact(out.dim.max(1))
                .zip(&blobs)
                .map(|(v, (_, hash, _))| (hash.clone(), v.to_vec()))
                .collect::<Vec<_>>();
            Ok::<_, UrsaError>((vectors, seconds))
        })
        .await
        .map_err(|e| UrsaError::Internal(format!("extraction task failed: {e}")))?
    }
}

fn count_cache_lookups(hits: usize, misses: usize) {
    use crate::telemetry::FEATURE_CACHE;
    ::metrics::counter!(FEATURE_CACHE, "result" => "hit").increment(hits as u64);
    ::metrics::counter!(FEATURE_CACHE, "result" => "miss").increment(misses as u64);
}

fn count_extraction(model: &str, pictures: usize, seconds: f64) {
    use crate::telemetry::{FEATURE_PICTURES, FEATURE_SECONDS};
    ::metrics::counter!(FEATURE_PICTURES, "model" => model.to_string()).increment(pictures as u64);
    ::metrics::histogram!(FEATURE_SECONDS, "model" => model.to_string()).record(seconds);
}

/// Labels of a set's pictures for the metrics: present only when every picture has one.
pub fn image_labels(images: &[ImageRecord]) -> Option<Vec<String>> {
    images.iter().map(|im| im.metadata.label.clone()).collect()
}
