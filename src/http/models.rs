//! Training jobs and model versions.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::subjects::parse_body;
use crate::core::features::FeatureEncoding;
use crate::core::model::{ClusterCount, ParamError, TrainParams};
use crate::service::AppState;
use crate::service::jobs::TrainJobRequest;
use crate::storage::{JobRow, ModelRow, Role};
use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// A training request: the sessions and the engine's parameters (each optional; the defaults are
/// the paper's method, as `posetrack eval`).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrainRequest {
    /// Sessions of this subject to train on, in order.
    pub session_ids: Vec<i64>,
    /// `euler` (default, the paper's) or `kinematic`.
    #[schema(value_type = Option<String>)]
    pub features: Option<FeatureEncoding>,
    /// Latent dimension d (default 3 for euler, 6 for kinematic).
    pub latent_dim: Option<usize>,
    /// A fixed number of clusters; otherwise `cluster_fraction`.
    pub clusters: Option<usize>,
    /// Clusters as a fraction of the training points (default 0.02).
    pub cluster_fraction: Option<f64>,
    /// k-means restarts (default 5).
    pub kmeans_restarts: Option<usize>,
    /// Lloyd iterations per restart at most (default 100).
    pub kmeans_max_iter: Option<usize>,
    /// Seed of every random choice in training (default 0).
    pub seed: Option<u64>,
    /// Centre posture differences before projecting (default false).
    pub centre: Option<bool>,
    /// An intercept per cluster map (default false).
    pub intercept: Option<bool>,
    /// Ridge regularisation (default 0).
    pub ridge: Option<f64>,
    /// Gap limit in seconds (default 1).
    pub max_gap_s: Option<f64>,
}

impl TrainRequest {
    pub fn params(&self) -> ApiResult<TrainParams> {
        let d = TrainParams::default();
        let features = self.features.unwrap_or(d.features);
        if self.clusters.is_some() && self.cluster_fraction.is_some() {
            return Err(ApiError::invalid(
                "clusters",
                "give clusters or cluster_fraction, not both",
            ));
        }
        let p = TrainParams {
            features,
            latent_dim: self.latent_dim.unwrap_or(features.default_latent_dim()),
            clusters: match (self.clusters, self.cluster_fraction) {
                (Some(k), _) => ClusterCount::Fixed(k),
                (None, Some(f)) => ClusterCount::Fraction(f),
                (None, None) => d.clusters,
            },
            kmeans_restarts: self.kmeans_restarts.unwrap_or(d.kmeans_restarts),
            kmeans_max_iter: self.kmeans_max_iter.unwrap_or(d.kmeans_max_iter),
            seed: self.seed.unwrap_or(d.seed),
            centre: self.centre.unwrap_or(d.centre),
            intercept: self.intercept.unwrap_or(d.intercept),
            ridge: self.ridge.unwrap_or(d.ridge),
            max_gap_s: self.max_gap_s.unwrap_or(d.max_gap_s),
        };
        p.check().map_err(|e| {
            let field = match e {
                ParamError::ZeroLatentDim => "latent_dim",
                ParamError::BadClusterFraction(_) => "cluster_fraction",
                ParamError::ZeroClusters => "clusters",
                ParamError::ZeroRestarts => "kmeans_restarts",
                ParamError::ZeroIterations => "kmeans_max_iter",
                ParamError::BadRidge(_) => "ridge",
                ParamError::BadMaxGap(_) => "max_gap_s",
            };
            ApiError::invalid(field, e.to_string())
        })?;
        Ok(p)
    }
}

/// A training job.
#[derive(Debug, Serialize, ToSchema)]
pub struct Job {
    pub id: i64,
    pub subject_id: i64,
    /// `queued`, `running`, `done` or `failed`.
    pub status: String,
    /// 0 to 1.
    pub progress: f64,
    /// `loading`, `features`, `pca`, `clustering`, `regression`, `summary`, `done`, `failed`.
    pub stage: Option<String>,
    pub error: Option<String>,
    /// The model version it produced, once done.
    pub model_version: Option<i64>,
    /// What was asked: session ids and the full parameters.
    #[schema(value_type = Object)]
    pub request: serde_json::Value,
    pub created_at: i64,
    pub updated_at: i64,
}

impl Job {
    fn from_row(state: &AppState, r: JobRow) -> Job {
        let (progress, stage) = match (r.status.as_str(), state.jobs.progress(r.id)) {
            ("running", Some((p, s))) => (p, Some(s)),
            _ => (r.progress, r.stage),
        };
        Job {
            id: r.id,
            subject_id: r.subject_id,
            status: r.status,
            progress,
            stage,
            error: r.error,
            model_version: r.model_version,
            request: r.request,
            created_at: r.created_at,
            updated_at: r.updated_at,
        }
    }
}

#[utoipa::path(post, path = "/api/v1/subjects/{id}/models", tag = "models",
    params(("id" = i64, Path, description = "Subject id")),
    request_body = TrainRequest,
    responses((status = 202, body = Job, description = "Queued; poll GET /api/v1/jobs/{id}"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn train(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> ApiResult<(StatusCode, Json<Job>)> {
    auth.require(&[Role::Analyst])?;
    state.store.subject(id).await?;
    let req: TrainRequest = parse_body(&body)?;
    let params = req.params()?;
    if req.session_ids.is_empty() {
        return Err(ApiError::invalid(
            "session_ids",
            "at least one session is needed",
        ));
    }
    for (i, sid) in req.session_ids.iter().enumerate() {
        if req.session_ids[..i].contains(sid) {
            return Err(ApiError::invalid(
                format!("session_ids[{i}]"),
                format!("session {sid} is listed twice"),
            ));
        }
        state
            .store
            .session(id, *sid)
            .await
            .map_err(|e| ApiError::from(e).with("field", format!("session_ids[{i}]")))?;
    }
    let job_req = TrainJobRequest {
        session_ids: req.session_ids.clone(),
        params,
    };
    let row = state
        .store
        .create_job(
            id,
            &serde_json::to_value(&job_req).map_err(|e| ApiError::internal(e.to_string()))?,
        )
        .await?;
    state.jobs.enqueue(row.id);
    Ok((StatusCode::ACCEPTED, Json(Job::from_row(&state, row))))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", tag = "models",
    params(("id" = i64, Path, description = "Job id")),
    responses((status = 200, body = Job), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_job(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
) -> ApiResult<Json<Job>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let row = state.store.job(id).await?;
    Ok(Json(Job::from_row(&state, row)))
}

/// A model version (immutable).
#[derive(Debug, Serialize, ToSchema)]
pub struct Model {
    pub subject_id: i64,
    pub version: i64,
    /// Whether live tracking uses this version.
    pub active: bool,
    /// The engine's training parameters.
    #[schema(value_type = Object)]
    pub params: serde_json::Value,
    /// Points, clusters, explained variance, per-cluster residuals, training error.
    #[schema(value_type = Object)]
    pub summary: serde_json::Value,
    /// Sessions trained on, in order.
    pub session_ids: Vec<i64>,
    /// SHA-256 over the training sessions' digests.
    pub digest: String,
    pub job_id: Option<i64>,
    pub created_at: i64,
}

fn model_of(r: ModelRow, active: Option<i64>) -> Model {
    Model {
        subject_id: r.subject_id,
        version: r.version,
        active: active == Some(r.version),
        params: r.params,
        summary: r.summary,
        session_ids: r.session_ids,
        digest: r.digest,
        job_id: r.job_id,
        created_at: r.created_at,
    }
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/models", tag = "models",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Vec<Model>), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_models(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
) -> ApiResult<Json<Vec<Model>>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let active = state.store.active_version(id).await?;
    Ok(Json(
        state
            .store
            .models(id)
            .await?
            .into_iter()
            .map(|m| model_of(m, active))
            .collect(),
    ))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/models/{version}", tag = "models",
    params(("id" = i64, Path, description = "Subject id"), ("version" = i64, Path, description = "Model version")),
    responses((status = 200, body = Model), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_model(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path((id, version)): Path<(i64, i64)>,
) -> ApiResult<Json<Model>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let active = state.store.active_version(id).await?;
    Ok(Json(model_of(
        state.store.model(id, version).await?,
        active,
    )))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/models/{version}/download", tag = "models",
    params(("id" = i64, Path, description = "Subject id"), ("version" = i64, Path, description = "Model version")),
    responses((status = 200, description = "The engine's model JSON (as `posetrack eval --save-model` writes)", content_type = "application/json", body = Object),
              (status = 404, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn download_model(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path((id, version)): Path<(i64, i64)>,
) -> ApiResult<axum::response::Response> {
    use axum::response::IntoResponse;
    auth.require(&[Role::Analyst, Role::Operator])?;
    let body = state.store.model_body(id, version).await?;
    Ok((
        [(axum::http::header::CONTENT_TYPE, "application/json")],
        body,
    )
        .into_response())
}

#[utoipa::path(post, path = "/api/v1/subjects/{id}/models/{version}/activate", tag = "models",
    params(("id" = i64, Path, description = "Subject id"), ("version" = i64, Path, description = "Model version")),
    responses((status = 200, body = Model, description = "Now active; new streams use it"),
              (status = 404, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn activate(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path((id, version)): Path<(i64, i64)>,
) -> ApiResult<Json<Model>> {
    auth.require(&[Role::Analyst])?;
    state.store.activate(id, version).await?;
    Ok(Json(model_of(
        state.store.model(id, version).await?,
        Some(version),
    )))
}
