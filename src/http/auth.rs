//! Bearer-token access. Every route but `/healthz` (and the static pages and docs) takes
//! `Authorization: Bearer <token>`; the WebSocket routes also take `?token=` for browsers, which
//! cannot set headers on a WebSocket. 401 without a valid token, 403 for the wrong role.

use super::error::ApiError;
use crate::service::{AppState, token_hash};
use crate::storage::{Role, TokenInfo};
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use std::sync::Arc;

/// The caller's token.
#[derive(Clone)]
pub struct Auth {
    pub info: TokenInfo,
    /// The secret as presented (kept in memory for this request only: idempotency records seal
    /// token secrets with a key derived from it).
    pub bearer: String,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Auth")
            .field("info", &self.info)
            .finish_non_exhaustive()
    }
}

impl Auth {
    /// Admin always passes; otherwise the role must be one of `roles`.
    pub fn require(&self, roles: &[Role]) -> Result<&TokenInfo, ApiError> {
        if self.info.role == Role::Admin || roles.contains(&self.info.role) {
            Ok(&self.info)
        } else {
            let names: Vec<&str> = roles.iter().map(|r| r.as_str()).collect();
            Err(ApiError::forbidden(format!(
                "{} {} token cannot do this; it needs admin or {}",
                if self.info.role == Role::Analyst {
                    "an"
                } else {
                    "a"
                },
                self.info.role.as_str(),
                names.join(" or ")
            ))
            .with("role", self.info.role.as_str()))
        }
    }
}

fn query_token(parts: &Parts) -> Option<String> {
    let q = parts.uri.query()?;
    form_urlencoded::parse(q.as_bytes())
        .find(|(k, _)| k == "token")
        .map(|(_, v)| v.into_owned())
}

impl FromRequestParts<Arc<AppState>> for Auth {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &Arc<AppState>,
    ) -> Result<Self, Self::Rejection> {
        let header = parts
            .headers
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .map(str::trim);
        let token = match header {
            Some(h) => match h
                .strip_prefix("Bearer ")
                .or_else(|| h.strip_prefix("bearer "))
            {
                Some(t) => Some(t.trim().to_string()),
                None => {
                    return Err(ApiError::unauthorized(
                        "Authorization header must be 'Bearer <token>'",
                    ));
                }
            },
            None if parts.uri.path().contains("/ws/") => query_token(parts),
            None => None,
        };
        let Some(token) = token else {
            return Err(ApiError::unauthorized(
                "a token is needed: Authorization: Bearer <token>",
            ));
        };
        match state.store.token_by_hash(&token_hash(&token)).await? {
            Some(info) => Ok(Auth {
                info,
                bearer: token,
            }),
            None => Err(ApiError::unauthorized("the token is not valid")),
        }
    }
}
