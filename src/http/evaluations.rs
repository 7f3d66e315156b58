//! Evaluations of a model version on sessions with ground truth, against double integration.

use super::auth::Auth;
use super::error::{ApiResult, ErrorBody};
use super::extract::{ApiJsonRaw, ApiPath};
use super::idem;
use crate::service::AppState;
use crate::service::analysis::{self, EvaluationInput};
use crate::service::error::ServiceResult;
use crate::service::idempotency::Answer;
use crate::storage::{EvaluationRow, Role};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

pub use crate::service::analysis::DEFAULT_MAX_POINTS;

/// An evaluation to run.
#[derive(Debug, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EvaluationRequest {
    pub subject_id: i64,
    /// Default: the active version.
    pub model_version: Option<i64>,
    /// Sessions of the subject with ground truth: 1 to 10,000, each once.
    #[schema(min_items = 1, max_items = 10000)]
    pub session_ids: Vec<i64>,
    /// Points kept per curve and trajectory (default 1000, evenly thinned, ends kept), 2 to
    /// 100,000.
    #[schema(minimum = 2, maximum = 100000)]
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
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again (24 hours)")),
    responses((status = 201, body = Evaluation, description = "Run and stored; `result` is an EvaluationResult"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody, description = "The subject has no model yet, or the model cannot be used"),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "The Idempotency-Key was used with another request"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_evaluation(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    headers: HeaderMap,
    ApiJsonRaw(req, raw): ApiJsonRaw<EvaluationRequest>,
) -> ApiResult<Response> {
    auth.require(&[Role::Analyst])?;
    let idem = idem::request(&headers, &auth, "POST /api/v1/evaluations", &[&raw])?;
    let input = EvaluationInput {
        subject_id: req.subject_id,
        model_version: req.model_version,
        session_ids: req.session_ids,
        max_points: req.max_points,
    };
    let st = &state;
    idem::run(
        &state,
        idem,
        |claim| async move {
            let row = analysis::run_evaluation(st, input, claim.as_ref()).await?;
            evaluation_answer(row)
        },
        |res, _| async move {
            let row = st
                .store
                .evaluation(idem::resource_id(&res, "evaluation_id")?)
                .await?;
            evaluation_answer(row)
        },
    )
    .await
}

fn evaluation_answer(row: EvaluationRow) -> ServiceResult<Answer> {
    idem::answer(StatusCode::CREATED, &evaluation_of(row))
}

#[utoipa::path(get, path = "/api/v1/evaluations/{id}", tag = "evaluations",
    params(("id" = i64, Path, description = "Evaluation id")),
    responses((status = 200, body = Evaluation), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_evaluation(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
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
    ApiPath(id): ApiPath<i64>,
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
