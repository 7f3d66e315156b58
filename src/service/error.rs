//! The service layer's own error: what a use case can fail with, independent of HTTP. `http/`
//! maps it to the API's error body once (`http::error`), and the WebSocket handlers map the
//! stream errors to close codes (`service::messages::close`).

use crate::storage::StoreError;

/// Where in a request a problem is: the field path, and for files the file, line and frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Location {
    /// A path such as `frames[12].orientations[3]`, `name`, `session_ids[0]`.
    pub field: String,
    pub frame_index: Option<usize>,
    pub file: Option<String>,
    pub line: Option<usize>,
}

impl Location {
    pub fn field(field: impl Into<String>) -> Location {
        Location {
            field: field.into(),
            ..Location::default()
        }
    }
}

/// A failed use case.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is wrong; `at` names where.
    #[error("{message}")]
    Invalid { at: Box<Location>, message: String },
    /// `field` names the request field that held the id, where there is one.
    #[error("{what} {id} not found")]
    NotFound {
        what: &'static str,
        id: String,
        field: Option<String>,
    },
    /// The request contradicts the current state (a used session, a busy key).
    #[error("{0}")]
    Conflict(String),
    /// The caller may not do this.
    #[error("{0}")]
    Forbidden(String),
    /// The request (or a part of it) is larger than the service accepts.
    #[error("{message}")]
    TooLarge { field: String, message: String },
    /// The same `Idempotency-Key` came with another request.
    #[error("{0}")]
    IdempotencyMismatch(String),
    /// The service is at its limit for this kind of work; try again later.
    #[error("{0}")]
    Busy(String),
    /// A bug or a broken dependency: the message is logged, never shown to the client.
    #[error("{0}")]
    Internal(String),
    #[error(transparent)]
    Store(StoreError),
}

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> ServiceError {
        match e {
            StoreError::NotFound { what, id } => ServiceError::NotFound {
                what,
                id,
                field: None,
            },
            StoreError::Conflict(m) => ServiceError::Conflict(m),
            other => ServiceError::Store(other),
        }
    }
}

impl ServiceError {
    /// Invalid, naming the field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> ServiceError {
        ServiceError::Invalid {
            at: Box::new(Location::field(field)),
            message: message.into(),
        }
    }
    /// Invalid at a location.
    pub fn invalid_at(at: Location, message: impl Into<String>) -> ServiceError {
        ServiceError::Invalid {
            at: Box::new(at),
            message: message.into(),
        }
    }
    pub fn internal(message: impl Into<String>) -> ServiceError {
        ServiceError::Internal(message.into())
    }
    /// Names the request field of a not-found id (`session_ids[2]`).
    pub fn in_field(self, name: impl Into<String>) -> ServiceError {
        match self {
            ServiceError::NotFound { what, id, .. } => ServiceError::NotFound {
                what,
                id,
                field: Some(name.into()),
            },
            other => other,
        }
    }
    pub fn not_found(what: &'static str, id: impl ToString) -> ServiceError {
        ServiceError::NotFound {
            what,
            id: id.to_string(),
            field: None,
        }
    }
}

pub type ServiceResult<T> = Result<T, ServiceError>;
