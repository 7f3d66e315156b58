//! Evaluation of a model on a session with ground truth, against double integration of the root
//! acceleration (BENCHMARK.md, "Metrics, per trial").
//!
//! Both methods start from the true initial position. The tracker starts from the session's true
//! initial heading where the session records one (the paper's known `theta_0`); the baseline from
//! the true initial velocity over the first interval (BENCHMARK.md). Pure: the caller loads the
//! data.

use super::baseline::{BaselineError, baseline_for_session, initial_velocity};
use super::features::FeatureError;
use super::metrics::{
    MetricsError, TrialMetrics, UncertaintyMetrics, cumulative_error_curve, trial_metrics,
    uncertainty_metrics,
};
use super::model::TranslationModel;
use super::session::{CaptureSession, SessionError};
use super::tracker::{Sample, TrackError, Tracker, TrackerConfig};
use serde::{Deserialize, Serialize};

/// Everything measured on one trial.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialEvaluation {
    /// The session's name.
    pub trial: String,
    /// Frame times, seconds.
    pub times: Vec<f64>,
    /// True positions.
    pub truth: Vec<[f64; 3]>,
    /// Manifold estimates.
    pub manifold: Vec<[f64; 3]>,
    /// Double-integration estimates.
    pub double_integration: Vec<[f64; 3]>,
    /// Metrics of the manifold.
    pub manifold_metrics: TrialMetrics,
    /// Metrics of double integration.
    pub baseline_metrics: TrialMetrics,
    /// Cumulative translation error over time of the manifold (paper, figures 6 and 8).
    pub manifold_curve: Vec<f64>,
    /// Cumulative translation error over time of double integration.
    pub baseline_curve: Vec<f64>,
    /// Intervals the tracker skipped as gaps.
    pub gaps: usize,
    /// The estimates' radial sigma per frame, metres (zeros for a model without an error model).
    pub sigma: Vec<f64>,
    /// The novelty score per frame.
    pub novelty: Vec<f64>,
    /// The novel flag per frame.
    pub novel: Vec<bool>,
    /// How well the uncertainty matches the error.
    pub uncertainty: UncertaintyMetrics,
}

/// Why a session could not be evaluated.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    #[error("{0}")]
    Session(#[from] SessionError),
    #[error("evaluation needs the optical position on every frame")]
    NoGroundTruth,
    #[error("{0}")]
    Features(#[from] FeatureError),
    #[error("frame {index}: {source}")]
    Track {
        index: usize,
        #[source]
        source: TrackError,
    },
    #[error("double integration: {0}")]
    Baseline(#[from] BaselineError),
    #[error("metrics: {0}")]
    Metrics(#[from] MetricsError),
}

/// Tracks `session` with `model` and with double integration and measures both.
pub fn evaluate_session(
    model: &TranslationModel,
    session: &CaptureSession,
) -> Result<TrialEvaluation, EvalError> {
    session.validate()?;
    if !session.has_ground_truth() {
        return Err(EvalError::NoGroundTruth);
    }
    let session = &*model.features.select(session)?;
    let times: Vec<f64> = session.frames.iter().map(|f| f.t).collect();
    let truth: Vec<[f64; 3]> = session
        .frames
        .iter()
        .map(|f| f.position.expect("checked"))
        .collect();
    let mut tracker = Tracker::new(
        model,
        TrackerConfig {
            initial_position: truth[0],
            initial_heading: session.initial_heading,
            max_gap_s: model.params.max_gap_s,
        },
    )
    .map_err(|source| EvalError::Track { index: 0, source })?;
    let mut manifold = Vec::with_capacity(times.len());
    let mut sigma = Vec::with_capacity(times.len());
    let mut novelty = Vec::with_capacity(times.len());
    let mut novel = Vec::with_capacity(times.len());
    let mut integrated = Vec::with_capacity(times.len());
    let mut gaps = 0;
    for (index, f) in session.frames.iter().enumerate() {
        let e = tracker
            .step(&Sample {
                t: f.t,
                orientations: &f.orientations,
                heading: f.heading,
            })
            .map_err(|source| EvalError::Track { index, source })?;
        gaps += usize::from(e.gap);
        manifold.push(e.position);
        sigma.push(e.sigma_m);
        novelty.push(e.novelty);
        novel.push(e.novel);
        integrated.push(e.cluster.is_some());
    }
    let v0 = initial_velocity(&times, &truth);
    let double_integration = baseline_for_session(session, truth[0], v0)?;
    let manifold_metrics = trial_metrics(&times, &manifold, &truth)?;
    let baseline_metrics = trial_metrics(&times, &double_integration, &truth)?;
    let uncertainty = uncertainty_metrics(&manifold, &truth, &sigma, &novelty, &novel, &integrated);
    Ok(TrialEvaluation {
        trial: session.name.clone(),
        sigma,
        novelty,
        novel,
        uncertainty,
        manifold_curve: cumulative_error_curve(&manifold, &truth),
        baseline_curve: cumulative_error_curve(&double_integration, &truth),
        times,
        truth,
        manifold,
        double_integration,
        manifold_metrics,
        baseline_metrics,
        gaps,
    })
}
