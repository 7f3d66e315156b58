//! Subjects: create, list, get, update, delete; and access tokens (admin).

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use crate::core::session::SegmentLengths;
use crate::service::AppState;
use crate::storage::{Role, SubjectRow};
use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// A subject.
#[derive(Debug, Serialize, ToSchema)]
pub struct Subject {
    pub id: i64,
    pub name: String,
    /// Free metadata (any JSON object).
    #[schema(value_type = Object)]
    pub metadata: serde_json::Value,
    /// Lower-body segment lengths in metres (`hip_width`, `thigh`, `shank`, `foot`), for the
    /// kinematic encoding when a session carries none.
    #[schema(value_type = Option<Object>)]
    pub segment_lengths: Option<serde_json::Value>,
    /// The model version live tracking uses (the chosen one, else the newest); null without models.
    pub active_model_version: Option<i64>,
    /// Unix milliseconds.
    pub created_at: i64,
    pub updated_at: i64,
}

impl From<SubjectRow> for Subject {
    fn from(r: SubjectRow) -> Subject {
        Subject {
            id: r.id,
            name: r.name,
            metadata: r.metadata,
            segment_lengths: r.segment_lengths,
            active_model_version: r.active_version,
            created_at: r.created_at,
            updated_at: r.updated_at,
        }
    }
}

/// A new subject.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewSubject {
    pub name: String,
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub metadata: Option<serde_json::Value>,
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub segment_lengths: Option<serde_json::Value>,
}

/// Changes to a subject; absent fields stay, `segment_lengths: null` clears them.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SubjectUpdate {
    pub name: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub metadata: Option<serde_json::Value>,
    #[serde(default, deserialize_with = "some_or_null")]
    #[schema(value_type = Option<Object>)]
    pub segment_lengths: Option<Option<serde_json::Value>>,
}

fn some_or_null<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Option<Option<serde_json::Value>>, D::Error> {
    Ok(Some(Option::deserialize(d)?))
}

fn check_name(name: &str) -> ApiResult<()> {
    if name.trim().is_empty() || name.len() > 200 {
        return Err(ApiError::invalid(
            "name",
            "name must be 1 to 200 characters, not blank",
        ));
    }
    Ok(())
}

fn check_metadata(m: &serde_json::Value) -> ApiResult<()> {
    if !m.is_object() {
        return Err(ApiError::invalid(
            "metadata",
            "metadata must be a JSON object",
        ));
    }
    Ok(())
}

fn check_lengths(v: &serde_json::Value) -> ApiResult<()> {
    let l: SegmentLengths = serde_json::from_value(v.clone()).map_err(|e| {
        ApiError::invalid(
            "segment_lengths",
            format!("segment_lengths: {e} (expected hip_width, thigh, shank, foot in metres)"),
        )
    })?;
    l.validate()
        .map_err(|e| ApiError::invalid(format!("segment_lengths.{}", e.field()), e.to_string()))
}

/// Parses a JSON body, turning serde's message into an `invalid` error.
pub fn parse_body<T: serde::de::DeserializeOwned>(body: &[u8]) -> ApiResult<T> {
    serde_json::from_slice(body).map_err(|e| {
        let msg = e.to_string();
        let field = super::error::serde_error_field(&msg)
            .unwrap_or("body")
            .to_string();
        ApiError::invalid(field, format!("request body: {msg}"))
    })
}

#[utoipa::path(post, path = "/api/v1/subjects", tag = "subjects",
    request_body = NewSubject,
    responses((status = 201, body = Subject), (status = 400, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_subject(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    body: axum::body::Bytes,
) -> ApiResult<(StatusCode, Json<Subject>)> {
    auth.require(&[Role::Analyst])?;
    let req: NewSubject = parse_body(&body)?;
    check_name(&req.name)?;
    let metadata = req.metadata.unwrap_or_else(|| serde_json::json!({}));
    check_metadata(&metadata)?;
    if let Some(l) = &req.segment_lengths {
        check_lengths(l)?;
    }
    let row = state
        .store
        .create_subject(req.name.trim(), &metadata, req.segment_lengths.as_ref())
        .await?;
    Ok((StatusCode::CREATED, Json(Subject::from(row))))
}

#[utoipa::path(get, path = "/api/v1/subjects", tag = "subjects",
    responses((status = 200, body = Vec<Subject>), (status = 401, body = ErrorBody),
              (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_subjects(
    State(state): State<Arc<AppState>>,
    auth: Auth,
) -> ApiResult<Json<Vec<Subject>>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let rows = state.store.subjects().await?;
    Ok(Json(rows.into_iter().map(Subject::from).collect()))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}", tag = "subjects",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Subject), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_subject(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
) -> ApiResult<Json<Subject>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let r = state.store.subject(id).await?;
    Ok(Json(Subject::from(r)))
}

#[utoipa::path(patch, path = "/api/v1/subjects/{id}", tag = "subjects",
    params(("id" = i64, Path, description = "Subject id")),
    request_body = SubjectUpdate,
    responses((status = 200, body = Subject), (status = 400, body = ErrorBody),
              (status = 404, body = ErrorBody), (status = 401, body = ErrorBody),
              (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn update_subject(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> ApiResult<Json<Subject>> {
    auth.require(&[Role::Analyst])?;
    let req: SubjectUpdate = parse_body(&body)?;
    if let Some(n) = &req.name {
        check_name(n)?;
    }
    if let Some(m) = &req.metadata {
        check_metadata(m)?;
    }
    if let Some(Some(l)) = &req.segment_lengths {
        check_lengths(l)?;
    }
    let r = state
        .store
        .update_subject(
            id,
            req.name.as_deref().map(str::trim),
            req.metadata.as_ref(),
            req.segment_lengths.as_ref().map(|o| o.as_ref()),
        )
        .await?;
    Ok(Json(Subject::from(r)))
}

/// `?force=true` deletes a subject that has models.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
pub struct DeleteQuery {
    #[serde(default)]
    pub force: bool,
}

#[utoipa::path(delete, path = "/api/v1/subjects/{id}", tag = "subjects",
    params(("id" = i64, Path, description = "Subject id"), DeleteQuery),
    responses((status = 204, description = "Deleted, with its sessions, models, evaluations and positions"),
              (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "The subject has models and force is not set"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn delete_subject(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
    Query(q): Query<DeleteQuery>,
) -> ApiResult<StatusCode> {
    auth.require(&[Role::Analyst])?;
    state.store.delete_subject(id, q.force).await?;
    state.hub.forget_subject(id);
    state.forget_models(id);
    Ok(StatusCode::NO_CONTENT)
}

/// A token to create.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewToken {
    pub role: Role,
    /// For gateways: the subjects it may stream for.
    #[serde(default)]
    pub subjects: Vec<i64>,
    #[serde(default)]
    pub label: Option<String>,
}

/// A created token: the secret is shown this once.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedToken {
    pub token: String,
    pub role: Role,
    pub subjects: Vec<i64>,
}

#[utoipa::path(post, path = "/api/v1/tokens", tag = "access",
    request_body = NewToken,
    responses((status = 201, body = CreatedToken), (status = 400, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_token(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    body: axum::body::Bytes,
) -> ApiResult<(StatusCode, Json<CreatedToken>)> {
    auth.require(&[])?;
    let req: NewToken = parse_body(&body)?;
    if req.role != Role::Gateway && !req.subjects.is_empty() {
        return Err(ApiError::invalid(
            "subjects",
            "only gateway tokens are bound to subjects",
        ));
    }
    let token =
        crate::service::create_token(&state.store, req.role, &req.subjects, req.label.as_deref())
            .await
            .map_err(|e| ApiError::from(e).with("field", "subjects"))?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedToken {
            token,
            role: req.role,
            subjects: req.subjects,
        }),
    ))
}
