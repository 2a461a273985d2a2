//! Content-addressed storage of image bytes, behind a trait: on disk (the embedded default)
//! or in an S3-compatible object store ([`super::s3`]). A blob's key is the SHA-256 of its bytes, so storing the same picture twice costs
//! nothing and a key never points at different content.

use std::path::PathBuf;
use std::sync::Arc;

use async_trait::async_trait;

#[async_trait]
pub trait BlobStore: Send + Sync + 'static {
    /// Stores `bytes` under `sha256` (their hash, checked by the caller); a no-op if present.
    async fn put(&self, sha256: &str, bytes: &[u8]) -> std::io::Result<()>;
    /// The bytes stored under `sha256`, if any.
    async fn get(&self, sha256: &str) -> std::io::Result<Option<Vec<u8>>>;
}

/// Where the blobs live: `--blob-url`.
pub fn open(url: Option<&str>, data_dir: &std::path::Path) -> Result<Arc<dyn BlobStore>, String> {
    match url.filter(|u| !u.is_empty()) {
        None => Ok(Arc::new(DiskBlobStore::new(data_dir.join("blobs")))),
        Some(u) if u.starts_with("s3://") => Ok(Arc::new(super::s3::S3BlobStore::from_url(u)?)),
        Some(u) => match u.strip_prefix("file://") {
            Some(dir) if !dir.is_empty() => Ok(Arc::new(DiskBlobStore::new(PathBuf::from(dir)))),
            _ => Err(format!(
                "unknown blob URL '{u}': expected s3://bucket/prefix or file:///a/folder"
            )),
        },
    }
}

/// Hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// Blobs as files `root/ab/abcdef...` (two-character fan-out keeps directories small).
pub struct DiskBlobStore {
    root: PathBuf,
}

impl DiskBlobStore {
    pub fn new(root: PathBuf) -> DiskBlobStore {
        DiskBlobStore { root }
    }

    fn path(&self, sha256: &str) -> PathBuf {
        self.root.join(&sha256[..2]).join(sha256)
    }
}

/// Returns true if and only if `s` looks like a hex SHA-256 (guards paths built from keys).
pub(super) fn is_sha256(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

#[async_trait]
impl BlobStore for DiskBlobStore {
    async fn put(&self, sha256: &str, bytes: &[u8]) -> std::io::Result<()> {
        if !is_sha256(sha256) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a sha256 key",
            ));
        }
        let path = self.path(sha256);
        if tokio::fs::try_exists(&path).await? {
            return Ok(());
        }
        let dir = path.parent().expect("fan-out directory");
        tokio::fs::create_dir_all(dir).await?;
        // Write then rename, so that a crash never leaves a partial blob under its key.
        let tmp = dir.join(format!(".{sha256}.{}.tmp", uuid::Uuid::new_v4().simple()));
        tokio::fs::write(&tmp, bytes).await?;
        tokio::fs::rename(&tmp, &path).await
    }

    async fn get(&self, sha256: &str) -> std::io::Result<Option<Vec<u8>>> {
        if !is_sha256(sha256) {
            return Ok(None);
        }
        match tokio::fs::read(self.path(sha256)).await {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn put_get_is_idempotent() {
        let dir = tempfile::tempdir().unwrap();
        let store = DiskBlobStore::new(dir.path().to_path_buf());
        let sha = sha256_hex(b"hello");
        store.put(&sha, b"hello").await.unwrap();
        store.put(&sha, b"hello").await.unwrap();
        assert_eq!(
            store.get(&sha).await.unwrap().as_deref(),
            Some(&b"hello"[..])
        );
        assert_eq!(store.get(&sha256_hex(b"other")).await.unwrap(), None);
        assert!(store.put("../../etc", b"x").await.is_err());
    }
}
