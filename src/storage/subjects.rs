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

impl Store {
    pub(super) fn subject_from(row: &sqlx::sqlite::SqliteRow) -> Result<SubjectRow> {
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
}
