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

/// An `evaluations` row as stored.
#[derive(sqlx::FromRow)]
struct EvaluationRecord {
    id: i64,
    subject_id: i64,
    model_version: i64,
    request: String,
    result: String,
    created_at: i64,
}

impl TryFrom<EvaluationRecord> for EvaluationRow {
    type Error = StoreError;
    fn try_from(r: EvaluationRecord) -> Result<EvaluationRow> {
        Ok(EvaluationRow {
            id: r.id,
            subject_id: r.subject_id,
            model_version: r.model_version,
            request: json_col(&r.request)?,
            result: json_col(&r.result)?,
            created_at: r.created_at,
        })
    }
}

impl Store {
    pub async fn insert_evaluation(
        &self,
        subject_id: i64,
        model_version: i64,
        request: &serde_json::Value,
        result: &serde_json::Value,
        idem: Option<&IdemClaim>,
    ) -> Result<EvaluationRow> {
        let mut tx = self.write_tx().await?;
        let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
            "INSERT INTO evaluations (subject_id, model_version, request, result, created_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(subject_id)
        .bind(model_version)
        .bind(request.to_string())
        .bind(result.to_string())
        .bind(now_ms())
        .fetch_one(&mut *c)
        .await)?;
        Self::claim(&mut tx, idem, serde_json::json!({ "evaluation_id": id })).await?;
        tx.commit().await?;
        self.evaluation(id).await
    }

    pub async fn evaluation(&self, id: i64) -> Result<EvaluationRow> {
        let row: EvaluationRecord = on_pool!(self, p => sqlx::query_as(
            "SELECT id, subject_id, model_version, request, result, created_at \
             FROM evaluations WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("evaluation", id))?;
        row.try_into()
    }

    /// A subject's evaluations, oldest first.
    pub async fn evaluations(&self, subject_id: i64) -> Result<Vec<EvaluationRow>> {
        self.subject(subject_id).await?;
        let rows: Vec<EvaluationRecord> = on_pool!(self, p => sqlx::query_as(
            "SELECT id, subject_id, model_version, request, result, created_at \
             FROM evaluations WHERE subject_id = $1 ORDER BY id",
        )
        .bind(subject_id)
        .fetch_all(p)
        .await)?;
        rows.into_iter().map(EvaluationRow::try_from).collect()
    }
}
