//! Parity of the two faces: one table of bad requests, each sent over HTTP and over gRPC to
//! the same server, must get the same answer: the same class of error (400 and
//! INVALID_ARGUMENT, 404 and NOT_FOUND) naming the same field. Each rule lives once in the
//! core, so a divergence here means a face grew a check of its own.

use crate::common;

use serde_json::{Value, json};
use tonic::Code;
use ursa::grpc::pb;

async fn start() -> common::Running {
    let dir = tempfile::tempdir().unwrap();
    let config = common::serve_config(&dir.path().join("data"));
    let mut running = common::start_server(&config).await;
    running.dir = Some(dir);
    running
}

/// The answer of one face: a status class and the field the error names.
#[derive(Debug, PartialEq)]
enum Answer {
    Invalid(String),
    NotFound,
    Other(String),
}

async fn http(base: &str, path: &str, body: Value) -> Answer {
    let r = reqwest::Client::new()
        .post(format!("{base}{path}"))
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let body: Value = r.json().await.unwrap_or(Value::Null);
    match status {
        400 => Answer::Invalid(body["error"]["field"].as_str().unwrap_or("?").to_string()),
        404 => Answer::NotFound,
        other => Answer::Other(format!("{other} {body}")),
    }
}

fn grpc<T: std::fmt::Debug>(r: Result<tonic::Response<T>, tonic::Status>) -> Answer {
    match r {
        Err(s) if s.code() == Code::InvalidArgument => {
            // The message is "<field>: <why>".
            let field = s.message().split(": ").next().unwrap_or("?");
            Answer::Invalid(field.to_string())
        }
        Err(s) if s.code() == Code::NotFound => Answer::NotFound,
        Err(s) => Answer::Other(format!("{:?} {}", s.code(), s.message())),
        Ok(r) => Answer::Other(format!("accepted: {:?}", r.into_inner())),
    }
}

#[tokio::test]
async fn both_faces_refuse_the_same_requests_naming_the_same_field() {
    use pb::clustering_service_client::ClusteringServiceClient;
    use pb::dataset_service_client::DatasetServiceClient;
    use pb::sorting_service_client::SortingServiceClient;
    use pb::trajectory_service_client::TrajectoryServiceClient;
    let s = start().await;
    let mut datasets = DatasetServiceClient::connect(s.grpc.clone()).await.unwrap();
    let mut clusterings = ClusteringServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let mut sorting = SortingServiceClient::connect(s.grpc.clone()).await.unwrap();
    let mut trajectories = TrajectoryServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let ds = datasets
        .create_dataset(pb::CreateDatasetRequest {
            name: "four".into(),
            csv: b"x,y\n0,0\n0,1\n10,10\n10,11\n".to_vec(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .id;
    let kmeans = pb::ClusteringAlgorithm::Kmeans as i32;
    let clustering = |algorithm: i32, k: u32, params: Option<pb::ClusteringParams>| {
        pb::CreateClusteringRequest {
            dataset_id: ds.clone(),
            algorithm,
            k,
            params,
            ..Default::default()
        }
    };
    let mut checked = 0;
    macro_rules! same {
        ($what:expr, $http:expr, $grpc:expr, $expected:expr) => {{
            let over_http = $http.await;
            let over_grpc = grpc($grpc.await);
            assert_eq!(over_http, $expected, "{} over HTTP", $what);
            assert_eq!(over_grpc, $expected, "{} over gRPC", $what);
            checked += 1;
        }};
    }
    let invalid = |f: &str| Answer::Invalid(f.to_string());

    same!(
        "k = 0",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "kmeans", "k": 0})
        ),
        clusterings.create_clustering(clustering(kmeans, 0, None)),
        invalid("k")
    );
    same!(
        "k above the number of items",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "kmeans", "k": 5})
        ),
        clusterings.create_clustering(clustering(kmeans, 5, None)),
        invalid("k")
    );
    same!(
        "jule's unfolding rate out of (0, 1)",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "jule", "k": 2, "params": {"eta": 1.0}})
        ),
        clusterings.create_clustering(clustering(
            pb::ClusteringAlgorithm::Jule as i32,
            2,
            Some(pb::ClusteringParams {
                eta: Some(1.0),
                ..Default::default()
            })
        )),
        invalid("params.eta")
    );
    same!(
        "jule with k = 1",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "jule", "k": 1})
        ),
        clusterings.create_clustering(clustering(pb::ClusteringAlgorithm::Jule as i32, 1, None)),
        invalid("k")
    );
    same!(
        "dmvc on a dataset",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "dmvc", "k": 2})
        ),
        clusterings.create_clustering(clustering(pb::ClusteringAlgorithm::Dmvc as i32, 2, None)),
        invalid("algorithm")
    );
    same!(
        "an exponent out of range",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "gr-kmeans", "k": 2, "params": {"exponent": 1000}})
        ),
        clusterings.create_clustering(clustering(
            pb::ClusteringAlgorithm::GrKmeans as i32,
            2,
            Some(pb::ClusteringParams {
                exponent: Some(1000.0),
                ..Default::default()
            })
        )),
        invalid("params.exponent")
    );
    same!(
        "a parameter the algorithm does not use",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": ds, "algorithm": "agglomerative", "k": 2, "params": {"n_init": 3}})
        ),
        clusterings.create_clustering(clustering(
            pb::ClusteringAlgorithm::Agglomerative as i32,
            2,
            Some(pb::ClusteringParams {
                n_init: Some(3),
                ..Default::default()
            })
        )),
        invalid("params.n_init")
    );
    same!(
        "an unknown dataset",
        http(
            &s.http,
            "/v1/clusterings",
            json!({"dataset_id": "nope", "algorithm": "kmeans", "k": 2})
        ),
        clusterings.create_clustering(pb::CreateClusteringRequest {
            dataset_id: "nope".into(),
            ..clustering(kmeans, 2, None)
        }),
        Answer::NotFound
    );
    same!(
        "no bins",
        http(
            &s.http,
            "/v1/sorting-sessions",
            json!({"image_set_id": "nope", "bins": 0})
        ),
        sorting.sort(pb::SortRequest {
            image_set_id: "nope".into(),
            bins: 0,
            ..Default::default()
        }),
        invalid("bins")
    );
    same!(
        "a dmvc variant for another method",
        http(
            &s.http,
            "/v1/sorting-sessions",
            json!({"image_set_id": "nope", "bins": 2, "method": "single-view", "variant": "views"})
        ),
        sorting.sort(pb::SortRequest {
            image_set_id: "nope".into(),
            bins: 2,
            method: pb::SortMethod::SingleView as i32,
            variant: pb::DmvcVariant::Views as i32,
            ..Default::default()
        }),
        invalid("variant")
    );
    same!(
        "an unknown image set",
        http(
            &s.http,
            "/v1/sorting-sessions",
            json!({"image_set_id": "nope", "bins": 2})
        ),
        sorting.sort(pb::SortRequest {
            image_set_id: "nope".into(),
            bins: 2,
            ..Default::default()
        }),
        Answer::NotFound
    );
    let positioning = || {
        Some(pb::trajectory_request::Task::Positioning(
            pb::PositioningTask {
                target_mm: vec![400.0, 100.0, 300.0],
                start_deg: vec![],
            },
        ))
    };
    let trajectory = |learner: pb::LearnerSettings| pb::StartTrajectoryRequest {
        request: Some(pb::TrajectoryRequest {
            robot: pb::Robot::Ur10 as i32,
            task: positioning(),
            learner: Some(learner),
            noise: None,
        }),
    };
    let task = json!({"kind": "positioning", "target_mm": [400, 100, 300]});
    same!(
        "no samples",
        http(
            &s.http,
            "/v1/trajectory-jobs",
            json!({"robot": "ur10", "task": task, "samples": 0})
        ),
        trajectories.start_trajectory(trajectory(pb::LearnerSettings {
            samples: Some(0),
            ..Default::default()
        })),
        invalid("samples")
    );
    same!(
        "a negative exploration noise",
        http(
            &s.http,
            "/v1/trajectory-jobs",
            json!({"robot": "ur10", "task": task, "params": {"sigma_ini": -1}})
        ),
        trajectories.start_trajectory(trajectory(pb::LearnerSettings {
            params: Some(pb::LearnerParams {
                sigma_ini: Some(-1.0),
                ..Default::default()
            }),
            ..Default::default()
        })),
        invalid("params.sigma_ini")
    );
    same!(
        "a target of two numbers",
        http(
            &s.http,
            "/v1/trajectory-jobs",
            json!({"robot": "ur10", "task": {"kind": "positioning", "target_mm": [1, 2]}})
        ),
        trajectories.start_trajectory(pb::StartTrajectoryRequest {
            request: Some(pb::TrajectoryRequest {
                robot: pb::Robot::Ur10 as i32,
                task: Some(pb::trajectory_request::Task::Positioning(
                    pb::PositioningTask {
                        target_mm: vec![1.0, 2.0],
                        start_deg: vec![],
                    }
                )),
                learner: None,
                noise: None,
            }),
        }),
        invalid("task.target_mm")
    );
    same!(
        "a page too large",
        async {
            let r = reqwest::get(format!("{}/v1/datasets?page_size=501", s.http))
                .await
                .unwrap();
            let status = r.status().as_u16();
            let body: Value = r.json().await.unwrap();
            match status {
                400 => Answer::Invalid(body["error"]["field"].as_str().unwrap().to_string()),
                other => Answer::Other(format!("{other} {body}")),
            }
        },
        datasets.list_datasets(pb::ListDatasetsRequest {
            page_size: 501,
            ..Default::default()
        }),
        invalid("page_size")
    );
    assert_eq!(checked, 15);
    // Nothing was stored by any of them: the dataset is still the only thing there.
    let runs: Value = reqwest::get(format!("{}/v1/clusterings", s.http))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(runs["clusterings"], json!([]));
    let jobs: Value = reqwest::get(format!("{}/v1/jobs", s.http))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(jobs["jobs"], json!([]));
    s.shutdown().await;
}
