//! Every query and transaction of the SQLite and PostgreSQL stores takes its connection
//! through here, so that the wait for it is recorded per pool in the
//! `ursa_store_pool_wait_seconds` histogram: sqlx has no hook that sees the wait itself
//! (its callbacks run once a connection is already found), and the scrape-time probe
//! (`ursa_store_pool_acquire_seconds`) shows the pool at one instant only.
//!
//! A connection taken here is held until the end of the statement that took it; a
//! statement never takes two from one pool (the SQLite writer pool has one connection).

use std::time::Instant;

use sqlx::pool::PoolConnection;
use sqlx::{Database, Pool, Transaction};

use crate::telemetry::POOL_WAIT;

fn record(pool: &'static str, started: Instant) {
    ::metrics::histogram!(POOL_WAIT, "pool" => pool).record(started.elapsed().as_secs_f64());
}

/// A connection of `pool` (named `name` in the metric).
pub(super) async fn connection<DB: Database>(
    pool: &Pool<DB>,
    name: &'static str,
) -> Result<PoolConnection<DB>, sqlx::Error> {
    let started = Instant::now();
    let connection = pool.acquire().await;
    record(name, started);
    connection
}

/// A transaction on a connection of `pool`: the wait recorded includes its `BEGIN`, one
/// round trip (sqlx starts a pool's transactions on connections it takes itself).
pub(super) async fn transaction<DB: Database>(
    pool: &Pool<DB>,
    name: &'static str,
) -> Result<Transaction<'static, DB>, sqlx::Error> {
    let started = Instant::now();
    let tx = pool.begin().await;
    record(name, started);
    tx
}
