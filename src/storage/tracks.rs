//! Stored track results (`migrations/0004_tracks.sql`): one row per finished track job, with the
//! track's JSON and its summary. The job itself is an ordinary row of `jobs`.

use super::{Result, Store, json_col, not_found, now_ms};
use serde::Serialize;
use sqlx::Row;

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

fn track_from(row: &sqlx::sqlite::SqliteRow) -> Result<TrackRow> {
    let origin: Option<String> = row.get(6);
    Ok(TrackRow {
        job_id: row.get(0),
        subject_id: row.get(1),
        session_id: row.get(2),
        session_name: row.get(3),
        model_version: row.get(4),
        calibration_id: row.get(5),
        origin: match origin {
            Some(o) => Some(serde_json::from_value(json_col(&o)?)?),
            None => None,
        },
        frames: row.get(7),
        duration_s: row.get(8),
        path_length_m: row.get(9),
        gaps: row.get(10),
        created_at: row.get(11),
    })
}

impl Store {
    /// Stores a track job's result, replacing the one of an earlier run of the same job (a job
    /// left running by a stopped process runs again at the next start).
    pub async fn insert_track(&self, t: &NewTrack) -> Result<TrackRow> {
        let origin = t.origin.map(|o| serde_json::json!(o).to_string());
        sqlx::query(
            "INSERT OR REPLACE INTO tracks (job_id, subject_id, session_id, session_name, \
             model_version, calibration_id, origin, frames, duration_s, path_length_m, gaps, \
             body, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
        .execute(&self.pool)
        .await?;
        self.track_result(t.job_id).await
    }

    /// The result of a track job.
    pub async fn track_result(&self, job_id: i64) -> Result<TrackRow> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {TRACK_COLS} FROM tracks WHERE job_id = ?"
        )))
        .bind(job_id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| not_found("track of job", job_id))?;
        track_from(&row)
    }

    /// The track's JSON.
    pub async fn track_result_body(&self, job_id: i64) -> Result<String> {
        sqlx::query_scalar("SELECT body FROM tracks WHERE job_id = ?")
            .bind(job_id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| not_found("track of job", job_id))
    }

    /// A subject's tracks, oldest first.
    pub async fn track_results(&self, subject_id: i64) -> Result<Vec<TrackRow>> {
        self.subject(subject_id).await?;
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {TRACK_COLS} FROM tracks WHERE subject_id = ? ORDER BY job_id"
        )))
        .bind(subject_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(track_from).collect()
    }
}
