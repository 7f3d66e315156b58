//! Stored sensor-to-segment calibrations, between the HTTP routes and storage: calibrating a
//! stored session (the engine's [`calibrate`]), storing an uploaded calibration, listing,
//! activating, attaching one to a session, and loading one for a stream, a track or a training.
//!
//! What is refused, and never stored: a calibration with a finding of severity `error` (the
//! engine's [`Calibration::check`]: a left/right swap, a device that does not move, a standing
//! interval that is not still), and one with warnings unless the caller accepts them
//! (`accept_warnings`). Every refusal is a [`CalibrationFailure`] naming the field, with the
//! findings. The pure calibration itself is `core::calibration`'s; nothing here changes it.

use super::AppState;
use super::error::{ServiceError, ServiceResult};
use super::idempotency::IdemRequest;
use crate::core::calibration::{
    Calibration, CalibrationError, CalibrationOptions, Finding, Interval, Severity, calibrate,
};
use crate::core::session::CaptureSession;
use crate::formats::json::session_from_json;
use crate::storage::{CalibrationRow, NewCalibration, Store, StoreError};
use serde::Serialize;

/// What a calibrate request asks (stored with the calibration as its `options`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CalibrateInput {
    /// The standing interval; default the first still second and more.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub standing: Option<Interval>,
    /// The walk; default from the first motion after standing.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub walk: Option<Interval>,
    /// Store a calibration whose findings include warnings (errors are always refused).
    pub accept_warnings: bool,
}

/// Why a calibration was not made, stored or applied.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFailure {
    /// Not found, conflicts, busy, internal: the service's own errors.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// The request or the data cannot give a calibration, or the calibration is not valid
    /// (HTTP 422); `field` names where.
    #[error("{message}")]
    Unprocessable { field: String, message: String },
    /// The checks refuse the calibration (HTTP 422): the findings that refuse it; the message
    /// lists their reasons.
    #[error("{message}")]
    Refused {
        field: String,
        message: String,
        findings: Vec<Finding>,
    },
}

impl From<StoreError> for CalibrationFailure {
    fn from(e: StoreError) -> CalibrationFailure {
        CalibrationFailure::Service(e.into())
    }
}

/// A use case's result.
pub type CalibrationResult<T> = Result<T, CalibrationFailure>;

fn unprocessable(field: impl Into<String>, message: impl Into<String>) -> CalibrationFailure {
    CalibrationFailure::Unprocessable {
        field: field.into(),
        message: message.into(),
    }
}

/// The engine's error as a 422 naming the field; `context` names the field of errors that are
/// about the calibration as a whole (a device it lacks, a segment that differs).
fn engine_error(e: CalibrationError, context: &str) -> CalibrationFailure {
    let field = match &e {
        CalibrationError::Field { field, .. } => field.clone(),
        CalibrationError::NoStanding { .. } => "standing".to_string(),
        CalibrationError::BadOrientation { frame, .. } => format!("frames[{frame}].orientations"),
        _ => context.to_string(),
    };
    unprocessable(field, e.to_string())
}

/// Refuses a calibration with error findings, and one with warnings unless they are accepted.
/// `field` is what the refusal is about (the session calibrated, an upload's findings).
fn admit(c: &Calibration, accept_warnings: bool, field: &str) -> CalibrationResult<()> {
    if let Err(e) = c.check() {
        return Err(CalibrationFailure::Refused {
            field: field.to_string(),
            message: e.to_string(),
            findings: c.refusals().into_iter().cloned().collect(),
        });
    }
    let warnings: Vec<Finding> = c
        .findings
        .iter()
        .filter(|f| f.severity == Severity::Warning)
        .cloned()
        .collect();
    if !warnings.is_empty() && !accept_warnings {
        let reasons: Vec<&str> = warnings.iter().map(|f| f.message.as_str()).collect();
        return Err(CalibrationFailure::Refused {
            field: "accept_warnings".to_string(),
            message: format!(
                "the calibration has warnings: {}; store it anyway with accept_warnings: true",
                reasons.join("; ")
            ),
            findings: warnings,
        });
    }
    Ok(())
}

/// Checks of the stored form beyond the engine's [`Calibration::validate`]: segments named,
/// intervals in order.
fn validate(c: &Calibration) -> CalibrationResult<()> {
    c.validate().map_err(|e| engine_error(e, "calibration"))?;
    for (i, d) in c.devices.iter().enumerate() {
        if d.segment.trim().is_empty() {
            return Err(unprocessable(
                format!("devices[{i}].segment"),
                format!("devices[{i}].segment: must not be empty"),
            ));
        }
    }
    let intervals = [("standing", Some(c.standing)), ("walk", c.walk)];
    for (name, i) in intervals {
        if let Some(i) = i
            && !(i.start_s.is_finite() && i.end_s.is_finite() && i.start_s < i.end_s)
        {
            return Err(unprocessable(
                name,
                format!(
                    "{name}: start {} s must be before end {} s",
                    i.start_s, i.end_s
                ),
            ));
        }
    }
    Ok(())
}

/// Calibrates a stored session of the subject (off the async runtime, one at a time with the
/// heavy uploads), and returns what to store, or the refusal. Nothing is stored here.
pub async fn calibrate_session(
    state: &AppState,
    subject_id: i64,
    session_id: i64,
    input: CalibrateInput,
) -> CalibrationResult<NewCalibration> {
    state.store.subject(subject_id).await?;
    let body = state
        .store
        .session_body(subject_id, session_id)
        .await
        .map_err(|e| ServiceError::from(e).in_field("session_id"))?;
    let _permit = super::ingest::permit(state).await?;
    let inp = input.clone();
    let cal = tokio::task::spawn_blocking(move || -> CalibrationResult<Calibration> {
        let s = session_from_json(&body)
            .map_err(|e| ServiceError::internal(format!("stored session {session_id}: {e}")))?;
        drop(body);
        let opts = CalibrationOptions {
            standing: inp.standing,
            walk: inp.walk,
            ..CalibrationOptions::default()
        };
        calibrate(&s, &opts).map_err(|e| engine_error(e, "session_id"))
    })
    .await
    .map_err(|e| ServiceError::internal(format!("calibration task: {e}")))??;
    admit(&cal, input.accept_warnings, "session_id")?;
    let options =
        serde_json::to_value(&input).map_err(|e| ServiceError::internal(e.to_string()))?;
    Ok(NewCalibration {
        subject_id,
        session_id: Some(session_id),
        source: "session",
        options,
        body: cal.to_json(),
    })
}

/// Checks an uploaded calibration (the engine's JSON form, parsed by the caller) and returns
/// what to store, or why not. Nothing is stored here.
pub async fn prepare_upload(
    state: &AppState,
    subject_id: i64,
    cal: Calibration,
    accept_warnings: bool,
) -> CalibrationResult<NewCalibration> {
    state.store.subject(subject_id).await?;
    validate(&cal)?;
    admit(&cal, accept_warnings, "findings")?;
    Ok(NewCalibration {
        subject_id,
        session_id: None,
        source: "upload",
        options: serde_json::json!({ "accept_warnings": accept_warnings }),
        body: cal.to_json(),
    })
}

/// Stores a prepared calibration as the subject's next version.
pub async fn store(
    state: &AppState,
    new: &NewCalibration,
    idem: Option<&IdemRequest>,
) -> ServiceResult<CalibrationRow> {
    Ok(state
        .store
        .insert_calibration(new, idem.map(|r| &r.claim))
        .await?)
}

/// A stored calibration's engine form, checked again (a stored one that fails is a conflict of
/// the stored state, never applied).
fn parse_row(row: &CalibrationRow) -> ServiceResult<Calibration> {
    let unusable = |e: &dyn std::fmt::Display| {
        tracing::error!(calibration = row.id, error = %e, "stored calibration is unusable");
        ServiceError::Conflict(format!(
            "calibration {} (version {} of subject {}) cannot be used: {e}",
            row.id, row.version, row.subject_id
        ))
    };
    let c = Calibration::from_json(&row.body).map_err(|e| unusable(&e))?;
    c.check().map_err(|e| unusable(&e))?;
    Ok(c)
}

/// Loads a stored calibration of the subject by its id, parsed and checked, for a stream, a
/// track or anything else that names one. Not found (naming the field `calibration_id`) when
/// the id is unknown or another subject's; a conflict when the stored one fails its checks.
pub async fn stored(
    state: &AppState,
    subject_id: i64,
    calibration_id: i64,
) -> ServiceResult<Calibration> {
    let not_found =
        || ServiceError::not_found("calibration", calibration_id).in_field("calibration_id");
    let row = match state.store.calibration(calibration_id).await {
        Ok(r) if r.subject_id == subject_id => r,
        Ok(_) | Err(StoreError::NotFound { .. }) => return Err(not_found()),
        Err(e) => return Err(e.into()),
    };
    parse_row(&row)
}

/// The subject's active calibration (its id and engine form), if one was activated.
pub async fn active(
    state: &AppState,
    subject_id: i64,
) -> ServiceResult<Option<(i64, Calibration)>> {
    match state.store.active_calibration(subject_id).await? {
        Some(id) => Ok(Some((id, stored(state, subject_id, id).await?))),
        None => Ok(None),
    }
}

/// A subject's calibrations, oldest first, and the id of the active one.
pub async fn list(
    state: &AppState,
    subject_id: i64,
) -> ServiceResult<(Vec<CalibrationRow>, Option<i64>)> {
    let rows = state.store.calibrations(subject_id).await?;
    let active = state.store.active_calibration(subject_id).await?;
    Ok((rows, active))
}

/// One version of a subject's calibrations, and the id of the active one.
pub async fn get(
    state: &AppState,
    subject_id: i64,
    version: i64,
) -> ServiceResult<(CalibrationRow, Option<i64>)> {
    let active = state.store.active_calibration(subject_id).await?;
    let row = state.store.calibration_version(subject_id, version).await?;
    Ok((row, active))
}

/// Makes a version the subject's active calibration, once it passes its checks again.
pub async fn activate(
    state: &AppState,
    subject_id: i64,
    version: i64,
) -> ServiceResult<CalibrationRow> {
    state.store.subject(subject_id).await?;
    let row = state.store.calibration_version(subject_id, version).await?;
    parse_row(&row)?;
    state.store.activate_calibration(subject_id, row.id).await?;
    Ok(row)
}

/// Attaches a calibration of the subject to one of its sessions: training and evaluations then
/// read the session calibrated. Refused (422, `calibration_id`) when it cannot be applied to the
/// session (a device of the session it lacks, or one on another segment).
pub async fn attach(
    state: &AppState,
    subject_id: i64,
    session_id: i64,
    calibration_id: i64,
) -> CalibrationResult<CalibrationRow> {
    state.store.subject(subject_id).await?;
    let body = state
        .store
        .session_body(subject_id, session_id)
        .await
        .map_err(|e| ServiceError::from(e).in_field("session_id"))?;
    let cal = stored(state, subject_id, calibration_id).await?;
    let _permit = super::ingest::permit(state).await?;
    tokio::task::spawn_blocking(move || -> CalibrationResult<()> {
        let s = session_from_json(&body)
            .map_err(|e| ServiceError::internal(format!("stored session {session_id}: {e}")))?;
        cal.apply(&s).map_err(|e| {
            unprocessable(
                "calibration_id",
                format!(
                    "calibration {calibration_id} cannot be applied to session {session_id}: {e}"
                ),
            )
        })?;
        Ok(())
    })
    .await
    .map_err(|e| ServiceError::internal(format!("calibration task: {e}")))??;
    state
        .store
        .attach_calibration(subject_id, session_id, calibration_id)
        .await
        .map_err(|e| ServiceError::from(e).in_field("calibration_id"))?;
    Ok(state.store.calibration(calibration_id).await?)
}

/// The calibration attached to a session, if any.
pub async fn attached(
    state: &AppState,
    subject_id: i64,
    session_id: i64,
) -> ServiceResult<Option<CalibrationRow>> {
    Ok(state
        .store
        .session_calibration(subject_id, session_id)
        .await?)
}

/// The calibration attached to a session (its id and engine form, checked), if any: what a
/// track of the session applies when its request names none.
pub async fn for_session(
    state: &AppState,
    subject_id: i64,
    session_id: i64,
) -> ServiceResult<Option<(i64, Calibration)>> {
    match state
        .store
        .session_calibration(subject_id, session_id)
        .await?
    {
        Some(row) => Ok(Some((row.id, parse_row(&row)?))),
        None => Ok(None),
    }
}

/// Detaches the session's calibration (not found when none is attached).
pub async fn detach(state: &AppState, subject_id: i64, session_id: i64) -> ServiceResult<()> {
    Ok(state
        .store
        .detach_calibration(subject_id, session_id)
        .await?)
}

/// `session` (stored session `session_id` of the subject, as parsed) with its attached
/// calibration applied; as it is when none is attached. `field` names the session in the
/// caller's request (`session_ids[2]`) in an error. This is what training and evaluations read.
pub async fn calibrated(
    store: &Store,
    subject_id: i64,
    session_id: i64,
    session: CaptureSession,
    field: &str,
) -> ServiceResult<CaptureSession> {
    let Some(row) = store.session_calibration(subject_id, session_id).await? else {
        return Ok(session);
    };
    let cal = parse_row(&row)?;
    cal.apply(&session).map_err(|e| {
        ServiceError::invalid(
            field,
            format!(
                "session {session_id}: its calibration {} (version {}) cannot be applied: {e}",
                row.id, row.version
            ),
        )
    })
}
