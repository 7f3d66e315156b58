//! Storage of capture sessions (their summaries and bodies).

use super::*;

/// A session's summary (the frames are downloaded separately).
#[derive(Clone, Debug, PartialEq)]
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

/// A `sessions` row as stored, without the body.
#[derive(sqlx::FromRow)]
struct SessionRecord {
    id: i64,
    subject_id: i64,
    name: String,
    source: String,
    frames: i64,
    duration_s: f64,
    devices: String,
    distance_m: Option<f64>,
    has_ground_truth: bool,
    has_acceleration: bool,
    digest: String,
    created_at: i64,
}

impl TryFrom<SessionRecord> for SessionRow {
    type Error = StoreError;
    fn try_from(r: SessionRecord) -> Result<SessionRow> {
        Ok(SessionRow {
            id: r.id,
            subject_id: r.subject_id,
            name: r.name,
            source: r.source,
            frames: r.frames,
            duration_s: r.duration_s,
            devices: serde_json::from_str(&r.devices)?,
            distance_m: r.distance_m,
            has_ground_truth: r.has_ground_truth,
            has_acceleration: r.has_acceleration,
            digest: r.digest,
            created_at: r.created_at,
        })
    }
}

impl Store {
    const SESSION_COLS: &'static str = "id, subject_id, name, source, frames, duration_s, devices, \
         distance_m, has_ground_truth, has_acceleration, digest, created_at";

    /// Stores sessions for a subject, all or none.
    pub async fn insert_sessions(
        &self,
        subject_id: i64,
        sessions: &[NewSession],
        idem: Option<&IdemClaim>,
    ) -> Result<Vec<SessionRow>> {
        let mut tx = self.write_tx().await?;
        let exists: Option<i64> = on_tx!(&mut tx, c => sqlx::query_scalar("SELECT id FROM subjects WHERE id = $1")
            .bind(subject_id)
            .fetch_optional(&mut *c)
            .await)?;
        if exists.is_none() {
            return Err(not_found("subject", subject_id));
        }
        let mut ids = Vec::new();
        for s in sessions {
            let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
                "INSERT INTO sessions (subject_id, name, source, frames, duration_s, devices, \
                 distance_m, has_ground_truth, has_acceleration, digest, body, created_at) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12) RETURNING id",
            )
            .bind(subject_id)
            .bind(&s.name)
            .bind(&s.source)
            .bind(s.frames)
            .bind(s.duration_s)
            .bind(serde_json::to_string(&s.devices)?)
            .bind(s.distance_m)
            .bind(s.has_ground_truth)
            .bind(s.has_acceleration)
            .bind(sha256_hex(s.body.as_bytes()))
            .bind(&s.body)
            .bind(now_ms())
            .fetch_one(&mut *c)
            .await)?;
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

    /// Sessions of a subject by id, in the given order (one query per 500 ids); not found names
    /// the first id that is not the subject's.
    pub async fn sessions_by_id(&self, subject_id: i64, ids: &[i64]) -> Result<Vec<SessionRow>> {
        let mut found: HashMap<i64, SessionRow> = HashMap::with_capacity(ids.len());
        for chunk in ids.chunks(500) {
            let sql = format!(
                "SELECT {} FROM sessions WHERE subject_id = $1 AND id IN ({})",
                Self::SESSION_COLS,
                placeholders(2, chunk.len())
            );
            let rows: Vec<SessionRecord> = on_pool!(self, p => {
                let mut q = sqlx::query_as(AssertSqlSafe(sql)).bind(subject_id);
                for id in chunk {
                    q = q.bind(id);
                }
                q.fetch_all(p).await
            })?;
            for r in rows {
                let row = SessionRow::try_from(r)?;
                found.insert(row.id, row);
            }
        }
        ids.iter()
            .map(|id| {
                found
                    .get(id)
                    .cloned()
                    .ok_or_else(|| not_found("session", id))
            })
            .collect()
    }

    pub async fn session(&self, subject_id: i64, id: i64) -> Result<SessionRow> {
        let row: SessionRecord = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM sessions WHERE id = $1 AND subject_id = $2",
            Self::SESSION_COLS
        )))
        .bind(id)
        .bind(subject_id)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("session", id))?;
        row.try_into()
    }

    pub async fn sessions(&self, subject_id: i64) -> Result<Vec<SessionRow>> {
        self.subject(subject_id).await?;
        let rows: Vec<SessionRecord> = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {} FROM sessions WHERE subject_id = $1 ORDER BY id",
            Self::SESSION_COLS
        )))
        .bind(subject_id)
        .fetch_all(p)
        .await)?;
        rows.into_iter().map(SessionRow::try_from).collect()
    }

    /// The session JSON as stored.
    pub async fn session_body(&self, subject_id: i64, id: i64) -> Result<String> {
        on_pool!(self, p => sqlx::query_scalar("SELECT body FROM sessions WHERE id = $1 AND subject_id = $2")
            .bind(id)
            .bind(subject_id)
            .fetch_optional(p)
            .await)?
            .ok_or_else(|| not_found("session", id))
    }

    /// Deletes a session unless a model was trained on it.
    pub async fn delete_session(&self, subject_id: i64, id: i64) -> Result<()> {
        let mut tx = self.write_tx().await?;
        self.session(subject_id, id).await?;
        let versions: Vec<i64> = on_tx!(&mut tx, c => sqlx::query_scalar(
            "SELECT m.version FROM model_sessions ms JOIN models m ON m.id = ms.model_id \
             WHERE ms.session_id = $1 ORDER BY m.version",
        )
        .bind(id)
        .fetch_all(&mut *c)
        .await)?;
        if !versions.is_empty() {
            return Err(StoreError::Conflict(format!(
                "session {id} was used to train model version(s) {versions:?}; delete those first"
            )));
        }
        on_tx!(&mut tx, c => sqlx::query("DELETE FROM sessions WHERE id = $1")
            .bind(id)
            .execute(&mut *c)
            .await.map(|r| r.rows_affected()))?;
        tx.commit().await?;
        Ok(())
    }
}
