//! Tracking a stored session offline, with or without optical positions: a track job on the
//! training queue ([`super::jobs`]), its result stored ([`crate::storage::TrackRow`]) and
//! downloaded as CSV, JSON or GeoJSON ([`crate::formats::track`]).
//!
//! A request is checked when it is made ([`prepare`]): the session and the model exist, the
//! session has every device the model reads (else [`TrackingError::MissingDevices`], a 422
//! naming them), the start heading is sane, and the calibration is chosen: the one named (the
//! subject's), else the one attached to the session then, as training and evaluations read it.
//! The job ([`run_job`]) loads the session, applies that calibration, and runs the model's
//! tracker over every frame off the async runtime, reporting progress as training does. The track starts at the origin `(0, 0, 0)` and,
//! unless the request gives `initial_heading`, with the first sample's heading as it is.
//! Not here: live tracking (that is [`super::live`]), and evaluation against ground truth
//! ([`super::analysis`]).

use super::error::{ServiceError, ServiceResult};
use super::idempotency::IdemRequest;
use super::{AppState, calibrations};
use crate::core::calibration::Calibration;
use crate::core::session::{CaptureSession, MAX_ABS_ANGLE_RAD};
use crate::formats::json::session_from_json;
use crate::formats::track::{
    Origin, Track, TrackFormat, TrackFormatError, TrackOptions, missing_devices, track_from_json,
    track_session_with_progress, track_to_json, write_track,
};
use crate::storage::{JobRow, JobStatus, NewTrack, TrackRow};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The `kind` a track job's stored request carries (training requests have none).
pub const TRACK_JOB_KIND: &str = "track";

/// What a track request asks for, parsed at the edge.
#[derive(Clone, Debug, Default)]
pub struct TrackInput {
    /// Default: the subject's active version.
    pub model_version: Option<i64>,
    /// A stored calibration to apply first.
    pub calibration_id: Option<i64>,
    /// Start heading, radians; default the first sample's.
    pub initial_heading: Option<f64>,
    /// The WGS84 position of the start, kept with the result as the GeoJSON default.
    pub origin: Option<Origin>,
}

/// What a track job was asked to do (stored as the job's request).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackJobRequest {
    /// Always [`TRACK_JOB_KIND`].
    pub kind: String,
    pub session_id: i64,
    pub model_version: i64,
    /// The calibration applied: the one the request named, else the one attached to the
    /// session when the request was made.
    pub calibration_id: Option<i64>,
    pub initial_heading: Option<f64>,
    /// `[lat, lon, height]`.
    pub origin: Option<[f64; 3]>,
}

/// Whether a stored job request is a track job's.
pub fn is_track_request(request: &serde_json::Value) -> bool {
    request.get("kind").and_then(|k| k.as_str()) == Some(TRACK_JOB_KIND)
}

/// Why a track request or download cannot be served.
#[derive(Debug, thiserror::Error)]
pub enum TrackingError {
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// The session lacks devices the model reads (the request is well formed, but cannot be
    /// done with this model and session).
    #[error(
        "session {session_id} lacks the device(s) {missing:?} of model version {model_version} \
         (the session has {session:?})"
    )]
    MissingDevices {
        session_id: i64,
        model_version: i64,
        missing: Vec<String>,
        session: Vec<String>,
    },
    /// Well formed but not possible with what is stored (GeoJSON without any origin).
    #[error("{message}")]
    Unprocessable { field: String, message: String },
}

/// Checks a track request against the stored state and returns what the job will do. A 404 names
/// the parameter (`session_id`, `model_version`, `calibration_id`).
pub async fn prepare(
    state: &AppState,
    subject_id: i64,
    session_id: i64,
    input: TrackInput,
) -> Result<TrackJobRequest, TrackingError> {
    let subject = state
        .store
        .subject(subject_id)
        .await
        .map_err(ServiceError::from)?;
    let session = state
        .store
        .session(subject_id, session_id)
        .await
        .map_err(|e| ServiceError::from(e).in_field("session_id"))?;
    let version = match input.model_version {
        Some(v) => v,
        None => subject.active_version.ok_or_else(|| {
            ServiceError::Conflict(format!(
                "subject {subject_id} has no model yet; train one first"
            ))
        })?,
    };
    state
        .store
        .model(subject_id, version)
        .await
        .map_err(|e| ServiceError::from(e).in_field("model_version"))?;
    let model = state.model(subject_id, version).await?;
    let missing = missing_devices(&model, &session.devices);
    if !missing.is_empty() {
        return Err(TrackingError::MissingDevices {
            session_id,
            model_version: version,
            missing,
            session: session.devices,
        });
    }
    if let Some(h) = input.initial_heading
        && !(h.is_finite() && h.abs() <= MAX_ABS_ANGLE_RAD)
    {
        return Err(ServiceError::invalid(
            "initial_heading",
            format!(
                "initial_heading must be a finite number of radians, magnitude at most \
                 {MAX_ABS_ANGLE_RAD:e}, got {h}"
            ),
        )
        .into());
    }
    // The calibration is chosen now (the one attached to the session may change before the job
    // runs), and checked.
    let calibration = calibration_for(state, subject_id, session_id, input.calibration_id).await?;
    Ok(TrackJobRequest {
        kind: TRACK_JOB_KIND.into(),
        session_id,
        model_version: version,
        calibration_id: calibration.map(|(id, _)| id),
        initial_heading: input.initial_heading,
        origin: input.origin.map(Origin::to_array),
    })
}

/// Queues a prepared track job.
pub async fn submit(
    state: &AppState,
    subject_id: i64,
    request: &TrackJobRequest,
    idem: Option<&IdemRequest>,
) -> ServiceResult<JobRow> {
    let body = serde_json::to_value(request).map_err(|e| ServiceError::internal(e.to_string()))?;
    let row = state
        .store
        .create_job(subject_id, &body, idem.map(|r| &r.claim))
        .await?;
    state.jobs.enqueue(row.id);
    Ok(row)
}

/// The calibration a track applies: the one the request named, else the one attached to the
/// session (as training and evaluations read it), else none; its id and engine form.
async fn calibration_for(
    state: &AppState,
    subject_id: i64,
    session_id: i64,
    named: Option<i64>,
) -> ServiceResult<Option<(i64, Calibration)>> {
    let id = match named {
        Some(id) => id,
        None => match state
            .store
            .session_calibration(subject_id, session_id)
            .await
            .map_err(|e| ServiceError::from(e).in_field("session_id"))?
        {
            Some(row) => row.id,
            None => return Ok(None),
        },
    };
    Ok(Some((
        id,
        calibrations::stored(state, subject_id, id).await?,
    )))
}

/// Runs a track job (the worker calls it for requests [`is_track_request`] says are tracks):
/// returns the model version used. Errors are the job's error message.
pub async fn run_job(
    state: &Arc<AppState>,
    id: i64,
    subject_id: i64,
    request: &serde_json::Value,
) -> ServiceResult<i64> {
    let req: TrackJobRequest = serde_json::from_value(request.clone())
        .map_err(|e| ServiceError::internal(format!("stored track request: {e}")))?;
    let body = state
        .store
        .session_body(subject_id, req.session_id)
        .await
        .map_err(|e| ServiceError::from(e).in_field("session_id"))?;
    let name = state.store.session(subject_id, req.session_id).await?.name;
    let model = state.model(subject_id, req.model_version).await?;
    let calibration = match req.calibration_id {
        Some(c) => Some((c, calibrations::stored(state, subject_id, c).await?)),
        None => None,
    };
    let st = state.clone();
    let opts = TrackOptions {
        initial_position: [0.0; 3],
        initial_heading: req.initial_heading,
    };
    let track = tokio::task::spawn_blocking(move || -> ServiceResult<Track> {
        let session: CaptureSession = session_from_json(&body)
            .map_err(|e| ServiceError::internal(format!("stored session: {e}")))?;
        let session = match calibration {
            Some((cid, c)) => c.apply(&session).map_err(|e| {
                ServiceError::invalid(
                    "calibration_id",
                    format!("calibration {cid} cannot be applied: {e}"),
                )
            })?,
            None => session,
        };
        track_session_with_progress(&model, &session, &opts, &mut |f| {
            st.jobs.set_progress(id, 0.05 + 0.9 * f, "tracking")
        })
        .map_err(|e| ServiceError::invalid(e.field(), format!("tracking: {e}")))
    })
    .await
    .map_err(|e| ServiceError::internal(format!("tracking task: {e}")))??;
    state.jobs.set_progress(id, 0.95, "storing");
    let summary = track.summary();
    let json = track_to_json(&track).map_err(|e| ServiceError::internal(e.to_string()))?;
    state
        .store
        .insert_track(&NewTrack {
            job_id: id,
            subject_id,
            session_id: req.session_id,
            session_name: name,
            model_version: req.model_version,
            calibration_id: req.calibration_id,
            origin: req.origin,
            frames: summary.frames as i64,
            duration_s: summary.duration_s,
            path_length_m: summary.path_length_m,
            gaps: summary.gaps as i64,
            body: json,
        })
        .await?;
    Ok(req.model_version)
}

/// A track result, written in the asked format.
#[derive(Clone, Debug)]
pub struct TrackDownload {
    pub format: TrackFormat,
    pub body: String,
    /// The session's name (for the file name).
    pub name: String,
}

/// The origin a download was given.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OriginArg {
    /// None: GeoJSON takes the track request's.
    Absent,
    Given(Origin),
    /// Half of one (`lat` without `lon`, or the other way round): `missing` names the half.
    Half {
        missing: &'static str,
    },
}

/// The origin GeoJSON uses: the one given, else the track request's; none is
/// [`TrackingError::Unprocessable`].
fn geojson_origin(arg: OriginArg, request: &serde_json::Value) -> Result<Origin, TrackingError> {
    let stored: Option<[f64; 3]> = serde_json::from_value(request["origin"].clone())
        .ok()
        .flatten();
    match (arg, stored) {
        (OriginArg::Given(o), _) => Ok(o),
        (OriginArg::Half { missing }, _) => Err(TrackingError::Unprocessable {
            field: missing.into(),
            message: format!("{missing}: an origin needs both lat and lon"),
        }),
        (OriginArg::Absent, Some([lat, lon, h])) => Origin::new(lat, lon, h)
            .map_err(|e| ServiceError::internal(format!("stored origin: {e}")).into()),
        (OriginArg::Absent, None) => Err(TrackingError::Unprocessable {
            field: "origin".into(),
            message: format!(
                "{}; give lat and lon (and height), or origin in the track request",
                TrackFormatError::NeedsOrigin
            ),
        }),
    }
}

/// The result of track job `job_id` in `format`. A job that is not a track job is not found;
/// one not finished (or failed) is a conflict; GeoJSON takes the origin given, else the one the
/// request gave, else it is [`TrackingError::Unprocessable`] (CSV and JSON take none).
pub async fn download(
    state: &AppState,
    job_id: i64,
    format: TrackFormat,
    origin: OriginArg,
) -> Result<TrackDownload, TrackingError> {
    let job = state.store.job(job_id).await.map_err(ServiceError::from)?;
    if !is_track_request(&job.request) {
        return Err(ServiceError::NotFound {
            what: "track job",
            id: job_id.to_string(),
            field: Some("id".into()),
        }
        .into());
    }
    match job.status {
        JobStatus::Done => {}
        JobStatus::Failed => {
            return Err(ServiceError::Conflict(format!(
                "track job {job_id} failed: {}",
                job.error.unwrap_or_default()
            ))
            .into());
        }
        s => {
            return Err(ServiceError::Conflict(format!(
                "track job {job_id} is {}; poll GET /api/v1/jobs/{job_id} until it is done",
                s.as_str()
            ))
            .into());
        }
    }
    let origin = match format {
        TrackFormat::Geojson => Some(geojson_origin(origin, &job.request)?),
        _ => None,
    };
    let row = state
        .store
        .track_result(job_id)
        .await
        .map_err(ServiceError::from)?;
    let body = state
        .store
        .track_result_body(job_id)
        .await
        .map_err(ServiceError::from)?;
    let body = match format {
        TrackFormat::Json => body,
        _ => tokio::task::spawn_blocking(move || {
            let track = track_from_json(&body)
                .map_err(|e| ServiceError::internal(format!("stored track: {e}")))?;
            write_track(&track, format, origin.as_ref())
                .map_err(|e| ServiceError::internal(format!("writing the track: {e}")))
        })
        .await
        .map_err(|e| ServiceError::internal(format!("track task: {e}")))??,
    };
    Ok(TrackDownload {
        format,
        body,
        name: row.session_name,
    })
}

/// A subject's track results, oldest first.
pub async fn list(state: &AppState, subject_id: i64) -> ServiceResult<Vec<TrackRow>> {
    Ok(state.store.track_results(subject_id).await?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::jobs;

    #[test]
    fn track_requests_are_told_from_training_requests() {
        let t = TrackJobRequest {
            kind: TRACK_JOB_KIND.into(),
            session_id: 3,
            model_version: 1,
            calibration_id: None,
            initial_heading: Some(0.5),
            origin: Some([55.0, -3.0, 0.0]),
        };
        let v = serde_json::to_value(&t).unwrap();
        assert!(is_track_request(&v));
        assert_eq!(serde_json::from_value::<TrackJobRequest>(v).unwrap(), t);
        let train = serde_json::to_value(jobs::TrainJobRequest {
            session_ids: vec![1],
            params: Default::default(),
        })
        .unwrap();
        assert!(!is_track_request(&train));
    }
}
