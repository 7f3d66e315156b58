//! Storage of evaluations.

use super::*;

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

impl Store {
    pub(super) fn evaluation_from(row: &sqlx::sqlite::SqliteRow) -> Result<EvaluationRow> {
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
