//! The request a piece of core work serves. The transports run each request inside
//! [`scope`] with its id (`x-request-id`); the core reads it with [`current`] where work
//! outlives the request (a queued job keeps it, and its worker logs under it).

use std::future::Future;

tokio::task_local! {
    static REQUEST_ID: String;
}

/// Runs `work` as part of the request `id`.
pub async fn scope<F: Future>(id: String, work: F) -> F::Output {
    REQUEST_ID.scope(id, work).await
}

/// The id of the request being served, if any.
pub fn current() -> Option<String> {
    REQUEST_ID
        .try_with(|id| id.clone())
        .ok()
        .filter(|id| !id.is_empty() && id != "-")
}
