//! Evaluations of a model version on sessions with ground truth, against double integration.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::subjects::parse_body;
use crate::service::AppState;
use crate::service::analysis::{self, EvaluationResult};
use crate::storage::{EvaluationRow, Role};
use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// Default and largest number of points kept per curve.
pub const DEFAULT_MAX_POINTS: usize = 1000;
const LIMIT_MAX_POINTS: usize = 100_000;

/// An evaluation to run.
#[derive(Debug, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EvaluationRequest {
    pub subject_id: i64,
    /// Default: the active version.
    pub model_version: Option<i64>,
    /// Sessions of the subject with ground truth.
    pub session_ids: Vec<i64>,
    /// Points kept per curve and trajectory (default 1000, evenly thinned, ends kept).
    pub max_points: Option<usize>,
}

/// A stored evaluation.
#[derive(Debug, Serialize, ToSchema)]
pub struct Evaluation {
    pub id: i64,
    pub subject_id: i64,
    pub model_version: i64,
    pub session_ids: Vec<i64>,
    pub max_points: usize,
    pub created_at: i64,
    #[schema(value_type = Object)]
    pub result: serde_json::Value,
}

/// An evaluation without its curves (for lists).
#[derive(Debug, Serialize, ToSchema)]
pub struct EvaluationListItem {
    pub id: i64,
    pub subject_id: i64,
    pub model_version: i64,
    pub session_ids: Vec<i64>,
    pub created_at: i64,
    #[schema(value_type = Object)]
    pub summary: serde_json::Value,
}

fn request_parts(r: &EvaluationRow) -> (Vec<i64>, usize) {
    let ids = r.request["session_ids"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_i64()).collect())
        .unwrap_or_default();
    let mp = r.request["max_points"]
        .as_u64()
        .map(|v| v as usize)
        .unwrap_or(DEFAULT_MAX_POINTS);
    (ids, mp)
}

fn evaluation_of(r: EvaluationRow) -> Evaluation {
    let (session_ids, max_points) = request_parts(&r);
    Evaluation {
        id: r.id,
        subject_id: r.subject_id,
        model_version: r.model_version,
        session_ids,
        max_points,
        created_at: r.created_at,
        result: r.result,
    }
}

#[utoipa::path(post, path = "/api/v1/evaluations", tag = "evaluations",
    request_body = EvaluationRequest,
    responses((status = 201, body = Evaluation, description = "Run and stored; `result` is an EvaluationResult"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_evaluation(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    body: axum::body::Bytes,
) -> ApiResult<(StatusCode, Json<Evaluation>)> {
    auth.require(&[Role::Analyst])?;
    let mut req: EvaluationRequest = parse_body(&body)?;
    state
        .store
        .subject(req.subject_id)
        .await
        .map_err(|e| ApiError::from(e).with("field", "subject_id"))?;
    let version = match req.model_version {
        Some(v) => v,
        None => state
            .store
            .active_version(req.subject_id)
            .await?
            .ok_or_else(|| ApiError::invalid("model_version", "the subject has no model yet"))?,
    };
    req.model_version = Some(version);
    let max_points = req.max_points.unwrap_or(DEFAULT_MAX_POINTS);
    if !(2..=LIMIT_MAX_POINTS).contains(&max_points) {
        return Err(ApiError::invalid(
            "max_points",
            format!("max_points must be 2 to {LIMIT_MAX_POINTS}"),
        ));
    }
    req.max_points = Some(max_points);
    if req.session_ids.is_empty() {
        return Err(ApiError::invalid(
            "session_ids",
            "at least one session is needed",
        ));
    }
    let model = state
        .model(req.subject_id, version)
        .await
        .map_err(|e| e.with("field", "model_version"))?;
    let sessions = analysis::load_sessions(&state.store, req.subject_id, &req.session_ids).await?;
    let pairs: Vec<(i64, _)> = req.session_ids.iter().copied().zip(sessions).collect();
    let result: EvaluationResult =
        tokio::task::spawn_blocking(move || analysis::evaluate(&model, &pairs, max_points))
            .await
            .map_err(|e| ApiError::internal(format!("evaluation task: {e}")))??;
    let result = serde_json::to_value(&result).map_err(|e| ApiError::internal(e.to_string()))?;
    let request = serde_json::to_value(&req).map_err(|e| ApiError::internal(e.to_string()))?;
    let row = state
        .store
        .insert_evaluation(req.subject_id, version, &request, &result)
        .await?;
    Ok((StatusCode::CREATED, Json(evaluation_of(row))))
}

#[utoipa::path(get, path = "/api/v1/evaluations/{id}", tag = "evaluations",
    params(("id" = i64, Path, description = "Evaluation id")),
    responses((status = 200, body = Evaluation), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_evaluation(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
) -> ApiResult<Json<Evaluation>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    Ok(Json(evaluation_of(state.store.evaluation(id).await?)))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/evaluations", tag = "evaluations",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Vec<EvaluationListItem>), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_evaluations(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
) -> ApiResult<Json<Vec<EvaluationListItem>>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    Ok(Json(
        state
            .store
            .evaluations(id)
            .await?
            .into_iter()
            .map(|r| {
                let (session_ids, _) = request_parts(&r);
                EvaluationListItem {
                    id: r.id,
                    subject_id: r.subject_id,
                    model_version: r.model_version,
                    session_ids,
                    created_at: r.created_at,
                    summary: r.result["summary"].clone(),
                }
            })
            .collect(),
    ))
}
