//! The findings of the attack on the running server (issue 16) about sizes and stored data,
//! one test each: no request can abort the process or store what cannot be read back. The
//! findings about time (deadlines, idle sessions and connections, job attempts, shutdown) are
//! in `robustness_time.rs`.

use crate::common;

use std::io::{Read, Write};

use serde_json::{Value, json};
use ursa::model::Job;
use ursa::server::ServeConfig;

use common::Running;

pub(crate) async fn start_with(tune: impl FnOnce(&mut ServeConfig)) -> Running {
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(dir.path());
    config.max_request_memory = Some(1 << 30);
    tune(&mut config);
    let mut running = common::start_server(&config).await;
    running.dir = Some(dir);
    running
}

pub(crate) async fn post(url: &str, body: Value) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(url)
        .json(&body)
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

pub(crate) async fn get(url: &str) -> (u16, Value) {
    let r = reqwest::get(url).await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

/// Posts a multipart upload of a new image set: status and body.
async fn upload_set(http: &str, form: reqwest::multipart::Form) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(format!("{http}/v1/image-sets"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

pub(crate) async fn csv_dataset(http: &str, csv: String) -> String {
    let r = reqwest::Client::new()
        .post(format!("{http}/v1/datasets?name=t"))
        .header("content-type", "text/csv")
        .body(csv)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

pub(crate) fn blobs_csv(n: usize, seed: u64) -> String {
    let (x, _) = ursa::datagen::blobs(n, 2, 3, 0.5, seed);
    let mut csv = String::from("a,b\n");
    for r in x.rows() {
        csv.push_str(&format!("{},{}\n", r[0], r[1]));
    }
    csv
}

/// Finding 1: a 778 KB request (200,000 x 1, agglomerative) asked for 320 GB and aborted
/// the process. Every algorithm's memory is estimated before it allocates.
#[tokio::test]
async fn a_request_too_big_for_memory_is_refused_with_what_would_fit() {
    let s = start_with(|_| {}).await;
    let mut csv = String::from("x\n");
    for i in 0..200_000 {
        csv.push_str(&format!("{}\n", (i * 7919) % 1000));
    }
    let id = csv_dataset(&s.http, csv).await;
    for body in [
        json!({"dataset_id": id, "algorithm": "agglomerative", "k": 2}),
        json!({"dataset_id": id, "algorithm": "agglomerative", "k": 2, "params": {"linkage": "single", "standardize": true}}),
    ] {
        let (code, err) = post(&format!("{}/v1/clusterings", s.http), body).await;
        assert_eq!(code, 413, "{err}");
        assert_eq!(err["error"]["code"], "resource_exhausted");
        let message = err["error"]["message"].as_str().unwrap();
        assert!(message.contains("320.0 GB"), "{message}");
        assert!(message.contains("--max-request-memory"), "{message}");
        assert!(message.contains("at most"), "{message}");
    }
    // The same as a job is refused at once, not failed (or crashed) later.
    let (code, err) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "clustering", "params": {"dataset_id": id, "algorithm": "agglomerative", "k": 2}}),
    )
    .await;
    assert_eq!(code, 413, "{err}");
    // K-means of the same data fits (its memory grows linearly) and the process is alive.
    let (code, run) = post(
        &format!("{}/v1/clusterings", s.http),
        json!({"dataset_id": id, "algorithm": "kmeans", "k": 2, "params": {"n_init": 1}}),
    )
    .await;
    assert_eq!(code, 201, "{run}");
    // Trajectory learning whose sample store would not fit.
    let (code, err) = post(
        &format!("{}/v1/trajectory-jobs", s.http),
        json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
               "samples": 10000, "max_iterations": 10, "params": {"horizon": 50, "reuse_batches": 20}}),
    )
    .await;
    assert_eq!(code, 413, "{err}");
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("samples fit")
    );
    assert_eq!(get(&format!("{}/healthz", s.http)).await.0, 200);
    s.shutdown().await;
}

pub(crate) fn job(id: &str) -> Job {
    common::queued_job(
        id,
        "clustering",
        json!({"dataset_id": "x", "algorithm": "kmeans", "k": 1}),
    )
}

pub(crate) fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

/// Finding 5: a gRPC upload stream of 24 x 30 MiB reached 800 MB before being refused; only
/// each message was capped. The stream's total is the core's rule.
#[tokio::test]
async fn an_upload_stream_is_capped_in_total_not_only_per_message() {
    use ursa::grpc::pb::image_set_service_client::ImageSetServiceClient;
    use ursa::grpc::pb::{ImageUpload, UploadHeader, UploadImagesRequest, upload_images_request};
    let s = start_with(|c| c.max_body_bytes = 1 << 20).await;
    let mut client = ImageSetServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let png = common::png(image::RgbImage::from_pixel(8, 8, image::Rgb([1, 2, 3])));
    let mut messages = vec![UploadImagesRequest {
        part: Some(upload_images_request::Part::Header(UploadHeader::default())),
    }];
    // Five messages of 300 KB each: every one under the 1 MiB limit, 1.5 MB together.
    for i in 0..5 {
        let mut data = png.clone();
        data.resize(300_000, 0);
        messages.push(UploadImagesRequest {
            part: Some(upload_images_request::Part::Image(ImageUpload {
                file_name: format!("{i}.png"),
                data,
                metadata: None,
            })),
        });
    }
    let e = client
        .upload_images(tokio_stream::iter(messages))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    s.shutdown().await;
}

/// Finding 5 (pictures): a 16-bit PNG is decoded under a memory limit.
#[tokio::test]
async fn pictures_are_decoded_within_a_memory_limit() {
    let t = common::core().await;
    // 2,000 x 1,500 RGB at 16 bits: 18 MB decoded, over a 4 MB limit.
    let img =
        image::ImageBuffer::<image::Rgb<u16>, _>::from_pixel(2000, 1500, image::Rgb([9, 9, 9]));
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png).unwrap();
    let limits = ursa::service::ImageLimits {
        max_bytes: 1 << 26,
        max_pixels: 1 << 26,
        max_upload_bytes: 1 << 26,
        max_decoded_bytes: 4 << 20,
    };
    let png16 = bytes.into_inner();
    let files = vec![ursa::service::UploadedImage {
        file_name: "deep.png".into(),
        bytes: png16.clone(),
    }];
    let Err(e) = ursa::service::images::check_images("s", files, Default::default(), limits) else {
        panic!("a picture over the decode limit is refused");
    };
    assert!(e.to_string().contains("limit"), "{e}");
    drop(t);
    // The server's decodes share its request memory budget: with 16 MiB, the decodes
    // running at once (one per thread) may not hold 18 MB each, whatever the per-picture
    // limit says.
    let s = start_with(|c| c.max_request_memory = Some(16 << 20)).await;
    let form = reqwest::multipart::Form::new().part(
        "image",
        reqwest::multipart::Part::bytes(png16).file_name("deep.png"),
    );
    let (code, err) = upload_set(&s.http, form).await;
    assert_eq!(code, 400);
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("needs more than the limit"),
        "{err}"
    );
    s.shutdown().await;
}

/// Finding 8: values near 1e308 gave a panic (500) in agglomerative clustering and
/// `inertia: null` in K-means. Every algorithm refuses them the same way.
#[tokio::test]
async fn overflowing_values_are_refused_by_every_algorithm() {
    let s = start_with(|_| {}).await;
    let id = csv_dataset(
        &s.http,
        "a,b\n1e308,-1e308\n-1e308,1e308\n1,2\n3,4\n".into(),
    )
    .await;
    for (algorithm, params) in [
        ("kmeans", json!({})),
        ("gr-kmeans", json!({})),
        ("cv-kmeans", json!({})),
        ("agglomerative", json!({"linkage": "ward"})),
        (
            "agglomerative",
            json!({"linkage": "single", "standardize": true}),
        ),
    ] {
        let (code, err) = post(
            &format!("{}/v1/clusterings", s.http),
            json!({"dataset_id": id, "algorithm": algorithm, "k": 2, "params": params}),
        )
        .await;
        assert_eq!(code, 400, "{algorithm}: {err}");
        assert_eq!(err["error"]["field"], "features", "{algorithm}");
    }
    // Large but representable values cluster, in single precision too.
    let id = csv_dataset(
        &s.http,
        "a,b\n1e50,0\n1.1e50,0\n-1e50,0\n-1.1e50,0\n".into(),
    )
    .await;
    let (code, run) = post(
        &format!("{}/v1/clusterings", s.http),
        json!({"dataset_id": id, "algorithm": "kmeans", "k": 2, "params": {"seed": 1}}),
    )
    .await;
    assert_eq!(code, 201, "{run}");
    assert!(run["inertia"].as_f64().unwrap().is_finite());
    let a = run["assignments"].as_array().unwrap();
    assert_eq!(a[0], a[1]);
    assert_ne!(a[0], a[2]);
    s.shutdown().await;
}

/// Findings 9 and 12: view angles and texts are checked for both faces by the core.
#[tokio::test]
async fn metadata_is_checked_the_same_way_for_both_faces() {
    use ursa::grpc::pb::image_set_service_client::ImageSetServiceClient;
    use ursa::grpc::pb::{
        Angles, ImageMetadata, ImageUpload, UploadHeader, UploadImagesRequest, View,
        upload_images_request, view,
    };
    let s = start_with(|_| {}).await;
    let png = common::png(image::RgbImage::from_pixel(8, 8, image::Rgb([1, 2, 3])));
    let mut client = ImageSetServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    for bad in [f64::NAN, f64::INFINITY, 500.0] {
        let messages = vec![
            UploadImagesRequest {
                part: Some(upload_images_request::Part::Header(UploadHeader::default())),
            },
            UploadImagesRequest {
                part: Some(upload_images_request::Part::Image(ImageUpload {
                    file_name: "a.png".into(),
                    data: png.clone(),
                    metadata: Some(ImageMetadata {
                        view: Some(View {
                            view: Some(view::View::Angles(Angles {
                                theta_deg: 10.0,
                                phi_deg: bad,
                                object_azimuth_deg: None,
                            })),
                        }),
                        ..Default::default()
                    }),
                })),
            },
        ];
        let e = client
            .upload_images(tokio_stream::iter(messages))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad}: {e:?}");
        assert!(e.message().contains("metadata[0].view.phi_deg"), "{e:?}");
    }
    let upload = |metadata: String| {
        let form = reqwest::multipart::Form::new()
            .part(
                "image",
                reqwest::multipart::Part::bytes(png.clone()).file_name("a.png"),
            )
            .text("metadata", metadata);
        upload_set(&s.http, form)
    };
    let (code, err) = upload(r#"[{"view": {"theta_deg": 10, "phi_deg": 500}}]"#.into()).await;
    assert_eq!(code, 400);
    assert_eq!(err["error"]["field"], "metadata[0].view.phi_deg");
    let long = "x".repeat(100_000);
    let (code, err) = upload(format!(r#"[{{"label": "{long}"}}]"#)).await;
    assert_eq!(code, 400);
    assert_eq!(err["error"]["field"], "metadata[0].label");
    // Nothing was stored.
    let (_, sets) = get(&format!("{}/v1/image-sets", s.http)).await;
    assert_eq!(sets["image_sets"].as_array().unwrap().len(), 0);
    s.shutdown().await;
}

/// Finding 9, the class: a row damaged in the database (by an older version, a manual edit, a
/// disk fault) never makes its set unreadable, and the store refuses to write what it could not
/// read back.
#[tokio::test]
async fn a_damaged_stored_row_never_makes_a_read_fail() {
    let s = start_with(|_| {}).await;
    let png = common::png(image::RgbImage::from_pixel(8, 8, image::Rgb([1, 2, 3])));
    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(png.clone()).file_name("a.png"),
        )
        .part(
            "image",
            reqwest::multipart::Part::bytes(png).file_name("b.png"),
        )
        .text(
            "metadata",
            r#"[{"view": {"theta_deg": 10, "phi_deg": 20}}, {"view": {"theta_deg": 30, "phi_deg": 40}}]"#,
        );
    let (_, set) = upload_set(&s.http, form).await;
    let id = set["id"].as_str().unwrap();
    // What a NaN became in an older version: `null` where a number must be.
    let db = s.data_dir().join("ursa.db");
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    sqlx::query("UPDATE images SET view = '{\"theta_deg\": null, \"phi_deg\": 20}' WHERE file_name = 'a.png'")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let (code, full) = get(&format!("{}/v1/image-sets/{id}", s.http)).await;
    assert_eq!(code, 200, "{full}");
    let images = full["images"].as_array().unwrap();
    assert!(images[0]["view"].is_null(), "{full}");
    assert_eq!(images[1]["view"]["phi_deg"], 40.0, "{full}");
    let (code, _) = get(&format!("{}/v1/image-sets", s.http)).await;
    assert_eq!(code, 200);
    s.shutdown().await;
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 7])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// Finding 10: the first half of a 640 x 480 JPEG was stored.
#[tokio::test]
async fn truncated_jpegs_are_refused() {
    let t = common::core().await;
    let whole = jpeg(640, 480);
    assert!(ursa::service::images::jpeg_structure(&whole).is_ok());
    for cut in [whole.len() / 2, whole.len() - 2, 700] {
        let files = vec![ursa::service::UploadedImage {
            file_name: "half.jpg".into(),
            bytes: whole[..cut].to_vec(),
        }];
        let e = t
            .ursa
            .create_image_set(None, files, ursa::service::UploadMetadata::default())
            .await
            .unwrap_err();
        assert!(e.to_string().contains("truncated"), "{cut}: {e}");
    }
    let ok = vec![ursa::service::UploadedImage {
        file_name: "whole.jpg".into(),
        bytes: whole,
    }];
    assert_eq!(
        t.ursa
            .create_image_set(None, ok, ursa::service::UploadMetadata::default())
            .await
            .unwrap()
            .n_images,
        1
    );
}

/// Finding 12: the smaller ones.
#[tokio::test]
async fn smaller_findings() {
    let s = start_with(|c| c.max_body_bytes = 1 << 20).await;
    // An evaluation job of 1e12 repeats is refused naming the field.
    let (code, err) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "evaluation", "params": {"image_set_id": "x", "repeats": 1_000_000_000_000u64}}),
    )
    .await;
    assert_eq!(code, 400, "{err}");
    assert_eq!(err["error"]["field"], "params.repeats");
    // Image bytes are served with nosniff.
    let png = common::png(image::RgbImage::from_pixel(8, 8, image::Rgb([1, 2, 3])));
    let form = reqwest::multipart::Form::new().part(
        "image",
        reqwest::multipart::Part::bytes(png).file_name("a.png"),
    );
    let (_, set) = upload_set(&s.http, form).await;
    let id = set["id"].as_str().unwrap();
    let (_, full) = get(&format!("{}/v1/image-sets/{id}", s.http)).await;
    let image_id = full["images"][0]["id"].as_str().unwrap();
    let r = reqwest::get(format!("{}/v1/image-sets/{id}/images/{image_id}", s.http))
        .await
        .unwrap();
    assert_eq!(r.headers()["x-content-type-options"], "nosniff");
    // A long query string is refused with the usual error body up to 64 KiB, where hyper
    // answers a bare 414 itself; the server is unharmed either way.
    let r = reqwest::get(format!(
        "{}/v1/datasets?name={}",
        s.http,
        "q".repeat(20_000)
    ))
    .await
    .unwrap();
    assert_eq!(r.status().as_u16(), 414);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "uri_too_long", "{body}");
    // Past 64 KiB no HTTP client library builds the request; a raw one gets hyper's 414.
    let addr = s.addr();
    let status_line = tokio::task::spawn_blocking(move || {
        let mut conn = std::net::TcpStream::connect(&addr).unwrap();
        let target = format!("/v1/datasets?name={}", "q".repeat(100_000));
        let _ = conn.write_all(format!("GET {target} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes());
        let mut answer = Vec::new();
        let _ = conn.read_to_end(&mut answer);
        String::from_utf8_lossy(&answer)
            .lines()
            .next()
            .unwrap_or("")
            .to_string()
    })
    .await
    .unwrap();
    assert!(status_line.starts_with("HTTP/1.1 414"), "{status_line}");
    assert_eq!(get(&format!("{}/healthz", s.http)).await.0, 200);
    // gRPC CreateDataset with both a CSV and features is ambiguous, not a CSV.
    use ursa::grpc::pb::dataset_service_client::DatasetServiceClient;
    use ursa::grpc::pb::{CreateDatasetRequest, Row};
    let mut datasets = DatasetServiceClient::connect(s.grpc.clone()).await.unwrap();
    let e = datasets
        .create_dataset(CreateDatasetRequest {
            csv: b"x\n1\n2\n".to_vec(),
            features: vec![Row { values: vec![1.0] }],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().starts_with("csv"), "{e:?}");
    // A message over the limit is RESOURCE_EXHAUSTED (tonic says OUT_OF_RANGE), and the
    // trajectory service has the configured limit, not tonic's 4 MiB.
    let e = datasets
        .create_dataset(CreateDatasetRequest {
            features: (0..100_000)
                .map(|i| Row {
                    values: vec![i as f64, 1.0],
                })
                .collect(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    use ursa::grpc::pb::trajectory_service_client::TrajectoryServiceClient;
    use ursa::grpc::pb::{
        PositioningTask, StartTrajectoryRequest, TrajectoryRequest, trajectory_request,
    };
    let mut trajectories = TrajectoryServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let e = trajectories
        .start_trajectory(StartTrajectoryRequest {
            request: Some(TrajectoryRequest {
                task: Some(trajectory_request::Task::Positioning(PositioningTask {
                    target_mm: vec![],
                    start_deg: vec![0.0; 300_000],
                })),
                ..Default::default()
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    s.shutdown().await;
}
