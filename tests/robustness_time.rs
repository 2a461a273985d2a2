//! The findings of the attack on the running server (issue 16) about time, one test each: no
//! request, session, connection or job can hold the server hostage, and shutdown ends what
//! is open. The findings about sizes and stored data are in `robustness.rs`. Gaps of the
//! same kind found later have their test here too (an assignment's deadline).

use crate::common;
use crate::robustness::{blobs_csv, csv_dataset, get, job, now_ms, post, start_with};

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use ursa::model::RunStatus;
use ursa::store::sqlite::SqliteStore;
use ursa::store::{JobStore, Store};

/// Finding 2: a job that kills its process was claimed again on every restart, forever.
/// Lost attempts are marked in the job's history and capped.
#[tokio::test]
async fn a_poison_job_ends_failed_after_its_attempts_and_each_lost_attempt_is_visible() {
    let dir = tempfile::tempdir().unwrap();
    let store = SqliteStore::open(&dir.path().join("ursa.db"))
        .await
        .unwrap();
    store.insert_job(&job("poison")).await.unwrap();
    // Three processes claim it and die (their leases expire at once).
    for attempt in 1..=3 {
        let j = store
            .claim_job(&format!("dead-{attempt}"), now_ms(), now_ms() - 1, 3)
            .await
            .unwrap()
            .expect("claimed");
        assert_eq!(j.attempts, attempt);
    }
    assert!(
        store
            .claim_job("next", now_ms(), now_ms() + 10_000, 3)
            .await
            .unwrap()
            .is_none()
    );
    let j = store.get_job("poison").await.unwrap().unwrap();
    assert_eq!(j.status, RunStatus::Failed);
    assert!(j.error.unwrap().contains("gave up after 3 attempts"));
    let events = store.job_events("poison", 0, 100).await.unwrap();
    let lost: Vec<&Value> = events
        .iter()
        .filter(|e| e.data["previous_attempt"] == "lost")
        .map(|e| &e.data)
        .collect();
    // Attempts 2 and 3 say the one before was lost, and so does the final failure.
    assert_eq!(lost.len(), 3, "{events:?}");
    assert_eq!(lost[0]["attempt"], 2);
    assert_eq!(lost[2]["status"], "failed");
    // A clean hand-back does not count as an attempt.
    store.insert_job(&job("handed-back")).await.unwrap();
    for _ in 0..5 {
        let j = store
            .claim_job("w", now_ms(), now_ms() + 10_000, 3)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(j.attempts, 1);
        assert!(store.release_job(&j.id, "w").await.unwrap());
    }
    store.close().await;
}

/// Finding 12: a trajectory job re-run after a crash showed both attempts' iterations
/// interleaved (0, 1, 2, 0, 1, ...). Its view shows the current attempt's only.
#[tokio::test]
async fn a_resumed_trajectory_job_shows_only_its_current_attempt() {
    let c = common::core().await;
    let request =
        json!({"robot": "ur10", "task": {"kind": "positioning", "target_mm": [-800, -300, 300]}});
    let j = common::queued_job("t", "trajectory", request);
    c.store.insert_job(&j).await.unwrap();
    let iteration = |i: u32| {
        json!({"iteration": {"iteration": i, "distance_mm": 1.0 / (i + 1) as f64, "cost": 1.0,
            "eta": 1.0, "kl": 0.1, "epsilon": 1000.0, "samples": 40 * (i + 1), "accepted": true}})
    };
    c.store
        .claim_job("dies", now_ms(), now_ms() - 1, 3)
        .await
        .unwrap()
        .unwrap();
    for i in 0..3 {
        assert!(c.store.job_log("t", "dies", &iteration(i)).await.unwrap());
    }
    c.store
        .claim_job("resumes", now_ms(), now_ms() + 60_000, 3)
        .await
        .unwrap()
        .unwrap();
    for i in 0..2 {
        assert!(
            c.store
                .job_log("t", "resumes", &iteration(i))
                .await
                .unwrap()
        );
    }
    let view = c.ursa.get_trajectory_job("t").await.unwrap();
    let shown: Vec<usize> = view.iterations.iter().map(|e| e.iteration).collect();
    assert_eq!(shown, [0, 1], "{view:?}");
    assert_eq!(view.attempts, 2);
}

/// Finding 3: two long K-means requests held both compute slots past 40 s and only kill -9
/// freed the CPU. A synchronous request stops at its deadline and frees its slot.
#[tokio::test]
async fn long_synchronous_work_stops_at_its_deadline_and_frees_the_slot() {
    // 5 s: the long request takes about 55 s on this 2-core machine, the small one 40 ms
    // alone; with 1 s the small one missed its deadline while the other tests of this file
    // loaded the cores.
    let s = start_with(|c| c.request_deadline = Duration::from_secs(5)).await;
    let id = csv_dataset(&s.http, blobs_csv(20_000, 1)).await;
    let long = json!({"dataset_id": id, "algorithm": "kmeans", "k": 5000});
    let t = Instant::now();
    let url = format!("{}/v1/clusterings", s.http);
    let (a, b) = tokio::join!(post(&url, long.clone()), post(&url, long.clone()));
    for (code, err) in [a, b] {
        assert_eq!(code, 504, "{err}");
        assert_eq!(err["error"]["code"], "deadline_exceeded");
        assert!(err["error"]["message"].as_str().unwrap().contains("job"));
    }
    assert!(t.elapsed() < Duration::from_secs(15), "{:?}", t.elapsed());
    // Both slots are free again: a small clustering runs at once.
    let (code, run) = post(
        &format!("{}/v1/clusterings", s.http),
        json!({"dataset_id": id, "algorithm": "kmeans", "k": 3, "params": {"n_init": 1}}),
    )
    .await;
    assert_eq!(code, 201, "{run}");
    let (_, ready) = get(&format!("{}/readyz", s.http)).await;
    assert_eq!(ready["load"]["compute_busy"], 0, "{ready}");

    s.shutdown().await;

    // gRPC: the client's own deadline is the request's (the server's is a minute here).
    let s = start_with(|c| c.request_deadline = Duration::from_secs(60)).await;
    let id = csv_dataset(&s.http, blobs_csv(100_000, 1)).await;
    use ursa::grpc::pb::CreateClusteringRequest;
    use ursa::grpc::pb::clustering_service_client::ClusteringServiceClient;
    let mut client = ClusteringServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let mut request = tonic::Request::new(CreateClusteringRequest {
        dataset_id: id.clone(),
        algorithm: ursa::grpc::pb::ClusteringAlgorithm::Kmeans.into(),
        k: 1000,
        ..Default::default()
    });
    request.set_timeout(Duration::from_millis(500));
    let e = client.create_clustering(request).await.unwrap_err();
    assert!(
        matches!(
            e.code(),
            tonic::Code::DeadlineExceeded | tonic::Code::Cancelled
        ),
        "{e:?}"
    );
    // The server stopped the work too: its slot is free soon after.
    let mut freed = false;
    for _ in 0..30 {
        let (_, ready) = get(&format!("{}/readyz", s.http)).await;
        if ready["load"]["compute_busy"] == 0 {
            freed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(freed, "the clustering stopped at the client's deadline");
    s.shutdown().await;
}

/// A Drive session that sends its settings and then nothing.
async fn idle_drive(
    grpc: &str,
) -> Result<
    (
        tokio::sync::mpsc::Sender<ursa::grpc::pb::CellMessage>,
        tonic::Streaming<ursa::grpc::pb::DriveMessage>,
    ),
    tonic::Status,
> {
    use ursa::grpc::pb::trajectory_service_client::TrajectoryServiceClient;
    use ursa::grpc::pb::{CellMessage, cell_message};
    let mut client = TrajectoryServiceClient::connect(grpc.to_string())
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(CellMessage {
        message: Some(cell_message::Message::Start(Default::default())),
    })
    .await
    .unwrap();
    let response = client
        .drive(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?;
    Ok((tx, response.into_inner()))
}

/// Finding 4: 512 idle Drive sessions exhausted the blocking pool, after which uploads and
/// clusterings hung while /healthz said 200.
#[tokio::test]
async fn idle_drive_sessions_are_limited_timed_out_and_reported_by_readiness() {
    let s = start_with(|c| {
        c.max_drive_sessions = 4;
        c.drive_idle_timeout = Duration::from_secs(2);
    })
    .await;
    let mut sessions = Vec::new();
    for _ in 0..4 {
        sessions.push(idle_drive(&s.grpc).await.expect("admitted"));
    }
    let e = idle_drive(&s.grpc).await.expect_err("the fifth is refused");
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-drive-sessions"), "{e:?}");
    let (code, ready) = get(&format!("{}/readyz", s.http)).await;
    assert_eq!(code, 503, "{ready}");
    // Other work is not starved meanwhile.
    let id = csv_dataset(&s.http, blobs_csv(300, 2)).await;
    let (code, _) = post(
        &format!("{}/v1/clusterings", s.http),
        json!({"dataset_id": id, "algorithm": "agglomerative", "k": 3}),
    )
    .await;
    assert_eq!(code, 201);
    // The idle cells are dropped after the timeout: each stream ends with DEADLINE_EXCEEDED
    // saying why (a typed backend error, no longer INVALID_ARGUMENT on a field `cell`).
    for (_tx, mut stream) in sessions {
        let mut ended = None;
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            match tokio::time::timeout(Duration::from_secs(20), stream.message()).await {
                Ok(Ok(Some(_))) => continue,
                Ok(Ok(None)) => break,
                Ok(Err(status)) => {
                    ended = Some(status);
                    break;
                }
                Err(_) => break,
            }
        }
        let status = ended.expect("an idle session ends with an error");
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{status:?}");
        assert!(
            status.message().contains("--drive-idle-timeout"),
            "{status:?}"
        );
    }
    let mut ready_again = false;
    for _ in 0..50 {
        if get(&format!("{}/readyz", s.http)).await.0 == 200 {
            ready_again = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(ready_again);
    s.shutdown().await;
}

/// Finding 6: 100 slow-header clients and 3,000 idle connections were all still open after
/// 44 s. Headers must arrive within the client timeout, and connections are limited.
#[tokio::test]
async fn slow_and_idle_connections_are_closed_and_connections_are_limited() {
    let s = start_with(|c| {
        c.client_timeout = Duration::from_secs(1);
        c.max_connections = 8;
    })
    .await;
    let addr = s.addr();
    let closed_within = |mut conn: std::net::TcpStream, limit: Duration| {
        conn.set_read_timeout(Some(limit)).unwrap();
        let mut buf = [0u8; 256];
        let t = Instant::now();
        loop {
            match conn.read(&mut buf) {
                Ok(0) => return Some(t.elapsed()),
                Ok(_) => continue,
                Err(_) => return None,
            }
        }
    };
    let grpc_addr = s.grpc.trim_start_matches("http://").to_string();
    let (slow, idle, idle_grpc) = tokio::task::spawn_blocking({
        let (addr, grpc_addr) = (addr.clone(), grpc_addr.clone());
        move || {
            let mut slow = std::net::TcpStream::connect(&addr).unwrap();
            slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x").unwrap();
            let idle = std::net::TcpStream::connect(&addr).unwrap();
            let idle_grpc = std::net::TcpStream::connect(&grpc_addr).unwrap();
            (
                closed_within(slow, Duration::from_secs(10)),
                closed_within(idle, Duration::from_secs(10)),
                closed_within(idle_grpc, Duration::from_secs(10)),
            )
        }
    })
    .await
    .unwrap();
    assert!(slow.is_some(), "a slow-header client is disconnected");
    assert!(idle.is_some(), "an idle connection is closed");
    assert!(idle_grpc.is_some(), "a silent gRPC connection is closed");
    // Eight idle connections take every slot; the ninth is closed on arrival, on either
    // listener.
    for addr in [addr, grpc_addr] {
        let full = tokio::task::spawn_blocking(move || {
            let held: Vec<_> = (0..8)
                .map(|_| std::net::TcpStream::connect(&addr).unwrap())
                .collect();
            std::thread::sleep(Duration::from_millis(200));
            let extra = std::net::TcpStream::connect(&addr).unwrap();
            let closed = closed_within(extra, Duration::from_millis(900));
            drop(held);
            closed
        })
        .await
        .unwrap();
        assert!(
            full.is_some(),
            "a connection past the limit is closed at once"
        );
    }
    // Served normally again once they are gone.
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(get(&format!("{}/healthz", s.http)).await.0, 200);
    s.shutdown().await;
}

/// Finding 7: camera poses with a robot ran inverse kinematics on the async executor, so
/// /healthz waited behind them (4.2 s with 4 requests).
#[tokio::test]
async fn camera_poses_do_not_stall_other_requests() {
    let s = start_with(|_| {}).await;
    let candidates: Vec<Value> = (0..1000)
        .map(|i| json!({"theta_deg": (i % 36) as f64 * 10.0, "phi_deg": 5.0 + (i / 36) as f64 * 3.0}))
        .collect();
    let body = json!({
        "center_m": [0.6, 0.0, 0.2], "size_m": [0.1, 0.1, 0.1],
        "intrinsics": {"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480},
        "candidates": candidates, "robot": "iiwa14"
    });
    let url = format!("{}/v1/camera-poses", s.http);
    let poses = (0..4).map(|_| post(&url, body.clone()));
    let health = async {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let t = Instant::now();
        let code = get(&format!("{}/healthz", s.http)).await.0;
        (code, t.elapsed())
    };
    let (results, (code, waited)) = tokio::join!(futures::future::join_all(poses), health);
    assert!(results.iter().all(|(c, _)| *c == 200));
    assert_eq!(code, 200);
    // Liveness, not speed: far below the 4.2 s it waited behind them on the executor.
    assert!(waited < Duration::from_millis(1500), "{waited:?}");
    s.shutdown().await;
}

/// Finding 11: SIGTERM waited for an SSE watcher to go away (30 s). Watch streams end with a
/// final `shutdown` event.
#[tokio::test]
async fn shutdown_closes_event_streams_with_a_final_event() {
    // A long learning job: its watcher would wait for it to end.
    let s = start_with(|c| c.job_workers = 1).await;
    let (code, job) = post(
        &format!("{}/v1/trajectory-jobs", s.http),
        json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
               "samples": 2000, "max_iterations": 1000, "params": {"tolerance_mm": 1e-9, "horizon": 10}}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    let url = format!("{}/v1/jobs/{}/events", s.http, job["id"].as_str().unwrap());
    let watcher =
        tokio::spawn(async move { reqwest::get(url).await.unwrap().text().await.unwrap() });
    tokio::time::sleep(Duration::from_millis(500)).await;
    let took = s.shutdown().await;
    assert!(took < Duration::from_secs(10), "{took:?}");
    let text = tokio::time::timeout(Duration::from_secs(5), watcher)
        .await
        .expect("the stream ended")
        .unwrap();
    assert!(text.contains("event: shutdown"), "{text}");
}

/// An assignment is a synchronous request too (it had no deadline and no admission): one
/// that cannot fit the deadline is refused before any work, and one admitted stops at the
/// deadline; both say how to make it fit, since there is no assignment job to submit.
#[tokio::test]
async fn an_assignment_fits_the_deadline_or_is_refused_saying_how_to_fit() {
    // 1 ms. 10,000 newcomers against the 20,000 rows of a graph run are at least 3e9
    // operations: 34 ms at the optimistic rate of 2 cores, still over 1 ms below 64 cores.
    let s = start_with(|c| c.request_deadline = Duration::from_millis(1)).await;
    let id = csv_dataset(&s.http, blobs_csv(20_000, 1)).await;
    // The run comes from a job, which has no deadline.
    let (code, job) = post(
        &format!("{}/v1/jobs", s.http),
        json!({"kind": "clustering", "params": {"dataset_id": id, "algorithm": "gdl", "k": 3}}),
    )
    .await;
    assert_eq!(code, 202, "{job}");
    let url = format!("{}/v1/jobs/{}", s.http, job["id"].as_str().unwrap());
    let until = Instant::now() + Duration::from_secs(120);
    let done = loop {
        let (_, j) = get(&url).await;
        if j["status"] == "finished" {
            break j;
        }
        assert!(j["status"] != "failed" && Instant::now() < until, "{j}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let assign = format!(
        "{}/v1/clusterings/{}/assign",
        s.http,
        done["result"]["clustering_id"].as_str().unwrap()
    );
    let rows = |m: usize| -> Vec<[f64; 2]> {
        (0..m)
            .map(|i| [(i % 7) as f64 - 3.0, (i % 5) as f64 - 2.0])
            .collect()
    };
    let (code, e) = post(&assign, json!({ "rows": rows(10_000) })).await;
    // (Before, a 200 with 10,000 assignments, after seconds of work.)
    assert_eq!(
        (code, e["error"]["code"].as_str()),
        (413, Some("resource_exhausted")),
        "{}",
        e["error"]
    );
    let message = e["error"]["message"].as_str().unwrap();
    assert!(message.contains("deadline"), "{message}");
    assert!(message.contains("fewer newcomers"), "{message}");
    // 250 newcomers are 250 passes over the 20,000 rows (tens of milliseconds): refused on
    // up to 2 cores (1.01 ms at the optimistic rate), admitted on more and stopped at the
    // deadline; never answered late.
    let (code, e) = post(&assign, json!({ "rows": rows(250) })).await;
    assert!(code == 413 || code == 504, "{code} {}", e["error"]);
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("fewer newcomers"),
        "{}",
        e["error"]
    );
    let (_, ready) = get(&format!("{}/readyz", s.http)).await;
    assert_eq!(ready["load"]["compute_busy"], 0, "{ready}");
    s.shutdown().await;
}
