//! Stored sensor-to-segment calibrations (`migrations/sqlite/0005_calibrations.sql`): versioned per
//! subject like models, immutable, the engine's JSON kept whole; which calibration a session is
//! trained and evaluated with (at most one per session); and the subject's active one. Row
//! types only: parsing the body and every check are the service's
//! ([`crate::service::calibrations`]).

use super::{IdemClaim, Result, Store, StoreError, not_found, now_ms, on_pool, on_tx, sha256_hex};
use serde::Serialize;
use sqlx::AssertSqlSafe;

/// A stored calibration, with its JSON (a few kilobytes: one mounting per device).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CalibrationRow {
    /// Unique over all subjects; what sessions, streams and tracks name it by.
    pub id: i64,
    pub subject_id: i64,
    /// 1, 2, ... per subject.
    pub version: i64,
    /// The session it was computed from; `None` for an upload, or once that session is deleted.
    pub session_id: Option<i64>,
    /// `session` (computed here) or `upload`.
    pub source: String,
    /// What the calibrate request asked (JSON object; `{}` for an upload).
    pub options: serde_json::Value,
    /// SHA-256 of `body`, hex.
    pub digest: String,
    /// The engine's calibration JSON as stored.
    pub body: String,
    pub created_at: i64,
}

/// What to store for a new calibration.
#[derive(Clone, Debug)]
pub struct NewCalibration {
    pub subject_id: i64,
    /// Must be a session of the subject.
    pub session_id: Option<i64>,
    /// `session` or `upload`.
    pub source: &'static str,
    pub options: serde_json::Value,
    pub body: String,
}

const COLS: &str = "c.id, c.subject_id, c.version, c.session_id, c.source, c.options, c.digest, c.body, \
     c.created_at";

/// A `calibrations` row as stored.
#[derive(sqlx::FromRow)]
struct CalibrationRecord {
    id: i64,
    subject_id: i64,
    version: i64,
    session_id: Option<i64>,
    source: String,
    options: String,
    digest: String,
    body: String,
    created_at: i64,
}

fn row_from(r: CalibrationRecord) -> Result<CalibrationRow> {
    Ok(CalibrationRow {
        id: r.id,
        subject_id: r.subject_id,
        version: r.version,
        session_id: r.session_id,
        source: r.source,
        options: super::json_col(&r.options)?,
        digest: r.digest,
        body: r.body,
        created_at: r.created_at,
    })
}

impl Store {
    /// Stores a calibration as the subject's next version, in one transaction with the
    /// idempotency claim. The subject must exist, and the session be one of its own.
    pub async fn insert_calibration(
        &self,
        c: &NewCalibration,
        idem: Option<&IdemClaim>,
    ) -> Result<CalibrationRow> {
        let mut tx = self.write_tx().await?;
        if !Self::lock_subject(&mut tx, c.subject_id).await? {
            return Err(not_found("subject", c.subject_id));
        }
        if let Some(s) = c.session_id {
            let ok: Option<i64> = on_tx!(&mut tx, conn => sqlx::query_scalar("SELECT id FROM sessions WHERE id = $1 AND subject_id = $2")
                    .bind(s)
                    .bind(c.subject_id)
                    .fetch_optional(&mut *conn)
                    .await)?;
            if ok.is_none() {
                return Err(not_found("session", s));
            }
        }
        let next: i64 = on_tx!(&mut tx, conn => sqlx::query_scalar(
            "SELECT COALESCE(MAX(version), 0) + 1 FROM calibrations WHERE subject_id = $1",
        )
        .bind(c.subject_id)
        .fetch_one(&mut *conn)
        .await)?;
        let id: i64 = on_tx!(&mut tx, conn => sqlx::query_scalar(
            "INSERT INTO calibrations (subject_id, version, session_id, source, options, digest, \
             body, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
        )
        .bind(c.subject_id)
        .bind(next)
        .bind(c.session_id)
        .bind(c.source)
        .bind(c.options.to_string())
        .bind(sha256_hex(c.body.as_bytes()))
        .bind(&c.body)
        .bind(now_ms())
        .fetch_one(&mut *conn)
        .await)?;
        Self::claim(
            &mut tx,
            idem,
            serde_json::json!({ "subject_id": c.subject_id, "calibration_id": id }),
        )
        .await?;
        tx.commit().await?;
        self.calibration(id).await
    }

    /// A calibration by id, whichever subject it belongs to (callers that take an id from a
    /// request check `subject_id`).
    pub async fn calibration(&self, id: i64) -> Result<CalibrationRow> {
        let row: CalibrationRecord = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {COLS} FROM calibrations c WHERE c.id = $1"
        )))
        .bind(id)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("calibration", id))?;
        row_from(row)
    }

    /// A subject's calibration by version.
    pub async fn calibration_version(
        &self,
        subject_id: i64,
        version: i64,
    ) -> Result<CalibrationRow> {
        let row: CalibrationRecord = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {COLS} FROM calibrations c WHERE c.subject_id = $1 AND c.version = $2"
        )))
        .bind(subject_id)
        .bind(version)
        .fetch_optional(p)
        .await)?
        .ok_or_else(|| not_found("calibration version", version))?;
        row_from(row)
    }

    /// A subject's calibrations, oldest version first (404 for an unknown subject).
    pub async fn calibrations(&self, subject_id: i64) -> Result<Vec<CalibrationRow>> {
        self.subject(subject_id).await?;
        let rows: Vec<CalibrationRecord> = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {COLS} FROM calibrations c WHERE c.subject_id = $1 ORDER BY c.version"
        )))
        .bind(subject_id)
        .fetch_all(p)
        .await)?;
        rows.into_iter().map(row_from).collect()
    }

    /// The id of the subject's active calibration; `None` until one is activated (404 for an
    /// unknown subject).
    pub async fn active_calibration(&self, subject_id: i64) -> Result<Option<i64>> {
        self.subject(subject_id).await?;
        Ok(on_pool!(self, p => sqlx::query_scalar(
            "SELECT calibration_id FROM active_calibrations WHERE subject_id = $1",
        )
        .bind(subject_id)
        .fetch_optional(p)
        .await)?)
    }

    /// Makes a calibration of the subject its active one.
    pub async fn activate_calibration(&self, subject_id: i64, calibration_id: i64) -> Result<()> {
        let c = self.calibration(calibration_id).await?;
        if c.subject_id != subject_id {
            return Err(not_found("calibration", calibration_id));
        }
        on_pool!(self, p => sqlx::query(
            "INSERT INTO active_calibrations (subject_id, calibration_id, updated_at) \
             VALUES ($1, $2, $3) ON CONFLICT (subject_id) DO UPDATE SET \
             calibration_id = excluded.calibration_id, updated_at = excluded.updated_at",
        )
        .bind(subject_id)
        .bind(calibration_id)
        .bind(now_ms())
        .execute(p)
        .await.map(|r| r.rows_affected()))?;
        Ok(())
    }

    /// The calibration attached to a session of the subject, if any (404 for a session that is
    /// not the subject's).
    pub async fn session_calibration(
        &self,
        subject_id: i64,
        session_id: i64,
    ) -> Result<Option<CalibrationRow>> {
        self.session(subject_id, session_id).await?;
        let row: Option<CalibrationRecord> = on_pool!(self, p => sqlx::query_as(AssertSqlSafe(format!(
            "SELECT {COLS} FROM session_calibrations sc JOIN calibrations c \
             ON c.id = sc.calibration_id WHERE sc.session_id = $1"
        )))
        .bind(session_id)
        .fetch_optional(p)
        .await)?;
        row.map(row_from).transpose()
    }

    /// Attaches a calibration of the subject to one of its sessions, replacing the one
    /// attached before.
    pub async fn attach_calibration(
        &self,
        subject_id: i64,
        session_id: i64,
        calibration_id: i64,
    ) -> Result<()> {
        let mut tx = self.write_tx().await?;
        let ok: Option<i64> = on_tx!(&mut tx, conn => sqlx::query_scalar("SELECT id FROM calibrations WHERE id = $1 AND subject_id = $2")
                .bind(calibration_id)
                .bind(subject_id)
                .fetch_optional(&mut *conn)
                .await)?;
        if ok.is_none() {
            return Err(not_found("calibration", calibration_id));
        }
        let ok: Option<i64> = on_tx!(&mut tx, conn => sqlx::query_scalar("SELECT id FROM sessions WHERE id = $1 AND subject_id = $2")
                .bind(session_id)
                .bind(subject_id)
                .fetch_optional(&mut *conn)
                .await)?;
        if ok.is_none() {
            return Err(not_found("session", session_id));
        }
        on_tx!(&mut tx, conn => sqlx::query(
            "INSERT INTO session_calibrations (session_id, calibration_id, attached_at) \
             VALUES ($1, $2, $3) ON CONFLICT (session_id) DO UPDATE SET \
             calibration_id = excluded.calibration_id, attached_at = excluded.attached_at",
        )
        .bind(session_id)
        .bind(calibration_id)
        .bind(now_ms())
        .execute(&mut *conn)
        .await.map(|r| r.rows_affected()))?;
        tx.commit().await?;
        Ok(())
    }

    /// Detaches the session's calibration; not found when none is attached.
    pub async fn detach_calibration(&self, subject_id: i64, session_id: i64) -> Result<()> {
        self.session(subject_id, session_id).await?;
        let n = on_pool!(self, p => sqlx::query("DELETE FROM session_calibrations WHERE session_id = $1")
            .bind(session_id)
            .execute(p)
            .await.map(|r| r.rows_affected()))?;
        if n == 0 {
            return Err(StoreError::NotFound {
                what: "calibration of session",
                id: session_id.to_string(),
            });
        }
        Ok(())
    }
}
