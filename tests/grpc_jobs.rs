//! The gRPC API's long work over a real socket: typed jobs (clustering, evaluation,
//! localisation datasets) watched to their end, and trajectory learning, started by the
//! server or driven by a cell over the bidirectional stream.

use crate::common;
use crate::grpc_api::{start, tiny_png};

use tonic::Code;
use ursa::grpc::pb::CreateDatasetRequest;
use ursa::grpc::pb::dataset_service_client::DatasetServiceClient;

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
