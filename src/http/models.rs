//! Training jobs and model versions.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJsonRaw, ApiPath};
use super::idem;
use crate::core::features::FeatureEncoding;
use crate::core::kmeans::KMeansAlgorithm;
use crate::core::model::{ClusterCount, Method, ParamError, TrainParams};
use crate::service::AppState;
use crate::service::error::ServiceResult;
use crate::service::idempotency::Answer;
use crate::service::jobs::{self, TrainJobRequest, TrainingError};
use crate::storage::{JobRow, JobStatus, ModelRow, Role};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// A training request: the sessions and the engine's parameters (each optional; the defaults are
/// the paper's method, as `posetrack eval`).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrainRequest {
    /// Sessions of this subject to train on, in order: 1 to 10,000, each once.
    #[schema(min_items = 1, max_items = 10000)]
    pub session_ids: Vec<i64>,
    /// How posture becomes translation: `manifold` (default, the paper's translation
    /// manifold), `contact` (contact odometry: the pelvis moves by minus the supporting foot's
    /// motion) or `hybrid` (per cluster, a learned blend of the two). `contact` and `hybrid`
    /// need a device on each of the seven lower-body segments (pelvis, lfemur, ltibia, lfoot,
    /// rfemur, rtibia, rfoot) in every training session, and segment lengths (the first
    /// session's or the subject's; without them they are fitted from the sessions' optical
    /// positions); otherwise 422 naming the session and what it lacks.
    #[schema(value_type = Option<MethodDoc>)]
    pub method: Option<Method>,
    /// `euler` (default, the paper's) or `kinematic`.
    #[schema(value_type = Option<FeatureEncodingDoc>)]
    pub features: Option<FeatureEncoding>,
    /// Latent dimension d (default 3 for euler, 6 for kinematic); at least 1 and at most the
    /// posture dimension (at most 64).
    #[schema(minimum = 1, maximum = 64)]
    pub latent_dim: Option<usize>,
    /// A fixed number of clusters (1 to 100,000); otherwise `cluster_fraction`. Not both.
    #[schema(minimum = 1, maximum = 100000)]
    pub clusters: Option<usize>,
    /// Clusters as a fraction of the training points (default 0.02), in (0, 1].
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub cluster_fraction: Option<f64>,
    /// k-means restarts (default 5), 1 to 50.
    #[schema(minimum = 1, maximum = 50)]
    pub kmeans_restarts: Option<usize>,
    /// Lloyd iterations per restart at most (default 100), 1 to 10,000.
    #[schema(minimum = 1, maximum = 10000)]
    pub kmeans_max_iter: Option<usize>,
    /// `classic` (default: k-means++ seeding, Lloyd to an absolute tolerance of 1e-12, as every
    /// model before the choice existed) or `scalable` (k-means|| seeding, Lloyd with Hamerly's
    /// bounds until the centres move less than 1e-4 of the points' variance; far faster at large k).
    #[schema(value_type = Option<KMeansAlgorithmDoc>)]
    pub kmeans_algorithm: Option<KMeansAlgorithm>,
    /// Seed of every random choice in training (default 0).
    pub seed: Option<u64>,
    /// Centre posture differences before projecting (default false).
    pub centre: Option<bool>,
    /// An intercept per cluster map (default false).
    pub intercept: Option<bool>,
    /// Ridge regularisation (default 0), at least 0.
    #[schema(minimum = 0.0)]
    pub ridge: Option<f64>,
    /// Gap limit in seconds (default 1), above 0.
    #[schema(exclusive_minimum = 0.0)]
    pub max_gap_s: Option<f64>,
}

/// The posture encodings.
#[derive(ToSchema)]
#[schema(as = FeatureEncoding)]
#[allow(dead_code)]
#[serde(rename_all = "lowercase")]
enum FeatureEncodingDoc {
    /// Euler angles of every device (the paper's).
    Euler,
    /// Joint positions from the segment lengths, in the posture's heading frame.
    Kinematic,
}

/// The model kinds.
#[derive(ToSchema)]
#[schema(as = Method)]
#[allow(dead_code)]
#[serde(rename_all = "lowercase")]
enum MethodDoc {
    /// The paper's translation manifold: the nearest cluster's map of the posture change.
    Manifold,
    /// Contact odometry from the leg devices and the segment lengths.
    Contact,
    /// Per cluster, a learned blend of contact odometry and the manifold.
    Hybrid,
}

/// The k-means algorithms.
#[derive(ToSchema)]
#[schema(as = KMeansAlgorithm)]
#[allow(dead_code)]
#[serde(rename_all = "lowercase")]
enum KMeansAlgorithmDoc {
    /// k-means|| seeding, Hamerly-accelerated Lloyd, relative tolerance.
    Scalable,
    /// k-means++ seeding, Lloyd to an absolute tolerance (the default; models before issue 9).
    Classic,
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
            method: self.method.unwrap_or(d.method),
            features,
            latent_dim: self.latent_dim.unwrap_or(features.default_latent_dim()),
            clusters: match (self.clusters, self.cluster_fraction) {
                (Some(k), _) => ClusterCount::Fixed(k),
                (None, Some(f)) => ClusterCount::Fraction(f),
                (None, None) => d.clusters,
            },
            kmeans_restarts: self.kmeans_restarts.unwrap_or(d.kmeans_restarts),
            kmeans_max_iter: self.kmeans_max_iter.unwrap_or(d.kmeans_max_iter),
            kmeans_algorithm: self.kmeans_algorithm.unwrap_or(d.kmeans_algorithm),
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
        // Bounds on the work one request may ask for (a training job holds the one worker).
        for (field, v, max) in [
            ("kmeans_restarts", p.kmeans_restarts, MAX_RESTARTS),
            ("kmeans_max_iter", p.kmeans_max_iter, MAX_ITERATIONS),
            ("latent_dim", p.latent_dim, MAX_LATENT_DIM),
        ] {
            if v > max {
                return Err(ApiError::invalid(
                    field,
                    format!("{field} must be at most {max}"),
                ));
            }
        }
        if let ClusterCount::Fixed(k) = p.clusters
            && k > MAX_CLUSTERS
        {
            return Err(ApiError::invalid(
                "clusters",
                format!("clusters must be at most {MAX_CLUSTERS}"),
            ));
        }
        Ok(p)
    }
}

/// Most k-means restarts per job (the default is 5; each restart is a full clustering).
const MAX_RESTARTS: usize = 50;
/// Most Lloyd iterations per restart (the default is 100; convergence takes tens).
const MAX_ITERATIONS: usize = 10_000;
/// Largest latent dimension (the richest posture encoding has a few dozen values).
const MAX_LATENT_DIM: usize = 64;
/// Most clusters (2 % of five million training points).
const MAX_CLUSTERS: usize = 100_000;

/// A training job.
#[derive(Debug, Serialize, ToSchema)]
pub struct Job {
    pub id: i64,
    pub subject_id: i64,
    pub status: JobStatus,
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
    params(("id" = i64, Path, description = "Subject id"),
           ("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again (24 hours)")),
    request_body = TrainRequest,
    responses((status = 202, body = Job, description = "Queued; poll GET /api/v1/jobs/{id}"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "A `contact` or `hybrid` model needs what a training session lacks (details.field names the session, details.missing_segments the lower-body segments without a device, details.missing_segment_lengths whether no lengths are given and the session has no optical positions to fit them from), or the Idempotency-Key was used with another request"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn train(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    headers: HeaderMap,
    ApiJsonRaw(req, raw): ApiJsonRaw<TrainRequest>,
) -> ApiResult<Response> {
    auth.require(&[Role::Analyst])?;
    state.store.subject(id).await?;
    let params = req.params()?;
    let job_req = TrainJobRequest {
        session_ids: req.session_ids.clone(),
        params,
    };
    let route = format!("POST /api/v1/subjects/{id}/models");
    let idem = idem::request(&headers, &auth, &route, &[&raw])?;
    jobs::check_method_inputs(&state, id, &job_req).await?;
    let st = &state;
    idem::run(
        &state,
        idem,
        |claim| async move {
            let row = jobs::submit(st, id, job_req, claim.as_ref()).await?;
            job_answer(st, row)
        },
        |res, _| async move {
            let row = st.store.job(idem::resource_id(&res, "job_id")?).await?;
            job_answer(st, row)
        },
    )
    .await
}

fn job_answer(state: &AppState, row: JobRow) -> ServiceResult<Answer> {
    idem::answer(StatusCode::ACCEPTED, &Job::from_row(state, row))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", tag = "models",
    params(("id" = i64, Path, description = "Job id")),
    responses((status = 200, body = Job), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_job(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Job>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let row = state.store.job(id).await?;
    Ok(Json(Job::from_row(&state, row)))
}

impl From<TrainingError> for ApiError {
    fn from(e: TrainingError) -> ApiError {
        match e {
            TrainingError::Service(s) => ApiError::from(s),
            TrainingError::MethodInputs {
                index,
                ref missing_segments,
                missing_segment_lengths,
                ..
            } => ApiError {
                status: StatusCode::UNPROCESSABLE_ENTITY,
                ..ApiError::invalid(format!("session_ids[{index}]"), e.to_string())
            }
            .with("missing_segments", missing_segments.clone())
            .with("missing_segment_lengths", missing_segment_lengths),
        }
    }
}

/// A model version (immutable).
#[derive(Debug, Serialize, ToSchema)]
pub struct Model {
    pub subject_id: i64,
    pub version: i64,
    /// How the model turns posture into translation (`manifold` for every model trained
    /// before the choice existed).
    #[schema(value_type = MethodDoc)]
    pub method: Method,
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

/// The method of stored training parameters: absent for the paper's (see `TrainParams`).
fn method_of(params: &serde_json::Value) -> Method {
    params
        .get("method")
        .and_then(|m| m.as_str())
        .and_then(|m| m.parse().ok())
        .unwrap_or_default()
}

fn model_of(r: ModelRow, active: Option<i64>) -> Model {
    Model {
        subject_id: r.subject_id,
        version: r.version,
        method: method_of(&r.params),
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
    ApiPath(id): ApiPath<i64>,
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
    ApiPath((id, version)): ApiPath<(i64, i64)>,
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
    ApiPath((id, version)): ApiPath<(i64, i64)>,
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
              (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody, description = "The stored model fails its checks (e.g. a non-finite number) and cannot be tracked with"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn activate(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, version)): ApiPath<(i64, i64)>,
) -> ApiResult<Json<Model>> {
    auth.require(&[Role::Analyst])?;
    crate::service::activate(&state, id, version).await?;
    Ok(Json(model_of(
        state.store.model(id, version).await?,
        Some(version),
    )))
}
