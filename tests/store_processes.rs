//! The stores across processes: an event written through one process's store wakes the
//! watchers of another's at once (PostgreSQL's NOTIFY; run by the PostgreSQL conformance test
//! of `store_conformance.rs`), and several processes claiming from one queue get each job
//! once, on SQLite and on PostgreSQL.

use crate::common;

use std::collections::HashSet;

use ursa::model::RunStatus;
use ursa::store::Store;

/// An event appended through one store (a worker's process) wakes the watchers of another
/// (an API replica's) at once, through PostgreSQL's NOTIFY; a progress write too.
pub(crate) async fn events_are_announced_to_other_processes(store: &dyn Store, url: &str) {
    let other = ursa::store::postgres::PgStore::open(url, 2).await.unwrap();
    let signal = other
        .job_events_signal()
        .expect("PostgreSQL announces events");
    store
        .insert_job(&common::queued_job(
            "announced",
            "trajectory",
            serde_json::json!({}),
        ))
        .await
        .unwrap();
    // Jobs the suite left queued are claimed first (oldest first): claim until ours.
    loop {
        let job = store.claim_job("w", 0, i64::MAX, 3).await.unwrap();
        if job.expect("the announced job is claimable").id == "announced" {
            break;
        }
    }
    // The other store's LISTEN starts in the background when it opens: log events until it
    // hears one; from then on, each write is heard.
    let mut tries = 0;
    while !heard(store, &signal, 0).await {
        tries += 1;
        assert!(tries < 10, "the other process never heard of an event");
    }
    for write in 1..5 {
        assert!(
            heard(store, &signal, write).await,
            "write {write} not heard"
        );
    }
    other.close().await;
}

/// Whether `signal` wakes within 2 s of a write to job `announced` (a log event for even
/// `write`, progress for odd).
async fn heard(store: &dyn Store, signal: &tokio::sync::Notify, write: u32) -> bool {
    let woken = signal.notified();
    tokio::pin!(woken);
    woken.as_mut().enable();
    if write.is_multiple_of(2) {
        let data = serde_json::json!({"i": write});
        assert!(store.job_log("announced", "w", &data).await.unwrap());
    } else {
        assert!(
            store
                .job_progress("announced", "w", 0.5, "half")
                .await
                .unwrap()
        );
    }
    tokio::time::timeout(std::time::Duration::from_secs(2), woken)
        .await
        .is_ok()
}

/// The child half of [`claims_by_several_processes`]: claims jobs from the store named by
/// `URSA_CLAIMER_STORE` until none is left, and prints the ids. Does nothing in a normal run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn claimer_child() {
    let Ok(url) = std::env::var("URSA_CLAIMER_STORE") else {
        return;
    };
    let owner = std::env::var("URSA_CLAIMER_NAME").unwrap();
    let location = ursa::store::Location::parse(Some(&url), std::path::Path::new(".")).unwrap();
    let store = ursa::store::open(&location).await.unwrap();
    let now = 5_000_000;
    while let Some(job) = store.claim_job(&owner, now, now + 60_000, 3).await.unwrap() {
        println!("CLAIMED {}", job.id);
    }
    store.close().await;
}

/// Several processes claim from one queue: every job is claimed once, by one of them.
async fn claims_by_several_processes(url: &str) {
    let location = ursa::store::Location::parse(Some(url), std::path::Path::new(".")).unwrap();
    let store = ursa::store::open(&location).await.unwrap();
    for i in 0..60 {
        store
            .insert_job(&common::queued_job(
                &format!("p{i:02}"),
                "features",
                serde_json::json!({}),
            ))
            .await
            .unwrap();
    }
    // The child's name in this binary's harness: its module path without the crate's name
    // (`store_processes::claimer_child` in the suite).
    let child_test = match module_path!().split_once("::") {
        Some((_, module)) => format!("{module}::claimer_child"),
        None => "claimer_child".to_string(),
    };
    let children: Vec<_> = (0..4)
        .map(|w| {
            std::process::Command::new(std::env::current_exe().unwrap())
                .args([
                    "--exact",
                    child_test.as_str(),
                    "--nocapture",
                    "--test-threads",
                    "1",
                ])
                .env("URSA_CLAIMER_STORE", url)
                .env("URSA_CLAIMER_NAME", format!("process-{w}"))
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut claimed = Vec::new();
    for child in children {
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "a claimer process failed");
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        // The child ran: a filter that names no test would pass with no claims.
        assert!(
            text.contains("1 passed"),
            "the claimer test did not run: {text}"
        );
        // The harness prints `test claimer_child ... ` before the test's own output, on
        // the same line.
        claimed.extend(
            text.lines()
                .filter_map(|l| l.split("CLAIMED ").nth(1))
                .map(|id| id.trim().to_string()),
        );
    }
    let distinct: HashSet<&String> = claimed.iter().collect();
    assert_eq!(claimed.len(), 60, "every job claimed: {claimed:?}");
    assert_eq!(distinct.len(), 60, "no job claimed twice");
    for i in 0..60 {
        let job = store.get_job(&format!("p{i:02}")).await.unwrap().unwrap();
        assert_eq!((job.status, job.attempts), (RunStatus::Running, 1));
    }
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_jobs_are_claimed_once_by_several_processes() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("ursa.db").display());
    claims_by_several_processes(&url).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_jobs_are_claimed_once_by_several_processes() {
    let dir = tempfile::tempdir().unwrap();
    let Some(url) = common::postgres_or_skip(dir.path()) else {
        return;
    };
    claims_by_several_processes(&url).await;
    common::drop_postgres_database(&url);
}
