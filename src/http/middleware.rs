//! Layers around every route: request spans with the token redacted, security headers, panics
//! turned into the API's 500, and the HTTP metrics.

use super::error::{ApiError, internal_error};
use crate::service::AppState;
use crate::service::metrics::HttpLabels;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::sync::Arc;
use std::time::Instant;

/// The query string with the value of `token` replaced, for logs (at every level: the span is
/// the only place the URI is recorded).
pub fn redact_query(q: &str) -> String {
    q.split('&')
        .map(|kv| match kv.split_once('=') {
            Some((k, _)) if k.eq_ignore_ascii_case("token") => format!("{k}=REDACTED"),
            _ => kv.to_string(),
        })
        .collect::<Vec<_>>()
        .join("&")
}

/// Request spans: method and path, and the query with `token` redacted.
#[derive(Clone, Copy, Debug)]
pub struct RedactedSpan;

impl<B> tower_http::trace::MakeSpan<B> for RedactedSpan {
    fn make_span(&mut self, req: &axum::http::Request<B>) -> tracing::Span {
        let query = req.uri().query().map(redact_query).unwrap_or_default();
        tracing::info_span!(
            "request",
            method = %req.method(),
            path = %req.uri().path(),
            query = %query,
        )
    }
}

/// The policy of every response that does not set its own: same-origin everything, no framing,
/// no sniffing, no referrer. Inline styles are allowed (the plots and Swagger UI set element
/// styles); scripts only from the server.
const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
     img-src 'self' data: blob:; connect-src 'self'; font-src 'self' data:; object-src 'none'; \
     base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

pub async fn security_headers(req: Request, next: Next) -> Response {
    let mut r = next.run(req).await;
    let h = r.headers_mut();
    for (name, value) in [
        (header::CONTENT_SECURITY_POLICY, CSP),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        (header::REFERRER_POLICY, "no-referrer"),
        (header::X_FRAME_OPTIONS, "DENY"),
    ] {
        if !h.contains_key(&name) {
            h.insert(name, HeaderValue::from_static(value));
        }
    }
    r
}

/// A panic in a handler becomes the API's 500 (with an incident id in the log) instead of a
/// dropped connection; the process and every other request go on.
pub async fn catch_panics(req: Request, next: Next) -> Response {
    use futures_util::FutureExt;
    match std::panic::AssertUnwindSafe(next.run(req))
        .catch_unwind()
        .await
    {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into());
            internal_error(&format!("panic in a request handler: {msg}")).into_response()
        }
    }
}

/// Counts requests by method, route template and status, with their duration.
pub async fn http_metrics(
    State(state): State<Arc<AppState>>,
    req: Request,
    next: Next,
) -> Response {
    // `{id}` written `:id`: braces in label values trip up some exposition-format parsers.
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().replace('{', ":").replace('}', ""))
        .unwrap_or_else(|| {
            if req.uri().path().starts_with("/docs") {
                "/docs".into()
            } else {
                "static".into()
            }
        });
    let method = req.method().to_string();
    let started = Instant::now();
    let r = next.run(req).await;
    let labels = HttpLabels {
        method,
        route,
        status: r.status().as_u16(),
    };
    state.metrics.http_requests.get_or_create(&labels).inc();
    state
        .metrics
        .http_duration
        .get_or_create(&labels)
        .observe(started.elapsed().as_secs_f64());
    r
}

/// `/metrics` takes an admin token or the configured metrics token.
pub async fn metrics_auth(state: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|h| h.trim().strip_prefix("Bearer "))
        .map(str::trim)
        .ok_or_else(|| {
            ApiError::unauthorized("a token is needed: Authorization: Bearer <token>")
        })?;
    let hash = crate::service::token_hash(bearer);
    if state.metrics_token.as_deref() == Some(hash.as_str()) {
        return Ok(());
    }
    match state.store.token_by_hash(&hash).await? {
        Some(t) if t.role == crate::storage::Role::Admin => Ok(()),
        Some(_) => Err(ApiError::forbidden(
            "/metrics needs an admin token or the metrics token",
        )),
        None => Err(ApiError::unauthorized("the token is not valid")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_redacted_from_queries() {
        assert_eq!(
            redact_query("subjects=1,2&token=pt_secret"),
            "subjects=1,2&token=REDACTED"
        );
        assert_eq!(redact_query("TOKEN=x"), "TOKEN=REDACTED");
        assert_eq!(redact_query("a=1"), "a=1");
    }
}
