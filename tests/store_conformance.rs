//! The store conformance suite: what every implementation of `Store` and `JobStore` must do,
//! written once against `&dyn Store` and run for each implementation (SQLite and
//! PostgreSQL). Every method, the all-or-nothing writes, pagination, and job claims by many
//! workers at once in one process; `store_processes.rs` checks the stores across processes.

use crate::common;
use crate::store_processes::events_are_announced_to_other_processes;

use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;

use ursa::model::{ApiToken, Scope};
use ursa::model::{
    BinSummary, ClusteringRun, Dataset, DatasetMeta, ImageMetadata, ImageRecord, ImageSetMeta,
    JobKind, ObjectDecision, PageRequest, ResolvedParams, RunStatus, SortingSession,
    ViewScorerInfo, now_rfc3339,
};
use ursa::store::{JobFilter, RunFilter, Store};

fn page(limit: usize) -> PageRequest {
    PageRequest { limit, after: None }
}

fn dataset(id: &str, n: usize) -> Dataset {
    Dataset {
        meta: DatasetMeta {
            id: id.into(),
            name: format!("set {id}"),
            n_items: n,
            n_features: 2,
            feature_names: vec!["x".into(), "y".into()],
            has_labels: true,
            created_at: now_rfc3339(),
        },
        features: (0..2 * n).map(|v| v as f64 * 0.5).collect(),
        labels: Some((0..n).map(|i| format!("c{}", i % 2)).collect()),
        object_ids: None,
    }
}

fn run(id: &str, dataset_id: Option<&str>, image_set_id: Option<&str>) -> ClusteringRun {
    ClusteringRun {
        id: id.into(),
        dataset_id: dataset_id.map(str::to_string),
        image_set_id: image_set_id.map(str::to_string),
        features: None,
        algorithm: "kmeans".into(),
        k: 2,
        status: RunStatus::Finished,
        params: ResolvedParams {
            seed: Some(7),
            ..Default::default()
        },
        assignments: vec![0, 1, 0, 1],
        metrics: None,
        weights: Some(vec![0.5, 0.5]),
        centroids: Some(vec![vec![0.0, 1.0], vec![2.0, 3.0]]),
        inertia: Some(1.5),
        n_iter: Some(3),
        merging: None,
        learned: None,
        timings_ms: BTreeMap::from([("total".to_string(), 1.0)]),
        created_at: now_rfc3339(),
    }
}

fn image(id: &str, set: &str, sha: &str) -> ImageRecord {
    ImageRecord {
        id: id.into(),
        image_set_id: set.into(),
        position: 0,
        file_name: format!("{id}.png"),
        sha256: sha.into(),
        format: "png".into(),
        width: 4,
        height: 3,
        bytes: 100,
        metadata: ImageMetadata {
            object_id: Some(format!("o-{id}")),
            label: Some("cup".into()),
            sample_id: Some(7),
            camera: Some("left".into()),
            kind: Some("robot-free".into()),
            ..Default::default()
        },
    }
}

fn at(position: usize, image: ImageRecord) -> ImageRecord {
    ImageRecord { position, ..image }
}

/// Every check of the suite, on one empty store.
pub async fn conformance(store: Arc<dyn Store>) {
    store.ready().await.unwrap();
    datasets_and_runs(store.as_ref()).await;
    image_sets(store.as_ref()).await;
    sessions_scorers_and_features(store.as_ref()).await;
    job_life_cycle(store.as_ref()).await;
    concurrent_claims(store.clone()).await;
    job_counts(store.as_ref()).await;
    tokens(store.as_ref()).await;
    // Every pool of an idle store gives a connection at once.
    let pools = store.pool_state().await;
    assert!(!pools.is_empty());
    for p in pools {
        assert!(p.open >= p.idle, "{p:?}");
        assert!(p.acquire_seconds.is_some_and(|s| s < 1.0), "{p:?}");
    }
}

/// The jobs by kind and status (the metrics' gauge) agree with the listings.
async fn job_counts(store: &dyn Store) {
    let counts = store.count_jobs().await.unwrap();
    let all = store
        .list_jobs(&JobFilter::default(), &page(1000))
        .await
        .unwrap()
        .items;
    assert_eq!(counts.iter().map(|c| c.2).sum::<u64>(), all.len() as u64);
    for (kind, status, n) in counts {
        let listed = all
            .iter()
            .filter(|j| j.kind == kind && j.status == status)
            .count();
        assert_eq!(n, listed as u64, "{kind:?} {status:?}");
        assert!(n > 0, "combinations without jobs are left out");
    }
}

/// Tokens: the hash is stored beside the public part, listing shows no hash, ids are
/// unique, revoking removes.
async fn tokens(store: &dyn Store) {
    assert!(!store.has_tokens().await.unwrap());
    let token = |id: &str, scope| ApiToken {
        id: id.into(),
        name: format!("holder {id}"),
        scope,
        created_at: now_rfc3339(),
    };
    store
        .insert_token(&token("t1", Scope::Read), "aa11")
        .await
        .unwrap();
    store
        .insert_token(&token("t2", Scope::Admin), "bb22")
        .await
        .unwrap();
    assert!(
        store
            .insert_token(&token("t1", Scope::Write), "cc33")
            .await
            .is_err()
    );
    assert!(store.has_tokens().await.unwrap());
    let (t, hash) = store.get_token("t2").await.unwrap().unwrap();
    assert_eq!((t.scope, hash.as_str()), (Scope::Admin, "bb22"));
    assert!(store.get_token("none").await.unwrap().is_none());
    let listed = store.list_tokens().await.unwrap();
    assert_eq!(
        listed.iter().map(|t| t.id.as_str()).collect::<Vec<_>>(),
        ["t1", "t2"],
        "oldest first"
    );
    assert!(store.delete_token("t1").await.unwrap());
    assert!(!store.delete_token("t1").await.unwrap());
    assert!(store.delete_token("t2").await.unwrap());
    assert!(!store.has_tokens().await.unwrap());
}

async fn datasets_and_runs(store: &dyn Store) {
    let first = dataset("d0", 4);
    store.insert_dataset(&first).await.unwrap();
    for i in 1..5 {
        store
            .insert_dataset(&dataset(&format!("d{i}"), 4))
            .await
            .unwrap();
    }
    // A second insert of the same id fails and leaves the first as it was.
    let mut clash = dataset("d0", 9);
    clash.meta.name = "clash".into();
    assert!(store.insert_dataset(&clash).await.is_err());
    assert_eq!(store.get_dataset("d0").await.unwrap(), Some(first));
    let meta = store.get_dataset_meta("d1").await.unwrap().unwrap();
    assert_eq!((meta.n_items, meta.n_features), (4, 2));
    assert!(store.get_dataset("none").await.unwrap().is_none());
    assert!(store.get_dataset_meta("none").await.unwrap().is_none());
    // Pages: newest first, every item once, a token while more remain.
    let mut seen = Vec::new();
    let mut request = page(2);
    loop {
        let p = store.list_datasets(&request).await.unwrap();
        seen.extend(p.items.iter().map(|d| d.id.clone()));
        match p.next_page_token {
            Some(t) => request.after = Some(t.parse().unwrap()),
            None => break,
        }
    }
    assert_eq!(seen, ["d4", "d3", "d2", "d1", "d0"]);

    let r1 = run("r1", Some("d1"), None);
    store.insert_run(&r1).await.unwrap();
    store
        .insert_run(&run("r2", Some("d2"), None))
        .await
        .unwrap();
    // A run must name something that exists.
    assert!(
        store
            .insert_run(&run("r3", None, Some("s-x")))
            .await
            .is_err()
    );
    assert_eq!(store.get_run("r1").await.unwrap(), Some(r1));
    let of = |dataset_id: Option<&str>, image_set_id: Option<&str>| RunFilter {
        dataset_id: dataset_id.map(str::to_string),
        image_set_id: image_set_id.map(str::to_string),
    };
    let ids =
        |p: ursa::model::Page<ClusteringRun>| p.items.into_iter().map(|r| r.id).collect::<Vec<_>>();
    assert_eq!(
        ids(store
            .list_runs(&of(Some("d2"), None), &page(10))
            .await
            .unwrap()),
        ["r2"]
    );
    assert_eq!(
        ids(store.list_runs(&of(None, None), &page(10)).await.unwrap()),
        ["r2", "r1"]
    );
    // Deleting a dataset deletes its runs with it.
    assert!(store.delete_dataset("d1").await.unwrap());
    assert!(!store.delete_dataset("d1").await.unwrap());
    assert!(store.get_run("r1").await.unwrap().is_none());
    assert!(store.get_run("r2").await.unwrap().is_some());
}

async fn image_sets(store: &dyn Store) {
    let set = |id: &str, n: usize| ImageSetMeta {
        id: id.into(),
        name: format!("pictures {id}"),
        n_images: n,
        created_at: now_rfc3339(),
    };
    store
        .insert_image_set(
            &set("s1", 2),
            &[image("a", "s1", "h1"), at(1, image("b", "s1", "h2"))],
        )
        .await
        .unwrap();
    // All or nothing: a set whose second picture clashes with an existing id is not stored,
    // and neither is its first picture.
    let e = store
        .insert_image_set(
            &set("s2", 2),
            &[image("c", "s2", "h3"), at(1, image("a", "s2", "h1"))],
        )
        .await;
    assert!(e.is_err());
    assert!(store.get_image_set("s2").await.unwrap().is_none());
    assert!(store.get_image("c").await.unwrap().is_none());
    // Appending continues the positions and the count.
    assert_eq!(
        store
            .append_images("s1", &[image("d", "s1", "h1")])
            .await
            .unwrap(),
        Some(3)
    );
    assert_eq!(store.append_images("none", &[]).await.unwrap(), None);
    let e = store
        .append_images(
            "s1",
            &[image("e", "s1", "h4"), at(1, image("b", "s1", "h2"))],
        )
        .await;
    assert!(e.is_err(), "a clashing append fails whole");
    assert!(store.get_image("e").await.unwrap().is_none());
    let images = store.list_images("s1").await.unwrap();
    let order: Vec<(&str, usize)> = images.iter().map(|i| (i.id.as_str(), i.position)).collect();
    assert_eq!(order, [("a", 0), ("b", 1), ("d", 2)]);
    assert_eq!(images[1].metadata.object_id.as_deref(), Some("o-b"));
    // A page of the set from a position on, and its distinct objects.
    let range = store.list_images_range("s1", 1, 5).await.unwrap();
    let order: Vec<&str> = range.iter().map(|i| i.id.as_str()).collect();
    assert_eq!(order, ["b", "d"]);
    let first = store.list_images_range("s1", 0, 1).await.unwrap();
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].id, "a");
    assert!(
        store
            .list_images_range("s1", 3, 5)
            .await
            .unwrap()
            .is_empty()
    );
    let distinct: std::collections::BTreeSet<Option<String>> = images
        .iter()
        .map(|i| i.metadata.object_id.clone())
        .filter(Option::is_some)
        .collect();
    assert_eq!(
        store.count_objects("s1").await.unwrap(),
        distinct.len() as u64
    );
    assert_eq!(store.count_objects("none").await.unwrap(), 0);
    assert_eq!(
        store.get_image_set("s1").await.unwrap().unwrap().n_images,
        3
    );
    assert_eq!(store.get_image("b").await.unwrap().unwrap().sha256, "h2");
    store
        .insert_run(&run("r3", None, Some("s1")))
        .await
        .unwrap();
    let of_s1 = store
        .list_runs(
            &RunFilter {
                dataset_id: None,
                image_set_id: Some("s1".into()),
            },
            &page(10),
        )
        .await
        .unwrap();
    assert_eq!(of_s1.items.len(), 1);
    assert_eq!(of_s1.items[0].id, "r3");
    store.insert_image_set(&set("s3", 0), &[]).await.unwrap();
    let listed = store.list_image_sets(&page(10)).await.unwrap();
    let names: Vec<&str> = listed.items.iter().map(|s| s.id.as_str()).collect();
    assert_eq!(names, ["s3", "s1"]);
    assert!(store.delete_image_set("s3").await.unwrap());
    assert!(!store.delete_image_set("s3").await.unwrap());
}

async fn sessions_scorers_and_features(store: &dyn Store) {
    let session = |id: &str, set: &str| SortingSession {
        id: id.into(),
        image_set_id: set.into(),
        method: "mvec-pictures".into(),
        n_bins: 2,
        params: ResolvedParams::default(),
        objects: vec![ObjectDecision {
            object_id: "o-a".into(),
            bin: 1,
            confidence: 0.5,
            ambiguous: false,
            n_pictures: 2,
            label: Some("cup".into()),
        }],
        bins: vec![BinSummary {
            bin: 1,
            medoid_image_id: "a".into(),
            object_ids: vec!["o-a".into()],
            majority_label: Some("mug".into()),
        }],
        metrics: None,
        features: vec![],
        partitions: 3,
        timings_ms: BTreeMap::new(),
        created_at: now_rfc3339(),
        clustering_id: None,
    };
    let p1 = session("p1", "s1");
    store.insert_sorting_session(&p1).await.unwrap();
    assert!(
        store
            .insert_sorting_session(&session("p2", "s9"))
            .await
            .is_err(),
        "a session of a set that does not exist"
    );
    store
        .insert_sorting_session(&session("p2", "s1"))
        .await
        .unwrap();
    assert_eq!(store.get_sorting_session("p1").await.unwrap(), Some(p1));
    assert!(store.get_sorting_session("none").await.unwrap().is_none());
    let of_s1 = store
        .list_sorting_sessions(Some("s1"), &page(10))
        .await
        .unwrap();
    assert_eq!(of_s1.items.len(), 2);
    assert_eq!(of_s1.items[0].objects[0].bin, 1);
    assert!(
        store
            .list_sorting_sessions(Some("s9"), &page(10))
            .await
            .unwrap()
            .items
            .is_empty()
    );
    assert_eq!(
        store
            .list_sorting_sessions(None, &page(10))
            .await
            .unwrap()
            .items
            .len(),
        2
    );

    let info = |kind: &str| ViewScorerInfo {
        name: "scorer".into(),
        kind: kind.into(),
        model: "m".into(),
        summary: serde_json::json!({"folds": 3}),
        created_at: now_rfc3339(),
    };
    store
        .put_view_scorer(&info("knn"), "{\"k\": 1}")
        .await
        .unwrap();
    // The same name replaces.
    store
        .put_view_scorer(&info("mlp"), "{\"w\": 2}")
        .await
        .unwrap();
    let (got, model) = store.get_view_scorer("scorer").await.unwrap().unwrap();
    assert_eq!((got.kind.as_str(), model.as_str()), ("mlp", "{\"w\": 2}"));
    assert_eq!(got.summary["folds"], 3);
    assert_eq!(
        store
            .get_view_scorer_info("scorer")
            .await
            .unwrap()
            .unwrap()
            .kind,
        "mlp"
    );
    assert!(store.get_view_scorer("none").await.unwrap().is_none());
    assert_eq!(store.list_view_scorers().await.unwrap().len(), 1);

    let features = vec![
        ("h1".to_string(), vec![1.0f32, 2.0]),
        ("h2".to_string(), vec![3.0f32, f32::MIN_POSITIVE]),
    ];
    store.cache_features("model@abc", &features).await.unwrap();
    let asked = ["h1".to_string(), "h2".to_string(), "h3".to_string()];
    let got = store.cached_features("model@abc", &asked).await.unwrap();
    assert_eq!(got.len(), 2);
    assert_eq!(got["h2"], vec![3.0f32, f32::MIN_POSITIVE], "bit-exact");
    // Keys do not mix: another model key sees nothing.
    assert!(
        store
            .cached_features("model@def", &asked)
            .await
            .unwrap()
            .is_empty()
    );
}

async fn job_life_cycle(store: &dyn Store) {
    let params = serde_json::json!({"dataset_id": "d2", "algorithm": "kmeans", "k": 2});
    store
        .insert_job(&common::queued_job("j1", "clustering", params.clone()))
        .await
        .unwrap();
    store
        .insert_job(&common::queued_job("j2", "features", serde_json::json!({})))
        .await
        .unwrap();
    assert!(
        store
            .insert_job(&common::queued_job("j1", "clustering", params.clone()))
            .await
            .is_err()
    );
    // Checkpoints belong to a job; the last write of a key wins.
    assert!(
        store
            .save_checkpoint("none", "chunk/0", "[1]")
            .await
            .is_err()
    );
    store.save_checkpoint("j1", "chunk/0", "[1]").await.unwrap();
    store.save_checkpoint("j1", "chunk/0", "[2]").await.unwrap();
    assert_eq!(
        store
            .load_checkpoint("j1", "chunk/0")
            .await
            .unwrap()
            .as_deref(),
        Some("[2]")
    );
    assert!(
        store
            .load_checkpoint("j1", "chunk/1")
            .await
            .unwrap()
            .is_none()
    );
    let filter = |status: Option<RunStatus>, kind: Option<JobKind>| JobFilter { status, kind };
    let listed = store
        .list_jobs(&filter(None, Some(JobKind::Features)), &page(10))
        .await
        .unwrap();
    assert_eq!(listed.items.len(), 1);
    assert_eq!(listed.items[0].id, "j2");

    // Claims take the oldest queued job; a held job is not claimed again before its lease
    // runs out.
    let now = 1_000_000;
    let j = store
        .claim_job("w1", now, now + 10_000, 3)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        (j.id.as_str(), j.attempts, j.status),
        ("j1", 1, RunStatus::Running)
    );
    let other = store
        .claim_job("w2", now, now + 10_000, 3)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(other.id, "j2");
    assert!(
        store
            .claim_job("w3", now, now + 10_000, 3)
            .await
            .unwrap()
            .is_none()
    );
    // Only the holder writes progress, logs, and the end.
    assert!(store.job_progress("j1", "w1", 0.5, "half").await.unwrap());
    assert!(
        !store
            .job_progress("j1", "w2", 0.9, "not mine")
            .await
            .unwrap()
    );
    assert!(
        store
            .job_log("j1", "w1", &serde_json::json!({"message": "hi"}))
            .await
            .unwrap()
    );
    let lease = store.renew_lease("j1", "w1", now + 20_000).await.unwrap();
    assert!(lease.held && !lease.cancel_requested);
    assert!(
        !store
            .renew_lease("j1", "w2", now + 20_000)
            .await
            .unwrap()
            .held
    );
    // Cancellation of a running job flags it for its worker.
    let flagged = store.request_cancel("j1").await.unwrap().unwrap();
    assert!(flagged.cancel_requested);
    assert!(
        store
            .renew_lease("j1", "w1", now + 20_000)
            .await
            .unwrap()
            .cancel_requested
    );
    assert!(store.request_cancel("none").await.unwrap().is_none());
    let result = serde_json::json!({"clustering_id": "r2"});
    assert!(
        !store
            .finish_job("j1", "w2", RunStatus::Finished, Some(&result), None)
            .await
            .unwrap()
    );
    assert!(
        store
            .finish_job("j1", "w1", RunStatus::Finished, Some(&result), None)
            .await
            .unwrap()
    );
    let done = store.get_job("j1").await.unwrap().unwrap();
    assert_eq!(
        (done.status, done.result),
        (RunStatus::Finished, Some(result))
    );
    assert!(done.finished_at.is_some());
    // The event log: every state change in order, seq strictly increasing, resumable.
    let events = store.job_events("j1", 0, 100).await.unwrap();
    let kinds: Vec<&str> = events.iter().map(|e| e.kind.as_str()).collect();
    assert_eq!(kinds.first(), Some(&"status"));
    assert!(kinds.contains(&"progress") && kinds.contains(&"log"));
    assert_eq!(events.last().unwrap().data["status"], "finished");
    assert!(events.windows(2).all(|w| w[0].seq < w[1].seq));
    let after = store.job_events("j1", events[1].seq, 100).await.unwrap();
    assert_eq!(after.len(), events.len() - 2);
    assert_eq!(store.job_events("j1", 0, 2).await.unwrap().len(), 2);

    // A released job (its worker shut down) goes back to the queue; the hand-back does not
    // count as an attempt.
    assert!(store.release_job("j2", "w2").await.unwrap());
    let again = store
        .claim_job("w4", now, now + 10, 3)
        .await
        .unwrap()
        .unwrap();
    assert_eq!((again.id.as_str(), again.attempts), ("j2", 1));
    // A lease that ran out lets another worker take the job over, saying the attempt was
    // lost; once `max_attempts` attempts were lost the job fails instead.
    for (attempt, at) in [(2, now + 100), (3, now + 200)] {
        let taken = store
            .claim_job("w5", at, at + 10, 3)
            .await
            .unwrap()
            .unwrap();
        assert_eq!((taken.id.as_str(), taken.attempts), ("j2", attempt));
        let events = store.job_events("j2", 0, 100).await.unwrap();
        assert_eq!(events.last().unwrap().data["previous_attempt"], "lost");
    }
    assert!(
        store
            .claim_job("w6", now + 300, now + 310, 3)
            .await
            .unwrap()
            .is_none()
    );
    let failed = store.get_job("j2").await.unwrap().unwrap();
    assert_eq!(failed.status, RunStatus::Failed, "{failed:?}");
    assert!(failed.error.unwrap().contains("3 attempts"));
    // A queued job is cancelled at once.
    store
        .insert_job(&common::queued_job("j3", "features", serde_json::json!({})))
        .await
        .unwrap();
    let cancelled = store.request_cancel("j3").await.unwrap().unwrap();
    assert_eq!(cancelled.status, RunStatus::Cancelled);
    let finished = store
        .list_jobs(&filter(Some(RunStatus::Finished), None), &page(10))
        .await
        .unwrap();
    assert_eq!(finished.items.len(), 1);
}

async fn concurrent_claims(store: Arc<dyn Store>) {
    for i in 0..40 {
        store
            .insert_job(&common::queued_job(
                &format!("c{i:02}"),
                "features",
                serde_json::json!({}),
            ))
            .await
            .unwrap();
    }
    let now = 5_000_000;
    let workers: Vec<_> = (0..8)
        .map(|w| {
            let store = store.clone();
            tokio::spawn(async move {
                let mut mine = Vec::new();
                while let Some(job) = store
                    .claim_job(&format!("w{w}"), now, now + 60_000, 3)
                    .await
                    .unwrap()
                {
                    mine.push(job.id);
                }
                mine
            })
        })
        .collect();
    let mut claimed = Vec::new();
    for w in workers {
        claimed.extend(w.await.unwrap());
    }
    let distinct: HashSet<&String> = claimed.iter().collect();
    assert_eq!(claimed.len(), 40, "every job claimed");
    assert_eq!(distinct.len(), 40, "no job claimed twice");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_sqlite_store_conforms() {
    let dir = tempfile::tempdir().unwrap();
    let store = ursa::store::sqlite::SqliteStore::open(&dir.path().join("ursa.db"))
        .await
        .unwrap();
    conformance(Arc::new(store)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_postgres_store_conforms() {
    let dir = tempfile::tempdir().unwrap();
    let Some(url) = common::postgres_or_skip(dir.path()) else {
        return;
    };
    let store: Arc<dyn Store> = Arc::new(
        ursa::store::postgres::PgStore::open(&url, 16)
            .await
            .unwrap(),
    );
    conformance(store.clone()).await;
    events_are_announced_to_other_processes(store.as_ref(), &url).await;
    store.close().await;
    common::drop_postgres_database(&url);
}
