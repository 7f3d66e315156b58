//! Tracking stored sessions offline (with or without optical positions): start a track job,
//! list a subject's results, download one as CSV, JSON or GeoJSON. The work is
//! [`crate::service::tracking`]'s; these handlers authenticate, parse and serialise.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJsonRaw, ApiPath, ApiQuery};
use super::idem;
use super::models::Job;
use super::sessions::attachment;
use crate::formats::track::{MAX_ORIGIN_HEIGHT_M, MAX_ORIGIN_LATITUDE_DEG, Origin, TrackFormat};
use crate::service::AppState;
use crate::service::error::ServiceResult;
use crate::service::idempotency::Answer;
use crate::service::tracking::{self, OriginArg, TrackInput, TrackingError};
use crate::storage::{JobRow, Role, TrackRow};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// Who may track and read tracks.
const TRACKERS: &[Role] = &[Role::Analyst];

/// A track request: every field optional (`{}` tracks with the active model from the origin).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrackRequest {
    /// Model version to track with (default: the subject's active version).
    pub model_version: Option<i64>,
    /// A stored calibration of the subject (its id) to apply to the session first; default the
    /// one attached to the session, if any (as training and evaluations do).
    pub calibration_id: Option<i64>,
    /// Start heading in radians, counter-clockwise from north (+x); default the first sample's
    /// heading as it is. At most 1e6 in magnitude.
    #[schema(minimum = -1000000.0, maximum = 1000000.0)]
    pub initial_heading: Option<f64>,
    /// WGS84 position of the start: kept with the result as the GeoJSON download's default
    /// origin.
    pub origin: Option<OriginBody>,
}

/// A WGS84 position: the track's start (its local origin).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OriginBody {
    /// Latitude, degrees north (within 85 of the equator: the tangent-plane approximation is not
    /// used near the poles).
    #[schema(minimum = -85.0, maximum = 85.0, example = 55.9445)]
    pub lat: f64,
    /// Longitude, degrees east.
    #[schema(minimum = -180.0, maximum = 180.0, example = -3.1892)]
    pub lon: f64,
    /// Ellipsoidal height, metres (default 0).
    #[schema(minimum = -100000.0, maximum = 100000.0)]
    pub height: Option<f64>,
}

/// A stored track result (the track itself is downloaded from
/// `GET /api/v1/jobs/{job_id}/track`).
#[derive(Debug, Serialize, ToSchema)]
pub struct TrackResult {
    /// The track job; the result's id.
    pub job_id: i64,
    pub subject_id: i64,
    /// Null once the session was deleted.
    pub session_id: Option<i64>,
    pub session_name: String,
    pub model_version: i64,
    pub calibration_id: Option<i64>,
    /// `[lat, lon, height]` of the start, if the request gave one.
    pub origin: Option<Vec<f64>>,
    pub frames: i64,
    pub duration_s: f64,
    /// Horizontal length of the tracked path, metres.
    pub path_length_m: f64,
    /// Path length over duration; null for no duration.
    pub mean_speed_m_s: Option<f64>,
    /// Intervals longer than the model's gap limit (position held).
    pub gaps: i64,
    pub created_at: i64,
}

impl From<TrackRow> for TrackResult {
    fn from(r: TrackRow) -> TrackResult {
        TrackResult {
            job_id: r.job_id,
            subject_id: r.subject_id,
            session_id: r.session_id,
            session_name: r.session_name,
            model_version: r.model_version,
            calibration_id: r.calibration_id,
            origin: r.origin.map(|o| o.to_vec()),
            frames: r.frames,
            duration_s: r.duration_s,
            path_length_m: r.path_length_m,
            mean_speed_m_s: (r.duration_s > 0.0).then(|| r.path_length_m / r.duration_s),
            gaps: r.gaps,
            created_at: r.created_at,
        }
    }
}

/// `format` (default `csv`) and, for GeoJSON, the origin.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TrackDownloadQuery {
    /// `csv` (default), `json` or `geojson`.
    #[param(inline)]
    pub format: Option<TrackFormat>,
    /// GeoJSON: latitude of the start, degrees (with `lon`; default the track request's origin;
    /// GeoJSON without any origin is 422). Not used by CSV and JSON.
    #[param(minimum = -85.0, maximum = 85.0, example = 55.9445)]
    pub lat: Option<f64>,
    /// GeoJSON: longitude of the start, degrees (with `lat`).
    #[param(minimum = -180.0, maximum = 180.0, example = -3.1892)]
    pub lon: Option<f64>,
    /// GeoJSON: ellipsoidal height of the start, metres (default 0).
    #[param(minimum = -100000.0, maximum = 100000.0)]
    pub height: Option<f64>,
}

/// One coordinate of an origin, checked: out of range (or not finite) names its field.
fn coordinate(field: &str, v: f64, max: f64) -> ApiResult<f64> {
    if v.is_finite() && v.abs() <= max {
        Ok(v)
    } else {
        Err(ApiError::invalid(
            field,
            format!("{field} must be a number from -{max} to {max}, got {v}"),
        ))
    }
}

/// A checked origin; the fields are `{prefix}lat`, `{prefix}lon`, `{prefix}height`.
fn origin(prefix: &str, lat: f64, lon: f64, height: Option<f64>) -> ApiResult<Origin> {
    let lat = coordinate(&format!("{prefix}lat"), lat, MAX_ORIGIN_LATITUDE_DEG)?;
    let lon = coordinate(&format!("{prefix}lon"), lon, 180.0)?;
    let h = coordinate(
        &format!("{prefix}height"),
        height.unwrap_or(0.0),
        MAX_ORIGIN_HEIGHT_M,
    )?;
    Origin::new(lat, lon, h).map_err(|e| ApiError::invalid(format!("{prefix}lat"), e.to_string()))
}

impl From<TrackingError> for ApiError {
    fn from(e: TrackingError) -> ApiError {
        let unprocessable = |field: &str, message: String| ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            ..ApiError::invalid(field, message)
        };
        match e {
            TrackingError::Service(s) => ApiError::from(s),
            TrackingError::MissingDevices {
                ref missing,
                ref session,
                ..
            } => unprocessable("model_version", e.to_string())
                .with("missing_devices", missing.clone())
                .with("session_devices", session.clone()),
            TrackingError::Unprocessable { field, message } => unprocessable(&field, message),
        }
    }
}

/// The job as `GET /api/v1/jobs/{id}` shows it.
fn job_of(state: &AppState, r: JobRow) -> Job {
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

fn job_answer(state: &AppState, row: JobRow) -> ServiceResult<Answer> {
    idem::answer(StatusCode::ACCEPTED, &job_of(state, row))
}

/// Tracks a stored session, with or without optical positions, with a model of the subject: a
/// job on the training queue (progress and status at `GET /api/v1/jobs/{id}`, stages `loading`,
/// `tracking`, `storing`, `done`), whose result is `GET /api/v1/jobs/{id}/track`. The track
/// starts at the origin, x north, y west, z up.
#[utoipa::path(post, path = "/api/v1/subjects/{id}/sessions/{session_id}/track", tag = "tracks",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id"),
           ("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same body answers the first answer again (24 hours)")),
    request_body = TrackRequest,
    responses((status = 202, body = Job, description = "Queued; poll GET /api/v1/jobs/{id}, then GET /api/v1/jobs/{id}/track"),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody, description = "No such subject, session, model version or calibration; details.field names it"),
              (status = 409, body = ErrorBody, description = "The subject has no model yet, or the stored model cannot be used"),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "The session lacks devices the model reads (details.missing_devices names them), or the Idempotency-Key was used with another request"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn start_track(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
    headers: HeaderMap,
    ApiJsonRaw(req, raw): ApiJsonRaw<TrackRequest>,
) -> ApiResult<Response> {
    auth.require(TRACKERS)?;
    let input = TrackInput {
        model_version: req.model_version,
        calibration_id: req.calibration_id,
        initial_heading: req.initial_heading,
        origin: req
            .origin
            .map(|o| origin("origin.", o.lat, o.lon, o.height))
            .transpose()?,
    };
    let route = format!("POST /api/v1/subjects/{id}/sessions/{sid}/track");
    let idem = idem::request(&headers, &auth, &route, &[&raw])?;
    let job = tracking::prepare(&state, id, sid, input).await?;
    let st = &state;
    let job = &job;
    idem::run(
        &state,
        idem,
        |claim| async move {
            let row = tracking::submit(st, id, job, claim.as_ref()).await?;
            job_answer(st, row)
        },
        |res, _| async move {
            let row = st.store.job(idem::resource_id(&res, "job_id")?).await?;
            job_answer(st, row)
        },
    )
    .await
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/tracks", tag = "tracks",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Vec<TrackResult>, description = "The subject's track results, oldest first"),
              (status = 404, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_tracks(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<TrackResult>>> {
    auth.require(TRACKERS)?;
    let rows = tracking::list(&state, id).await?;
    Ok(Json(rows.into_iter().map(TrackResult::from).collect()))
}

/// The result of a track job: one row (CSV) or point (JSON) per session frame with `t`, `x`,
/// `y`, `z` (metres: north, west, up from the start), `heading` (radians, counter-clockwise
/// from north), `cluster` and `gap`; or RFC 7946 GeoJSON, a LineString of WGS84
/// `[lon, lat, height]` from the origin by a local tangent-plane approximation (horizontal error
/// under 0.6 d^2 tan|lat| / 6371 km at distance d: 0.8 m at 3 km at 45 degrees).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/track", tag = "tracks",
    params(("id" = i64, Path, description = "Track job id"), TrackDownloadQuery),
    responses((status = 200, description = "The track (`posetrack track --to` writes the same)",
                content((String = "text/csv"), (Object = "application/json"), (Object = "application/geo+json"))),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody, description = "No such job, or not a track job"),
              (status = 409, body = ErrorBody, description = "The job is not done (queued, running) or failed"),
              (status = 422, body = ErrorBody, description = "GeoJSON without an origin (neither lat and lon nor one in the track request)"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn download_track(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<TrackDownloadQuery>,
) -> ApiResult<Response> {
    auth.require(TRACKERS)?;
    let format = q.format.unwrap_or_default();
    // A value out of range is refused whatever the format.
    for (name, v, max) in [
        ("lat", q.lat, MAX_ORIGIN_LATITUDE_DEG),
        ("lon", q.lon, 180.0),
        ("height", q.height, MAX_ORIGIN_HEIGHT_M),
    ] {
        if let Some(v) = v {
            coordinate(name, v, max)?;
        }
    }
    let origin = match (q.lat, q.lon) {
        (Some(lat), Some(lon)) => OriginArg::Given(origin("", lat, lon, q.height)?),
        (Some(_), None) => OriginArg::Half { missing: "lon" },
        (None, Some(_)) => OriginArg::Half { missing: "lat" },
        (None, None) if q.height.is_some() => OriginArg::Half { missing: "lat" },
        (None, None) => OriginArg::Absent,
    };
    let d = tracking::download(&state, id, format, origin).await?;
    let name = format!("{}-track", d.name);
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static(d.format.content_type()),
            ),
            (
                header::CONTENT_DISPOSITION,
                attachment(&name, d.format.extension()),
            ),
        ],
        d.body,
    )
        .into_response())
}
