//! Persistence behind a trait, so that the service core never names a database.
//!
//! [`Store`] is what the core needs; [`sqlite::SqliteStore`] implements it today. A PostgreSQL
//! implementation for replicated deployments would be a second file here (one implementation
//! per database is simpler than sqlx's `Any` driver; see stack-notes).
//!
//! Architecture invariant: every method is one transaction, so a failure leaves nothing
//! half-written.

pub mod sqlite;

use async_trait::async_trait;

use crate::model::{ClusteringRun, Dataset, DatasetMeta, Page, PageRequest};

/// Failure of the storage layer. Not the client's fault: it maps to 500/UNAVAILABLE.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("migration failed: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
}

#[async_trait]
pub trait Store: Send + Sync + 'static {
    /// Succeeds when the database answers and its schema is current.
    async fn ready(&self) -> Result<(), StoreError>;

    async fn insert_dataset(&self, dataset: &Dataset) -> Result<(), StoreError>;
    async fn get_dataset(&self, id: &str) -> Result<Option<Dataset>, StoreError>;
    async fn get_dataset_meta(&self, id: &str) -> Result<Option<DatasetMeta>, StoreError>;
    async fn list_datasets(&self, page: &PageRequest) -> Result<Page<DatasetMeta>, StoreError>;
    /// Deletes the dataset and its runs; false if there was none.
    async fn delete_dataset(&self, id: &str) -> Result<bool, StoreError>;

    async fn insert_run(&self, run: &ClusteringRun) -> Result<(), StoreError>;
    async fn get_run(&self, id: &str) -> Result<Option<ClusteringRun>, StoreError>;
    async fn list_runs(
        &self,
        dataset_id: Option<&str>,
        page: &PageRequest,
    ) -> Result<Page<ClusteringRun>, StoreError>;
}
