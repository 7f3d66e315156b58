//! The `Idempotency-Key` header of the creating POSTs, between the handler and
//! [`crate::service::idempotency`]: reads the header, runs the request at most once per key and
//! answers with the first answer again (`Idempotent-Replayed: true`) on a retry.

use super::auth::Auth;
use super::error::{ApiError, ApiResult};
use crate::service::AppState;
use crate::service::error::ServiceResult;
use crate::service::idempotency::{self, Answer, IdemRequest};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use std::future::Future;

/// The header.
pub const HEADER: &str = "idempotency-key";

/// The idempotency request of a call, if it has the header. `parts` are the request's body
/// parts as they define "the same request" (the JSON body, or the multipart parts).
pub fn request(
    headers: &HeaderMap,
    auth: &Auth,
    route: &str,
    parts: &[&[u8]],
) -> ApiResult<Option<IdemRequest>> {
    let Some(v) = headers.get(HEADER) else {
        return Ok(None);
    };
    let key = v.to_str().map_err(|_| {
        ApiError::invalid("Idempotency-Key", "Idempotency-Key must be visible ASCII")
    })?;
    Ok(Some(IdemRequest::new(
        auth.info.id,
        &auth.bearer,
        key,
        route,
        parts,
    )?))
}

/// A JSON answer.
pub fn answer<T: serde::Serialize>(status: StatusCode, body: &T) -> ServiceResult<Answer> {
    let text = serde_json::to_string(body)
        .map_err(|e| crate::service::error::ServiceError::internal(e.to_string()))?;
    Ok((status.as_u16(), text))
}

/// Runs a creating request at most once per key (see [`idempotency::run`]).
pub async fn run<C, CF, R, RF>(
    state: &AppState,
    req: Option<IdemRequest>,
    create: C,
    render: R,
) -> ApiResult<Response>
where
    C: FnOnce(Option<IdemRequest>) -> CF,
    CF: Future<Output = ServiceResult<Answer>>,
    R: FnOnce(serde_json::Value, IdemRequest) -> RF,
    RF: Future<Output = ServiceResult<Answer>>,
{
    let ((status, body), replayed) = idempotency::run(&state.store, req, create, render).await?;
    let status = StatusCode::from_u16(status).unwrap_or(StatusCode::OK);
    let mut r = (
        status,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response();
    if replayed {
        r.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(r)
}

/// The id `name` of an idempotency record's created resource.
pub fn resource_id(res: &serde_json::Value, name: &str) -> ServiceResult<i64> {
    res[name].as_i64().ok_or_else(|| {
        crate::service::error::ServiceError::internal(format!(
            "idempotency record without {name}: {res}"
        ))
    })
}
