//! Blobs in an S3-compatible object store (AWS S3, MinIO, Ceph, a local `moto_server` in the
//! tests), for replicated deployments where every process must read every picture: the
//! `object_store` crate speaks the protocol (signing, retries, multipart); this file only
//! maps content keys to object paths.

use std::sync::Arc;

use async_trait::async_trait;
use object_store::aws::AmazonS3Builder;
use object_store::path::Path;
use object_store::{ObjectStore, PutPayload};

use super::blobs::{BlobStore, is_sha256};

pub struct S3BlobStore {
    store: Arc<dyn ObjectStore>,
    /// Folder of the blobs inside the bucket (no leading or trailing slash; may be empty).
    prefix: String,
}

impl S3BlobStore {
    /// The store at `s3://bucket/prefix`, with credentials, region and endpoint from the
    /// usual AWS environment variables (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
    /// `AWS_REGION`, `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP=true` for a plain-HTTP endpoint).
    pub fn from_url(url: &str) -> Result<S3BlobStore, String> {
        S3BlobStore::from_url_with(url, &[])
    }

    /// [`S3BlobStore::from_url`] with settings that override the environment's, by their
    /// `object_store` names (`aws_endpoint`, `aws_allow_http`, `aws_access_key_id`, ...).
    pub fn from_url_with(url: &str, settings: &[(&str, &str)]) -> Result<S3BlobStore, String> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| format!("blob URL '{url}' is not s3://bucket/prefix"))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(format!("blob URL '{url}' names no bucket"));
        }
        let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket);
        for (key, value) in settings {
            let key = key
                .parse()
                .map_err(|e| format!("unknown S3 setting '{key}': {e}"))?;
            builder = builder.with_config(key, *value);
        }
        let store = builder
            .build()
            .map_err(|e| format!("cannot use {url}: {e}"))?;
        Ok(S3BlobStore {
            store: Arc::new(store),
            prefix: prefix.trim_matches('/').to_string(),
        })
    }

    /// `prefix/ab/abcdef...`, the disk store's fan-out (it also keeps listings short).
    fn path(&self, sha256: &str) -> Path {
        if self.prefix.is_empty() {
            Path::from(format!("{}/{sha256}", &sha256[..2]))
        } else {
            Path::from(format!("{}/{}/{sha256}", self.prefix, &sha256[..2]))
        }
    }
}

fn io(e: object_store::Error) -> std::io::Error {
    std::io::Error::other(e)
}

#[async_trait]
impl BlobStore for S3BlobStore {
    async fn put(&self, sha256: &str, bytes: &[u8]) -> std::io::Result<()> {
        if !is_sha256(sha256) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a sha256 key",
            ));
        }
        let path = self.path(sha256);
        // Content-addressed: a blob already there has these bytes, so one HEAD saves the
        // upload. A PUT is atomic in S3, so a crash never leaves a partial object.
        match self.store.head(&path).await {
            Ok(_) => return Ok(()),
            Err(object_store::Error::NotFound { .. }) => {}
            Err(e) => return Err(io(e)),
        }
        self.store
            .put(&path, PutPayload::from(bytes.to_vec()))
            .await
            .map(|_| ())
            .map_err(io)
    }

    async fn get(&self, sha256: &str) -> std::io::Result<Option<Vec<u8>>> {
        if !is_sha256(sha256) {
            return Ok(None);
        }
        match self.store.get(&self.path(sha256)).await {
            Ok(found) => Ok(Some(found.bytes().await.map_err(io)?.to_vec())),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(io(e)),
        }
    }
}
