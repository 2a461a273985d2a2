//! What an operator watches: Prometheus metrics (the `metrics` facade, rendered by
//! `metrics-exporter-prometheus` at `GET /metrics`) and the names they go by.
//!
//! One recorder per process, installed by the first server (tests start several in one
//! process; they share it). Counters and histograms are recorded where things happen (the
//! two faces' layers, the workers, feature extraction); gauges that are a state of the
//! store (jobs by status, pool connections) are read when `/metrics` is scraped.

use std::sync::OnceLock;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

pub const HTTP_REQUESTS: &str = "ursa_http_requests_total";
pub const HTTP_DURATION: &str = "ursa_http_request_duration_seconds";
pub const HTTP_RESPONSE_BYTES: &str = "ursa_http_response_bytes_total";
pub const GRPC_REQUESTS: &str = "ursa_grpc_requests_total";
pub const GRPC_DURATION: &str = "ursa_grpc_request_duration_seconds";
pub const JOBS: &str = "ursa_jobs";
pub const JOBS_ENDED: &str = "ursa_jobs_ended_total";
pub const JOB_DURATION: &str = "ursa_job_duration_seconds";
pub const JOB_QUEUE_WAIT: &str = "ursa_job_queue_wait_seconds";
pub const FEATURE_PICTURES: &str = "ursa_feature_pictures_total";
pub const FEATURE_SECONDS: &str = "ursa_feature_extraction_seconds";
pub const FEATURE_CACHE: &str = "ursa_feature_cache_lookups_total";
pub const POOL_CONNECTIONS: &str = "ursa_store_pool_connections";
pub const POOL_ACQUIRE: &str = "ursa_store_pool_acquire_seconds";
pub const POOL_WAIT: &str = "ursa_store_pool_wait_seconds";
pub const RESIDENT_MEMORY: &str = "process_resident_memory_bytes";
pub const VIRTUAL_MEMORY: &str = "process_virtual_memory_bytes";

/// Latency buckets of requests (seconds): sub-millisecond reads to half-minute deadlines.
const REQUEST_BUCKETS: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0, 30.0,
];
/// Buckets of jobs' durations and queue waits (seconds): a second to a few hours.
const JOB_BUCKETS: [f64; 12] = [
    0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0, 14400.0,
];

/// Buckets of the waits for a database connection (seconds): microseconds when a pool has
/// one idle, up to the pools' acquire timeout.
const POOL_WAIT_BUCKETS: [f64; 12] = [
    1e-5, 5e-5, 1e-4, 5e-4, 0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0,
];

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// The process's recorder, installed on first use. `None` when another recorder was
/// installed first (an embedding program's): then `/metrics` says so.
pub fn handle() -> Option<&'static PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Prefix("ursa_http_".into()), &REQUEST_BUCKETS)
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Prefix("ursa_grpc_".into()), &REQUEST_BUCKETS)
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Prefix("ursa_job_".into()), &JOB_BUCKETS)
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(FEATURE_SECONDS.into()), &JOB_BUCKETS)
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(POOL_WAIT.into()), &POOL_WAIT_BUCKETS)
                });
            match builder.and_then(|b| b.install_recorder()) {
                Ok(handle) => {
                    describe();
                    Some(handle)
                }
                Err(e) => {
                    tracing::warn!(error = %e, "no Prometheus recorder: /metrics will be empty");
                    None
                }
            }
        })
        .as_ref()
}

fn describe() {
    use ::metrics::{Unit, describe_counter, describe_gauge, describe_histogram};
    describe_counter!(
        HTTP_REQUESTS,
        "HTTP requests by method, route template and status code"
    );
    describe_histogram!(
        HTTP_DURATION,
        Unit::Seconds,
        "HTTP request latency by method and route"
    );
    describe_counter!(
        HTTP_RESPONSE_BYTES,
        Unit::Bytes,
        "HTTP response body bytes by route"
    );
    describe_counter!(
        GRPC_REQUESTS,
        "gRPC calls by service, method and gRPC status code"
    );
    describe_histogram!(
        GRPC_DURATION,
        Unit::Seconds,
        "gRPC call latency by service and method"
    );
    describe_gauge!(JOBS, "background jobs by kind and status, as stored");
    describe_counter!(
        JOBS_ENDED,
        "jobs this process ran to an end, by kind and final status"
    );
    describe_histogram!(
        JOB_DURATION,
        Unit::Seconds,
        "time from a job's claim to its end, by kind"
    );
    describe_histogram!(
        JOB_QUEUE_WAIT,
        Unit::Seconds,
        "time from a job's creation to its first claim, by kind"
    );
    describe_counter!(
        FEATURE_PICTURES,
        "pictures whose CNN features were extracted, by model"
    );
    describe_histogram!(
        FEATURE_SECONDS,
        Unit::Seconds,
        "time of each extraction batch, by model (pictures per second: rate of the pictures over rate of this histogram's sum)"
    );
    describe_counter!(FEATURE_CACHE, "feature cache lookups by result (hit, miss)");
    describe_gauge!(
        POOL_CONNECTIONS,
        "database pool connections by pool and state (idle, busy)"
    );
    describe_histogram!(
        POOL_WAIT,
        Unit::Seconds,
        "wait of each store call for a connection of its pool (and a transaction's BEGIN), by pool"
    );
    describe_gauge!(
        POOL_ACQUIRE,
        Unit::Seconds,
        "time to take a connection from each pool at the last scrape (1 when none came within a second)"
    );
    describe_gauge!(
        RESIDENT_MEMORY,
        Unit::Bytes,
        "resident set size of the process"
    );
    describe_gauge!(
        VIRTUAL_MEMORY,
        Unit::Bytes,
        "virtual memory size of the process"
    );
}

/// The process's memory from `/proc/self/status` (Linux; elsewhere nothing is reported).
/// Read by hand: two lines of one file (`VmRSS`, `VmSize`, in kB), where a process-metrics
/// crate would bring a platform layer for them.
pub fn record_process_memory() {
    let Ok(status) = std::fs::read_to_string("/proc/self/status") else {
        return;
    };
    let kb = |key: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|rest| {
                rest.trim()
                    .trim_end_matches("kB")
                    .trim()
                    .parse::<f64>()
                    .ok()
            })
    };
    if let Some(v) = kb("VmRSS:") {
        ::metrics::gauge!(RESIDENT_MEMORY).set(v * 1024.0);
    }
    if let Some(v) = kb("VmSize:") {
        ::metrics::gauge!(VIRTUAL_MEMORY).set(v * 1024.0);
    }
}

/// The text of `/metrics`.
pub fn render() -> String {
    match handle() {
        Some(h) => h.render(),
        None => "# no Prometheus recorder is installed in this process\n".into(),
    }
}
