//! The analyst's work on stored data: loading sessions for training, the digest a model records,
//! and evaluations against double integration (the engine's `evaluate_session`, the same call
//! `posetrack eval` makes).

use crate::core::eval::{TrialEvaluation, evaluate_session};
use crate::core::metrics::{TrialMetrics, downsample_indices, summarize};
use crate::core::model::TranslationModel;
use crate::core::session::{CaptureSession, SegmentLengths};
use crate::formats::json::session_from_json;
use crate::service::error::{ServiceError, ServiceResult};
use crate::storage::{Store, sha256_hex};
use serde::Serialize;
use utoipa::ToSchema;

/// Loads sessions of a subject in the given order; the subject's segment lengths fill in where a
/// session has none, and a session with a calibration attached is read calibrated.
pub async fn load_sessions(
    store: &Store,
    subject_id: i64,
    ids: &[i64],
) -> ServiceResult<Vec<CaptureSession>> {
    let subject = store.subject(subject_id).await?;
    let lengths: Option<SegmentLengths> = match &subject.segment_lengths {
        Some(v) => Some(
            serde_json::from_value(v.clone())
                .map_err(|e| ServiceError::internal(format!("stored segment lengths: {e}")))?,
        ),
        None => None,
    };
    let mut out = Vec::with_capacity(ids.len());
    for (i, &id) in ids.iter().enumerate() {
        let body = store
            .session_body(subject_id, id)
            .await
            .map_err(|e| ServiceError::from(e).in_field(format!("session_ids[{i}]")))?;
        let mut s = session_from_json(&body)
            .map_err(|e| ServiceError::internal(format!("stored session {id}: {e}")))?;
        if s.segment_lengths.is_none() {
            s.segment_lengths = lengths;
        }
        let field = format!("session_ids[{i}]");
        out.push(super::calibrations::calibrated(store, subject_id, id, s, &field).await?);
    }
    Ok(out)
}

/// SHA-256 over the stored sessions' digests, in order: what a model was trained on. A session
/// with a calibration attached counts as its digest, `:` and the calibration's digest.
pub async fn sessions_digest(store: &Store, subject_id: i64, ids: &[i64]) -> ServiceResult<String> {
    let mut all = String::new();
    for &id in ids {
        all.push_str(&store.session(subject_id, id).await?.digest);
        if let Some(c) = store.session_calibration(subject_id, id).await? {
            all.push(':');
            all.push_str(&c.digest);
        }
        all.push('\n');
    }
    Ok(sha256_hex(all.as_bytes()))
}

/// One session's evaluation as the API returns it.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct SessionEvaluation {
    pub session_id: i64,
    pub trial: String,
    pub duration_s: f64,
    pub distance_m: f64,
    /// Every per-trial metric of BENCHMARK.md for the manifold tracker.
    #[schema(value_type = Object)]
    pub manifold: TrialMetrics,
    /// The same for double integration of the root acceleration.
    #[schema(value_type = Object)]
    pub double_integration: TrialMetrics,
    /// Intervals the tracker skipped as gaps.
    pub gaps: usize,
    /// How well the estimates' uncertainty matched their error: the fractions of frames within
    /// 1 and 2 sigma, and the correlation of the novelty score with the step error.
    #[schema(value_type = Object)]
    pub uncertainty: crate::core::metrics::UncertaintyMetrics,
    /// Cumulative-error curves and trajectories, evenly thinned (first and last sample kept).
    pub curves: Curves,
}

/// Downsampled curves of one session.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct Curves {
    /// Indices of the kept samples in the session.
    pub index: Vec<usize>,
    pub t: Vec<f64>,
    /// Cumulative translation error of the manifold, metres (paper, figures 6 and 8).
    pub manifold_error_m: Vec<f64>,
    pub double_integration_error_m: Vec<f64>,
    /// Trajectories `[x, y, z]` (paper, figures 7 and 11).
    pub truth: Vec<[f64; 3]>,
    pub manifold: Vec<[f64; 3]>,
    pub double_integration: Vec<[f64; 3]>,
}

/// A whole evaluation's result.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct EvaluationResult {
    pub sessions: Vec<SessionEvaluation>,
    /// Medians, maxima and win counts (as `posetrack eval` prints them).
    #[schema(value_type = Object)]
    pub summary: crate::core::metrics::ProtocolSummary,
    /// The model's method (`manifold`, `contact` or `hybrid`).
    #[schema(value_type = String)]
    pub method: crate::core::model::Method,
    /// The uncertainty metrics of all sessions' frames together.
    #[schema(value_type = Object)]
    pub uncertainty: crate::core::metrics::UncertaintyMetrics,
}

fn curves(e: &TrialEvaluation, max_points: usize) -> Curves {
    let idx = downsample_indices(e.times.len(), max_points);
    let pick = |v: &[f64]| idx.iter().map(|&i| v[i]).collect::<Vec<_>>();
    let pick3 = |v: &[[f64; 3]]| idx.iter().map(|&i| v[i]).collect::<Vec<_>>();
    Curves {
        t: pick(&e.times),
        manifold_error_m: pick(&e.manifold_curve),
        double_integration_error_m: pick(&e.baseline_curve),
        truth: pick3(&e.truth),
        manifold: pick3(&e.manifold),
        double_integration: pick3(&e.double_integration),
        index: idx,
    }
}

/// Evaluates `model` on the sessions (blocking: call off the runtime). The error names the
/// session by its position in `session_ids`.
pub fn evaluate(
    model: &TranslationModel,
    sessions: &[(i64, CaptureSession)],
    max_points: usize,
) -> ServiceResult<EvaluationResult> {
    let mut out = Vec::with_capacity(sessions.len());
    let mut pairs = Vec::with_capacity(sessions.len());
    for (i, (id, s)) in sessions.iter().enumerate() {
        let e = evaluate_session(model, s).map_err(|err| {
            ServiceError::invalid(format!("session_ids[{i}]"), format!("session {id}: {err}"))
        })?;
        pairs.push((e.manifold_metrics.clone(), e.baseline_metrics.clone()));
        out.push(SessionEvaluation {
            session_id: *id,
            trial: e.trial.clone(),
            duration_s: e.manifold_metrics.duration_s,
            distance_m: e.manifold_metrics.distance_m,
            manifold: e.manifold_metrics.clone(),
            double_integration: e.baseline_metrics.clone(),
            gaps: e.gaps,
            uncertainty: e.uncertainty,
            curves: curves(&e, max_points),
        });
    }
    let u: Vec<_> = out.iter().map(|s| s.uncertainty).collect();
    Ok(EvaluationResult {
        sessions: out,
        summary: summarize(&pairs),
        method: model.params.method,
        uncertainty: crate::core::metrics::UncertaintyMetrics::pooled(&u),
    })
}

/// What an evaluation is asked to do.
#[derive(Clone, Debug, Serialize)]
pub struct EvaluationInput {
    pub subject_id: i64,
    /// Default: the active version.
    pub model_version: Option<i64>,
    pub session_ids: Vec<i64>,
    /// Points kept per curve (default [`DEFAULT_MAX_POINTS`]).
    pub max_points: Option<usize>,
}

/// Default and largest number of points kept per curve.
pub const DEFAULT_MAX_POINTS: usize = 1000;
pub const LIMIT_MAX_POINTS: usize = 100_000;

/// Runs an evaluation (off the async runtime) and stores it.
pub async fn run_evaluation(
    state: &super::AppState,
    mut input: EvaluationInput,
    idem: Option<&super::idempotency::IdemRequest>,
) -> ServiceResult<crate::storage::EvaluationRow> {
    let subject = state
        .store
        .subject(input.subject_id)
        .await
        .map_err(|e| ServiceError::from(e).in_field("subject_id"))?;
    let version = match input.model_version {
        Some(v) => v,
        None => subject.active_version.ok_or_else(|| {
            ServiceError::Conflict(format!(
                "subject {} has no model yet; train one first",
                input.subject_id
            ))
        })?,
    };
    input.model_version = Some(version);
    let max_points = input.max_points.unwrap_or(DEFAULT_MAX_POINTS);
    if !(2..=LIMIT_MAX_POINTS).contains(&max_points) {
        return Err(ServiceError::invalid(
            "max_points",
            format!("max_points must be 2 to {LIMIT_MAX_POINTS}"),
        ));
    }
    input.max_points = Some(max_points);
    super::jobs::check_session_ids(state, input.subject_id, &input.session_ids).await?;
    state
        .store
        .model(input.subject_id, version)
        .await
        .map_err(|e| ServiceError::from(e).in_field("model_version"))?;
    let model = state.model(input.subject_id, version).await?;
    let sessions = load_sessions(&state.store, input.subject_id, &input.session_ids).await?;
    let pairs: Vec<(i64, _)> = input.session_ids.iter().copied().zip(sessions).collect();
    let result = tokio::task::spawn_blocking(move || evaluate(&model, &pairs, max_points))
        .await
        .map_err(|e| ServiceError::internal(format!("evaluation task: {e}")))??;
    let to_json = |v: serde_json::Result<serde_json::Value>| {
        v.map_err(|e| ServiceError::internal(e.to_string()))
    };
    let result = to_json(serde_json::to_value(&result))?;
    let request = to_json(serde_json::to_value(&input))?;
    Ok(state
        .store
        .insert_evaluation(
            input.subject_id,
            version,
            &request,
            &result,
            idem.map(|r| &r.claim),
        )
        .await?)
}
