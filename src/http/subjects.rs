//! Subjects: create, list, get, update, delete; and access tokens (admin).

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiJsonRaw, ApiPath, ApiQuery};
use super::idem;
use crate::core::session::SegmentLengths;
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::idempotency::{self, Answer};
use crate::service::{AppState, limits};
use crate::storage::{Role, SubjectRow};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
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
    /// 1 to 200 characters, not blank, no control characters.
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001F\u007F-\u009F]*[^\s\u0000-\u001F\u007F-\u009F][^\u0000-\u001F\u007F-\u009F]*$"
    )]
    pub name: String,
    /// Free metadata: a JSON object of at most 16 KiB.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub metadata: Option<serde_json::Value>,
    #[serde(default)]
    #[schema(value_type = Option<SegmentLengthsDoc>)]
    pub segment_lengths: Option<serde_json::Value>,
}

/// Changes to a subject; absent fields stay, `segment_lengths: null` clears them.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SubjectUpdate {
    /// 1 to 200 characters, not blank, no control characters.
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001F\u007F-\u009F]*[^\s\u0000-\u001F\u007F-\u009F][^\u0000-\u001F\u007F-\u009F]*$"
    )]
    pub name: Option<String>,
    /// Free metadata: a JSON object of at most 16 KiB.
    #[schema(value_type = Option<Object>)]
    pub metadata: Option<serde_json::Value>,
    #[serde(default, deserialize_with = "some_or_null")]
    #[schema(value_type = Option<SegmentLengthsDoc>)]
    pub segment_lengths: Option<Option<serde_json::Value>>,
}

fn some_or_null<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Option<Option<serde_json::Value>>, D::Error> {
    Ok(Some(Option::deserialize(d)?))
}

/// Lower-body segment lengths in metres, each in (0, 100].
#[derive(ToSchema)]
#[schema(as = SegmentLengths)]
#[allow(dead_code)]
pub struct SegmentLengthsDoc {
    /// Distance between the two hip joints.
    #[schema(exclusive_minimum = 0.0, maximum = 100.0)]
    hip_width: f64,
    /// Hip to knee.
    #[schema(exclusive_minimum = 0.0, maximum = 100.0)]
    thigh: f64,
    /// Knee to ankle.
    #[schema(exclusive_minimum = 0.0, maximum = 100.0)]
    shank: f64,
    /// Ankle to toe joint.
    #[schema(exclusive_minimum = 0.0, maximum = 100.0)]
    foot: f64,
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

fn subject_answer(row: SubjectRow, status: StatusCode) -> ServiceResult<Answer> {
    idem::answer(status, &Subject::from(row))
}

#[utoipa::path(post, path = "/api/v1/subjects", tag = "subjects",
    request_body = NewSubject,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again (1 to 255 visible ASCII characters; kept 24 hours)")),
    responses((status = 201, body = Subject), (status = 400, body = ErrorBody),
              (status = 413, body = ErrorBody, description = "Body over 1 MiB, or metadata over 16 KiB"),
              (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "The Idempotency-Key was used with another request"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_subject(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    headers: HeaderMap,
    ApiJsonRaw(req, raw): ApiJsonRaw<NewSubject>,
) -> ApiResult<Response> {
    auth.require(&[Role::Analyst])?;
    limits::check_name("name", &req.name)?;
    let metadata = req.metadata.unwrap_or_else(|| serde_json::json!({}));
    limits::check_metadata(&metadata)?;
    if let Some(l) = &req.segment_lengths {
        check_lengths(l)?;
    }
    let idem = idem::request(&headers, &auth, "POST /api/v1/subjects", &[&raw])?;
    let store = &state.store;
    idem::run(
        &state,
        idem,
        |claim| async move {
            let row = store
                .create_subject(
                    req.name.trim(),
                    &metadata,
                    req.segment_lengths.as_ref(),
                    claim.as_ref().map(|c| &c.claim),
                )
                .await?;
            subject_answer(row, StatusCode::CREATED)
        },
        |res, _| async move {
            let row = store
                .subject(idem::resource_id(&res, "subject_id")?)
                .await?;
            subject_answer(row, StatusCode::CREATED)
        },
    )
    .await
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
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Subject>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let r = state.store.subject(id).await?;
    Ok(Json(Subject::from(r)))
}

#[utoipa::path(patch, path = "/api/v1/subjects/{id}", tag = "subjects",
    params(("id" = i64, Path, description = "Subject id")),
    request_body = SubjectUpdate,
    responses((status = 200, body = Subject), (status = 400, body = ErrorBody),
              (status = 404, body = ErrorBody), (status = 413, body = ErrorBody),
              (status = 415, body = ErrorBody), (status = 401, body = ErrorBody),
              (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn update_subject(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    ApiJson(req): ApiJson<SubjectUpdate>,
) -> ApiResult<Json<Subject>> {
    auth.require(&[Role::Analyst])?;
    if let Some(n) = &req.name {
        limits::check_name("name", n)?;
    }
    if let Some(m) = &req.metadata {
        limits::check_metadata(m)?;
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
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct DeleteQuery {
    /// `true` or `false` (default).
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
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<DeleteQuery>,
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
    /// For gateways (only): the subjects it may stream for, at most 10,000, each existing.
    #[serde(default)]
    #[schema(max_items = 10000)]
    pub subjects: Vec<i64>,
    /// 1 to 200 characters, not blank, no control characters.
    #[serde(default)]
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001F\u007F-\u009F]*[^\s\u0000-\u001F\u007F-\u009F][^\u0000-\u001F\u007F-\u009F]*$"
    )]
    pub label: Option<String>,
}

/// A created token: the secret is shown this once.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedToken {
    pub token: String,
    pub role: Role,
    pub subjects: Vec<i64>,
}

/// The calling token: its role, label and subjects (any token; what the dashboard shows and
/// which controls it offers).
#[utoipa::path(get, path = "/api/v1/tokens/self", tag = "access",
    responses((status = 200, body = crate::service::TokenSelf), (status = 401, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn token_self(
    State(state): State<Arc<AppState>>,
    auth: Auth,
) -> ApiResult<Json<crate::service::TokenSelf>> {
    let info = auth.require(&[Role::Analyst, Role::Operator, Role::Gateway])?;
    Ok(Json(crate::service::token_self(&state.store, info).await?))
}

#[utoipa::path(post, path = "/api/v1/tokens", tag = "access",
    request_body = NewToken,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again, secret included (kept sealed with a key derived from the caller's token; 24 hours)")),
    responses((status = 201, body = CreatedToken), (status = 400, body = ErrorBody, description = "Invalid; `subjects` only for gateway tokens"),
              (status = 404, body = ErrorBody, description = "A subject in `subjects` does not exist"),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "The Idempotency-Key was used with another request"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_token(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    headers: HeaderMap,
    ApiJsonRaw(req, raw): ApiJsonRaw<NewToken>,
) -> ApiResult<Response> {
    auth.require(&[])?;
    let idem = idem::request(&headers, &auth, "POST /api/v1/tokens", &[&raw])?;
    let store = &state.store;
    let (role, subjects) = (req.role, req.subjects.clone());
    idem::run(
        &state,
        idem,
        |claim| async move {
            let token = crate::service::create_token(
                store,
                req.role,
                &req.subjects,
                req.label.as_deref(),
                claim.as_ref().map(|c| (&c.claim, &c.seal)),
            )
            .await?;
            idem::answer(
                StatusCode::CREATED,
                &CreatedToken {
                    token,
                    role: req.role,
                    subjects: req.subjects,
                },
            )
        },
        |res, r| async move {
            let token = res["sealed_token"]
                .as_str()
                .and_then(|s| idempotency::unseal(&r.seal, s))
                .ok_or_else(|| ServiceError::internal("idempotency record: no sealed token"))?;
            idem::answer(
                StatusCode::CREATED,
                &CreatedToken {
                    token,
                    role,
                    subjects,
                },
            )
        },
    )
    .await
}
