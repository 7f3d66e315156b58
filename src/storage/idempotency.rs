//! Storage of `Idempotency-Key` claims and records.

use super::*;

/// An `Idempotency-Key` claimed by a creating request: written in the same transaction as what
/// it creates.
#[derive(Clone, Debug, PartialEq)]
pub struct IdemClaim {
    pub token_id: i64,
    pub key: String,
    pub route: String,
    pub fingerprint: String,
    /// Kept with the created ids in the record (e.g. a sealed token secret).
    pub extra: serde_json::Value,
}

/// A stored `Idempotency-Key` record.
#[derive(Clone, Debug, PartialEq)]
pub struct IdemRecord {
    pub route: String,
    pub fingerprint: String,
    /// The created ids (and the claim's extra), set when the creating transaction committed.
    pub resource: Option<serde_json::Value>,
    /// The first answer, once it was sent.
    pub response: Option<(u16, String)>,
}

/// An `idempotency` row as stored.
#[derive(sqlx::FromRow)]
struct IdemRecordRow {
    route: String,
    fingerprint: String,
    resource: Option<String>,
    status: Option<i64>,
    response: Option<String>,
}

impl Store {
    /// Records an idempotency claim with what the transaction created.
    pub(super) async fn claim(
        tx: &mut Tx,
        claim: Option<&IdemClaim>,
        mut resource: serde_json::Value,
    ) -> Result<()> {
        let Some(c) = claim else { return Ok(()) };
        if let (Some(r), Some(extra)) = (resource.as_object_mut(), c.extra.as_object()) {
            for (k, v) in extra {
                r.insert(k.clone(), v.clone());
            }
        }
        let res = on_tx!(tx, conn => sqlx::query(
            "INSERT INTO idempotency (token_id, key, route, fingerprint, resource, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(c.token_id)
        .bind(&c.key)
        .bind(&c.route)
        .bind(&c.fingerprint)
        .bind(resource.to_string())
        .bind(now_ms())
        .execute(&mut *conn)
        .await.map(|r| r.rows_affected()));
        match res {
            Ok(_) => Ok(()),
            Err(sqlx::Error::Database(d)) if d.is_unique_violation() => Err(StoreError::KeyTaken),
            Err(e) => Err(e.into()),
        }
    }

    /// The record of an idempotency key of a token.
    pub async fn idem_record(&self, token_id: i64, key: &str) -> Result<Option<IdemRecord>> {
        let row: Option<IdemRecordRow> = on_pool!(self, p => sqlx::query_as(
            "SELECT route, fingerprint, resource, status, response FROM idempotency \
             WHERE token_id = $1 AND key = $2",
        )
        .bind(token_id)
        .bind(key)
        .fetch_optional(p)
        .await)?;
        let Some(r) = row else { return Ok(None) };
        Ok(Some(IdemRecord {
            route: r.route,
            fingerprint: r.fingerprint,
            resource: r.resource.as_deref().map(json_col).transpose()?,
            response: r.status.zip(r.response).map(|(s, b)| (s as u16, b)),
        }))
    }

    /// Keeps the first answer of an idempotent request.
    pub async fn idem_answer(
        &self,
        token_id: i64,
        key: &str,
        status: u16,
        body: &str,
    ) -> Result<()> {
        on_pool!(self, p => sqlx::query(
            "UPDATE idempotency SET status = $1, response = $2 WHERE token_id = $3 AND key = $4 \
             AND status IS NULL",
        )
        .bind(status as i64)
        .bind(body)
        .bind(token_id)
        .bind(key)
        .execute(p)
        .await.map(|r| r.rows_affected()))?;
        Ok(())
    }

    /// Forgets idempotency records older than `max_age_ms`.
    pub async fn idem_purge(&self, max_age_ms: i64) -> Result<u64> {
        Ok(
            on_pool!(self, p => sqlx::query("DELETE FROM idempotency WHERE created_at < $1")
            .bind(now_ms() - max_age_ms)
            .execute(p)
            .await.map(|r| r.rows_affected()))?,
        )
    }
}
