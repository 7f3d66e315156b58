//! Storage of training and evaluation jobs.

use super::*;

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

/// A `jobs` row as stored.
#[derive(sqlx::FromRow)]
pub(super) struct JobRecord {
    id: i64,
    subject_id: i64,
    status: String,
    progress: f64,
    stage: Option<String>,
    error: Option<String>,
    request: String,
    model_version: Option<i64>,
    created_at: i64,
    updated_at: i64,
}

impl TryFrom<JobRecord> for JobRow {
    type Error = StoreError;
    fn try_from(r: JobRecord) -> Result<JobRow> {
        Ok(JobRow {
            id: r.id,
            subject_id: r.subject_id,
            status: r.status.parse()?,
            progress: r.progress,
            stage: r.stage,
            error: r.error,
            request: json_col(&r.request)?,
            model_version: r.model_version,
            created_at: r.created_at,
            updated_at: r.updated_at,
        })
    }
}

impl Store {
    const JOB_COLS: &'static str = "id, subject_id, status, progress, stage, error, \
         request, model_version, created_at, updated_at";

    pub async fn create_job(
        &self,
        subject_id: i64,
        request: &serde_json::Value,
        idem: Option<&IdemClaim>,
    ) -> Result<JobRow> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
            "INSERT INTO jobs (subject_id, status, request, created_at, updated_at) \
             VALUES ($1, 'queued', $2, $3, $4) RETURNING id",
        )
        .bind(subject_id)
        .bind(request.to_string())
        .bind(now)
        .bind(now)
        .fetch_one(&mut *c)
        .await)?;
        Self::claim(&mut tx, idem, serde_json::json!({ "job_id": id })).await?;
        tx.commit().await?;
        self.job(id).await
    }

    pub async fn job(&self, id: i64) -> Result<JobRow> {
        let row: JobRecord = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM jobs WHERE id = $1",
            Self::JOB_COLS
        )))
        .bind(id)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("job", id))?;
        row.try_into()
    }

    /// Claims the oldest job that is queued, or running under a lease that ran out (its process
    /// died), for `owner` until `now + lease_ms`, and marks it running. On PostgreSQL the
    /// candidate row is locked with `FOR UPDATE SKIP LOCKED`, so replicas claiming at once take
    /// different jobs and each job goes to exactly one; SQLite's write lock does the same.
    pub async fn claim_job(&self, owner: &str, now: i64, lease_ms: i64) -> Result<Option<JobRow>> {
        let lock = match self.pool {
            super::Pool::Sqlite(_) => "",
            super::Pool::Postgres(_) => " FOR UPDATE SKIP LOCKED",
        };
        let sql = format!(
            "UPDATE jobs SET status = 'running', lease_owner = $1, lease_until = $2, \
             updated_at = $3 WHERE id = (SELECT id FROM jobs WHERE status = 'queued' \
             OR (status = 'running' AND (lease_until IS NULL OR lease_until < $3)) \
             ORDER BY id LIMIT 1{lock}) RETURNING {}",
            Self::JOB_COLS
        );
        let row: Option<JobRecord> = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(sql))
            .bind(owner)
            .bind(now + lease_ms)
            .bind(now)
            .fetch_optional(p)
            .await)?;
        row.map(JobRow::try_from).transpose()
    }

    /// Extends `owner`'s lease of a running job to `until`; `false` when the lease is no longer
    /// its own (it ran out and another process claimed the job) or the job is not running.
    pub async fn renew_job_lease(&self, id: i64, owner: &str, until: i64) -> Result<bool> {
        let n = on_pool!(self, p => sqlx::query(
            "UPDATE jobs SET lease_until = $1 WHERE id = $2 AND lease_owner = $3 \
             AND status = 'running'",
        )
        .bind(until)
        .bind(id)
        .bind(owner)
        .execute(p)
        .await
        .map(|r| r.rows_affected()))?;
        Ok(n == 1)
    }

    /// Puts every unfinished job back in the queue, without a lease (for a single process
    /// starting again on SQLite, whose jobs left running are its own).
    pub async fn requeue_unfinished(&self) -> Result<u64> {
        Ok(on_pool!(self, p => sqlx::query(
            "UPDATE jobs SET status = 'queued', progress = 0, stage = NULL, lease_owner = NULL, \
             lease_until = NULL, updated_at = $1 WHERE status IN ('queued', 'running')",
        )
        .bind(now_ms())
        .execute(p)
        .await
        .map(|r| r.rows_affected()))?)
    }

    /// Jobs waiting in the queue (all processes').
    pub async fn queued_jobs(&self) -> Result<i64> {
        Ok(on_pool!(self, p => sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE status = 'queued'",
        )
        .fetch_one(p)
        .await)?)
    }

    /// Records a job's state, only while that process holds the job's lease (a
    /// process that lost it must not overwrite the new holder's record). Returns whether a row
    /// was written.
    #[allow(clippy::too_many_arguments)]
    pub async fn record_job(
        &self,
        id: i64,
        owner: &str,
        status: JobStatus,
        progress: f64,
        stage: Option<&str>,
        error: Option<&str>,
        model_version: Option<i64>,
    ) -> Result<bool> {
        let n = on_pool!(self, p => sqlx::query(
            "UPDATE jobs SET status = $1, progress = $2, stage = $3, error = $4, \
             model_version = $5, updated_at = $6 WHERE id = $7 AND lease_owner = $8",
        )
        .bind(status.as_str())
        .bind(progress)
        .bind(stage)
        .bind(error)
        .bind(model_version)
        .bind(now_ms())
        .bind(id)
        .bind(owner)
        .execute(p)
        .await
        .map(|r| r.rows_affected()))?;
        Ok(n == 1)
    }
}
