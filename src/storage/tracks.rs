//! Stored track results (`migrations/sqlite/0004_tracks.sql`): one row per finished track job, with the
//! track's JSON and its summary. The job itself is an ordinary row of `jobs`.

use super::{Result, Store, StoreError, json_col, not_found, now_ms, on_pool};
use serde::Serialize;

/// A stored track without its body.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrackRow {
    pub job_id: i64,
    pub subject_id: i64,
    /// `None` once the session was deleted.
    pub session_id: Option<i64>,
    pub session_name: String,
    pub model_version: i64,
    pub calibration_id: Option<i64>,
    /// `[lat, lon, height]` the request gave, if any.
    pub origin: Option<[f64; 3]>,
    pub frames: i64,
    pub duration_s: f64,
    pub path_length_m: f64,
    pub gaps: i64,
    pub created_at: i64,
}

/// What to store for a finished track job.
#[derive(Clone, Debug)]
pub struct NewTrack {
    pub job_id: i64,
    pub subject_id: i64,
    pub session_id: i64,
    pub session_name: String,
    pub model_version: i64,
    pub calibration_id: Option<i64>,
    pub origin: Option<[f64; 3]>,
    pub frames: i64,
    pub duration_s: f64,
    pub path_length_m: f64,
    pub gaps: i64,
    /// The track's JSON.
    pub body: String,
}

const TRACK_COLS: &str = "job_id, subject_id, session_id, session_name, model_version, \
     calibration_id, origin, frames, duration_s, path_length_m, gaps, created_at";

/// A `tracks` row as stored, without the body.
#[derive(sqlx::FromRow)]
struct TrackRecord {
    job_id: i64,
    subject_id: i64,
    session_id: Option<i64>,
    session_name: String,
    model_version: i64,
    calibration_id: Option<i64>,
    origin: Option<String>,
    frames: i64,
    duration_s: f64,
    path_length_m: f64,
    gaps: i64,
    created_at: i64,
}

impl TryFrom<TrackRecord> for TrackRow {
    type Error = StoreError;
    fn try_from(r: TrackRecord) -> Result<TrackRow> {
        Ok(TrackRow {
            job_id: r.job_id,
            subject_id: r.subject_id,
            session_id: r.session_id,
            session_name: r.session_name,
            model_version: r.model_version,
            calibration_id: r.calibration_id,
            origin: match r.origin {
                Some(o) => Some(serde_json::from_value(json_col(&o)?)?),
                None => None,
            },
            frames: r.frames,
            duration_s: r.duration_s,
            path_length_m: r.path_length_m,
            gaps: r.gaps,
            created_at: r.created_at,
        })
    }
}

impl Store {
    /// Stores a track job's result, replacing the one of an earlier run of the same job (a job
    /// left running by a stopped process runs again at the next start).
    pub async fn insert_track(&self, t: &NewTrack) -> Result<TrackRow> {
        let origin = t.origin.map(|o| serde_json::json!(o).to_string());
        on_pool!(self, p => sqlx::query(
            "INSERT INTO tracks (job_id, subject_id, session_id, session_name, \
             model_version, calibration_id, origin, frames, duration_s, path_length_m, gaps, \
             body, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13) \
             ON CONFLICT (job_id) DO UPDATE SET subject_id = excluded.subject_id, \
             session_id = excluded.session_id, session_name = excluded.session_name, \
             model_version = excluded.model_version, calibration_id = excluded.calibration_id, \
             origin = excluded.origin, frames = excluded.frames, duration_s = excluded.duration_s, \
             path_length_m = excluded.path_length_m, gaps = excluded.gaps, body = excluded.body, \
             created_at = excluded.created_at",
        )
        .bind(t.job_id)
        .bind(t.subject_id)
        .bind(t.session_id)
        .bind(&t.session_name)
        .bind(t.model_version)
        .bind(t.calibration_id)
        .bind(origin)
        .bind(t.frames)
        .bind(t.duration_s)
        .bind(t.path_length_m)
        .bind(t.gaps)
        .bind(&t.body)
        .bind(now_ms())
        .execute(p)
        .await.map(|r| r.rows_affected()))?;
        self.track_result(t.job_id).await
    }

    /// The result of a track job.
    pub async fn track_result(&self, job_id: i64) -> Result<TrackRow> {
        let row: TrackRecord = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {TRACK_COLS} FROM tracks WHERE job_id = $1"
        )))
        .bind(job_id)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("track of job", job_id))?;
        row.try_into()
    }

    /// The track's JSON.
    pub async fn track_result_body(&self, job_id: i64) -> Result<String> {
        on_pool!(self, p => sqlx::query_scalar("SELECT body FROM tracks WHERE job_id = $1")
            .bind(job_id)
            .fetch_optional(p)
            .await)?
        .ok_or_else(|| not_found("track of job", job_id))
    }

    /// A subject's tracks, oldest first.
    pub async fn track_results(&self, subject_id: i64) -> Result<Vec<TrackRow>> {
        self.subject(subject_id).await?;
        let rows: Vec<TrackRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {TRACK_COLS} FROM tracks WHERE subject_id = $1 ORDER BY job_id"
        )))
        .bind(subject_id)
        .fetch_all(p)
        .await)?;
        rows.into_iter().map(TrackRow::try_from).collect()
    }
}
