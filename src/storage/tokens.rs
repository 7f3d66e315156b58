//! Storage of access tokens and their roles.

use super::*;

/// Roles of access tokens.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Everything.
    Admin,
    /// Subjects, sessions, training, evaluation (and reading positions).
    Analyst,
    /// Read positions and models, watch live.
    Operator,
    /// Stream for the subjects the token is bound to, nothing else.
    Gateway,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Analyst => "analyst",
            Role::Operator => "operator",
            Role::Gateway => "gateway",
        }
    }
}

impl FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Role, String> {
        match s {
            "admin" => Ok(Role::Admin),
            "analyst" => Ok(Role::Analyst),
            "operator" => Ok(Role::Operator),
            "gateway" => Ok(Role::Gateway),
            _ => Err(format!(
                "unknown role {s:?}: expected admin, analyst, operator or gateway"
            )),
        }
    }
}

/// A token as the service knows it (never the secret itself).
#[derive(Clone, Debug, PartialEq)]
pub struct TokenInfo {
    pub id: i64,
    pub role: Role,
    /// For gateways: the subjects it may stream for.
    pub subjects: Vec<i64>,
}

/// How long an unshown first admin token is taken to be another replica's, starting at the same
/// time (on PostgreSQL).
pub const UNSHOWN_GRACE_MS: i64 = 60_000;
/// The advisory lock replicas take turns under to create the first admin token.
const FIRST_ADMIN_LOCK: i64 = 0x7074_6164; // "ptad"

impl Store {
    /// Stores a token's hash with its role and subjects; returns its id. Subjects must exist.
    pub async fn insert_token(
        &self,
        hash: &str,
        role: Role,
        subjects: &[i64],
        label: Option<&str>,
        idem: Option<&IdemClaim>,
    ) -> Result<i64> {
        let mut tx = self.write_tx().await?;
        let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
                "INSERT INTO tokens (hash, role, label, created_at) VALUES ($1, $2, $3, $4) \
                 RETURNING id")
                .bind(hash)
                .bind(role.as_str())
                .bind(label)
                .bind(now_ms())
                .fetch_one(&mut *c)
                .await)?;
        for s in subjects {
            let exists: Option<i64> = on_tx!(&mut tx, c => sqlx::query_scalar("SELECT id FROM subjects WHERE id = $1")
                .bind(s)
                .fetch_optional(&mut *c)
                .await)?;
            if exists.is_none() {
                return Err(not_found("subject", s));
            }
            on_tx!(&mut tx, c => sqlx::query("INSERT INTO token_subjects (token_id, subject_id) VALUES ($1, $2)")
                .bind(id)
                .bind(s)
                .execute(&mut *c)
                .await.map(|r| r.rows_affected()))?;
        }
        Self::claim(&mut tx, idem, serde_json::json!({ "token_id": id })).await?;
        tx.commit().await?;
        Ok(id)
    }

    /// Creates the first admin token, marked unshown, replacing an earlier first admin token
    /// that was never shown. Returns `None` (creating nothing) when other tokens exist.
    ///
    /// On PostgreSQL, replicas starting together take turns (an advisory lock), and an unshown
    /// token younger than [`UNSHOWN_GRACE_MS`] is another replica's, printing it now: it is
    /// kept, and this start creates none. SQLite has one process, whose earlier start it is.
    pub async fn first_admin_token(&self, hash: &str) -> Result<Option<i64>> {
        let mut tx = self.write_tx().await?;
        let before = match &mut tx {
            Tx::Sqlite(_) => i64::MAX,
            Tx::Postgres(t) => {
                sqlx::query("SELECT pg_advisory_xact_lock($1)")
                    .bind(FIRST_ADMIN_LOCK)
                    .execute(&mut **t)
                    .await?;
                now_ms() - UNSHOWN_GRACE_MS
            }
        };
        on_tx!(&mut tx, c => sqlx::query(
            "DELETE FROM tokens WHERE unshown = TRUE AND created_at < $1",
        )
        .bind(before)
        .execute(&mut *c)
        .await.map(|r| r.rows_affected()))?;
        let n: i64 = on_tx!(&mut tx, c => sqlx::query_scalar("SELECT COUNT(*) FROM tokens")
            .fetch_one(&mut *c)
            .await)?;
        if n > 0 {
            tx.commit().await?;
            return Ok(None);
        }
        let id: i64 = on_tx!(&mut tx, c => sqlx::query_scalar(
            "INSERT INTO tokens (hash, role, label, created_at, unshown) \
             VALUES ($1, 'admin', 'first admin', $2, TRUE) RETURNING id",
        )
        .bind(hash)
        .bind(now_ms())
        .fetch_one(&mut *c)
        .await)?;
        tx.commit().await?;
        Ok(Some(id))
    }

    /// Records that a token's secret was shown.
    pub async fn token_shown(&self, id: i64) -> Result<()> {
        on_pool!(self, p => sqlx::query("UPDATE tokens SET unshown = FALSE WHERE id = $1")
            .bind(id)
            .execute(p)
            .await.map(|r| r.rows_affected()))?;
        Ok(())
    }

    /// A token's label (`None` when it has none or does not exist).
    pub async fn token_label(&self, id: i64) -> Result<Option<String>> {
        let label: Option<Option<String>> = on_pool!(self, p => sqlx::query_scalar("SELECT label FROM tokens WHERE id = $1")
            .bind(id)
            .fetch_optional(p)
            .await)?;
        Ok(label.flatten())
    }

    /// The token with this hash, if any.
    pub async fn token_by_hash(&self, hash: &str) -> Result<Option<TokenInfo>> {
        let row: Option<(i64, String)> = on_pool!(self, p => sqlx::query_as("SELECT id, role FROM tokens WHERE hash = $1")
            .bind(hash)
            .fetch_optional(p)
            .await)?;
        let Some((id, role)) = row else {
            return Ok(None);
        };
        let subjects: Vec<i64> = on_pool!(self, p => sqlx::query_scalar(
            "SELECT subject_id FROM token_subjects WHERE token_id = $1 ORDER BY subject_id",
        )
        .bind(id)
        .fetch_all(p)
        .await)?;
        Ok(Some(TokenInfo {
            id,
            role: role.parse().map_err(StoreError::Conflict)?,
            subjects,
        }))
    }
}
