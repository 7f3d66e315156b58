//! Storage: the database behind the service, SQLite (the default, one file) or PostgreSQL (for
//! replicas), chosen by the database URL ([`Store::open`]). sqlx with runtime queries; each
//! backend's schema in `migrations/sqlite/` and `migrations/postgres/`. Every multi-row change
//! runs in one transaction, so a failed request leaves nothing half-written. Engine values are
//! stored as their serde JSON forms. One module per aggregate, each with its `FromRow` records
//! (the columns as stored, read by name) and its part of [`Store`]: `tokens`, `idempotency`,
//! `subjects`, `sessions`, `models`, `jobs`, `evaluations`, `calibrations`, `tracks`, `alerts` and
//! `estimates` (positions: streams, blocks, checkpoints).
//!
//! One SQL text serves both backends: `$1, $2, ...` parameters (SQLite reads `$N` as parameter
//! N), `RETURNING` for new ids, `ON CONFLICT`, `TRUE`/`FALSE`, `CAST(... AS BIGINT)` where
//! PostgreSQL would widen a sum to NUMERIC. [`on_pool!`] and [`on_tx!`] type-check each query once
//! per backend. The few statements that differ are written per backend beside each other.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::postgres::{PgConnectOptions, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{AssertSqlSafe, PgPool, Postgres, Sqlite, SqlitePool};
use std::collections::HashMap;
use std::path::PathBuf;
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
    /// The `--db` value is neither a file path, a `sqlite:` URL nor a `postgres://` URL.
    #[error("database URL {0:?}: expected a file path, sqlite:PATH or postgres://...")]
    BadUrl(String),
}

pub type Result<T> = std::result::Result<T, StoreError>;

mod estimates;
pub use estimates::{
    BlockCutter, BlockWrite, CheckpointRow, EstimateRow, MAX_BLOCK, MAX_BLOCK_SPAN_S, Packed,
    RECORD, RECORD_V2, StreamRow, decode as decode_block, encode as encode_block,
};
mod tracks;
pub use tracks::{NewTrack, TrackRow};
mod alerts;
pub use alerts::{AlertFilter, AlertRow, NewAlert};
mod sites;
pub use sites::{PlanInfo, SiteRow, SiteSettings, ZoneRow};
mod calibrations;
pub use calibrations::{CalibrationRow, NewCalibration};
mod tokens;
pub use tokens::{Role, TokenInfo, UNSHOWN_GRACE_MS};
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
mod retention;
pub use retention::{DAY_MS, DAYS_AHEAD, Upkeep, partition_day, partition_name};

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

/// Thread name of the live writer's SQLite connection ([`Store::dedicated_writer`]; at most
/// 15 bytes, Linux's limit).
pub const WRITER_THREAD: &str = "pt-sqlite-write";

/// Where the database is, as `--db` gives it: a file path or `sqlite:PATH` (SQLite), or a
/// `postgres://` / `postgresql://` URL (PostgreSQL).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DbUrl {
    Sqlite(PathBuf),
    Postgres(String),
}

impl FromStr for DbUrl {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<DbUrl> {
        let s = s.trim();
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            return Ok(DbUrl::Postgres(s.to_string()));
        }
        let path = s
            .strip_prefix("sqlite://")
            .or_else(|| s.strip_prefix("sqlite:"))
            .unwrap_or(s);
        // A URL of another scheme (mysql://, http://...) is not a file name anyone means.
        if path.is_empty() || (path.contains("://") && !s.starts_with("sqlite:")) {
            return Err(StoreError::BadUrl(s.to_string()));
        }
        Ok(DbUrl::Sqlite(PathBuf::from(path)))
    }
}

impl std::fmt::Display for DbUrl {
    /// The location without a password (for logs).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DbUrl::Sqlite(p) => write!(f, "{}", p.display()),
            DbUrl::Postgres(u) => match (u.find("://"), u.rfind('@')) {
                (Some(a), Some(b)) if b > a => write!(f, "{}***{}", &u[..a + 3], &u[b..]),
                _ => write!(f, "{u}"),
            },
        }
    }
}

/// The connection pool of one backend.
#[derive(Clone, Debug)]
pub(crate) enum Pool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// A write transaction of one backend.
pub(crate) enum Tx {
    Sqlite(sqlx::Transaction<'static, Sqlite>),
    Postgres(sqlx::Transaction<'static, Postgres>),
}

impl Tx {
    pub(crate) async fn commit(self) -> Result<()> {
        match self {
            Tx::Sqlite(t) => t.commit().await?,
            Tx::Postgres(t) => t.commit().await?,
        }
        Ok(())
    }
}

/// Runs `$e` with `$p` bound to the store's pool, once per backend (the expression is
/// type-checked for each).
macro_rules! on_pool {
    ($store:expr, $p:ident => $e:expr) => {
        match &$store.pool {
            $crate::storage::Pool::Sqlite($p) => $e,
            $crate::storage::Pool::Postgres($p) => $e,
        }
    };
}
pub(crate) use on_pool;

/// Runs `$e` with `$c` bound to the transaction's connection, once per backend.
macro_rules! on_tx {
    ($tx:expr, $c:ident => $e:expr) => {
        match $tx {
            $crate::storage::Tx::Sqlite(t) => {
                let $c = &mut **t;
                $e
            }
            $crate::storage::Tx::Postgres(t) => {
                let $c = &mut **t;
                $e
            }
        }
    };
}
pub(crate) use on_tx;

/// The database.
#[derive(Clone, Debug)]
pub struct Store {
    pub(crate) pool: Pool,
}

/// What `/healthz` reports of the database.
#[derive(Clone, Debug, PartialEq)]
pub struct DbHealth {
    /// `sqlite` or `postgres`.
    pub backend: &'static str,
    /// SQLite's journal mode (`wal`); PostgreSQL always writes ahead (`wal`).
    pub journal_mode: String,
    /// Whether foreign keys are enforced (SQLite's pragma; always on PostgreSQL).
    pub foreign_keys: bool,
}

/// `$from, $from+1, ...`: `n` parameters for an `IN (...)` list.
fn placeholders(from: usize, n: usize) -> String {
    let mut s = String::with_capacity(n * 5);
    for i in 0..n {
        if i > 0 {
            s.push_str(", ");
        }
        s.push_str(&format!("${}", from + i));
    }
    s
}

fn json_col(s: &str) -> Result<serde_json::Value> {
    Ok(serde_json::from_str(s)?)
}

impl Store {
    /// Opens the database `url` names (see [`DbUrl`]) and applies its backend's migrations.
    pub async fn open(url: &str) -> Result<Store> {
        match url.parse::<DbUrl>()? {
            DbUrl::Sqlite(path) => Store::open_sqlite(&path).await,
            DbUrl::Postgres(url) => Store::open_postgres(&url).await,
        }
    }

    /// Opens (creating if missing) a SQLite file: WAL journal, foreign keys on.
    pub async fn open_sqlite(path: &std::path::Path) -> Result<Store> {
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
        sqlx::migrate!("./migrations/sqlite").run(&pool).await?;
        let store = Store {
            pool: Pool::Sqlite(pool),
        };
        store.convert_legacy_estimates().await?;
        Ok(store)
    }

    /// Connects to a PostgreSQL database (which must exist) and applies the migrations; replicas
    /// starting together wait for each other on sqlx's migration lock.
    pub async fn open_postgres(url: &str) -> Result<Store> {
        let opts = PgConnectOptions::from_str(url)?;
        let pool = PgPoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(opts)
            .await?;
        sqlx::migrate!("./migrations/postgres").run(&pool).await?;
        let store = Store {
            pool: Pool::Postgres(pool),
        };
        // Today's partitions before the first write (no retention here: the service's upkeep
        // applies it).
        store.upkeep(now_ms(), None).await?;
        Ok(store)
    }

    /// `sqlite` or `postgres`.
    pub fn backend(&self) -> &'static str {
        match self.pool {
            Pool::Sqlite(_) => "sqlite",
            Pool::Postgres(_) => "postgres",
        }
    }

    /// A store on a connection of its own, for the live writer: it never waits for a pooled
    /// connection behind API reads. On SQLite, its work runs on one long-lived thread named
    /// [`WRITER_THREAD`] (the connection is never closed for idleness or age), which the writer
    /// can find and lower in priority.
    pub async fn dedicated_writer(&self) -> Result<Store> {
        let pool = match &self.pool {
            Pool::Sqlite(p) => {
                let opts = (*p.connect_options())
                    .clone()
                    .thread_name(|_| WRITER_THREAD.to_string());
                Pool::Sqlite(
                    SqlitePoolOptions::new()
                        .max_connections(1)
                        .min_connections(1)
                        .idle_timeout(None)
                        .max_lifetime(None)
                        .connect_with(opts)
                        .await?,
                )
            }
            Pool::Postgres(p) => Pool::Postgres(
                PgPoolOptions::new()
                    .max_connections(1)
                    .min_connections(1)
                    .acquire_timeout(Duration::from_secs(10))
                    .connect_with((*p.connect_options()).clone())
                    .await?,
            ),
        };
        Ok(Store { pool })
    }

    /// A write transaction. On SQLite `BEGIN IMMEDIATE` takes the write lock up front (waiting up
    /// to the busy timeout): a deferred transaction that reads first and then writes fails at
    /// once with "database is locked" when another connection wrote in between (seen with uploads
    /// racing a training job's model insert). PostgreSQL's transactions run concurrently (read
    /// committed); what must not race takes a row lock ([`Store::lock_subject`]).
    pub(crate) async fn write_tx(&self) -> Result<Tx> {
        Ok(match &self.pool {
            Pool::Sqlite(p) => Tx::Sqlite(p.begin_with("BEGIN IMMEDIATE").await?),
            Pool::Postgres(p) => Tx::Postgres(p.begin().await?),
        })
    }

    /// Locks a subject's row until the transaction ends, so that numbering its next model or
    /// calibration version does not race another replica's (on SQLite the write lock already
    /// serialises them; the statement changes nothing). Not found: `false`.
    pub(crate) async fn lock_subject(tx: &mut Tx, subject_id: i64) -> Result<bool> {
        let n = on_tx!(tx, c => sqlx::query("UPDATE subjects SET id = id WHERE id = $1")
            .bind(subject_id)
            .execute(c)
            .await?
            .rows_affected());
        Ok(n == 1)
    }

    /// Closes the pool (after the last write).
    pub async fn close(&self) {
        on_pool!(self, p => p.close().await)
    }

    /// The backend and what it enforces (for tests and `/healthz`); an error when the database
    /// does not answer.
    pub async fn health(&self) -> Result<DbHealth> {
        match &self.pool {
            Pool::Sqlite(p) => {
                let mut c = p.acquire().await?;
                let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
                    .fetch_one(&mut *c)
                    .await?;
                let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
                    .fetch_one(&mut *c)
                    .await?;
                Ok(DbHealth {
                    backend: "sqlite",
                    journal_mode: mode,
                    foreign_keys: fk == 1,
                })
            }
            Pool::Postgres(p) => {
                let one: i32 = sqlx::query_scalar("SELECT 1").fetch_one(p).await?;
                Ok(DbHealth {
                    backend: "postgres",
                    journal_mode: "wal".into(),
                    foreign_keys: one == 1,
                })
            }
        }
    }
}
