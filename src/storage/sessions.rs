//! Storage of capture sessions (their summaries and bodies).

use super::*;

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

impl Store {
    const SESSION_COLS: &'static str = "id, subject_id, name, source, frames, duration_s, devices, \
         distance_m, has_ground_truth, has_acceleration, digest, created_at";

    pub(super) fn session_from(row: &sqlx::sqlite::SqliteRow) -> Result<SessionRow> {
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
}
