//! The service core: every operation of the API, once. The HTTP and gRPC handlers convert
//! their wire types, call a method of [`Ursa`], and convert the result back; no rule lives
//! in a handler.
//!
//! CPU-heavy work (the clustering itself) runs on the blocking pool, never on the async
//! executor, so that a long clustering does not stall other requests.

pub mod clusterings;
pub mod datasets;
pub mod error;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use ndarray::ArrayView2;

pub use clusterings::{ClusterParams, ClusterRequest};
pub use datasets::{DatasetLimits, NewDataset, parse_csv};
pub use error::UrsaError;

use crate::cluster::spec::cluster;
use crate::metrics::{self, Scores};
use crate::model::{
    ClusteringRun, Dataset, DatasetMeta, Page, PageRequest, RunStatus, new_id, now_rfc3339,
};
use crate::store::Store;

/// Default and largest page sizes of listings.
pub const DEFAULT_PAGE_SIZE: usize = 50;
pub const MAX_PAGE_SIZE: usize = 500;

/// The core, cheap to clone: transports hold one each.
#[derive(Clone)]
pub struct Ursa {
    store: Arc<dyn Store>,
    limits: DatasetLimits,
    /// Clusterings running at once. Each one already uses every core (rayon), so more would
    /// only add memory (a copy of the data and a distance matrix each), not throughput.
    compute: Arc<tokio::sync::Semaphore>,
}

/// Builds a [`PageRequest`] from the optional size and token of a listing request.
pub fn page_request(limit: Option<usize>, token: Option<&str>) -> Result<PageRequest, UrsaError> {
    let limit = match limit {
        None | Some(0) => DEFAULT_PAGE_SIZE,
        Some(l) if l > MAX_PAGE_SIZE => {
            return Err(UrsaError::invalid(
                "limit",
                format!("must be at most {MAX_PAGE_SIZE}"),
            ));
        }
        Some(l) => l,
    };
    let after = match token.filter(|t| !t.is_empty()) {
        None => None,
        Some(t) => Some(t.parse::<i64>().map_err(|_| {
            UrsaError::invalid("page_token", "is not a token from a previous page")
        })?),
    };
    Ok(PageRequest { limit, after })
}

fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

impl Ursa {
    /// A core over `store`; at most `max_concurrent_jobs` clusterings compute at once.
    pub fn new(store: Arc<dyn Store>, limits: DatasetLimits, max_concurrent_jobs: usize) -> Ursa {
        let compute = Arc::new(tokio::sync::Semaphore::new(max_concurrent_jobs.max(1)));
        Ursa {
            store,
            limits,
            compute,
        }
    }

    pub async fn ready(&self) -> Result<(), UrsaError> {
        self.store
            .ready()
            .await
            .map_err(|e| UrsaError::Unavailable(e.to_string()))
    }

    pub async fn create_dataset(&self, upload: NewDataset) -> Result<DatasetMeta, UrsaError> {
        let dataset = upload.validate(self.limits)?;
        self.store.insert_dataset(&dataset).await?;
        tracing::info!(id = %dataset.meta.id, n_items = dataset.meta.n_items, n_features = dataset.meta.n_features, "dataset created");
        Ok(dataset.meta)
    }

    pub async fn get_dataset(&self, id: &str) -> Result<Dataset, UrsaError> {
        self.store
            .get_dataset(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("dataset", id))
    }

    pub async fn get_dataset_meta(&self, id: &str) -> Result<DatasetMeta, UrsaError> {
        self.store
            .get_dataset_meta(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("dataset", id))
    }

    pub async fn list_datasets(&self, page: PageRequest) -> Result<Page<DatasetMeta>, UrsaError> {
        Ok(self.store.list_datasets(&page).await?)
    }

    pub async fn delete_dataset(&self, id: &str) -> Result<(), UrsaError> {
        if self.store.delete_dataset(id).await? {
            Ok(())
        } else {
            Err(UrsaError::not_found("dataset", id))
        }
    }

    /// Clusters a stored dataset, persists the run and returns it.
    pub async fn create_clustering(
        &self,
        request: ClusterRequest,
    ) -> Result<ClusteringRun, UrsaError> {
        let started = Instant::now();
        request.check_shape()?;
        let dataset = self.get_dataset(&request.dataset_id).await?;
        let (algorithm, params) = request.resolve(dataset.meta.n_items)?;
        let load_ms = elapsed_ms(started);
        let _permit = self
            .compute
            .acquire()
            .await
            .map_err(|_| UrsaError::Unavailable("shutting down".into()))?;

        let (outcome, cluster_ms, scores, metrics_ms) = tokio::task::spawn_blocking(move || {
            let t = Instant::now();
            let (n, d) = (dataset.meta.n_items, dataset.meta.n_features);
            let data =
                ArrayView2::from_shape((n, d), &dataset.features).expect("store checked the shape");
            let outcome = cluster(&algorithm, data)?;
            let cluster_ms = elapsed_ms(t);
            let t = Instant::now();
            let scores = dataset
                .labels
                .as_ref()
                .map(|l| Scores::compute(&metrics::encode(l), &outcome.labels));
            Ok::<_, UrsaError>((outcome, cluster_ms, scores, elapsed_ms(t)))
        })
        .await
        .map_err(|e| UrsaError::Internal(format!("clustering task failed: {e}")))??;

        let timings_ms = BTreeMap::from([
            ("load".to_string(), load_ms),
            ("cluster".to_string(), cluster_ms),
            ("metrics".to_string(), metrics_ms),
            ("total".to_string(), elapsed_ms(started)),
        ]);
        let run = ClusteringRun {
            id: new_id(),
            dataset_id: request.dataset_id,
            algorithm: request.algorithm,
            k: request.k as usize,
            status: RunStatus::Finished,
            params,
            assignments: outcome.labels,
            metrics: scores,
            weights: outcome.weights.map(|w| w.to_vec()),
            centroids: outcome
                .centroids
                .map(|c| c.rows().into_iter().map(|r| r.to_vec()).collect()),
            inertia: outcome.inertia,
            n_iter: outcome.n_iter,
            timings_ms,
            created_at: now_rfc3339(),
        };
        self.store.insert_run(&run).await?;
        tracing::info!(id = %run.id, algorithm = %run.algorithm, k = run.k, ms = run.timings_ms["total"], "clustering finished");
        Ok(run)
    }

    pub async fn get_clustering(&self, id: &str) -> Result<ClusteringRun, UrsaError> {
        self.store
            .get_run(id)
            .await?
            .ok_or_else(|| UrsaError::not_found("clustering", id))
    }

    pub async fn list_clusterings(
        &self,
        dataset_id: Option<&str>,
        page: PageRequest,
    ) -> Result<Page<ClusteringRun>, UrsaError> {
        Ok(self.store.list_runs(dataset_id, &page).await?)
    }
}
