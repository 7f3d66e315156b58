//! Parsing at the edge: JSON bodies, path parameters and query strings whose rejections are the
//! API's own JSON error naming the field (axum's own extractors answer `400 text/plain`).
//!
//! - [`ApiJson`]: the body must be a JSON object (a derived struct would also accept an array of
//!   its fields), at most [`MAX_JSON_BYTES`]; unknown and missing fields are named by their path
//!   (serde_path_to_error); over the limit is 413.
//! - [`ApiPath`]: path parameters; an id that is not an integer (or overflows i64) names the
//!   parameter.
//! - [`ApiQuery`]: the query string, with the offending parameter named.

use super::error::ApiError;
use crate::service::messages::path_and_message;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use serde::de::DeserializeOwned;

/// Largest JSON request body of the small routes (subjects, tokens, training, evaluations),
/// bytes. The largest legitimate one is a training or evaluation request with a few thousand
/// session ids (tens of kilobytes); names are capped at 200 characters and metadata at
/// [`crate::service::limits::MAX_METADATA_BYTES`]. Session JSON uploads have their own limit.
pub const MAX_JSON_BYTES: usize = 1 << 20;

/// A JSON object body, parsed into `T`.
pub struct ApiJson<T>(pub T);

/// The body's bytes, or 413 over `limit`.
pub async fn body_bytes(req: Request, limit: usize) -> Result<axum::body::Bytes, ApiError> {
    axum::body::to_bytes(req.into_body(), limit)
        .await
        .map_err(|e| {
            if is_length_limit(&e) {
                ApiError::too_large(format!("the request body is larger than {limit} bytes"))
                    .with("field", "body")
                    .with("limit", limit)
            } else {
                ApiError::invalid("body", format!("reading the body: {e}"))
            }
        })
}

/// Whether an error (or its cause) is a body length limit.
pub fn is_length_limit(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cur {
        if c.is::<http_body_util::LengthLimitError>() {
            return true;
        }
        cur = c.source();
    }
    false
}

/// Parses a JSON object into `T`, naming the offending field by its path.
pub fn parse_json_object<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let v: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| ApiError::invalid("body", format!("request body: not JSON: {e}")))?;
    if !v.is_object() {
        return Err(ApiError::invalid(
            "body",
            "request body: expected a JSON object",
        ));
    }
    serde_path_to_error::deserialize(v).map_err(|e| {
        let (field, inner) = path_and_message(e);
        let field = if field.is_empty() {
            "body".into()
        } else {
            field
        };
        ApiError::invalid(field, format!("request body: {inner}"))
    })
}

/// A JSON object body parsed into `T`, with its bytes (an idempotency fingerprint).
pub struct ApiJsonRaw<T>(pub T, pub axum::body::Bytes);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, s: &S) -> Result<Self, Self::Rejection> {
        let ApiJsonRaw(v, _) = ApiJsonRaw::from_request(req, s).await?;
        Ok(ApiJson(v))
    }
}

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for ApiJsonRaw<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, _: &S) -> Result<Self, Self::Rejection> {
        let ok = req
            .headers()
            .get(axum::http::header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map(|v| {
                let essence = v.split(';').next().unwrap_or("").trim();
                essence.eq_ignore_ascii_case("application/json")
                    || essence.to_ascii_lowercase().ends_with("+json")
            })
            .unwrap_or(false);
        if !ok {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "expected Content-Type: application/json",
            )
            .with("field", "Content-Type"));
        }
        let bytes = body_bytes(req, MAX_JSON_BYTES).await?;
        let v = parse_json_object(&bytes)?;
        Ok(ApiJsonRaw(v, bytes))
    }
}

/// Path parameters.
pub struct ApiPath<T>(pub T);

impl<T: DeserializeOwned + Send, S: Send + Sync> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        use axum::extract::rejection::PathRejection;
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(ApiPath(v)),
            Err(PathRejection::FailedToDeserializePathParams(e)) => {
                let raw: Vec<(String, String)> =
                    match axum::extract::RawPathParams::from_request_parts(parts, state).await {
                        Ok(r) => r
                            .iter()
                            .map(|(k, v)| (k.to_string(), v.to_string()))
                            .collect(),
                        Err(_) => Vec::new(),
                    };
                let kind = e.into_kind();
                let field = path_field(&kind, &raw);
                Err(ApiError::invalid(
                    field.clone(),
                    format!("path parameter {field}: {kind}"),
                ))
            }
            Err(e) => Err(ApiError::internal_status(e.status(), e.body_text())),
        }
    }
}

/// The path parameter an error is about: named by the error, or found by its position or value.
fn path_field(kind: &axum::extract::path::ErrorKind, raw: &[(String, String)]) -> String {
    use axum::extract::path::ErrorKind;
    let by = |pick: Option<&(String, String)>| pick.map(|(k, _)| k.clone());
    match kind {
        ErrorKind::ParseErrorAtKey { key, .. } | ErrorKind::DeserializeError { key, .. } => {
            Some(key.clone())
        }
        ErrorKind::ParseErrorAtIndex { index, .. } => by(raw.get(*index)),
        ErrorKind::ParseError { value, .. } => by(raw.iter().find(|(_, v)| v == value)),
        _ => None,
    }
    .unwrap_or_else(|| "path".into())
}

/// The query string.
pub struct ApiQuery<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        let q = parts.uri.query().unwrap_or("");
        parse_query(q).map(ApiQuery)
    }
}

/// Parses a query string into `T`, naming the parameter that is wrong.
pub fn parse_query<T: DeserializeOwned>(q: &str) -> Result<T, ApiError> {
    let de = serde_urlencoded::Deserializer::new(form_urlencoded::parse(q.as_bytes()));
    serde_path_to_error::deserialize(de).map_err(|e| {
        let (field, inner) = path_and_message(e);
        let field = if field.is_empty() {
            "query".into()
        } else {
            field
        };
        ApiError::invalid(field.clone(), format!("query parameter {field}: {inner}"))
    })
}

impl ApiError {
    /// An error of axum's own with its status (not a client's data problem).
    pub fn internal_status(status: StatusCode, message: String) -> ApiError {
        let code = if status.is_server_error() {
            "internal"
        } else {
            "invalid"
        };
        ApiError::new(status, code, message)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Q {
        force: Option<bool>,
        to: Option<f64>,
    }

    #[test]
    fn query_errors_name_the_parameter() {
        let e = parse_query::<Q>("force=null").unwrap_err();
        assert_eq!(e.details["field"], "force");
        let e = parse_query::<Q>("to=null").unwrap_err();
        assert_eq!(e.details["field"], "to");
        let e = parse_query::<Q>("nope=1").unwrap_err();
        assert_eq!(e.details["field"], "nope", "{}", e.message);
        assert!(parse_query::<Q>("force=true&to=1.5").is_ok());
    }

    #[test]
    fn json_bodies_must_be_objects_and_name_nested_fields() {
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct B {
            a: Vec<u32>,
        }
        let e = parse_json_object::<B>(b"[[1]]").unwrap_err();
        assert_eq!(e.details["field"], "body");
        let e = parse_json_object::<B>(br#"{"a": [1, "x"]}"#).unwrap_err();
        assert_eq!(e.details["field"], "a[1]");
        let e = parse_json_object::<B>(b"{}").unwrap_err();
        assert_eq!(e.details["field"], "a");
    }
}
