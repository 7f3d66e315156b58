//! Storage: the SQLite database behind the service (sqlx, runtime queries, schema in
//! `migrations/`). Every multi-row change runs in one transaction, so a failed request leaves
//! nothing half-written. Engine values are stored as their serde JSON forms.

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

/// Roles of access tokens.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Everything.
    Admin,
    /// Subjects, sessions, training, evaluation (and reading positions).
    Analyst,
    /// Read positions and models, watch live.
    Operator,
    /// Stream for the subjects the token is bound to, nothing else.
    Gateway,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Analyst => "analyst",
            Role::Operator => "operator",
            Role::Gateway => "gateway",
        }
    }
}

impl FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Role, String> {
        match s {
            "admin" => Ok(Role::Admin),
            "analyst" => Ok(Role::Analyst),
            "operator" => Ok(Role::Operator),
            "gateway" => Ok(Role::Gateway),
            _ => Err(format!(
                "unknown role {s:?}: expected admin, analyst, operator or gateway"
            )),
        }
    }
}

/// A token as the service knows it (never the secret itself).
#[derive(Clone, Debug, PartialEq)]
pub struct TokenInfo {
    pub id: i64,
    pub role: Role,
    /// For gateways: the subjects it may stream for.
    pub subjects: Vec<i64>,
}

/// A subject row.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SubjectRow {
    pub id: i64,
    pub name: String,
    pub metadata: serde_json::Value,
    pub segment_lengths: Option<serde_json::Value>,
    /// The version live tracking uses: the chosen one, else the newest; `None` without models.
    pub active_version: Option<i64>,
    pub created_at: i64,
    pub updated_at: i64,
}

// A stored capture session without its frames; the API returns it as is.
/// A session's summary (the frames are downloaded separately).
#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
#[schema(as = SessionSummary)]
pub struct SessionRow {
    pub id: i64,
    pub subject_id: i64,
    pub name: String,
    /// `json`, `csv`, `bvh` or `asf_amc`.
    pub source: String,
    pub frames: i64,
    pub duration_s: f64,
    pub devices: Vec<String>,
    /// Horizontal distance travelled by the optical position; null without ground truth.
    pub distance_m: Option<f64>,
    pub has_ground_truth: bool,
    pub has_acceleration: bool,
    /// SHA-256 of the stored session JSON.
    pub digest: String,
    pub created_at: i64,
}

/// What to store for a new session.
#[derive(Clone, Debug)]
pub struct NewSession {
    pub name: String,
    pub source: String,
    pub frames: i64,
    pub duration_s: f64,
    pub devices: Vec<String>,
    pub distance_m: Option<f64>,
    pub has_ground_truth: bool,
    pub has_acceleration: bool,
    pub body: String,
}

/// A stored model without its body.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelRow {
    pub id: i64,
    pub subject_id: i64,
    pub version: i64,
    pub params: serde_json::Value,
    pub summary: serde_json::Value,
    pub digest: String,
    pub session_ids: Vec<i64>,
    pub job_id: Option<i64>,
    pub created_at: i64,
}

/// Where a training job is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Done,
    Failed,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Done => "done",
            JobStatus::Failed => "failed",
        }
    }
    /// Done or failed: the job will not run again.
    pub fn is_final(self) -> bool {
        matches!(self, JobStatus::Done | JobStatus::Failed)
    }
}

impl FromStr for JobStatus {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<JobStatus> {
        match s {
            "queued" => Ok(JobStatus::Queued),
            "running" => Ok(JobStatus::Running),
            "done" => Ok(JobStatus::Done),
            "failed" => Ok(JobStatus::Failed),
            other => Err(StoreError::Conflict(format!("stored job status {other:?}"))),
        }
    }
}

/// A job row.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobRow {
    pub id: i64,
    pub subject_id: i64,
    pub status: JobStatus,
    pub progress: f64,
    pub stage: Option<String>,
    pub error: Option<String>,
    pub request: serde_json::Value,
    pub model_version: Option<i64>,
    pub created_at: i64,
    pub updated_at: i64,
}

/// An evaluation row.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvaluationRow {
    pub id: i64,
    pub subject_id: i64,
    pub model_version: i64,
    pub request: serde_json::Value,
    pub result: serde_json::Value,
    pub created_at: i64,
}

/// An `Idempotency-Key` claimed by a creating request: written in the same transaction as what
/// it creates.
#[derive(Clone, Debug, PartialEq)]
pub struct IdemClaim {
    pub token_id: i64,
    pub key: String,
    pub route: String,
    pub fingerprint: String,
    /// Kept with the created ids in the record (e.g. a sealed token secret).
    pub extra: serde_json::Value,
}

/// A stored `Idempotency-Key` record.
#[derive(Clone, Debug, PartialEq)]
pub struct IdemRecord {
    pub route: String,
    pub fingerprint: String,
    /// The created ids (and the claim's extra), set when the creating transaction committed.
    pub resource: Option<serde_json::Value>,
    /// The first answer, once it was sent.
    pub response: Option<(u16, String)>,
}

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

    // ----- idempotency -----

    /// Records an idempotency claim with what the transaction created.
    async fn claim(
        tx: &mut sqlx::Transaction<'static, sqlx::Sqlite>,
        claim: Option<&IdemClaim>,
        mut resource: serde_json::Value,
    ) -> Result<()> {
        let Some(c) = claim else { return Ok(()) };
        if let (Some(r), Some(extra)) = (resource.as_object_mut(), c.extra.as_object()) {
            for (k, v) in extra {
                r.insert(k.clone(), v.clone());
            }
        }
        let res = sqlx::query(
            "INSERT INTO idempotency (token_id, key, route, fingerprint, resource, created_at) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(c.token_id)
        .bind(&c.key)
        .bind(&c.route)
        .bind(&c.fingerprint)
        .bind(resource.to_string())
        .bind(now_ms())
        .execute(&mut **tx)
        .await;
        match res {
            Ok(_) => Ok(()),
            Err(sqlx::Error::Database(d)) if d.is_unique_violation() => Err(StoreError::KeyTaken),
            Err(e) => Err(e.into()),
        }
    }

    /// The record of an idempotency key of a token.
    pub async fn idem_record(&self, token_id: i64, key: &str) -> Result<Option<IdemRecord>> {
        let row = sqlx::query(
            "SELECT route, fingerprint, resource, status, response FROM idempotency \
             WHERE token_id = ? AND key = ?",
        )
        .bind(token_id)
        .bind(key)
        .fetch_optional(&self.pool)
        .await?;
        let Some(r) = row else { return Ok(None) };
        let resource: Option<String> = r.get(2);
        let status: Option<i64> = r.get(3);
        let response: Option<String> = r.get(4);
        Ok(Some(IdemRecord {
            route: r.get(0),
            fingerprint: r.get(1),
            resource: resource.as_deref().map(json_col).transpose()?,
            response: status.zip(response).map(|(s, b)| (s as u16, b)),
        }))
    }

    /// Keeps the first answer of an idempotent request.
    pub async fn idem_answer(
        &self,
        token_id: i64,
        key: &str,
        status: u16,
        body: &str,
    ) -> Result<()> {
        sqlx::query(
            "UPDATE idempotency SET status = ?, response = ? WHERE token_id = ? AND key = ? \
             AND status IS NULL",
        )
        .bind(status as i64)
        .bind(body)
        .bind(token_id)
        .bind(key)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Forgets idempotency records older than `max_age_ms`.
    pub async fn idem_purge(&self, max_age_ms: i64) -> Result<u64> {
        Ok(sqlx::query("DELETE FROM idempotency WHERE created_at < ?")
            .bind(now_ms() - max_age_ms)
            .execute(&self.pool)
            .await?
            .rows_affected())
    }

    // ----- tokens -----

    /// Stores a token's hash with its role and subjects; returns its id. Subjects must exist.
    pub async fn insert_token(
        &self,
        hash: &str,
        role: Role,
        subjects: &[i64],
        label: Option<&str>,
        idem: Option<&IdemClaim>,
    ) -> Result<i64> {
        let mut tx = self.write_tx().await?;
        let id =
            sqlx::query("INSERT INTO tokens (hash, role, label, created_at) VALUES (?, ?, ?, ?)")
                .bind(hash)
                .bind(role.as_str())
                .bind(label)
                .bind(now_ms())
                .execute(&mut *tx)
                .await?
                .last_insert_rowid();
        for s in subjects {
            let exists: Option<i64> = sqlx::query_scalar("SELECT id FROM subjects WHERE id = ?")
                .bind(s)
                .fetch_optional(&mut *tx)
                .await?;
            if exists.is_none() {
                return Err(not_found("subject", s));
            }
            sqlx::query("INSERT INTO token_subjects (token_id, subject_id) VALUES (?, ?)")
                .bind(id)
                .bind(s)
                .execute(&mut *tx)
                .await?;
        }
        Self::claim(&mut tx, idem, serde_json::json!({ "token_id": id })).await?;
        tx.commit().await?;
        Ok(id)
    }

    /// Creates the first admin token, marked unshown, replacing an earlier first admin token
    /// that was never shown. Returns `None` (creating nothing) when other tokens exist.
    pub async fn first_admin_token(&self, hash: &str) -> Result<Option<i64>> {
        let mut tx = self.write_tx().await?;
        sqlx::query("DELETE FROM tokens WHERE unshown = 1")
            .execute(&mut *tx)
            .await?;
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM tokens")
            .fetch_one(&mut *tx)
            .await?;
        if n > 0 {
            tx.commit().await?;
            return Ok(None);
        }
        let id = sqlx::query(
            "INSERT INTO tokens (hash, role, label, created_at, unshown) \
             VALUES (?, 'admin', 'first admin', ?, 1)",
        )
        .bind(hash)
        .bind(now_ms())
        .execute(&mut *tx)
        .await?
        .last_insert_rowid();
        tx.commit().await?;
        Ok(Some(id))
    }

    /// Records that a token's secret was shown.
    pub async fn token_shown(&self, id: i64) -> Result<()> {
        sqlx::query("UPDATE tokens SET unshown = 0 WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The token with this hash, if any.
    pub async fn token_by_hash(&self, hash: &str) -> Result<Option<TokenInfo>> {
        let row = sqlx::query("SELECT id, role FROM tokens WHERE hash = ?")
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let id: i64 = row.get(0);
        let role: String = row.get(1);
        let subjects: Vec<i64> = sqlx::query_scalar(
            "SELECT subject_id FROM token_subjects WHERE token_id = ? ORDER BY subject_id",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?;
        Ok(Some(TokenInfo {
            id,
            role: role.parse().map_err(StoreError::Conflict)?,
            subjects,
        }))
    }

    // ----- subjects -----

    fn subject_from(row: &sqlx::sqlite::SqliteRow) -> Result<SubjectRow> {
        let seg: Option<String> = row.get(3);
        Ok(SubjectRow {
            id: row.get(0),
            name: row.get(1),
            metadata: json_col(row.get::<&str, _>(2))?,
            segment_lengths: seg.as_deref().map(json_col).transpose()?,
            active_version: row.get(4),
            created_at: row.get(5),
            updated_at: row.get(6),
        })
    }

    const SUBJECT_COLS: &'static str = "id, name, metadata, segment_lengths, \
         COALESCE(active_version, (SELECT MAX(version) FROM models m WHERE m.subject_id = subjects.id)), \
         created_at, updated_at";

    pub async fn create_subject(
        &self,
        name: &str,
        metadata: &serde_json::Value,
        segment_lengths: Option<&serde_json::Value>,
        idem: Option<&IdemClaim>,
    ) -> Result<SubjectRow> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let id = sqlx::query(
            "INSERT INTO subjects (name, metadata, segment_lengths, created_at, updated_at) \
             VALUES (?, ?, ?, ?, ?)",
        )
        .bind(name)
        .bind(metadata.to_string())
        .bind(segment_lengths.map(|v| v.to_string()))
        .bind(now)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .last_insert_rowid();
        Self::claim(&mut tx, idem, serde_json::json!({ "subject_id": id })).await?;
        tx.commit().await?;
        self.subject(id).await
    }

    pub async fn subject(&self, id: i64) -> Result<SubjectRow> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM subjects WHERE id = ?",
            Self::SUBJECT_COLS
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| not_found("subject", id))?;
        Self::subject_from(&row)
    }

    pub async fn subjects(&self) -> Result<Vec<SubjectRow>> {
        let rows = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM subjects ORDER BY id",
            Self::SUBJECT_COLS
        )))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(Self::subject_from).collect()
    }

    /// Updates the given fields; `segment_lengths: Some(None)` clears them.
    pub async fn update_subject(
        &self,
        id: i64,
        name: Option<&str>,
        metadata: Option<&serde_json::Value>,
        segment_lengths: Option<Option<&serde_json::Value>>,
    ) -> Result<SubjectRow> {
        let cur = self.subject(id).await?;
        let name = name.unwrap_or(&cur.name);
        let metadata = metadata.unwrap_or(&cur.metadata).to_string();
        let seg = match segment_lengths {
            Some(v) => v.map(|v| v.to_string()),
            None => cur.segment_lengths.as_ref().map(|v| v.to_string()),
        };
        sqlx::query(
            "UPDATE subjects SET name = ?, metadata = ?, segment_lengths = ?, updated_at = ? \
             WHERE id = ?",
        )
        .bind(name)
        .bind(metadata)
        .bind(seg)
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?;
        self.subject(id).await
    }

    /// Deletes a subject and everything of it. With models and without `force`: a conflict.
    pub async fn delete_subject(&self, id: i64, force: bool) -> Result<()> {
        let mut tx = self.write_tx().await?;
        let exists: Option<i64> = sqlx::query_scalar("SELECT id FROM subjects WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Err(not_found("subject", id));
        }
        let models: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM models WHERE subject_id = ?")
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        if models > 0 && !force {
            return Err(StoreError::Conflict(format!(
                "subject {id} has {models} model(s); delete with ?force=true"
            )));
        }
        // Models first: their links restrict deleting the sessions they used.
        sqlx::query("DELETE FROM models WHERE subject_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM subjects WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    // ----- sessions -----

    const SESSION_COLS: &'static str = "id, subject_id, name, source, frames, duration_s, devices, \
         distance_m, has_ground_truth, has_acceleration, digest, created_at";

    fn session_from(row: &sqlx::sqlite::SqliteRow) -> Result<SessionRow> {
        Ok(SessionRow {
            id: row.get(0),
            subject_id: row.get(1),
            name: row.get(2),
            source: row.get(3),
            frames: row.get(4),
            duration_s: row.get(5),
            devices: serde_json::from_str(row.get::<&str, _>(6))?,
            distance_m: row.get(7),
            has_ground_truth: row.get::<i64, _>(8) != 0,
            has_acceleration: row.get::<i64, _>(9) != 0,
            digest: row.get(10),
            created_at: row.get(11),
        })
    }

    /// Stores sessions for a subject, all or none.
    pub async fn insert_sessions(
        &self,
        subject_id: i64,
        sessions: &[NewSession],
        idem: Option<&IdemClaim>,
    ) -> Result<Vec<SessionRow>> {
        let mut tx = self.write_tx().await?;
        let exists: Option<i64> = sqlx::query_scalar("SELECT id FROM subjects WHERE id = ?")
            .bind(subject_id)
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Err(not_found("subject", subject_id));
        }
        let mut ids = Vec::new();
        for s in sessions {
            let id = sqlx::query(
                "INSERT INTO sessions (subject_id, name, source, frames, duration_s, devices, \
                 distance_m, has_ground_truth, has_acceleration, digest, body, created_at) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(subject_id)
            .bind(&s.name)
            .bind(&s.source)
            .bind(s.frames)
            .bind(s.duration_s)
            .bind(serde_json::to_string(&s.devices)?)
            .bind(s.distance_m)
            .bind(s.has_ground_truth as i64)
            .bind(s.has_acceleration as i64)
            .bind(sha256_hex(s.body.as_bytes()))
            .bind(&s.body)
            .bind(now_ms())
            .execute(&mut *tx)
            .await?
            .last_insert_rowid();
            ids.push(id);
        }
        Self::claim(
            &mut tx,
            idem,
            serde_json::json!({ "subject_id": subject_id, "session_ids": ids }),
        )
        .await?;
        tx.commit().await?;
        self.sessions_by_id(subject_id, &ids).await
    }

    /// Sessions of a subject by id, in the given order.
    pub async fn sessions_by_id(&self, subject_id: i64, ids: &[i64]) -> Result<Vec<SessionRow>> {
        let mut out = Vec::with_capacity(ids.len());
        for &id in ids {
            out.push(self.session(subject_id, id).await?);
        }
        Ok(out)
    }

    pub async fn session(&self, subject_id: i64, id: i64) -> Result<SessionRow> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM sessions WHERE id = ? AND subject_id = ?",
            Self::SESSION_COLS
        )))
        .bind(id)
        .bind(subject_id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| not_found("session", id))?;
        Self::session_from(&row)
    }

    pub async fn sessions(&self, subject_id: i64) -> Result<Vec<SessionRow>> {
        self.subject(subject_id).await?;
        let rows = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM sessions WHERE subject_id = ? ORDER BY id",
            Self::SESSION_COLS
        )))
        .bind(subject_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(Self::session_from).collect()
    }

    /// The session JSON as stored.
    pub async fn session_body(&self, subject_id: i64, id: i64) -> Result<String> {
        sqlx::query_scalar("SELECT body FROM sessions WHERE id = ? AND subject_id = ?")
            .bind(id)
            .bind(subject_id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| not_found("session", id))
    }

    /// Deletes a session unless a model was trained on it.
    pub async fn delete_session(&self, subject_id: i64, id: i64) -> Result<()> {
        let mut tx = self.write_tx().await?;
        self.session(subject_id, id).await?;
        let versions: Vec<i64> = sqlx::query_scalar(
            "SELECT m.version FROM model_sessions ms JOIN models m ON m.id = ms.model_id \
             WHERE ms.session_id = ? ORDER BY m.version",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        if !versions.is_empty() {
            return Err(StoreError::Conflict(format!(
                "session {id} was used to train model version(s) {versions:?}; delete those first"
            )));
        }
        sqlx::query("DELETE FROM sessions WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    // ----- models -----

    async fn model_sessions(&self, model_id: i64) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar(
            "SELECT session_id FROM model_sessions WHERE model_id = ? ORDER BY position",
        )
        .bind(model_id)
        .fetch_all(&self.pool)
        .await?)
    }

    async fn model_from(&self, row: &sqlx::sqlite::SqliteRow) -> Result<ModelRow> {
        let id: i64 = row.get(0);
        Ok(ModelRow {
            id,
            subject_id: row.get(1),
            version: row.get(2),
            params: json_col(row.get::<&str, _>(3))?,
            summary: json_col(row.get::<&str, _>(4))?,
            digest: row.get(5),
            job_id: row.get(6),
            created_at: row.get(7),
            session_ids: self.model_sessions(id).await?,
        })
    }

    const MODEL_COLS: &'static str =
        "id, subject_id, version, params, summary, digest, job_id, created_at";

    /// Stores a new model as the subject's next version, with the sessions it used, in one
    /// transaction. Returns the row.
    #[allow(clippy::too_many_arguments)]
    pub async fn insert_model(
        &self,
        subject_id: i64,
        params: &serde_json::Value,
        summary: &serde_json::Value,
        digest: &str,
        body: &str,
        session_ids: &[i64],
        job_id: Option<i64>,
    ) -> Result<ModelRow> {
        let mut tx = self.write_tx().await?;
        let next: i64 = sqlx::query_scalar(
            "SELECT COALESCE(MAX(version), 0) + 1 FROM models WHERE subject_id = ?",
        )
        .bind(subject_id)
        .fetch_one(&mut *tx)
        .await?;
        let id = sqlx::query(
            "INSERT INTO models (subject_id, version, params, summary, digest, body, job_id, \
             created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(subject_id)
        .bind(next)
        .bind(params.to_string())
        .bind(summary.to_string())
        .bind(digest)
        .bind(body)
        .bind(job_id)
        .bind(now_ms())
        .execute(&mut *tx)
        .await?
        .last_insert_rowid();
        for (pos, s) in session_ids.iter().enumerate() {
            sqlx::query(
                "INSERT INTO model_sessions (model_id, session_id, position) VALUES (?, ?, ?)",
            )
            .bind(id)
            .bind(s)
            .bind(pos as i64)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        self.model(subject_id, next).await
    }

    pub async fn model(&self, subject_id: i64, version: i64) -> Result<ModelRow> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM models WHERE subject_id = ? AND version = ?",
            Self::MODEL_COLS
        )))
        .bind(subject_id)
        .bind(version)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| not_found("model version", version))?;
        self.model_from(&row).await
    }

    pub async fn models(&self, subject_id: i64) -> Result<Vec<ModelRow>> {
        self.subject(subject_id).await?;
        let rows = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM models WHERE subject_id = ? ORDER BY version",
            Self::MODEL_COLS
        )))
        .bind(subject_id)
        .fetch_all(&self.pool)
        .await?;
        let mut out = Vec::new();
        for r in &rows {
            out.push(self.model_from(r).await?);
        }
        Ok(out)
    }

    /// The model JSON of a version.
    pub async fn model_body(&self, subject_id: i64, version: i64) -> Result<String> {
        sqlx::query_scalar("SELECT body FROM models WHERE subject_id = ? AND version = ?")
            .bind(subject_id)
            .bind(version)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| not_found("model version", version))
    }

    /// The version live tracking uses: the chosen one, else the newest. `None` without models.
    pub async fn active_version(&self, subject_id: i64) -> Result<Option<i64>> {
        Ok(self.subject(subject_id).await?.active_version)
    }

    /// Chooses the version live tracking uses.
    pub async fn activate(&self, subject_id: i64, version: i64) -> Result<()> {
        self.model(subject_id, version).await?;
        sqlx::query("UPDATE subjects SET active_version = ?, updated_at = ? WHERE id = ?")
            .bind(version)
            .bind(now_ms())
            .bind(subject_id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    // ----- jobs -----

    const JOB_COLS: &'static str = "id, subject_id, status, progress, stage, error, request, \
         model_version, created_at, updated_at";

    fn job_from(row: &sqlx::sqlite::SqliteRow) -> Result<JobRow> {
        Ok(JobRow {
            id: row.get(0),
            subject_id: row.get(1),
            status: row.get::<&str, _>(2).parse()?,
            progress: row.get(3),
            stage: row.get(4),
            error: row.get(5),
            request: json_col(row.get::<&str, _>(6))?,
            model_version: row.get(7),
            created_at: row.get(8),
            updated_at: row.get(9),
        })
    }

    pub async fn create_job(
        &self,
        subject_id: i64,
        request: &serde_json::Value,
        idem: Option<&IdemClaim>,
    ) -> Result<JobRow> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let id = sqlx::query(
            "INSERT INTO jobs (subject_id, status, request, created_at, updated_at) \
             VALUES (?, 'queued', ?, ?, ?)",
        )
        .bind(subject_id)
        .bind(request.to_string())
        .bind(now)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .last_insert_rowid();
        Self::claim(&mut tx, idem, serde_json::json!({ "job_id": id })).await?;
        tx.commit().await?;
        self.job(id).await
    }

    pub async fn job(&self, id: i64) -> Result<JobRow> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM jobs WHERE id = ?",
            Self::JOB_COLS
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| not_found("job", id))?;
        Self::job_from(&row)
    }

    /// Jobs not finished (queued or running), oldest first.
    pub async fn unfinished_jobs(&self) -> Result<Vec<JobRow>> {
        let rows = sqlx::query(AssertSqlSafe(format!(
            "SELECT {} FROM jobs WHERE status IN ('queued', 'running') ORDER BY id",
            Self::JOB_COLS
        )))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(Self::job_from).collect()
    }

    /// Records a job's state.
    pub async fn update_job(
        &self,
        id: i64,
        status: JobStatus,
        progress: f64,
        stage: Option<&str>,
        error: Option<&str>,
        model_version: Option<i64>,
    ) -> Result<()> {
        sqlx::query(
            "UPDATE jobs SET status = ?, progress = ?, stage = ?, error = ?, model_version = ?, \
             updated_at = ? WHERE id = ?",
        )
        .bind(status.as_str())
        .bind(progress)
        .bind(stage)
        .bind(error)
        .bind(model_version)
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    // ----- evaluations -----

    fn evaluation_from(row: &sqlx::sqlite::SqliteRow) -> Result<EvaluationRow> {
        Ok(EvaluationRow {
            id: row.get(0),
            subject_id: row.get(1),
            model_version: row.get(2),
            request: json_col(row.get::<&str, _>(3))?,
            result: json_col(row.get::<&str, _>(4))?,
            created_at: row.get(5),
        })
    }

    pub async fn insert_evaluation(
        &self,
        subject_id: i64,
        model_version: i64,
        request: &serde_json::Value,
        result: &serde_json::Value,
        idem: Option<&IdemClaim>,
    ) -> Result<EvaluationRow> {
        let mut tx = self.write_tx().await?;
        let id = sqlx::query(
            "INSERT INTO evaluations (subject_id, model_version, request, result, created_at) \
             VALUES (?, ?, ?, ?, ?)",
        )
        .bind(subject_id)
        .bind(model_version)
        .bind(request.to_string())
        .bind(result.to_string())
        .bind(now_ms())
        .execute(&mut *tx)
        .await?
        .last_insert_rowid();
        Self::claim(&mut tx, idem, serde_json::json!({ "evaluation_id": id })).await?;
        tx.commit().await?;
        self.evaluation(id).await
    }

    pub async fn evaluation(&self, id: i64) -> Result<EvaluationRow> {
        let row = sqlx::query(
            "SELECT id, subject_id, model_version, request, result, created_at \
             FROM evaluations WHERE id = ?",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| not_found("evaluation", id))?;
        Self::evaluation_from(&row)
    }

    /// A subject's evaluations, oldest first.
    pub async fn evaluations(&self, subject_id: i64) -> Result<Vec<EvaluationRow>> {
        self.subject(subject_id).await?;
        let rows = sqlx::query(
            "SELECT id, subject_id, model_version, request, result, created_at \
             FROM evaluations WHERE subject_id = ? ORDER BY id",
        )
        .bind(subject_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(Self::evaluation_from).collect()
    }
}
