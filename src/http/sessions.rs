//! Capture sessions of a subject: upload (JSON, CSV, or BVH / ASF+AMC through virtual sensors),
//! list, get, download the frames again, delete.

use super::MAX_BODY_BYTES;
use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiPath, ApiQuery};
use super::idem;
use crate::core::sensors::{NoisePreset, OrientationForm};
use crate::formats::csv::session_to_csv;
use crate::formats::import::Vertical;
use crate::formats::json::session_from_json;
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::idempotency::Answer;
use crate::service::ingest::{self, Upload};
use crate::service::recording::RecordingOptions;
use crate::service::{AppState, limits};
use crate::storage::{NewSession, Role, SessionRow};
use axum::Json;
use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// A session's summary (the frames are downloaded separately).
#[derive(Clone, Debug, PartialEq, Serialize, ToSchema)]
pub struct SessionSummary {
    pub id: i64,
    pub subject_id: i64,
    pub name: String,
    /// `json`, `csv`, `bvh` or `asf_amc`.
    pub source: String,
    pub frames: i64,
    pub duration_s: f64,
    pub devices: Vec<String>,
    /// Horizontal distance travelled by the optical position; null without ground truth.
    pub distance_m: Option<f64>,
    pub has_ground_truth: bool,
    pub has_acceleration: bool,
    /// SHA-256 of the stored session JSON.
    pub digest: String,
    pub created_at: i64,
}

impl From<SessionRow> for SessionSummary {
    fn from(r: SessionRow) -> SessionSummary {
        SessionSummary {
            id: r.id,
            subject_id: r.subject_id,
            name: r.name,
            source: r.source,
            frames: r.frames,
            duration_s: r.duration_s,
            devices: r.devices,
            distance_m: r.distance_m,
            has_ground_truth: r.has_ground_truth,
            has_acceleration: r.has_acceleration,
            digest: r.digest,
            created_at: r.created_at,
        }
    }
}

/// What an upload stored.
#[derive(Debug, Serialize, ToSchema)]
pub struct SessionsCreated {
    pub sessions: Vec<SessionSummary>,
}

/// The multipart form of a mocap (or session file) upload. Any number of `file` parts (`.bvh`,
/// `.json`, `.csv`, by file name) and/or one `asf` part with any number of `amc` parts; all are
/// stored or none.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct UploadForm {
    #[schema(value_type = Vec<String>, format = Binary)]
    file: Vec<Vec<u8>>,
    #[schema(value_type = Option<String>, format = Binary)]
    asf: Option<Vec<u8>>,
    #[schema(value_type = Option<Vec<String>>, format = Binary)]
    amc: Option<Vec<Vec<u8>>>,
    /// Comma-separated segments to put devices on (default the seven of BENCHMARK.md).
    devices: Option<String>,
    /// Heading device (default `pelvis`).
    heading_device: Option<String>,
    /// `ideal` (default) or `mems`.
    noise: Option<String>,
    /// Seed of the sensor errors (default 0).
    seed: Option<u64>,
    /// `quat` (default) or `euler`.
    form: Option<String>,
    /// Metres per BVH unit (default 0.01).
    scale: Option<f64>,
    /// Session name, for a single file (default: the file name without extension).
    name: Option<String>,
    /// A real recording's files, each part's file name its path inside the recording
    /// (`Left Foot 64F0EBCE (UDP)/Quaternion.csv`, `MT_..._00B421E6.txt`, `Qualisys.c3d`): x-IMU3
    /// unit folders, x-io inertial CSVs, Xsens MT Manager / DOT files, at most one C3D or TRC file.
    /// One session; not combined with `file`, `asf` or `amc`.
    #[schema(value_type = Option<Vec<String>>, format = Binary)]
    recording: Option<Vec<Vec<u8>>>,
    /// Recording: `UNIT=SEGMENT` pairs, comma-separated, for units whose names do not say their
    /// segment (`ignore` leaves one out).
    segments: Option<String>,
    /// Recording: grid rate in Hz (default the fastest unit's).
    rate: Option<f64>,
    /// Recording: longest packet-loss gap bridged, seconds (default 0.1).
    max_gap: Option<f64>,
    /// Recording: sample rate of an x-IMU CSV without time.
    raw_rate: Option<f64>,
    /// Recording: the pelvis markers (comma-separated) of the optical root.
    pelvis_markers: Option<String>,
    /// Recording: vertical axis of the optical file, `z` or `y`.
    vertical: Option<String>,
    /// Recording: optical clock offset in seconds (default estimated).
    optical_offset: Option<f64>,
}

fn parse_opt<T: std::str::FromStr>(field: &str, v: &str) -> ApiResult<T>
where
    T::Err: std::fmt::Display,
{
    v.trim()
        .parse()
        .map_err(|e| ApiError::invalid(field, format!("{field}: {e}")))
}

/// Largest text field of a multipart upload (devices, names, numbers), bytes.
const MAX_FORM_FIELD_BYTES: usize = 4 << 10;

fn field_text(name: &str, bytes: &[u8]) -> ApiResult<String> {
    if bytes.len() > MAX_FORM_FIELD_BYTES {
        return Err(ApiError::too_large(format!(
            "multipart field {name} is {} bytes; at most {MAX_FORM_FIELD_BYTES}",
            bytes.len()
        ))
        .with("field", name));
    }
    String::from_utf8(bytes.to_vec())
        .map_err(|_| ApiError::invalid(name, format!("{name}: not UTF-8 text")))
}

/// A multipart error: 413 when the body limit was hit, else 400.
fn multipart_error(name: &str, e: axum::extract::multipart::MultipartError) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("the upload is larger than {MAX_BODY_BYTES} bytes"))
            .with("field", "body")
            .with("limit", MAX_BODY_BYTES)
    } else {
        ApiError::invalid(name, format!("multipart: {}", e.body_text()))
    }
}

/// Reads the multipart form: file parts as bytes, options parsed. Returns the upload and the
/// parts that define it for an idempotency fingerprint (name, file name and bytes of each).
/// Public for the fuzz target of the upload path.
pub async fn read_multipart(mut mp: Multipart) -> ApiResult<(Upload, Vec<Vec<u8>>)> {
    let mut up = Upload::default();
    let mut parts: Vec<Vec<u8>> = Vec::new();
    while let Some(field) = mp
        .next_field()
        .await
        .map_err(|e| multipart_error("body", e))?
    {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        let bytes = field.bytes().await.map_err(|e| multipart_error(&name, e))?;
        parts.push(name.clone().into_bytes());
        parts.push(file_name.clone().unwrap_or_default().into_bytes());
        let fname = || file_name.clone().unwrap_or_else(|| name.clone());
        match name.as_str() {
            "file" | "asf" | "amc" | "recording" => {
                // The fingerprint takes a digest of big parts, not a copy.
                parts.push(crate::storage::sha256_hex(&bytes).into_bytes());
                match name.as_str() {
                    "file" => up.files.push((fname(), bytes)),
                    "recording" => up.recording.push((fname(), bytes)),
                    "asf" if up.asf.is_some() => {
                        return Err(ApiError::invalid("asf", "only one asf part per upload"));
                    }
                    "asf" => up.asf = Some((fname(), bytes)),
                    _ => up.amcs.push((fname(), bytes)),
                }
                continue;
            }
            _ => parts.push(bytes.to_vec()),
        }
        let text = field_text(&name, &bytes)?;
        let opts = &mut up.opts;
        match name.as_str() {
            "devices" => {
                opts.devices = Some(
                    text.split(',')
                        .map(|s| s.trim().to_string())
                        .filter(|s| !s.is_empty())
                        .collect(),
                )
            }
            "heading_device" => opts.heading_device = Some(text.trim().to_string()),
            "noise" => opts.noise = Some(parse_opt::<NoisePreset>("noise", &text)?),
            "seed" => opts.seed = Some(parse_opt("seed", &text)?),
            "form" => {
                opts.form = Some(match text.trim() {
                    "quat" => OrientationForm::Quat,
                    "euler" => OrientationForm::Euler,
                    other => {
                        return Err(ApiError::invalid(
                            "form",
                            format!("form: expected quat or euler, got {other:?}"),
                        ));
                    }
                })
            }
            "scale" => {
                let s: f64 = parse_opt("scale", &text)?;
                if !(s.is_finite() && s > 0.0) {
                    return Err(ApiError::invalid(
                        "scale",
                        "scale must be a positive number",
                    ));
                }
                opts.scale = Some(s)
            }
            "name" => {
                let n = text.trim().to_string();
                limits::check_name("name", &n)?;
                opts.name = Some(n)
            }
            "segments" | "rate" | "max_gap" | "raw_rate" | "pelvis_markers" | "vertical"
            | "optical_offset" => recording_option(&mut up.recording_opts, &name, &text)?,
            other => {
                return Err(ApiError::invalid(
                    other,
                    format!("unknown multipart part {other:?}"),
                ));
            }
        }
    }
    up.check()?;
    Ok((up, parts))
}

/// A positive, finite number of a multipart text part.
fn positive(field: &str, text: &str) -> ApiResult<f64> {
    let v: f64 = parse_opt(field, text)?;
    if !(v.is_finite() && v > 0.0) {
        return Err(ApiError::invalid(
            field,
            format!("{field} must be a positive number"),
        ));
    }
    Ok(v)
}

/// One option of a recording upload.
fn recording_option(o: &mut RecordingOptions, name: &str, text: &str) -> ApiResult<()> {
    let list = || -> Vec<String> {
        text.split(',')
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect()
    };
    match name {
        "segments" => {
            for pair in list() {
                let (u, s) = pair.split_once('=').ok_or_else(|| {
                    ApiError::invalid(
                        "segments",
                        format!("segments: {pair:?}: expected UNIT=SEGMENT (comma-separated)"),
                    )
                })?;
                o.segments
                    .push((u.trim().to_string(), s.trim().to_string()));
            }
        }
        "rate" => o.rate_hz = Some(positive(name, text)?),
        "max_gap" => o.max_gap_s = Some(positive(name, text)?),
        "raw_rate" => o.raw_rate_hz = Some(positive(name, text)?),
        "pelvis_markers" => o.pelvis_markers = Some(list()),
        "vertical" => {
            o.vertical = Some(match text.trim() {
                "z" | "Z" => Vertical::Z,
                "y" | "Y" => Vertical::Y,
                other => {
                    return Err(ApiError::invalid(
                        "vertical",
                        format!("vertical: expected z or y, got {other:?}"),
                    ));
                }
            })
        }
        _ => {
            let v: f64 = parse_opt(name, text)?;
            if !v.is_finite() {
                return Err(ApiError::invalid(
                    name,
                    format!("{name} must be a finite number"),
                ));
            }
            o.optical_offset_s = Some(v)
        }
    }
    Ok(())
}

/// The parsing of an upload, to run off the async runtime.
type ParseFn = Box<dyn FnOnce() -> ServiceResult<Vec<NewSession>> + Send>;

fn sessions_answer(rows: Vec<SessionRow>) -> ServiceResult<Answer> {
    let sessions = rows.into_iter().map(SessionSummary::from).collect();
    idem::answer(StatusCode::CREATED, &SessionsCreated { sessions })
}

#[utoipa::path(post, path = "/api/v1/subjects/{id}/sessions", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id"),
           ("Idempotency-Key" = Option<String>, Header, description = "Makes a retry safe: the same key with the same files and options answers the first answer again (24 hours)")),
    request_body(description = "The session JSON (`application/json`), the documented CSV (`text/csv`), or a multipart form with mocap files and virtual-sensor options. At most 512 MiB.",
        content(
            (Object = "application/json"),
            (String = "text/csv"),
            (UploadForm = "multipart/form-data"))),
    responses((status = 201, body = SessionsCreated),
              (status = 400, body = ErrorBody, description = "Invalid (an empty body too); details name the field, frame_index, file and line"),
              (status = 404, body = ErrorBody), (status = 413, body = ErrorBody, description = "Over 512 MiB"),
              (status = 415, body = ErrorBody),
              (status = 422, body = ErrorBody, description = "The Idempotency-Key was used with another request"),
              (status = 503, body = ErrorBody, description = "Other uploads kept the service busy for 120 s"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn upload_session(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    headers: HeaderMap,
    req: Request,
) -> ApiResult<Response> {
    auth.require(&[Role::Analyst])?;
    state.store.subject(id).await?;
    let ctype = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let essence = ctype.split(';').next().unwrap_or("").trim().to_string();
    if !["multipart/form-data", "application/json", "text/csv"].contains(&essence.as_str()) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!(
                "Content-Type {ctype:?}: expected application/json, text/csv or multipart/form-data"
            ),
        )
        .with("field", "Content-Type"));
    }
    // The body is read only once it is this upload's turn, so waiting uploads hold no memory.
    let _permit = ingest::permit(&state).await?;
    let route = format!("POST /api/v1/subjects/{id}/sessions");
    let (parse, idem): (ParseFn, _) = if essence == "multipart/form-data" {
        let mp = Multipart::from_request(req, &state)
            .await
            .map_err(|e| ApiError::invalid("body", format!("multipart: {}", e.body_text())))?;
        let (up, parts) = read_multipart(mp).await?;
        let refs: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
        (
            Box::new(move || up.sessions()),
            idem::request(&headers, &auth, &route, &refs)?,
        )
    } else {
        let bytes = super::extract::body_bytes(req, MAX_BODY_BYTES).await?;
        if bytes.is_empty() {
            return Err(ApiError::invalid("body", "the body is empty"));
        }
        let digest = crate::storage::sha256_hex(&bytes);
        let source = if essence == "text/csv" { "csv" } else { "json" };
        (
            Box::new(move || Ok(vec![ingest::body_session(source, bytes)?])),
            idem::request(
                &headers,
                &auth,
                &route,
                &[essence.as_bytes(), digest.as_bytes()],
            )?,
        )
    };
    let st = &state;
    idem::run(
        &state,
        idem,
        |claim| async move {
            let rows = ingest::store_upload(st, id, parse, claim.as_ref()).await?;
            tracing::info!(subject = id, n = rows.len(), "sessions stored");
            sessions_answer(rows)
        },
        |res, _| async move {
            let ids: Vec<i64> = serde_json::from_value(res["session_ids"].clone())
                .map_err(|e| ServiceError::internal(format!("idempotency record: {e}")))?;
            sessions_answer(st.store.sessions_by_id(id, &ids).await?)
        },
    )
    .await
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Vec<SessionSummary>), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_sessions(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<SessionSummary>>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    let rows = state.store.sessions(id).await?;
    Ok(Json(rows.into_iter().map(SessionSummary::from).collect()))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions/{session_id}", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id")),
    responses((status = 200, body = SessionSummary), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_session(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
) -> ApiResult<Json<SessionSummary>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    Ok(Json(state.store.session(id, sid).await?.into()))
}

/// The download format.
#[derive(Clone, Copy, Debug, Default, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum FramesFormat {
    /// The session JSON, byte for byte what the engine exports.
    #[default]
    Json,
    /// The documented CSV.
    Csv,
}

/// `format=json` (default) or `csv`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct FramesQuery {
    /// `json` (default) or `csv`.
    #[param(inline)]
    pub format: Option<FramesFormat>,
}

/// `Content-Disposition: attachment` for a stored name: an ASCII fallback with anything but
/// letters, digits, `-`, `_`, `.` and space replaced by `_`, and the exact name as RFC 5987
/// `filename*` (UTF-8, percent-encoded), so no name can break or extend the header.
pub fn attachment(name: &str, ext: &str) -> HeaderValue {
    let fallback: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | ' ') {
                c
            } else {
                '_'
            }
        })
        .collect();
    let full = format!("{name}.{ext}");
    let exact = percent_encoding::utf8_percent_encode(&full, percent_encoding::NON_ALPHANUMERIC);
    HeaderValue::from_str(&format!(
        "attachment; filename=\"{fallback}.{ext}\"; filename*=UTF-8''{exact}"
    ))
    .unwrap_or_else(|_| HeaderValue::from_static("attachment"))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions/{session_id}/frames", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id"), FramesQuery),
    responses((status = 200, description = "The whole session, byte for byte what the engine exports (`posetrack import --to x.json|x.csv`)",
                content((Object = "application/json"), (String = "text/csv"))),
              (status = 400, body = ErrorBody, description = "A bad format, or a session CSV cannot hold"), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn download_frames(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
    ApiQuery(q): ApiQuery<FramesQuery>,
) -> ApiResult<Response> {
    auth.require(&[Role::Analyst])?;
    let body = state.store.session_body(id, sid).await?;
    let name = state.store.session(id, sid).await?.name;
    match q.format.unwrap_or_default() {
        FramesFormat::Json => Ok((
            [
                (
                    header::CONTENT_TYPE,
                    HeaderValue::from_static("application/json"),
                ),
                (header::CONTENT_DISPOSITION, attachment(&name, "json")),
            ],
            Body::from(body),
        )
            .into_response()),
        FramesFormat::Csv => {
            let csv = tokio::task::spawn_blocking(move || {
                let s = session_from_json(&body).map_err(|e| {
                    ApiError::from(ServiceError::internal(format!("stored session: {e}")))
                })?;
                session_to_csv(&s).map_err(|e| {
                    ApiError::invalid(
                        "format",
                        format!("this session cannot be written as CSV: {e}"),
                    )
                })
            })
            .await
            .map_err(|e| ApiError::from(ServiceError::internal(format!("csv task: {e}"))))??;
            Ok((
                [
                    (header::CONTENT_TYPE, HeaderValue::from_static("text/csv")),
                    (header::CONTENT_DISPOSITION, attachment(&name, "csv")),
                ],
                Body::from(csv),
            )
                .into_response())
        }
    }
}

#[utoipa::path(delete, path = "/api/v1/subjects/{id}/sessions/{session_id}", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id")),
    responses((status = 204, description = "Deleted"), (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody, description = "A model was trained on it"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn delete_session(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, sid)): ApiPath<(i64, i64)>,
) -> ApiResult<StatusCode> {
    auth.require(&[Role::Analyst])?;
    state.store.delete_session(id, sid).await?;
    Ok(StatusCode::NO_CONTENT)
}
