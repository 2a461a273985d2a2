//! The blob store conformance suite, written once against `&dyn BlobStore` and run for the
//! disk store and the S3-compatible store (against a local `moto_server`, started here).

use crate::common;

use std::sync::Arc;

use ursa::store::blobs::{BlobStore, DiskBlobStore, sha256_hex};
use ursa::store::s3::S3BlobStore;

async fn conformance(blobs: Arc<dyn BlobStore>) {
    let picture: Vec<u8> = (0..200_000u32).map(|i| (i * 7 % 251) as u8).collect();
    let key = sha256_hex(&picture);
    assert_eq!(blobs.get(&key).await.unwrap(), None, "absent before");
    blobs.put(&key, &picture).await.unwrap();
    blobs.put(&key, &picture).await.unwrap();
    assert_eq!(
        blobs.get(&key).await.unwrap().as_deref(),
        Some(&picture[..])
    );
    let empty = sha256_hex(b"");
    blobs.put(&empty, b"").await.unwrap();
    assert_eq!(blobs.get(&empty).await.unwrap().as_deref(), Some(&b""[..]));
    // Keys are hashes: anything else is refused on write and absent on read.
    assert!(blobs.put("../../etc/passwd", b"x").await.is_err());
    assert_eq!(blobs.get("../../etc/passwd").await.unwrap(), None);
    // Many writers of the same and of different blobs at once.
    let writers: Vec<_> = (0..16u8)
        .map(|i| {
            let blobs = blobs.clone();
            tokio::spawn(async move {
                let bytes = vec![i % 4; 1000];
                blobs.put(&sha256_hex(&bytes), &bytes).await.unwrap();
                bytes
            })
        })
        .collect();
    for w in writers {
        let bytes = w.await.unwrap();
        assert_eq!(
            blobs.get(&sha256_hex(&bytes)).await.unwrap(),
            Some(bytes.clone())
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_disk_blob_store_conforms() {
    let dir = tempfile::tempdir().unwrap();
    conformance(Arc::new(DiskBlobStore::new(dir.path().join("blobs")))).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_s3_blob_store_conforms() {
    let Some(s3) = common::LocalS3::start().await else {
        return;
    };
    let bucket = s3.bucket("conformance").await;
    let store =
        S3BlobStore::from_url_with(&format!("s3://{bucket}/some/prefix"), &s3.settings()).unwrap();
    conformance(Arc::new(store)).await;
    // The objects sit under the prefix, with the disk store's fan-out.
    let listing = reqwest::get(format!("{}/{bucket}?list-type=2", s3.endpoint))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let key = sha256_hex(b"");
    assert!(
        listing.contains(&format!("some/prefix/{}/{key}", &key[..2])),
        "{listing}"
    );
    // Another prefix of the same bucket is another store.
    let other =
        S3BlobStore::from_url_with(&format!("s3://{bucket}/other"), &s3.settings()).unwrap();
    assert_eq!(other.get(&key).await.unwrap(), None);
}
