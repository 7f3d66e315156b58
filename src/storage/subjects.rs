//! Storage of subjects.

use super::*;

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

/// A `subjects` row as stored, with the version in use.
#[derive(sqlx::FromRow)]
struct SubjectRecord {
    id: i64,
    name: String,
    metadata: String,
    segment_lengths: Option<String>,
    active_version: Option<i64>,
    created_at: i64,
    updated_at: i64,
}

impl TryFrom<SubjectRecord> for SubjectRow {
    type Error = StoreError;
    fn try_from(r: SubjectRecord) -> Result<SubjectRow> {
        Ok(SubjectRow {
            id: r.id,
            name: r.name,
            metadata: json_col(&r.metadata)?,
            segment_lengths: r.segment_lengths.as_deref().map(json_col).transpose()?,
            active_version: r.active_version,
            created_at: r.created_at,
            updated_at: r.updated_at,
        })
    }
}

impl Store {
    const SUBJECT_COLS: &'static str = "id, name, metadata, segment_lengths, \
         COALESCE(active_version, (SELECT MAX(version) FROM models m \
         WHERE m.subject_id = subjects.id)) AS active_version, created_at, updated_at";

    pub async fn create_subject(
        &self,
        name: &str,
        metadata: &serde_json::Value,
        segment_lengths: Option<&serde_json::Value>,
        idem: Option<&IdemClaim>,
    ) -> Result<SubjectRow> {
        let now = now_ms();
        let mut tx = self.write_tx().await?;
        let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
            "INSERT INTO subjects (name, metadata, segment_lengths, created_at, updated_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(name)
        .bind(metadata.to_string())
        .bind(segment_lengths.map(|v| v.to_string()))
        .bind(now)
        .bind(now)
        .fetch_one(&mut *c)
        .await)?;
        Self::claim(&mut tx, idem, serde_json::json!({ "subject_id": id })).await?;
        tx.commit().await?;
        self.subject(id).await
    }

    pub async fn subject(&self, id: i64) -> Result<SubjectRow> {
        let row: SubjectRecord = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM subjects WHERE id = $1",
            Self::SUBJECT_COLS
        )))
        .bind(id)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("subject", id))?;
        row.try_into()
    }

    pub async fn subjects(&self) -> Result<Vec<SubjectRow>> {
        let rows: Vec<SubjectRecord> = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM subjects ORDER BY id",
            Self::SUBJECT_COLS
        )))
        .fetch_all(p)
        .await)?;
        rows.into_iter().map(SubjectRow::try_from).collect()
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
        on_pool!(self, p => sqlx::query(
            "UPDATE subjects SET name = $1, metadata = $2, segment_lengths = $3, updated_at = $4 \
             WHERE id = $5",
        )
        .bind(name)
        .bind(metadata)
        .bind(seg)
        .bind(now_ms())
        .bind(id)
        .execute(p)
        .await.map(|r| r.rows_affected()))?;
        self.subject(id).await
    }

    /// Deletes a subject and everything of it. With models and without `force`: a conflict.
    pub async fn delete_subject(&self, id: i64, force: bool) -> Result<()> {
        let mut tx = self.write_tx().await?;
        let exists: Option<i64> = on_tx!(&mut tx, c => sqlx::query_scalar("SELECT id FROM subjects WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *c)
            .await)?;
        if exists.is_none() {
            return Err(not_found("subject", id));
        }
        let models: i64 = on_tx!(&mut tx, c => sqlx::query_scalar("SELECT COUNT(*) FROM models WHERE subject_id = $1")
            .bind(id)
            .fetch_one(&mut *c)
            .await)?;
        if models > 0 && !force {
            return Err(StoreError::Conflict(format!(
                "subject {id} has {models} model(s); delete with ?force=true"
            )));
        }
        // Models first: their links restrict deleting the sessions they used.
        on_tx!(&mut tx, c => sqlx::query("DELETE FROM models WHERE subject_id = $1")
            .bind(id)
            .execute(&mut *c)
            .await.map(|r| r.rows_affected()))?;
        on_tx!(&mut tx, c => sqlx::query("DELETE FROM subjects WHERE id = $1")
            .bind(id)
            .execute(&mut *c)
            .await.map(|r| r.rows_affected()))?;
        tx.commit().await?;
        Ok(())
    }
}
