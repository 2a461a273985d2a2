//! The gRPC API over a real socket: a server bound to 127.0.0.1:0, a tonic client, health
//! and reflection services present, status codes for bad requests.

use crate::common;

use tonic::Code;
use ursa::grpc::pb::clustering_service_client::ClusteringServiceClient;
use ursa::grpc::pb::dataset_service_client::DatasetServiceClient;
use ursa::grpc::pb::{
    ClusteringParams, CreateClusteringRequest, CreateDatasetRequest, GetClusteringRequest, Row,
};

async fn start() -> common::Running {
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

fn tiny_png(shade: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(8, 8, |x, y| image::Rgb([x as u8 * shade, y as u8, shade]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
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
async fn grpc_trajectory_learning_streams_its_iterations() {
    use ursa::grpc::pb::trajectory_service_client::TrajectoryServiceClient;
    use ursa::grpc::pb::{
        GetJobRequest, JobStatus, LearnerSettings, PositioningTask, Robot, StartTrajectoryRequest,
        TrajectoryRequest, WatchJobRequest, trajectory_request,
    };
    let s = start().await;
    let grpc = s.grpc.clone();
    let mut client = TrajectoryServiceClient::connect(grpc).await.unwrap();
    let request = |robot: Robot| StartTrajectoryRequest {
        request: Some(TrajectoryRequest {
            robot: robot.into(),
            task: Some(trajectory_request::Task::Positioning(PositioningTask {
                target_mm: vec![400.0, 100.0, 300.0],
                start_deg: vec![],
            })),
            learner: Some(LearnerSettings {
                seed: Some(1),
                ..Default::default()
            }),
            noise: None,
        }),
    };
    let job = client
        .start_trajectory(request(Robot::Irb140))
        .await
        .unwrap()
        .into_inner();
    // One snapshot: a queued job shows no iteration.
    if job.status == JobStatus::Queued as i32 {
        assert!(job.iterations.is_empty(), "{job:?}");
    }
    assert_eq!(
        job.request.as_ref().unwrap().robot,
        Robot::Irb140 as i32,
        "the request as stored"
    );
    let mut events = client
        .watch_trajectory(WatchJobRequest {
            id: job.id.clone(),
            after_seq: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut logged = 0;
    while let Some(e) = events.message().await.unwrap() {
        logged += matches!(e.data, Some(ursa::grpc::pb::job_event::Data::Iteration(_))) as usize;
    }
    let done = client
        .get_trajectory(GetJobRequest { id: job.id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(done.status, JobStatus::Finished as i32, "{done:?}");
    let outcome = done.outcome.as_ref().expect("a finished job's outcome");
    assert!(outcome.converged, "{done:?}");
    assert_eq!(outcome.final_command_deg.len(), 6);
    assert_eq!(done.iterations.len(), logged);
    assert_eq!(done.seed, Some(1));
    let bad = client
        .start_trajectory(request(Robot::Unspecified))
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().starts_with("robot"), "{}", bad.message());
    s.shutdown().await;
}

/// A cell drives the learner over the bidirectional `Drive` stream: here the "cell" is the
/// library's UR10 simulator in the client, which the server never sees.
#[tokio::test]
async fn a_cell_drives_the_learner_over_a_bidirectional_stream() {
    use ursa::grpc::pb::trajectory_service_client::TrajectoryServiceClient;
    use ursa::grpc::pb::{CellMessage, CellState, LearnerSettings, cell_message, drive_message};
    use ursa::robot::{Arm, Backend, PositioningSim, SimSettings};
    let s = start().await;
    let grpc = s.grpc.clone();
    let mut client = TrajectoryServiceClient::connect(grpc).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel::<CellMessage>(4);
    tx.send(CellMessage {
        message: Some(cell_message::Message::Start(LearnerSettings {
            seed: Some(3),
            samples: Some(40),
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let mut replies = client
        .drive(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut cell = PositioningSim::new(
        Arm::ur10(),
        [-800.0, -300.0, 300.0],
        vec![0.0; 6],
        SimSettings::default(),
    );
    let (mut commands, mut iterations) = (0, 0);
    let mut outcome = None;
    while let Some(m) = replies.message().await.unwrap() {
        match m.message.unwrap() {
            drive_message::Message::Command(c) => {
                commands += 1;
                let (joints_deg, reading) = if c.reset {
                    (cell.reset().unwrap(), 0.0)
                } else {
                    cell.step(&c.command_deg).unwrap()
                };
                let state = CellState {
                    joints_deg,
                    reading,
                };
                tx.send(CellMessage {
                    message: Some(cell_message::Message::State(state)),
                })
                .await
                .unwrap();
            }
            drive_message::Message::Iteration(it) => {
                assert_eq!(it.iteration, iterations as u64);
                iterations += 1;
            }
            drive_message::Message::Outcome(o) => {
                outcome = Some(o);
                // The session is over: the cell closes its side.
                break;
            }
        }
    }
    drop(tx);
    assert!(
        replies.message().await.unwrap().is_none(),
        "nothing after the outcome"
    );
    let outcome = outcome.expect("an outcome at the end");
    assert!(outcome.converged, "{outcome:?}");
    assert!(outcome.final_distance_mm.is_finite(), "{outcome:?}");
    assert_eq!(outcome.iterations.len(), iterations);
    assert_eq!(outcome.final_command_deg.len(), 6);
    assert!(commands > 40 * iterations, "{commands} commands");
    // A stream that does not start with the settings is refused.
    let (tx, rx) = tokio::sync::mpsc::channel::<CellMessage>(1);
    tx.send(CellMessage {
        message: Some(cell_message::Message::Start(LearnerSettings {
            samples: Some(1),
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let bad = client
        .drive(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().starts_with("samples"), "{}", bad.message());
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

/// The generic job service: typed kinds and statuses, a clustering job watched to its end.
#[tokio::test]
async fn jobs_have_typed_kinds_and_statuses() {
    use ursa::grpc::pb::job_event::Data;
    use ursa::grpc::pb::job_params::Kind;
    use ursa::grpc::pb::job_result::Kind as ResultKind;
    use ursa::grpc::pb::job_service_client::JobServiceClient;
    use ursa::grpc::pb::{
        ClusteringAlgorithm, CreateClusteringRequest, CreateJobRequest, GetJobRequest, JobKind,
        JobParams, JobStatus, ListJobsRequest, WatchJobRequest,
    };
    let s = start().await;
    let mut datasets = DatasetServiceClient::connect(s.grpc.clone()).await.unwrap();
    let ds = datasets
        .create_dataset(CreateDatasetRequest {
            name: "csv".into(),
            csv: b"x,y\n0,0\n0,1\n10,10\n10,11\n".to_vec(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut jobs = JobServiceClient::connect(s.grpc.clone()).await.unwrap();
    let clustering = |k: u32| CreateJobRequest {
        params: Some(JobParams {
            kind: Some(Kind::Clustering(CreateClusteringRequest {
                dataset_id: ds.id.clone(),
                algorithm: ClusteringAlgorithm::Kmeans.into(),
                k,
                ..Default::default()
            })),
        }),
    };
    let job = jobs.create_job(clustering(2)).await.unwrap().into_inner();
    assert_eq!(job.kind, JobKind::Clustering as i32);
    // The parameters come back typed, defaults and all.
    let Some(Kind::Clustering(shown)) = job.params.and_then(|p| p.kind) else {
        panic!("clustering parameters");
    };
    assert_eq!(
        (shown.k, shown.algorithm),
        (2, ClusteringAlgorithm::Kmeans as i32)
    );
    let e = jobs.create_job(clustering(0)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("params.clustering.k"), "{e:?}");
    let mut events = jobs
        .watch_job(WatchJobRequest {
            id: job.id.clone(),
            after_seq: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut seen = Vec::new();
    while let Some(e) = events.message().await.unwrap() {
        seen.push(e.data.expect("every event says what it is"));
    }
    // Typed events: the running status with its attempt, the final one with the result.
    assert!(
        seen.iter()
            .any(|d| matches!(d, Data::Status(s) if s.status == JobStatus::Running as i32 && s.attempt == Some(1))),
        "{seen:?}"
    );
    let Some(Data::Status(last)) = seen.last() else {
        panic!("{seen:?}")
    };
    let made = match last.result.as_ref().and_then(|r| r.kind.as_ref()) {
        Some(ResultKind::Clustering(c)) => c.clustering_id.clone(),
        other => panic!("{other:?}"),
    };
    assert!(!made.is_empty());
    let done = jobs
        .get_job(GetJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(done.status, JobStatus::Finished as i32, "{done:?}");
    let listed = |status: JobStatus, kind: JobKind| ListJobsRequest {
        status: status.into(),
        kind: kind.into(),
        ..Default::default()
    };
    let finished = jobs
        .list_jobs(listed(JobStatus::Finished, JobKind::Unspecified))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(finished.jobs.len(), 1);
    let trajectories = jobs
        .list_jobs(listed(JobStatus::Unspecified, JobKind::Trajectory))
        .await
        .unwrap()
        .into_inner();
    assert!(trajectories.jobs.is_empty());
    let e = jobs
        .list_jobs(ListJobsRequest {
            page_size: 501,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("page_size"), "{e:?}");
    let e = jobs
        .create_job(CreateJobRequest { params: None })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("params"), "{e:?}");
    s.shutdown().await;
}

/// An evaluation job's dmvc configurations are typed (variant enum, optional retraining,
/// unset against empty), come back as stored, and are refused naming the field.
#[tokio::test]
async fn evaluation_jobs_take_typed_dmvc_configurations() {
    use ursa::grpc::pb::job_params::Kind;
    use ursa::grpc::pb::job_service_client::JobServiceClient;
    use ursa::grpc::pb::{
        CreateJobRequest, DmvcRun, DmvcRuns, DmvcVariant, EvaluationRequest, JobParams,
    };
    let s = start().await;
    let form = reqwest::multipart::Form::new().part(
        "image",
        reqwest::multipart::Part::bytes(tiny_png(90)).file_name("a.png"),
    );
    let set = common::post_form(&format!("{}/v1/image-sets", s.http), form).await;
    let set_id = set["id"].as_str().unwrap().to_string();
    let mut jobs = JobServiceClient::connect(s.grpc.clone()).await.unwrap();
    let evaluation = |dmvc: Option<DmvcRuns>| CreateJobRequest {
        params: Some(JobParams {
            kind: Some(Kind::Evaluation(EvaluationRequest {
                image_set_id: set_id.clone(),
                dmvc,
                ..Default::default()
            })),
        }),
    };
    let asked = DmvcRuns {
        runs: vec![
            DmvcRun {
                variant: DmvcVariant::Views.into(),
                retrain: Some(true),
            },
            DmvcRun::default(),
        ],
    };
    let job = jobs
        .create_job(evaluation(Some(asked.clone())))
        .await
        .unwrap()
        .into_inner();
    let Some(Kind::Evaluation(shown)) = job.params.and_then(|p| p.kind) else {
        panic!("evaluation parameters");
    };
    assert_eq!(shown.dmvc, Some(asked));
    assert_eq!((shown.problems, shown.repeats), (Some(1000), Some(5)));
    // Unset and empty stay apart.
    for dmvc in [None, Some(DmvcRuns { runs: vec![] })] {
        let job = jobs
            .create_job(evaluation(dmvc.clone()))
            .await
            .unwrap()
            .into_inner();
        let Some(Kind::Evaluation(shown)) = job.params.and_then(|p| p.kind) else {
            panic!("evaluation parameters");
        };
        assert_eq!(shown.dmvc, dmvc);
    }
    let refused = [
        (
            DmvcRuns {
                runs: vec![DmvcRun::default(); 9],
            },
            "params.evaluation.dmvc:",
        ),
        (
            DmvcRuns {
                runs: vec![DmvcRun {
                    variant: 99,
                    retrain: None,
                }],
            },
            "params.evaluation.dmvc.runs[0].variant:",
        ),
    ];
    for (dmvc, field) in refused {
        let e = jobs.create_job(evaluation(Some(dmvc))).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with(field), "{e:?}");
    }
    s.shutdown().await;
}

/// A stereo localisation dataset through the typed job API: the request's messages (a rig,
/// a tool), a bad one refused naming its field, and the typed result.
#[tokio::test]
async fn localization_datasets_are_typed_jobs() {
    use ursa::grpc::pb::job_params::Kind;
    use ursa::grpc::pb::job_result::Kind as ResultKind;
    use ursa::grpc::pb::job_service_client::JobServiceClient;
    use ursa::grpc::pb::{
        CameraSpec, CreateJobRequest, GetJobRequest, JobParams, JobStatus,
        LocalizationDatasetRequest, PictureFormat, Vec3,
    };
    let s = start().await;
    let mut jobs = JobServiceClient::connect(s.grpc.clone()).await.unwrap();
    let camera = |name: &str, y: f64, look_x: f64| CameraSpec {
        name: name.into(),
        width: 160,
        height: 120,
        fx: 155.0,
        fy: 155.0,
        position_mm: Some(Vec3 {
            x: 1700.0,
            y,
            z: 900.0,
        }),
        look_at_mm: Some(Vec3 {
            x: look_x,
            y: 0.0,
            z: 350.0,
        }),
        ..Default::default()
    };
    let request = |cameras: Vec<CameraSpec>, tools: Vec<String>| CreateJobRequest {
        params: Some(JobParams {
            kind: Some(Kind::LocalizationDataset(LocalizationDatasetRequest {
                cameras,
                tools,
                samples: Some(3),
                seed: Some(2),
                format: PictureFormat::Png.into(),
                ..Default::default()
            })),
        }),
    };
    let rig = || vec![camera("left", -350.0, 550.0), camera("right", 350.0, 550.0)];
    let e = jobs
        .create_job(request(rig(), vec!["hammer".into()]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message()
            .starts_with("params.localization_dataset.tools[0]"),
        "{e:?}"
    );
    let mut no_pose = rig();
    no_pose[1].look_at_mm = None;
    let e = jobs.create_job(request(no_pose, vec![])).await.unwrap_err();
    assert!(
        e.message()
            .starts_with("params.localization_dataset.cameras[1].look_at_mm"),
        "{e:?}"
    );
    let job = jobs
        .create_job(request(rig(), vec![]))
        .await
        .unwrap()
        .into_inner();
    let done = loop {
        let j = jobs
            .get_job(GetJobRequest { id: job.id.clone() })
            .await
            .unwrap()
            .into_inner();
        if j.status == JobStatus::Finished as i32 {
            break j;
        }
        assert!(
            j.status == JobStatus::Queued as i32 || j.status == JobStatus::Running as i32,
            "{j:?}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    };
    let Some(ResultKind::LocalizationDataset(r)) = done.result.and_then(|r| r.kind) else {
        panic!("a localization result");
    };
    assert_eq!((r.samples, r.pictures, r.cameras.len()), (3, 30, 2));
    assert_eq!(r.rejections.unwrap().kept, 3);
    assert!(r.triangulation_labels_mm.unwrap().worst < 1e-3);
    s.shutdown().await;
}
