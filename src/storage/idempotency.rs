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

impl Store {
    /// Records an idempotency claim with what the transaction created.
    pub(super) async fn claim(
        tx: &mut sqlx::Transaction<'static, sqlx::Sqlite>,
        claim: Option<&IdemClaim>,
        mut resource: serde_json::Value,
    ) -> Result<()> {
        let Some(c) = claim else { return Ok(()) };
        if let (Some(r), Some(extra)) = (resource.as_object_mut(), c.extra.as_object()) {
            for (k, v) in extra {
                r.insert(k.clone(), v.clone());
            }
        }
        let res = sqlx::query(
            "INSERT INTO idempotency (token_id, key, route, fingerprint, resource, created_at) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(c.token_id)
        .bind(&c.key)
        .bind(&c.route)
        .bind(&c.fingerprint)
        .bind(resource.to_string())
        .bind(now_ms())
        .execute(&mut **tx)
        .await;
        match res {
            Ok(_) => Ok(()),
            Err(sqlx::Error::Database(d)) if d.is_unique_violation() => Err(StoreError::KeyTaken),
            Err(e) => Err(e.into()),
        }
    }

    /// The record of an idempotency key of a token.
    pub async fn idem_record(&self, token_id: i64, key: &str) -> Result<Option<IdemRecord>> {
        let row = sqlx::query(
            "SELECT route, fingerprint, resource, status, response FROM idempotency \
             WHERE token_id = ? AND key = ?",
        )
        .bind(token_id)
        .bind(key)
        .fetch_optional(&self.pool)
        .await?;
        let Some(r) = row else { return Ok(None) };
        let resource: Option<String> = r.get(2);
        let status: Option<i64> = r.get(3);
        let response: Option<String> = r.get(4);
        Ok(Some(IdemRecord {
            route: r.get(0),
            fingerprint: r.get(1),
            resource: resource.as_deref().map(json_col).transpose()?,
            response: status.zip(response).map(|(s, b)| (s as u16, b)),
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
        sqlx::query(
            "UPDATE idempotency SET status = ?, response = ? WHERE token_id = ? AND key = ? \
             AND status IS NULL",
        )
        .bind(status as i64)
        .bind(body)
        .bind(token_id)
        .bind(key)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Forgets idempotency records older than `max_age_ms`.
    pub async fn idem_purge(&self, max_age_ms: i64) -> Result<u64> {
        Ok(sqlx::query("DELETE FROM idempotency WHERE created_at < ?")
            .bind(now_ms() - max_age_ms)
            .execute(&self.pool)
            .await?
            .rows_affected())
    }
}
