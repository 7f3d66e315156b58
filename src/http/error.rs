//! The one error shape of the API: `{"error": {"code", "message", "details"}}`, where `details`
//! names the field (`field`) and, for frames, the index (`frame_index`).

use crate::service::error::ServiceError;
use crate::storage::StoreError;
use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// An API error.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub details: serde_json::Value,
}

/// The error body.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// What went wrong.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: `unauthorized`, `forbidden`, `not_found`, `invalid`, `conflict`,
    /// `unsupported_media_type`, `too_large`, `idempotency_mismatch`, `not_websocket`, `busy`,
    /// `internal`.
    pub code: String,
    /// For people.
    pub message: String,
    /// `field` (a path such as `frames[12].orientations[3]`), `frame_index`, `file`, `line`, and
    /// for internal errors `incident` (the id of the log line with the cause).
    #[schema(value_type = Object)]
    pub details: serde_json::Value,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            details: serde_json::json!({}),
        }
    }
    /// 400 naming the field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> ApiError {
        let field = field.into();
        ApiError {
            details: serde_json::json!({ "field": field }),
            ..ApiError::new(StatusCode::BAD_REQUEST, "invalid", message)
        }
    }
    pub fn unauthorized(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
    }
    pub fn forbidden(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::FORBIDDEN, "forbidden", message)
    }
    pub fn not_found(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::NOT_FOUND, "not_found", message)
    }
    pub fn conflict(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::CONFLICT, "conflict", message)
    }
    /// 413 naming what was too large.
    pub fn too_large(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "too_large", message)
    }
    /// Adds a detail.
    pub fn with(mut self, key: &str, value: impl Into<serde_json::Value>) -> ApiError {
        self.details[key] = value.into();
        self
    }
    pub fn body(&self) -> serde_json::Value {
        serde_json::json!({"error": {"code": self.code, "message": self.message, "details": self.details}})
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(code = self.code, message = %self.message, "request failed");
        }
        (self.status, Json(self.body())).into_response()
    }
}

/// A short random reference that ties a client's generic "internal error" to the log line with
/// the cause.
fn incident_id() -> String {
    let mut b = [0u8; 6];
    let _ = getrandom::fill(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// An internal error as the client sees it: a generic message and an id; the cause goes to the
/// log under the same id, never to the client.
pub fn internal_error(cause: &dyn std::fmt::Display) -> ApiError {
    let id = incident_id();
    tracing::error!(incident = %id, cause = %cause, "internal error");
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        "internal",
        format!("internal error (incident {id}; the cause is in the service log)"),
    )
    .with("incident", id)
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> ApiError {
        match e {
            ServiceError::Invalid { at, message } => {
                let mut err = ApiError::invalid(at.field, message);
                if let Some(i) = at.frame_index {
                    err = err.with("frame_index", i);
                }
                if let Some(f) = at.file {
                    err = err.with("file", f);
                }
                if let Some(l) = at.line {
                    err = err.with("line", l);
                }
                err
            }
            ServiceError::NotFound {
                ref field,
                ref what,
                ref id,
            } => {
                let err = ApiError::not_found(format!("{what} {id} not found"));
                let field = field.clone();
                match field {
                    Some(f) => err.with("field", f),
                    None => err,
                }
            }
            ServiceError::Conflict(m) => ApiError::conflict(m),
            ServiceError::Forbidden(m) => ApiError::forbidden(m),
            ServiceError::TooLarge { field, message } => {
                ApiError::too_large(message).with("field", field)
            }
            ServiceError::IdempotencyMismatch(m) => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "idempotency_mismatch", m)
                    .with("field", "Idempotency-Key")
            }
            ServiceError::Busy(m) => ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", m),
            ServiceError::Internal(m) => internal_error(&m),
            ServiceError::Store(s) => internal_error(&s),
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        ApiError::from(ServiceError::from(e))
    }
}

/// Result of a handler.
pub type ApiResult<T> = Result<T, ApiError>;
