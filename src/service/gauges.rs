//! The gauges of `/metrics` that are a state rather than an event: jobs by kind and status
//! (as stored, so every replica over one database reports the same), the store's pool
//! connections, the process's memory. Read when the metrics are scraped.

use super::Ursa;
use crate::model::{JobKind, RunStatus};
use crate::telemetry::{JOBS, POOL_ACQUIRE, POOL_CONNECTIONS, record_process_memory};

impl Ursa {
    /// Sets the state gauges; a store that does not answer leaves the jobs' as they were.
    pub async fn record_gauges(&self) {
        match self.store.count_jobs().await {
            Ok(counts) => {
                // Every combination, so that a count that fell to zero reads 0.
                for kind in JobKind::ALL {
                    for status in RunStatus::ALL {
                        let n = counts
                            .iter()
                            .find(|(k, s, _)| *k == kind && *s == status)
                            .map_or(0, |c| c.2);
                        ::metrics::gauge!(JOBS, "kind" => kind.as_str(), "status" => status.as_str())
                            .set(n as f64);
                    }
                }
            }
            Err(e) => tracing::warn!(error = %e, "cannot count jobs for the metrics"),
        }
        for p in self.store.pool_state().await {
            let pool = p.pool;
            ::metrics::gauge!(POOL_CONNECTIONS, "pool" => pool, "state" => "idle")
                .set(p.idle as f64);
            ::metrics::gauge!(POOL_CONNECTIONS, "pool" => pool, "state" => "busy")
                .set(p.open.saturating_sub(p.idle) as f64);
            // A pool that gave no connection within a second reads 1 (s): saturated.
            ::metrics::gauge!(POOL_ACQUIRE, "pool" => pool).set(p.acquire_seconds.unwrap_or(1.0));
        }
        record_process_memory();
    }
}
