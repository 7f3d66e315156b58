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

impl Store {
    const JOB_COLS: &'static str = "id, subject_id, status, progress, stage, error, request, \
         model_version, created_at, updated_at";

    pub(super) fn job_from(row: &sqlx::sqlite::SqliteRow) -> Result<JobRow> {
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
}
