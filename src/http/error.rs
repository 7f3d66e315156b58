//! The one error shape of the API: `{"error": {"code", "message", "details"}}`, where `details`
//! names the field (`field`) and, for frames, the index (`frame_index`).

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
    /// `unsupported_media_type`, `too_large`, `internal`.
    pub code: String,
    /// For people.
    pub message: String,
    /// `field` (a path such as `frames[12].orientations[3]`), `frame_index`, and more where known.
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
    /// 400 naming the field and the frame.
    pub fn invalid_frame(
        field: impl Into<String>,
        frame_index: Option<usize>,
        message: impl Into<String>,
    ) -> ApiError {
        let mut e = ApiError::invalid(field, message);
        if let Some(i) = frame_index {
            e.details["frame_index"] = i.into();
        }
        e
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
    pub fn internal(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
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

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        match e {
            StoreError::NotFound { .. } => ApiError::not_found(e.to_string()),
            StoreError::Conflict(m) => ApiError::conflict(m),
            other => ApiError::internal(other.to_string()),
        }
    }
}

/// The field serde names in a message such as "unknown field `x`" or "missing field `x`".
pub fn serde_error_field(msg: &str) -> Option<&str> {
    if msg.contains("field") {
        msg.split('`').nth(1)
    } else {
        None
    }
}

/// Result of a handler.
pub type ApiResult<T> = Result<T, ApiError>;
