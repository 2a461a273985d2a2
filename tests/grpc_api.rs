//! The gRPC API over a real socket: a server bound to 127.0.0.1:0, a tonic client, health
//! and reflection services present, status codes for bad requests.

use crate::common;

use tonic::Code;
use ursa::grpc::pb::clustering_service_client::ClusteringServiceClient;
use ursa::grpc::pb::dataset_service_client::DatasetServiceClient;
use ursa::grpc::pb::{
    ClusteringParams, CreateClusteringRequest, CreateDatasetRequest, GetClusteringRequest, Row,
};

pub(crate) async fn start() -> common::Running {
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(&dir.path().join("data"));
    config.max_body_bytes = 1 << 20;
    config.max_image_bytes = 1 << 20;
    config.job_lease_secs = 30;
    let mut running = common::start_server(&config).await;
    running.dir = Some(dir);
    running
}

#[tokio::test]
async fn grpc_round_trip_health_and_errors() {
    let s = start().await;
    let (grpc, http) = (s.grpc.clone(), s.http.clone());
    let mut datasets = DatasetServiceClient::connect(grpc.clone()).await.unwrap();
    let mut clusterings = ClusteringServiceClient::connect(grpc.clone())
        .await
        .unwrap();

    let csv = b"x,y,label\n0,0,a\n0,1,a\n10,10,b\n10,11,b\n".to_vec();
    let ds = datasets
        .create_dataset(CreateDatasetRequest {
            name: "csv".into(),
            csv,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((ds.n_items, ds.n_features, ds.has_labels), (4, 2, true));

    let run = clusterings
        .create_clustering(CreateClusteringRequest {
            dataset_id: ds.id.clone(),
            algorithm: ursa::grpc::pb::ClusteringAlgorithm::GrKmeans.into(),
            k: 2,
            params: Some(ClusteringParams {
                seed: Some(3),
                exponent: Some(2.0),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(run.assignments.len(), 4);
    assert_eq!(run.metrics.unwrap().nmi, 1.0);
    assert_eq!(run.weights.len(), 2);
    let again = clusterings
        .get_clustering(GetClusteringRequest { id: run.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.assignments, run.assignments);

    // The same run is visible over HTTP: one core behind both faces.
    let body: serde_json::Value = reqwest::get(format!("{http}/v1/clusterings/{}", run.id))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(body["params"]["exponent"], 2.0);

    let bad = datasets
        .create_dataset(CreateDatasetRequest {
            features: vec![
                Row { values: vec![1.0] },
                Row {
                    values: vec![f64::NAN],
                },
            ],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(
        bad.message().starts_with("features[1][0]"),
        "{}",
        bad.message()
    );
    let bad = clusterings
        .create_clustering(CreateClusteringRequest {
            dataset_id: ds.id.clone(),
            algorithm: ursa::grpc::pb::ClusteringAlgorithm::Kmeans.into(),
            k: 9,
            params: None,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().starts_with("k:"));
    let missing = clusterings
        .get_clustering(GetClusteringRequest { id: "nope".into() })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), Code::NotFound);

    let channel = tonic::transport::Endpoint::from_shared(grpc)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let reflection_channel = channel.clone();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "ursa.v1.DatasetService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        status.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    // Reflection lists the ursa services, so grpcurl works without proto files.
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(reflection_channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("no service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for expected in [
        "ursa.v1.DatasetService",
        "ursa.v1.ClusteringService",
        "grpc.health.v1.Health",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} missing from {names:?}"
        );
    }
    // The v1alpha protocol too: Python's stock reflection client (grpcio-reflection) speaks it.
    {
        use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
        let channel = tonic::transport::Endpoint::from_shared(s.grpc.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut reflection = ServerReflectionClient::new(channel);
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let answer = reflection
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .unwrap()
            .into_inner()
            .message()
            .await
            .unwrap()
            .unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
            panic!("no v1alpha service list")
        };
        assert!(
            list.service
                .iter()
                .any(|s| s.name == "ursa.v1.TrajectoryService"),
            "{list:?}"
        );
    }

    s.shutdown().await;
}

pub(crate) fn tiny_png(shade: u8) -> Vec<u8> {
    common::png(image::RgbImage::from_fn(8, 8, |x, y| {
        image::Rgb([x as u8 * shade, y as u8, shade])
    }))
}

#[tokio::test]
async fn grpc_streaming_image_upload() {
    use ursa::grpc::pb::image_set_service_client::ImageSetServiceClient;
    use ursa::grpc::pb::upload_images_request::Part;
    use ursa::grpc::pb::{
        Angles, GetImageSetRequest, ImageMetadata, ImageUpload, UploadHeader, UploadImagesRequest,
        View, view,
    };

    let s = start().await;
    let grpc = s.grpc.clone();
    let mut client = ImageSetServiceClient::connect(grpc).await.unwrap();
    let header = |image_set_id: &str| UploadImagesRequest {
        part: Some(Part::Header(UploadHeader {
            image_set_id: image_set_id.into(),
            ..Default::default()
        })),
    };
    let image = |name: &str, data: Vec<u8>, object: &str| UploadImagesRequest {
        part: Some(Part::Image(ImageUpload {
            file_name: name.into(),
            data,
            metadata: Some(ImageMetadata {
                object_id: Some(object.into()),
                view: Some(View {
                    view: Some(view::View::Angles(Angles {
                        theta_deg: 15.0,
                        phi_deg: 30.0,
                        object_azimuth_deg: Some(195.0),
                    })),
                }),
                ..Default::default()
            }),
        })),
    };
    let set = client
        .upload_images(tokio_stream::iter(vec![
            header(""),
            image("a.png", tiny_png(1), "o1"),
            image("b.png", tiny_png(2), "o2"),
        ]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(set.n_images, 2);
    let more = client
        .upload_images(tokio_stream::iter(vec![
            header(&set.id),
            image("c.png", tiny_png(3), "o1"),
        ]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(more.n_images, 3);
    let full = client
        .get_image_set(GetImageSetRequest { id: set.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(full.images.len(), 3);
    assert_eq!(
        full.images[2]
            .metadata
            .as_ref()
            .unwrap()
            .object_id
            .as_deref(),
        Some("o1")
    );
    assert_eq!(full.images[2].position, 2);
    // The view, with the object-frame azimuth, makes the round trip through the store.
    let view = full.images[2].metadata.as_ref().unwrap().view;
    let Some(view::View::Angles(angles)) = view.and_then(|v| v.view) else {
        panic!("view lost")
    };
    assert_eq!(angles.object_azimuth_deg, Some(195.0));

    let bad = client
        .upload_images(tokio_stream::iter(vec![
            header(&set.id),
            image("d.png", tiny_png(4), "o3"),
            image("e.png", b"junk".to_vec(), "o3"),
        ]))
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().contains("e.png"), "{}", bad.message());
    let full = client
        .get_image_set(GetImageSetRequest { id: set.id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(full.images.len(), 3, "the failed upload stored nothing");

    // Labels and object ids read from the names, the core's rule: the image's own object
    // id wins, the label comes from its folder.
    let named = client
        .upload_images(tokio_stream::iter(vec![
            UploadImagesRequest {
                part: Some(Part::Header(UploadHeader {
                    label_from_dir: true,
                    object_from_name: 1,
                    ..Default::default()
                })),
            },
            image("tools/cup/21.png", tiny_png(5), "mine"),
            UploadImagesRequest {
                part: Some(Part::Image(ImageUpload {
                    file_name: "tools/key/34.png".into(),
                    data: tiny_png(6),
                    metadata: None,
                })),
            },
        ]))
        .await
        .unwrap()
        .into_inner();
    let full = client
        .get_image_set(GetImageSetRequest { id: named.id })
        .await
        .unwrap()
        .into_inner();
    let read: Vec<(Option<String>, Option<String>)> = full
        .images
        .iter()
        .map(|im| {
            let m = im.metadata.clone().unwrap();
            (m.label, m.object_id)
        })
        .collect();
    assert_eq!(
        read,
        [
            (Some("cup".into()), Some("mine".into())),
            (Some("key".into()), Some("key-3".into())),
        ]
    );

    s.shutdown().await;
}

#[tokio::test]
async fn grpc_lists_the_model_registry() {
    let s = start().await;
    let grpc = s.grpc.clone();
    let mut models = ursa::grpc::pb::model_service_client::ModelServiceClient::connect(grpc)
        .await
        .unwrap();
    let listed = models
        .list_models(ursa::grpc::pb::ListModelsRequest {})
        .await
        .unwrap()
        .into_inner()
        .models;
    if listed.is_empty() {
        common::skip("the model checks: var/models is not provisioned (make models)");
    } else {
        let lite0 = listed
            .iter()
            .find(|m| m.name == "efficientnet-lite0")
            .expect("lite0 provisioned with the others");
        let input = lite0.config.as_ref().unwrap().input.as_ref().unwrap();
        assert_eq!(input.width, 224);
        assert_eq!(input.mean.len(), 3);
        assert_eq!(input.layout, ursa::grpc::pb::TensorLayout::Nchw as i32);
        assert_eq!(lite0.sha256.len(), 64);
    }
    let missing = models
        .get_model(ursa::grpc::pb::GetModelRequest {
            name: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), Code::NotFound);
    s.shutdown().await;
}

#[tokio::test]
async fn view_service_lists_scorers_and_refuses_bad_poses() {
    use ursa::grpc::pb::view_service_client::ViewServiceClient;
    use ursa::grpc::pb::{
        CameraAngles, ListViewScorersRequest, ScoreViewsRequest, score_views_request,
    };
    let s = start().await;
    let grpc = s.grpc.clone();
    let mut views = ViewServiceClient::connect(grpc).await.unwrap();
    let listed = views
        .list_scorers(ListViewScorersRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(listed.scorers.is_empty());
    let request = |phi_deg: f64| ScoreViewsRequest {
        scorer: "nobody".into(),
        reference: Some(score_views_request::Reference::ReferenceImage(vec![
            1, 2, 3,
        ])),
        candidates: vec![CameraAngles {
            theta_deg: 10.0,
            phi_deg,
        }],
    };
    let e = views.score(request(120.0)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().contains("candidates[0].phi_deg"),
        "{}",
        e.message()
    );
    let e = views.score(request(45.0)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{}", e.message());
    let mut no_reference = request(45.0);
    no_reference.reference = None;
    assert_eq!(
        views.score(no_reference).await.unwrap_err().code(),
        Code::InvalidArgument
    );
    s.shutdown().await;
}
