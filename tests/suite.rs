//! Every integration test but the metrics one (`observability.rs`, a binary of its own):
//! each file of `tests/` is a module here, so they compile and link as one binary. Run one
//! file's tests with a filter: `cargo test --release --test suite sorting::`.
//! A file added to `tests/` must be added here (the architecture test checks it).

#[path = "common/mod.rs"]
mod common;

#[path = "architecture.rs"]
mod architecture;

#[path = "auth.rs"]
mod auth;

#[path = "blob_stores.rs"]
mod blob_stores;

#[path = "browser.rs"]
mod browser;

#[path = "cli.rs"]
mod cli;

#[path = "deep_clustering.rs"]
mod deep_clustering;

#[path = "deploy.rs"]
mod deploy;

#[path = "graph_clustering.rs"]
mod graph_clustering;

#[path = "grpc_api.rs"]
mod grpc_api;

#[path = "grpc_jobs.rs"]
mod grpc_jobs;

#[path = "http_api.rs"]
mod http_api;

#[path = "image_clustering.rs"]
mod image_clustering;

#[path = "image_sets.rs"]
mod image_sets;

#[path = "jobs.rs"]
mod jobs;

#[path = "localization.rs"]
mod localization;

#[path = "models.rs"]
mod models;

#[path = "openapi.rs"]
mod openapi;

#[path = "pages.rs"]
mod pages;

#[path = "parity.rs"]
mod parity;

#[path = "python_client.rs"]
mod python_client;

#[path = "reference_fixtures.rs"]
mod reference_fixtures;

#[path = "replicas.rs"]
mod replicas;

#[path = "request_properties.rs"]
mod request_properties;

#[path = "robustness.rs"]
mod robustness;

#[path = "robustness_time.rs"]
mod robustness_time;

#[path = "schemathesis.rs"]
mod schemathesis;

#[path = "sorting.rs"]
mod sorting;

#[path = "store_conformance.rs"]
mod store_conformance;

#[path = "store_processes.rs"]
mod store_processes;

#[path = "table_2_2.rs"]
mod table_2_2;

#[path = "trajectory_learning.rs"]
mod trajectory_learning;

#[path = "view_selection.rs"]
mod view_selection;
