//! Stored safety alerts (`migrations/sqlite/0007_alerts.sql`): raised, cleared and acknowledged.
//! At most one alert per stream and key is open (a unique partial index), so a replayed or
//! resumed stream that raises the same condition again does not store it twice.

use super::{Result, Store, StoreError, json_col, not_found, now_ms, on_pool};

/// An alert as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct AlertRow {
    pub id: i64,
    pub subject_id: i64,
    pub stream_id: String,
    pub kind: String,
    /// The kind, or `zone:<id>` for a zone alert.
    pub key: String,
    pub detail: Option<serde_json::Value>,
    /// Stream time (s) and server time (Unix ms) of the start.
    pub started_t: f64,
    pub started_at: i64,
    pub ended_t: Option<f64>,
    pub ended_at: Option<i64>,
    pub position: [f64; 3],
    /// The token that acknowledged it, its label then, and when.
    pub acked_by: Option<i64>,
    pub acked_label: Option<String>,
    pub acked_at: Option<i64>,
}

/// An alert to store.
#[derive(Clone, Debug, PartialEq)]
pub struct NewAlert {
    pub subject_id: i64,
    pub stream_id: String,
    pub kind: String,
    pub key: String,
    pub detail: Option<serde_json::Value>,
    pub started_t: f64,
    pub position: [f64; 3],
}

/// Which alerts to list: all filters optional; newest first, below `before_id`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AlertFilter {
    pub subject_id: Option<i64>,
    pub kind: Option<String>,
    /// Open (not cleared) or cleared only.
    pub active: Option<bool>,
    pub acknowledged: Option<bool>,
    pub before_id: Option<i64>,
    pub limit: i64,
}

const COLS: &str = "id, subject_id, stream_id, kind, key, detail, started_t, started_at, \
     ended_t, ended_at, x, y, z, acked_by, acked_label, acked_at";

#[derive(sqlx::FromRow)]
struct AlertRecord {
    id: i64,
    subject_id: i64,
    stream_id: String,
    kind: String,
    key: String,
    detail: Option<String>,
    started_t: f64,
    started_at: i64,
    ended_t: Option<f64>,
    ended_at: Option<i64>,
    x: f64,
    y: f64,
    z: f64,
    acked_by: Option<i64>,
    acked_label: Option<String>,
    acked_at: Option<i64>,
}

impl TryFrom<AlertRecord> for AlertRow {
    type Error = StoreError;
    fn try_from(r: AlertRecord) -> Result<AlertRow> {
        Ok(AlertRow {
            id: r.id,
            subject_id: r.subject_id,
            stream_id: r.stream_id,
            kind: r.kind,
            key: r.key,
            detail: r.detail.as_deref().map(json_col).transpose()?,
            started_t: r.started_t,
            started_at: r.started_at,
            ended_t: r.ended_t,
            ended_at: r.ended_at,
            position: [r.x, r.y, r.z],
            acked_by: r.acked_by,
            acked_label: r.acked_label,
            acked_at: r.acked_at,
        })
    }
}

fn rows(rs: Vec<AlertRecord>) -> Result<Vec<AlertRow>> {
    rs.into_iter().map(AlertRow::try_from).collect()
}

impl Store {
    /// Stores a raised alert; `None` when the stream already has an open alert of that key (the
    /// condition was raised before, e.g. by the replica that fed the stream until a handover).
    pub async fn insert_alert(&self, a: &NewAlert) -> Result<Option<AlertRow>> {
        let detail = a.detail.as_ref().map(|d| d.to_string());
        let r: Option<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "INSERT INTO alerts (subject_id, stream_id, kind, key, detail, started_t, started_at, \
             x, y, z) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
             ON CONFLICT (stream_id, key) WHERE ended_at IS NULL DO NOTHING RETURNING {COLS}"
        )))
        .bind(a.subject_id)
        .bind(&a.stream_id)
        .bind(&a.kind)
        .bind(&a.key)
        .bind(detail)
        .bind(a.started_t)
        .bind(now_ms())
        .bind(a.position[0])
        .bind(a.position[1])
        .bind(a.position[2])
        .fetch_optional(p)
        .await)?;
        r.map(AlertRow::try_from).transpose()
    }

    /// Clears the stream's open alert of `key` at stream time `t`; `None` when none is open.
    pub async fn end_alert(&self, stream_id: &str, key: &str, t: f64) -> Result<Option<AlertRow>> {
        let r: Option<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "UPDATE alerts SET ended_t = $3, ended_at = $4 \
             WHERE stream_id = $1 AND key = $2 AND ended_at IS NULL RETURNING {COLS}"
        )))
        .bind(stream_id)
        .bind(key)
        .bind(t)
        .bind(now_ms())
        .fetch_optional(p)
        .await)?;
        r.map(AlertRow::try_from).transpose()
    }

    /// The stream's open alerts, oldest first.
    pub async fn open_alerts(&self, stream_id: &str) -> Result<Vec<AlertRow>> {
        let rs: Vec<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {COLS} FROM alerts WHERE stream_id = $1 AND ended_at IS NULL ORDER BY id"
        )))
        .bind(stream_id)
        .fetch_all(p)
        .await)?;
        rows(rs)
    }

    /// One alert.
    pub async fn alert(&self, id: i64) -> Result<AlertRow> {
        let r: Option<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {COLS} FROM alerts WHERE id = $1"
        )))
        .bind(id)
        .fetch_optional(p)
        .await)?;
        r.ok_or_else(|| not_found("alert", id))?.try_into()
    }

    /// Alerts matching `f`, newest first (at most `f.limit`).
    pub async fn alerts(&self, f: &AlertFilter) -> Result<Vec<AlertRow>> {
        let rs: Vec<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {COLS} FROM alerts WHERE \
             (CAST($1 AS BIGINT) IS NULL OR subject_id = $1) \
             AND (CAST($2 AS TEXT) IS NULL OR kind = $2) \
             AND (CAST($3 AS BIGINT) IS NULL OR (ended_at IS NULL) = ($3 = 1)) \
             AND (CAST($4 AS BIGINT) IS NULL OR (acked_at IS NOT NULL) = ($4 = 1)) \
             AND (CAST($5 AS BIGINT) IS NULL OR id < $5) \
             ORDER BY id DESC LIMIT $6"
        )))
        .bind(f.subject_id)
        .bind(f.kind.as_deref())
        .bind(f.active.map(i64::from))
        .bind(f.acknowledged.map(i64::from))
        .bind(f.before_id)
        .bind(f.limit)
        .fetch_all(p)
        .await)?;
        rows(rs)
    }

    /// Acknowledges an alert by token `token_id` (its label recorded as it is now). The first
    /// acknowledgement stands: a second one changes nothing. Returns the alert and whether this
    /// call acknowledged it.
    pub async fn ack_alert(&self, id: i64, token_id: i64) -> Result<(AlertRow, bool)> {
        let r: Option<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "UPDATE alerts SET acked_by = $2, acked_at = $3, \
             acked_label = (SELECT label FROM tokens WHERE id = $2) \
             WHERE id = $1 AND acked_at IS NULL RETURNING {COLS}"
        )))
        .bind(id)
        .bind(token_id)
        .bind(now_ms())
        .fetch_optional(p)
        .await)?;
        match r {
            Some(r) => Ok((r.try_into()?, true)),
            None => Ok((self.alert(id).await?, false)),
        }
    }
}

impl Store {
    /// Ends every open alert of `key` (a deleted zone's), on whichever stream; their stream
    /// time of ending is unknown (`ended_t` stays `NULL`).
    pub async fn end_alerts_of_key(&self, key: &str) -> Result<Vec<AlertRow>> {
        let rs: Vec<AlertRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "UPDATE alerts SET ended_at = $2 WHERE key = $1 AND ended_at IS NULL RETURNING {COLS}"
        )))
        .bind(key)
        .bind(now_ms())
        .fetch_all(p)
        .await)?;
        rows(rs)
    }
}
