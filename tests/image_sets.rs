//! Image sets over HTTP: multipart uploads, content-addressed storage, atomic rejection.

use crate::common;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use serde_json::{Value, json};
use tower::ServiceExt;

const BOUNDARY: &str = "ursa-test-boundary";

enum Part<'a> {
    File(&'a str, &'a str, Vec<u8>),
    Text(&'a str, String),
}

fn multipart(parts: Vec<Part>) -> Vec<u8> {
    let mut body = Vec::new();
    for part in parts {
        body.extend(format!("--{BOUNDARY}\r\n").as_bytes());
        match part {
            Part::File(name, file, bytes) => {
                body.extend(format!("Content-Disposition: form-data; name=\"{name}\"; filename=\"{file}\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes());
                body.extend(bytes);
            }
            Part::Text(name, text) => {
                body.extend(
                    format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n{text}")
                        .as_bytes(),
                );
            }
        }
        body.extend(b"\r\n");
    }
    body.extend(format!("--{BOUNDARY}--\r\n").as_bytes());
    body
}

fn encode(img: image::RgbImage, format: image::ImageFormat) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

fn png(seed: u8) -> Vec<u8> {
    encode(
        image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([x as u8 * seed, y as u8, seed])),
        image::ImageFormat::Png,
    )
}

fn jpeg() -> Vec<u8> {
    encode(
        image::RgbImage::from_fn(20, 10, |x, _| image::Rgb([x as u8 * 10, 100, 50])),
        image::ImageFormat::Jpeg,
    )
}

async fn send(
    app: &axum::Router,
    method: &str,
    uri: &str,
    body: Vec<u8>,
) -> (StatusCode, Value, Vec<u8>) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .header(
            "content-type",
            format!("multipart/form-data; boundary={BOUNDARY}"),
        )
        .body(Body::from(body))
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let bytes = body_of(resp).await;
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
        bytes,
    )
}

async fn body_of(resp: axum::response::Response) -> Vec<u8> {
    resp.into_body()
        .collect()
        .await
        .unwrap()
        .to_bytes()
        .to_vec()
}

fn blob_count(dir: &std::path::Path) -> usize {
    walk(dir)
}

fn walk(dir: &std::path::Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| {
            if e.path().is_dir() {
                walk(&e.path())
            } else {
                1
            }
        })
        .sum()
}

#[tokio::test]
async fn upload_list_get_append_and_delete() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), 4 << 20);
    let metadata = json!([
        {"object_id": "o1", "view": 0, "label": "mug"},
        {"object_id": "o1", "view": {"theta_deg": 30.0, "phi_deg": 10.0}, "label": "mug", "scene": "s1"},
        {"object_id": "o2", "label": "cat", "condition": "dim"}
    ]);
    let body = multipart(vec![
        Part::Text("name", "desk".into()),
        Part::File("image", "a.png", png(1)),
        Part::File("image", "b.jpg", jpeg()),
        Part::File("image", "a-again.png", png(1)),
        Part::Text("metadata", metadata.to_string()),
    ]);
    let (s, set, _) = send(&app, "POST", "/v1/image-sets", body).await;
    assert_eq!(s, StatusCode::CREATED, "{set}");
    assert_eq!(
        (set["name"].as_str(), set["n_images"].as_u64()),
        (Some("desk"), Some(3))
    );
    let id = set["id"].as_str().unwrap();
    // Identical bytes are stored once.
    assert_eq!(blob_count(&core.blob_dir), 2);

    let (s, full, _) = send(&app, "GET", &format!("/v1/image-sets/{id}"), vec![]).await;
    assert_eq!(s, StatusCode::OK);
    let images = full["images"].as_array().unwrap();
    assert_eq!(images.len(), 3);
    assert_eq!(images[1]["format"], "jpeg");
    assert_eq!(
        (images[1]["width"].as_u64(), images[1]["height"].as_u64()),
        (Some(20), Some(10))
    );
    assert_eq!(
        images[1]["view"],
        json!({"theta_deg": 30.0, "phi_deg": 10.0})
    );
    assert_eq!(images[0]["view"], 0);
    assert_eq!(images[2]["condition"], "dim");
    assert_eq!(images[0]["sha256"], images[2]["sha256"]);

    let (s, _, bytes) = send(
        &app,
        "GET",
        &format!(
            "/v1/image-sets/{id}/images/{}",
            images[0]["id"].as_str().unwrap()
        ),
        vec![],
    )
    .await;
    assert_eq!((s, bytes), (StatusCode::OK, png(1)));

    let (s, more, _) = send(
        &app,
        "POST",
        &format!("/v1/image-sets/{id}/images"),
        multipart(vec![Part::File("image", "c.png", png(2))]),
    )
    .await;
    assert_eq!(
        (s, more["n_images"].as_u64()),
        (StatusCode::OK, Some(4)),
        "{more}"
    );
    // Adding pictures cannot rename the set (the core's rule, gRPC's UploadImages too).
    let (s, e, _) = send(
        &app,
        "POST",
        &format!("/v1/image-sets/{id}/images"),
        multipart(vec![
            Part::Text("name", "renamed".into()),
            Part::File("image", "d.png", png(3)),
        ]),
    )
    .await;
    assert_eq!(
        (s, e["error"]["field"].as_str()),
        (StatusCode::BAD_REQUEST, Some("name"))
    );
    let (_, full, _) = send(&app, "GET", &format!("/v1/image-sets/{id}"), vec![]).await;
    assert_eq!(
        full["images"].as_array().unwrap().len(),
        4,
        "nothing was added"
    );
    assert_eq!(full["images"][3]["position"], 3);
    assert_eq!(full["images"][3]["file_name"], "c.png");

    let (_, list, _) = send(&app, "GET", "/v1/image-sets", vec![]).await;
    assert_eq!(list["image_sets"].as_array().unwrap().len(), 1);
    let (s, _, _) = send(&app, "DELETE", &format!("/v1/image-sets/{id}"), vec![]).await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    let (s, _, _) = send(&app, "GET", &format!("/v1/image-sets/{id}"), vec![]).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn bad_uploads_are_rejected_and_nothing_is_stored() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), 4 << 20);
    let mut truncated = png(3);
    truncated.truncate(truncated.len() - 20);
    let cases: Vec<(Vec<Part>, &str, &str)> = vec![
        (
            vec![
                Part::File("image", "ok.png", png(1)),
                Part::File("image", "broken.png", b"\x89PNG\r\n\x1a\nrubbish".to_vec()),
            ],
            "image[1]",
            "broken.png",
        ),
        (
            vec![
                Part::File("image", "ok.png", png(1)),
                Part::File("image", "zero.png", vec![]),
            ],
            "image[1]",
            "zero.png: the file is empty",
        ),
        (
            vec![Part::File(
                "image",
                "huge.png",
                ursa::datagen::png_declaring_size(50_000, 50_000),
            )],
            "image[0]",
            "50000 x 50000 pixels exceed",
        ),
        (
            vec![Part::File("image", "cut.png", truncated)],
            "image[0]",
            "cut.png: corrupt or truncated",
        ),
        (
            vec![Part::File("image", "notes.txt", b"hello".to_vec())],
            "image[0]",
            "not a PNG or JPEG",
        ),
        (
            vec![
                Part::File("image", "a.png", png(1)),
                Part::Text("metadata", "[{}, {}]".into()),
            ],
            "metadata",
            "has 2 entries for 1 images",
        ),
        (
            vec![
                Part::File("image", "a.png", png(1)),
                Part::Text("metadata", "[{\"colour\": 1}]".into()),
            ],
            "metadata[0]",
            "unknown field",
        ),
        (
            vec![Part::File("photo", "a.png", png(1))],
            "multipart",
            "unknown part 'photo'",
        ),
        (
            vec![
                Part::File("image", "a.png", png(1)),
                Part::Text("object_from_name", "one".into()),
            ],
            "object_from_name",
            "whole number",
        ),
        (
            vec![
                Part::File("image", "a.png", png(1)),
                Part::Text("label_from_dir", "yes".into()),
            ],
            "label_from_dir",
            "true or false",
        ),
        (
            vec![
                Part::File("image", "desk/cat/11.png", png(1)),
                Part::File("image", "a.png", png(2)),
                Part::Text("label_from_dir", "true".into()),
            ],
            "label_from_dir",
            "image[1] 'a.png' names no folder",
        ),
        (
            vec![Part::Text("name", "empty".into())],
            "image",
            "no part named 'image'",
        ),
    ];
    for (parts, field, message) in cases {
        let (s, e, _) = send(&app, "POST", "/v1/image-sets", multipart(parts)).await;
        assert_eq!(s, StatusCode::BAD_REQUEST, "{e}");
        assert!(
            e["error"]["field"].as_str().unwrap().starts_with(field),
            "{e}"
        );
        assert!(
            e["error"]["message"].as_str().unwrap().contains(message),
            "{e}"
        );
    }
    // Not multipart at all.
    let req = Request::builder()
        .method("POST")
        .uri("/v1/image-sets")
        .header("content-type", "application/json")
        .body(Body::from("{}"))
        .unwrap();
    assert_eq!(
        app.clone().oneshot(req).await.unwrap().status(),
        StatusCode::BAD_REQUEST
    );
    // Over the body limit.
    let small = ursa::http::router(core.ursa.clone(), 1024);
    let (s, _, _) = send(
        &small,
        "POST",
        "/v1/image-sets",
        multipart(vec![Part::File("image", "big.png", vec![0u8; 4096])]),
    )
    .await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE);

    let (_, list, _) = send(&app, "GET", "/v1/image-sets", vec![]).await;
    assert_eq!(list["image_sets"].as_array().unwrap().len(), 0);
    assert_eq!(blob_count(&core.blob_dir), 0, "no blob was written");

    // A failed append leaves the set as it was.
    let (_, set, _) = send(
        &app,
        "POST",
        "/v1/image-sets",
        multipart(vec![Part::File("image", "a.png", png(1))]),
    )
    .await;
    let id = set["id"].as_str().unwrap();
    let bad = multipart(vec![
        Part::File("image", "b.png", png(2)),
        Part::File("image", "zero.png", vec![]),
    ]);
    let (s, _, _) = send(&app, "POST", &format!("/v1/image-sets/{id}/images"), bad).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (_, full, _) = send(&app, "GET", &format!("/v1/image-sets/{id}"), vec![]).await;
    assert_eq!(full["n_images"], 1);
    assert_eq!(full["images"].as_array().unwrap().len(), 1);
    assert_eq!(blob_count(&core.blob_dir), 1);
}

#[tokio::test]
async fn real_photographs_upload() {
    let Some(dir) = common::shared_dataset("tools/conditions1") else {
        return;
    };
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), 16 << 20);
    let mut files: Vec<std::path::PathBuf> = walk_files(&dir)
        .into_iter()
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    files.sort();
    files.truncate(8);
    let parts = files
        .iter()
        .map(|p| {
            Part::File(
                "image",
                p.file_name().unwrap().to_str().unwrap(),
                std::fs::read(p).unwrap(),
            )
        })
        .collect();
    let (s, set, _) = send(&app, "POST", "/v1/image-sets", multipart(parts)).await;
    assert_eq!(s, StatusCode::CREATED, "{set}");
    let (_, full, _) = send(
        &app,
        "GET",
        &format!("/v1/image-sets/{}", set["id"].as_str().unwrap()),
        vec![],
    )
    .await;
    assert_eq!(
        (
            full["images"][0]["width"].as_u64(),
            full["images"][0]["height"].as_u64()
        ),
        (Some(640), Some(480))
    );
}

fn walk_files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.path().is_dir() {
            out.extend(walk_files(&e.path()));
        } else {
            out.push(e.path());
        }
    }
    out
}

#[tokio::test]
async fn thumbnails_fit_their_size_are_tagged_and_refuse_bad_sizes() {
    let core = common::core().await;
    let app = ursa::http::router(core.ursa.clone(), 4 << 20);
    let big = encode(
        image::RgbImage::from_fn(400, 300, |x, y| image::Rgb([x as u8, y as u8, 7])),
        image::ImageFormat::Png,
    );
    let body = multipart(vec![
        Part::File("image", "big.png", big.clone()),
        Part::File("image", "small.jpg", jpeg()),
    ]);
    let (s, set, _) = send(&app, "POST", "/v1/image-sets", body).await;
    assert_eq!(s, StatusCode::CREATED, "{set}");
    let id = set["id"].as_str().unwrap().to_string();
    let (_, full, _) = send(&app, "GET", &format!("/v1/image-sets/{id}"), vec![]).await;
    let ids: Vec<String> = full["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|im| im["id"].as_str().unwrap().to_string())
        .collect();
    let uri = |image: &str, q: &str| format!("/v1/image-sets/{id}/images/{image}/thumbnail{q}");
    let get = |uri: String, tag: Option<String>| {
        let app = app.clone();
        async move {
            let mut req = Request::builder().uri(uri);
            if let Some(tag) = tag {
                req = req.header("if-none-match", tag);
            }
            let resp = app.oneshot(req.body(Body::empty()).unwrap()).await.unwrap();
            let status = resp.status();
            let headers = resp.headers().clone();
            (status, headers, body_of(resp).await)
        }
    };
    // A JPEG that fits the square, aspect kept; a small picture is not enlarged.
    let (s, headers, bytes) = get(uri(&ids[0], "?size=100"), None).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(headers["content-type"], "image/jpeg");
    let thumb = image::load_from_memory(&bytes).unwrap();
    assert_eq!((thumb.width(), thumb.height()), (100, 75));
    assert!(bytes.len() < big.len());
    let (_, _, small) = get(uri(&ids[1], ""), None).await;
    let small = image::load_from_memory(&small).unwrap();
    assert_eq!((small.width(), small.height()), (20, 10));
    // The tag names content and size: a browser that has it gets 304, and the same
    // request again gives the same bytes (from the cache).
    let tag = headers["etag"].to_str().unwrap().to_string();
    let (s, _, empty) = get(uri(&ids[0], "?size=100"), Some(tag.clone())).await;
    assert_eq!((s, empty.len()), (StatusCode::NOT_MODIFIED, 0));
    let (_, again, bytes_again) = get(uri(&ids[0], "?size=100"), None).await;
    assert_eq!(
        (again["etag"].to_str().unwrap(), &bytes_again),
        (tag.as_str(), &bytes)
    );
    let (_, other, _) = get(uri(&ids[0], "?size=50"), None).await;
    assert_ne!(other["etag"], headers["etag"]);
    // Sizes out of range name the field; unknown pictures and sets are 404.
    for q in ["?size=8", "?size=5000"] {
        let (s, _, body) = get(uri(&ids[0], q), None).await;
        let e: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(
            (s, e["error"]["field"].as_str()),
            (StatusCode::BAD_REQUEST, Some("size"))
        );
    }
    let (s, _, _) = get(uri(&ids[0], "?size=big"), None).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (s, _, _) = get(uri("nope", ""), None).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    let (s, _, _) = get(
        format!("/v1/image-sets/other/images/{}/thumbnail", ids[0]),
        None,
    )
    .await;
    assert_eq!(s, StatusCode::NOT_FOUND, "a picture of another set");
}
