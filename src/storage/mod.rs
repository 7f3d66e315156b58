//! Storage: the SQLite database behind the service (sqlx, runtime queries, schema in
//! `migrations/`). Every multi-row change runs in one transaction, so a failed request leaves
//! nothing half-written. Engine values are stored as their serde JSON forms. One module per
//! aggregate, each with its row types and its part of [`Store`]: `tokens`, `idempotency`,
//! `subjects`, `sessions`, `models`, `jobs`, `evaluations`, `calibrations`, `tracks` and
//! `estimates` (positions: streams, blocks, checkpoints).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{AssertSqlSafe, Row, SqlitePool};
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

/// What can go wrong in storage.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: String },
    #[error("{0}")]
    Conflict(String),
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("stored JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// Another request holds this `Idempotency-Key` (its creating transaction committed first).
    #[error("the idempotency key is taken")]
    KeyTaken,
}

type Result<T> = std::result::Result<T, StoreError>;

mod estimates;
pub use estimates::{
    BlockCutter, BlockWrite, CheckpointRow, EstimateRow, MAX_BLOCK, MAX_BLOCK_SPAN_S, Packed,
    RECORD, RECORD_V2, StreamRow, decode as decode_block, encode as encode_block,
};
mod tracks;
pub use tracks::{NewTrack, TrackRow};
mod calibrations;
pub use calibrations::{CalibrationRow, NewCalibration};
mod tokens;
pub use tokens::{Role, TokenInfo};
mod subjects;
pub use subjects::SubjectRow;
mod sessions;
pub use sessions::{NewSession, SessionRow};
mod models;
pub use models::ModelRow;
mod jobs;
pub use jobs::{JobRow, JobStatus};
mod evaluations;
pub use evaluations::EvaluationRow;
mod idempotency;
pub use idempotency::{IdemClaim, IdemRecord};

fn not_found(what: &'static str, id: impl ToString) -> StoreError {
    StoreError::NotFound {
        what,
        id: id.to_string(),
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// SHA-256 of `bytes`, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

// A stored capture session without its frames; the API returns it as is.

/// Thread name of the live writer's SQLite connection ([`Store::dedicated_writer`]; at most
/// 15 bytes, Linux's limit).
pub const WRITER_THREAD: &str = "pt-sqlite-write";

/// The database.
#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
}

fn json_col(s: &str) -> Result<serde_json::Value> {
    Ok(serde_json::from_str(s)?)
}

impl Store {
    /// Opens (creating if missing) the database file and applies the migrations. WAL journal,
    /// foreign keys on.
    pub async fn open(path: &Path) -> Result<Store> {
        let opts = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(opts)
            .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        let store = Store { pool };
        store.convert_legacy_estimates().await?;
        Ok(store)
    }

    /// A store on one connection of its own, for the live writer: it never waits for a pooled
    /// connection behind API reads, and SQLite's work for it runs on one long-lived thread named
    /// [`WRITER_THREAD`] (the connection is never closed for idleness or age), which the writer
    /// can find and lower in priority.
    pub async fn dedicated_writer(&self) -> Result<Store> {
        let opts = (*self.pool.connect_options())
            .clone()
            .thread_name(|_| WRITER_THREAD.to_string());
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .idle_timeout(None)
            .max_lifetime(None)
            .connect_with(opts)
            .await?;
        Ok(Store { pool })
    }

    /// A write transaction. `BEGIN IMMEDIATE` takes the write lock up front (waiting up to the busy
    /// timeout): a deferred transaction that reads first and then writes fails at once with
    /// "database is locked" when another connection wrote in between (seen with uploads racing
    /// a training job's model insert).
    async fn write_tx(&self) -> Result<sqlx::Transaction<'static, sqlx::Sqlite>> {
        Ok(self.pool.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// Closes the pool (after the last write).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// The journal mode and foreign-key setting in force (for tests and `/healthz`).
    pub async fn pragmas(&self) -> Result<(String, bool)> {
        let mut c = self.pool.acquire().await?;
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(&mut *c)
            .await?;
        let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
            .fetch_one(&mut *c)
            .await?;
        Ok((mode, fk == 1))
    }
}
