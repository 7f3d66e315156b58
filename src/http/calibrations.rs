//! Sensor-to-segment calibrations: calibrate a stored session, upload one, list and read a
//! subject's versions, activate one, attach one to a session (training and evaluations then
//! read that session calibrated). The work is [`crate::service::calibrations`]'s; these handlers
//! authenticate, parse and serialise.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiJsonRaw, ApiPath, ApiQuery};
use super::idem;
use crate::core::calibration::{Calibration, Interval};
use crate::service::AppState;
use crate::service::calibrations::{self as cals, CalibrateInput, CalibrationFailure};
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::idempotency::Answer;
use crate::storage::{CalibrationRow, NewCalibration, Role};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// Who may calibrate, upload, activate and attach.
const WRITERS: &[Role] = &[Role::Analyst];
/// Who may read calibrations.
const READERS: &[Role] = &[Role::Analyst, Role::Operator];

/// A time interval of the session to calibrate from, seconds on its frame times.
#[derive(Clone, Copy, Debug, Deserialize, ToSchema)]
#[schema(as = CalibrateInterval)]
#[serde(deny_unknown_fields)]
pub struct IntervalBody {
    pub start_s: f64,
    /// After `start_s`.
    pub end_s: f64,
}

impl From<IntervalBody> for Interval {
    fn from(i: IntervalBody) -> Interval {
        Interval {
            start_s: i.start_s,
            end_s: i.end_s,
        }
    }
}

/// A calibrate request; every field optional (`{}` finds both intervals in the session).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrateRequest {
    /// The standing (N-pose) interval: every device still, legs straight, feet forward. Default:
    /// the first still stretch of at least 1 s.
    pub standing: Option<IntervalBody>,
    /// The walk after it (its first 4 s give the heading). Default: from the first leg motion
    /// after standing, up to 10 s, until the subject stands still again. Each given interval
    /// must hold at least two frames of the session, its start before its end.
    pub walk: Option<IntervalBody>,
    /// Store the calibration although its findings include warnings (an assumed heading, no
    /// walk, a segment far from vertical while standing). Default false: warnings are refused
    /// like errors, with the findings in the answer. Errors are always refused.
    pub accept_warnings: Option<bool>,
}

/// `accept_warnings` of an upload.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct UploadQuery {
    /// Store the calibration although its findings include warnings (default false). Findings of
    /// severity `error` are always refused.
    pub accept_warnings: Option<bool>,
}

/// Which calibration to attach.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AttachRequest {
    /// The calibration's `id` (one of this subject's).
    pub calibration_id: i64,
}

/// A time interval of the session a calibration was made from, seconds on its frame times.
#[derive(ToSchema)]
#[schema(as = CalibrationInterval)]
#[allow(dead_code)]
struct IntervalDoc {
    start_s: f64,
    /// After `start_s`.
    end_s: f64,
}

/// Where the subject's heading came from.
#[derive(ToSchema)]
#[schema(as = HeadingSource)]
#[allow(dead_code)]
#[serde(rename_all = "snake_case")]
enum HeadingSourceDoc {
    /// The optical root's displacement over the start of the walk.
    Optical,
    /// The knees' flexion axis during the walk.
    Knees,
    /// The heading device's own forward axis (no walk, or no thigh and shank pair).
    Assumed,
    /// Given by the caller.
    Given,
}

/// How bad a finding is.
#[derive(ToSchema)]
#[schema(as = FindingSeverity)]
#[allow(dead_code)]
#[serde(rename_all = "snake_case")]
enum SeverityDoc {
    /// Worth a look; stored only with `accept_warnings`.
    Warning,
    /// The calibration is wrong: never stored.
    Error,
}

/// What a check found.
#[derive(ToSchema)]
#[schema(as = FindingKind)]
#[allow(dead_code)]
#[serde(rename_all = "snake_case")]
enum FindingKindDoc {
    NotStill,
    NoWalk,
    HeadingAssumed,
    SegmentNotVertical,
    DeviceNotMoving,
    LeftRightSwap,
}

/// One check's result.
#[derive(ToSchema)]
#[schema(as = CalibrationFinding)]
#[allow(dead_code)]
struct FindingDoc {
    kind: FindingKindDoc,
    severity: SeverityDoc,
    /// The devices concerned.
    devices: Vec<String>,
    /// The reason, in words.
    message: String,
}

/// One device's mounting.
#[derive(ToSchema)]
#[schema(as = DeviceMount)]
#[allow(dead_code)]
struct DeviceMountDoc {
    /// The device's name in the session (unique in the calibration).
    #[schema(min_length = 1)]
    device: String,
    /// Its body segment (`pelvis`, `lfemur`, `ltibia`, `lfoot`, ...).
    #[schema(min_length = 1)]
    segment: String,
    /// The mounting, a unit quaternion `[w, x, y, z]` (norm within 1e-3 of 1): calibrated
    /// orientation = reading * mount.
    #[schema(min_items = 4, max_items = 4)]
    mount: Vec<f64>,
    /// Largest angle of the device from its mean while standing, degrees.
    standing_spread_deg: f64,
    /// Largest tilt of the calibrated segment from vertical during the walk, degrees.
    walk_tilt_deg: Option<f64>,
}

/// A calibration in the engine's JSON form (what `POST .../calibrate` computes and an upload
/// sends): each device's mounting and the subject's heading while standing.
#[derive(ToSchema)]
#[schema(as = Calibration)]
#[allow(dead_code)]
struct CalibrationDoc {
    /// 1.
    #[schema(minimum = 1, maximum = 1)]
    format_version: u32,
    #[schema(min_items = 1)]
    devices: Vec<DeviceMountDoc>,
    /// The subject's heading while standing, radians in the earth frame.
    heading_rad: f64,
    heading_from: HeadingSourceDoc,
    standing: IntervalDoc,
    walk: Option<IntervalDoc>,
    /// Correlation of the pelvis yaw with left-minus-right hip flexion during the walk
    /// (negative in a normal gait).
    pelvis_hip_correlation: Option<f64>,
    /// What the checks found (an upload with a finding of severity `error` is refused).
    findings: Vec<FindingDoc>,
}

/// How a calibration came to be.
#[derive(ToSchema)]
#[schema(as = CalibrationSource)]
#[allow(dead_code)]
#[serde(rename_all = "lowercase")]
enum SourceDoc {
    /// Computed here from a stored session.
    Session,
    /// Uploaded.
    Upload,
}

/// A stored calibration (immutable).
#[derive(Debug, Serialize, ToSchema)]
pub struct StoredCalibration {
    /// Unique over all subjects: what a session's attachment, a track request and a gateway's
    /// `open` name it by.
    pub id: i64,
    pub subject_id: i64,
    /// 1, 2, ... per subject.
    pub version: i64,
    /// Whether it is the subject's active calibration.
    pub active: bool,
    /// The session it was computed from (null for an upload, or once that session is deleted).
    pub session_id: Option<i64>,
    #[schema(value_type = SourceDoc)]
    pub source: String,
    /// What the calibrate request asked (intervals, accept_warnings).
    #[schema(value_type = Object)]
    pub options: serde_json::Value,
    /// SHA-256 of the stored calibration JSON.
    pub digest: String,
    pub created_at: i64,
    /// The calibration itself.
    #[schema(value_type = CalibrationDoc)]
    pub calibration: serde_json::Value,
}

fn stored_of(r: CalibrationRow, active: Option<i64>) -> ServiceResult<StoredCalibration> {
    let calibration = serde_json::from_str(&r.body)
        .map_err(|e| ServiceError::internal(format!("stored calibration {}: {e}", r.id)))?;
    Ok(StoredCalibration {
        active: active == Some(r.id),
        id: r.id,
        subject_id: r.subject_id,
        version: r.version,
        session_id: r.session_id,
        source: r.source,
        options: r.options,
        digest: r.digest,
        created_at: r.created_at,
        calibration,
    })
}

impl From<CalibrationFailure> for ApiError {
    fn from(e: CalibrationFailure) -> ApiError {
        let unprocessable = |field: &str, message: String| ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            ..ApiError::invalid(field, message)
        };
        match e {
            CalibrationFailure::Service(s) => ApiError::from(s),
            CalibrationFailure::Unprocessable { field, message } => unprocessable(&field, message),
            CalibrationFailure::Refused {
                field,
                message,
                findings,
            } => {
                let reasons: Vec<&str> = findings.iter().map(|f| f.message.as_str()).collect();
                let err = unprocessable(&field, message.clone()).with("reasons", reasons);
                match serde_json::to_value(&findings) {
                    Ok(f) => err.with("findings", f),
                    Err(_) => err,
                }
            }
        }
    }
}

/// Stores a prepared calibration at most once per Idempotency-Key and answers 201.
async fn store_answer(
    state: &Arc<AppState>,
    headers: &HeaderMap,
    auth: &Auth,
    route: &str,
    raw: &[u8],
    new: NewCalibration,
) -> ApiResult<Response> {
    let idem = idem::request(headers, auth, route, &[raw])?;
    let st = state;
    let new = &new;
    idem::run(
        state,
        idem,
        |claim| async move {
            let row = cals::store(st, new, claim.as_ref()).await?;
            tracing::info!(
                subject = row.subject_id,
                calibration = row.id,
                version = row.version,
                source = %row.source,
                "calibration stored"
            );
            created(st, row).await
        },
        |res, _| async move {
            let row = st
                .store
                .calibration(idem::resource_id(&res, "calibration_id")?)
                .await?;
            created(st, row).await
        },
    )
    .await
}

async fn created(state: &AppState, row: CalibrationRow) -> ServiceResult<Answer> {
    let active = state.store.active_calibration(row.subject_id).await?;
    idem::answer(StatusCode::CREATED, &stored_of(row, active)?)
}

/// Calibrates a stored session of raw device orientations: from a standing interval and the walk
/// after it, each device's mounting and the subject's heading (from optical positions when the
/// session has them, else from the knees' flexion axis), stored as the subject's next version.
/// Refused with 422 and the findings when a check fails (left and right swapped, a leg device
/// that does not move, a standing interval that is not still), or has warnings without
/// `accept_warnings`; nothing is stored then. The same calibration as `posetrack calibrate`
/// computes from the session's frames.
#[utoipa::path(post, path = "/api/v1/subjects/{id}/sessions/{session_id}/calibrate", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id"),
           ("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again (24 hours)")),
    request_body = CalibrateRequest,
    responses((status = 201, body = StoredCalibration, description = "Stored as the subject's next version"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody, description = "No such subject or session"),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "Refused: details.field names what (`standing`, `walk`, `session_id`, `accept_warnings`), details.reasons and details.findings say why; or the Idempotency-Key was used with another request"),
              (status = 503, body = ErrorBody, description = "Other heavy work (uploads) kept the service busy for 120 s"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn calibrate_session(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
    headers: HeaderMap,
    ApiJsonRaw(req, raw): ApiJsonRaw<CalibrateRequest>,
) -> ApiResult<Response> {
    auth.require(WRITERS)?;
    let input = CalibrateInput {
        standing: req.standing.map(Interval::from),
        walk: req.walk.map(Interval::from),
        accept_warnings: req.accept_warnings.unwrap_or(false),
    };
    let route = format!("POST /api/v1/subjects/{id}/sessions/{sid}/calibrate");
    // Checked before the work so that a bad key costs nothing.
    idem::request(&headers, &auth, &route, &[&raw])?;
    let new = cals::calibrate_session(&state, id, sid, input).await?;
    store_answer(&state, &headers, &auth, &route, &raw, new).await
}

/// Stores a calibration made elsewhere (the engine's JSON form, as the `calibration` of a
/// stored one) as the subject's next version. Validated: format version 1, devices named once
/// each with a segment, unit mountings, a finite heading, intervals in order; refused with 422
/// naming the field, and with the findings when one has severity `error` (or warnings without
/// `accept_warnings`).
#[utoipa::path(post, path = "/api/v1/subjects/{id}/calibrations", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), UploadQuery,
           ("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again (24 hours)")),
    request_body = CalibrationDoc,
    responses((status = 201, body = StoredCalibration, description = "Stored as the subject's next version"),
              (status = 400, body = ErrorBody, description = "Not a calibration object (a missing field, a wrong type); details.field names it"),
              (status = 404, body = ErrorBody),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "Invalid (details.field names it, e.g. `devices[1].mount`) or refused by its findings (details.findings); or the Idempotency-Key was used with another request"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn upload_calibration(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<UploadQuery>,
    headers: HeaderMap,
    ApiJsonRaw(cal, raw): ApiJsonRaw<Calibration>,
) -> ApiResult<Response> {
    auth.require(WRITERS)?;
    let accept = q.accept_warnings.unwrap_or(false);
    let route = format!("POST /api/v1/subjects/{id}/calibrations?accept_warnings={accept}");
    let new = cals::prepare_upload(&state, id, cal, accept).await?;
    store_answer(&state, &headers, &auth, &route, &raw, new).await
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/calibrations", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Vec<StoredCalibration>, description = "The subject's calibrations, oldest version first"),
              (status = 404, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_calibrations(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<StoredCalibration>>> {
    auth.require(READERS)?;
    let (rows, active) = cals::list(&state, id).await?;
    let out = rows
        .into_iter()
        .map(|r| stored_of(r, active))
        .collect::<ServiceResult<Vec<_>>>()?;
    Ok(Json(out))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/calibrations/{version}", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), ("version" = i64, Path, description = "Calibration version")),
    responses((status = 200, body = StoredCalibration), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_calibration(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, version)): ApiPath<(i64, i64)>,
) -> ApiResult<Json<StoredCalibration>> {
    auth.require(READERS)?;
    let (row, active) = cals::get(&state, id, version).await?;
    Ok(Json(stored_of(row, active)?))
}

/// Makes a version the subject's active calibration (none is active until one is activated).
#[utoipa::path(post, path = "/api/v1/subjects/{id}/calibrations/{version}/activate", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), ("version" = i64, Path, description = "Calibration version")),
    responses((status = 200, body = StoredCalibration, description = "Now the subject's active calibration"),
              (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody, description = "The stored calibration fails its checks and cannot be used"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn activate_calibration(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, version)): ApiPath<(i64, i64)>,
) -> ApiResult<Json<StoredCalibration>> {
    auth.require(WRITERS)?;
    let row = cals::activate(&state, id, version).await?;
    let active = Some(row.id);
    Ok(Json(stored_of(row, active)?))
}

/// Attaches a calibration of the subject to one of its sessions, replacing any before:
/// training jobs and evaluations then read the session calibrated (a session without one is
/// read as stored). Refused with 422 when the calibration cannot be applied to the session (a
/// device of the session it lacks, or one calibrated for another segment).
#[utoipa::path(put, path = "/api/v1/subjects/{id}/sessions/{session_id}/calibration", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id")),
    request_body = AttachRequest,
    responses((status = 200, body = StoredCalibration, description = "Attached"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody, description = "No such subject, session or calibration of the subject; details.field names it"),
              (status = 409, body = ErrorBody, description = "The stored calibration fails its checks and cannot be used"),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "The calibration cannot be applied to the session (details.field: calibration_id)"),
              (status = 503, body = ErrorBody, description = "Other heavy work (uploads) kept the service busy for 120 s"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn attach_calibration(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
    ApiJson(req): ApiJson<AttachRequest>,
) -> ApiResult<Json<StoredCalibration>> {
    auth.require(WRITERS)?;
    let row = cals::attach(&state, id, sid, req.calibration_id).await?;
    let active = state.store.active_calibration(id).await?;
    Ok(Json(stored_of(row, active)?))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions/{session_id}/calibration", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id")),
    responses((status = 200, body = StoredCalibration, description = "The calibration attached to the session"),
              (status = 404, body = ErrorBody, description = "No such subject or session, or none attached"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn session_calibration(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
) -> ApiResult<Json<StoredCalibration>> {
    auth.require(READERS)?;
    let row = cals::attached(&state, id, sid)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("session {sid} has no calibration attached")))?;
    let active = state.store.active_calibration(id).await?;
    Ok(Json(stored_of(row, active)?))
}

/// Detaches the session's calibration: it is read as stored again.
#[utoipa::path(delete, path = "/api/v1/subjects/{id}/sessions/{session_id}/calibration", tag = "calibrations",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id")),
    responses((status = 204, description = "Detached"),
              (status = 404, body = ErrorBody, description = "No such subject or session, or none attached"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn detach_calibration(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
) -> ApiResult<StatusCode> {
    auth.require(WRITERS)?;
    cals::detach(&state, id, sid).await?;
    Ok(StatusCode::NO_CONTENT)
}
