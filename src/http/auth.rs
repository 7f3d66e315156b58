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
#[derive(Clone, Debug)]
pub struct Auth(pub TokenInfo);

impl Auth {
    /// Admin always passes; otherwise the role must be one of `roles`.
    pub fn require(&self, roles: &[Role]) -> Result<&TokenInfo, ApiError> {
        if self.0.role == Role::Admin || roles.contains(&self.0.role) {
            Ok(&self.0)
        } else {
            let names: Vec<&str> = roles.iter().map(|r| r.as_str()).collect();
            Err(ApiError::forbidden(format!(
                "a {} token cannot do this; it needs admin or {}",
                self.0.role.as_str(),
                names.join(" or ")
            ))
            .with("role", self.0.role.as_str()))
        }
    }
}

fn query_token(parts: &Parts) -> Option<String> {
    let q = parts.uri.query()?;
    q.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=')?;
        (k == "token").then(|| v.to_string())
    })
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
            Some(info) => Ok(Auth(info)),
            None => Err(ApiError::unauthorized("the token is not valid")),
        }
    }
}
