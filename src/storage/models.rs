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

impl Store {
    pub(super) async fn model_sessions(&self, model_id: i64) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar(
            "SELECT session_id FROM model_sessions WHERE model_id = ? ORDER BY position",
        )
        .bind(model_id)
        .fetch_all(&self.pool)
        .await?)
    }

    pub(super) async fn model_from(&self, row: &sqlx::sqlite::SqliteRow) -> Result<ModelRow> {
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
}
