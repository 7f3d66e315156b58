//! Storage of trained models: versions, bodies, the active version.

use super::*;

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

/// A `models` row as stored, without the body.
#[derive(sqlx::FromRow)]
struct ModelRecord {
    id: i64,
    subject_id: i64,
    version: i64,
    params: String,
    summary: String,
    digest: String,
    job_id: Option<i64>,
    created_at: i64,
}

impl ModelRecord {
    fn into_row(self, session_ids: Vec<i64>) -> Result<ModelRow> {
        Ok(ModelRow {
            id: self.id,
            subject_id: self.subject_id,
            version: self.version,
            params: json_col(&self.params)?,
            summary: json_col(&self.summary)?,
            digest: self.digest,
            session_ids,
            job_id: self.job_id,
            created_at: self.created_at,
        })
    }
}

impl Store {
    /// The sessions of the given models (by model id, each in training order), in one query.
    async fn model_sessions(&self, model_ids: &[i64]) -> Result<HashMap<i64, Vec<i64>>> {
        let mut out: HashMap<i64, Vec<i64>> = HashMap::new();
        for chunk in model_ids.chunks(500) {
            let sql = format!(
                "SELECT model_id, session_id FROM model_sessions WHERE model_id IN ({}) \
                 ORDER BY model_id, position",
                placeholders(1, chunk.len())
            );
            let rows: Vec<(i64, i64)> = on_pool!(self, p => {
                let mut q = sqlx::query_as(AssertSqlSafe(sql));
                for id in chunk {
                    q = q.bind(id);
                }
                q.fetch_all(p).await
            })?;
            for (m, s) in rows {
                out.entry(m).or_default().push(s);
            }
        }
        Ok(out)
    }

    /// Rows with their sessions: two queries, whatever the number of models.
    async fn models_from(&self, records: Vec<ModelRecord>) -> Result<Vec<ModelRow>> {
        let ids: Vec<i64> = records.iter().map(|r| r.id).collect();
        let mut sessions = self.model_sessions(&ids).await?;
        records
            .into_iter()
            .map(|r| {
                let s = sessions.remove(&r.id).unwrap_or_default();
                r.into_row(s)
            })
            .collect()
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
        if !Self::lock_subject(&mut tx, subject_id).await? {
            return Err(not_found("subject", subject_id));
        }
        let next: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
            "SELECT COALESCE(MAX(version), 0) + 1 FROM models WHERE subject_id = $1",
        )
        .bind(subject_id)
        .fetch_one(&mut *c)
        .await)?;
        let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
            "INSERT INTO models (subject_id, version, params, summary, digest, body, job_id, \
             created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
        )
        .bind(subject_id)
        .bind(next)
        .bind(params.to_string())
        .bind(summary.to_string())
        .bind(digest)
        .bind(body)
        .bind(job_id)
        .bind(now_ms())
        .fetch_one(&mut *c)
        .await)?;
        for (pos, s) in session_ids.iter().enumerate() {
            on_tx!(&mut tx, c => sqlx::query(
                "INSERT INTO model_sessions (model_id, session_id, position) VALUES ($1, $2, $3)",
            )
            .bind(id)
            .bind(s)
            .bind(pos as i64)
            .execute(&mut *c)
            .await.map(|r| r.rows_affected()))?;
        }
        tx.commit().await?;
        self.model(subject_id, next).await
    }

    pub async fn model(&self, subject_id: i64, version: i64) -> Result<ModelRow> {
        let row: ModelRecord = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM models WHERE subject_id = $1 AND version = $2",
            Self::MODEL_COLS
        )))
        .bind(subject_id)
        .bind(version)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("model version", version))?;
        let mut s = self.model_sessions(&[row.id]).await?;
        let sessions = s.remove(&row.id).unwrap_or_default();
        row.into_row(sessions)
    }

    pub async fn models(&self, subject_id: i64) -> Result<Vec<ModelRow>> {
        self.subject(subject_id).await?;
        let rows: Vec<ModelRecord> = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM models WHERE subject_id = $1 ORDER BY version",
            Self::MODEL_COLS
        )))
        .bind(subject_id)
        .fetch_all(p)
        .await)?;
        self.models_from(rows).await
    }

    /// The model JSON of a version.
    pub async fn model_body(&self, subject_id: i64, version: i64) -> Result<String> {
        on_pool!(self, p => sqlx::query_scalar("SELECT body FROM models WHERE subject_id = $1 AND version = $2")
            .bind(subject_id)
            .bind(version)
            .fetch_optional(p)
            .await)?
            .ok_or_else(|| not_found("model version", version))
    }

    /// The version live tracking uses: the chosen one, else the newest. `None` without models.
    pub async fn active_version(&self, subject_id: i64) -> Result<Option<i64>> {
        Ok(self.subject(subject_id).await?.active_version)
    }

    /// Chooses the version live tracking uses.
    pub async fn activate(&self, subject_id: i64, version: i64) -> Result<()> {
        self.model(subject_id, version).await?;
        on_pool!(self, p => sqlx::query("UPDATE subjects SET active_version = $1, updated_at = $2 WHERE id = $3")
            .bind(version)
            .bind(now_ms())
            .bind(subject_id)
            .execute(p)
            .await.map(|r| r.rows_affected()))?;
        Ok(())
    }
}
