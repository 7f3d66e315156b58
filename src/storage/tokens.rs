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
        let id =
            sqlx::query("INSERT INTO tokens (hash, role, label, created_at) VALUES (?, ?, ?, ?)")
                .bind(hash)
                .bind(role.as_str())
                .bind(label)
                .bind(now_ms())
                .execute(&mut *tx)
                .await?
                .last_insert_rowid();
        for s in subjects {
            let exists: Option<i64> = sqlx::query_scalar("SELECT id FROM subjects WHERE id = ?")
                .bind(s)
                .fetch_optional(&mut *tx)
                .await?;
            if exists.is_none() {
                return Err(not_found("subject", s));
            }
            sqlx::query("INSERT INTO token_subjects (token_id, subject_id) VALUES (?, ?)")
                .bind(id)
                .bind(s)
                .execute(&mut *tx)
                .await?;
        }
        Self::claim(&mut tx, idem, serde_json::json!({ "token_id": id })).await?;
        tx.commit().await?;
        Ok(id)
    }

    /// Creates the first admin token, marked unshown, replacing an earlier first admin token
    /// that was never shown. Returns `None` (creating nothing) when other tokens exist.
    pub async fn first_admin_token(&self, hash: &str) -> Result<Option<i64>> {
        let mut tx = self.write_tx().await?;
        sqlx::query("DELETE FROM tokens WHERE unshown = 1")
            .execute(&mut *tx)
            .await?;
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM tokens")
            .fetch_one(&mut *tx)
            .await?;
        if n > 0 {
            tx.commit().await?;
            return Ok(None);
        }
        let id = sqlx::query(
            "INSERT INTO tokens (hash, role, label, created_at, unshown) \
             VALUES (?, 'admin', 'first admin', ?, 1)",
        )
        .bind(hash)
        .bind(now_ms())
        .execute(&mut *tx)
        .await?
        .last_insert_rowid();
        tx.commit().await?;
        Ok(Some(id))
    }

    /// Records that a token's secret was shown.
    pub async fn token_shown(&self, id: i64) -> Result<()> {
        sqlx::query("UPDATE tokens SET unshown = 0 WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The token with this hash, if any.
    pub async fn token_by_hash(&self, hash: &str) -> Result<Option<TokenInfo>> {
        let row = sqlx::query("SELECT id, role FROM tokens WHERE hash = ?")
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let id: i64 = row.get(0);
        let role: String = row.get(1);
        let subjects: Vec<i64> = sqlx::query_scalar(
            "SELECT subject_id FROM token_subjects WHERE token_id = ? ORDER BY subject_id",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?;
        Ok(Some(TokenInfo {
            id,
            role: role.parse().map_err(StoreError::Conflict)?,
            subjects,
        }))
    }
}
