//! Capture sessions of a subject: upload (JSON, CSV, or BVH / ASF+AMC through virtual sensors),
//! list, get, download the frames again, delete.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use crate::core::sensors::{NoisePreset, OrientationForm};
use crate::core::session::CaptureSession;
use crate::formats::csv::session_to_csv;
use crate::formats::json::session_from_json;
use crate::service::AppState;
use crate::service::ingest::{self, MocapOptions};
use crate::storage::{NewSession, Role};
use axum::Json;
use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

/// A session's summary: the stored row (see [`SessionRow`]).
pub use crate::storage::SessionRow as SessionSummary;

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
}

fn text_of(field: &str, bytes: &[u8]) -> ApiResult<String> {
    String::from_utf8(bytes.to_vec())
        .map_err(|_| ApiError::invalid(field, format!("{field}: not UTF-8 text")))
}

fn parse_opt<T: std::str::FromStr>(field: &str, v: &str) -> ApiResult<T>
where
    T::Err: std::fmt::Display,
{
    v.trim()
        .parse()
        .map_err(|e| ApiError::invalid(field, format!("{field}: {e}")))
}

fn by_extension(
    file: &str,
    text: &str,
    opts: &MocapOptions,
) -> ApiResult<(CaptureSession, &'static str)> {
    let ext = std::path::Path::new(file)
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "bvh" => Ok((ingest::from_bvh(file, text, opts)?, "bvh")),
        "json" => Ok((ingest::from_json(file, text)?, "json")),
        "csv" => Ok((ingest::from_csv(file, text)?, "csv")),
        _ => Err(ApiError::invalid(
            "file",
            format!("{file}: unknown file type; expected .bvh, .json or .csv (ASF/AMC go in the asf and amc parts)"),
        )
        .with("file", file)),
    }
}

async fn from_multipart(mut mp: Multipart) -> ApiResult<Vec<NewSession>> {
    let mut files: Vec<(String, String)> = Vec::new();
    let mut asf: Option<(String, String)> = None;
    let mut amcs: Vec<(String, String)> = Vec::new();
    let mut opts = MocapOptions::default();
    while let Some(field) = mp
        .next_field()
        .await
        .map_err(|e| ApiError::invalid("body", format!("multipart: {e}")))?
    {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        let bytes = field
            .bytes()
            .await
            .map_err(|e| ApiError::invalid(&name, format!("multipart part {name}: {e}")))?;
        let text = text_of(&name, &bytes)?;
        let fname = || file_name.clone().unwrap_or_else(|| name.clone());
        match name.as_str() {
            "file" => files.push((fname(), text)),
            "asf" => {
                if asf.is_some() {
                    return Err(ApiError::invalid("asf", "only one asf part per upload"));
                }
                asf = Some((fname(), text));
            }
            "amc" => amcs.push((fname(), text)),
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
            "name" => opts.name = Some(text.trim().to_string()),
            other => {
                return Err(ApiError::invalid(
                    other,
                    format!("unknown multipart part {other:?}"),
                ));
            }
        }
    }
    if asf.is_some() == amcs.is_empty() {
        return Err(ApiError::invalid(
            if asf.is_some() { "amc" } else { "asf" },
            "an ASF skeleton needs at least one amc part, and amc parts need the asf part",
        ));
    }
    if files.is_empty() && amcs.is_empty() {
        return Err(ApiError::invalid("file", "no file in the upload"));
    }
    if opts.name.is_some() && files.len() + amcs.len() > 1 {
        return Err(ApiError::invalid(
            "name",
            "name can only be given for a single file",
        ));
    }
    let mut out = Vec::new();
    for (f, text) in &files {
        let (s, source) = by_extension(f, text, &opts)?;
        out.push(ingest::prepare(f, source, &s)?);
    }
    if let Some((af, atext)) = &asf {
        for (mf, mtext) in &amcs {
            let s = ingest::from_asf_amc(af, atext, mf, mtext, &opts)?;
            out.push(ingest::prepare(mf, "asf_amc", &s)?);
        }
    }
    Ok(out)
}

#[utoipa::path(post, path = "/api/v1/subjects/{id}/sessions", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id")),
    request_body(description = "The session JSON (`application/json`), the documented CSV (`text/csv`), or a multipart form with mocap files and virtual-sensor options",
        content(
            (Object = "application/json"),
            (String = "text/csv"),
            (UploadForm = "multipart/form-data"))),
    responses((status = 201, body = SessionsCreated),
              (status = 400, body = ErrorBody, description = "Invalid; details name the field, frame_index, file and line"),
              (status = 404, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn upload_session(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
    req: Request,
) -> ApiResult<(StatusCode, Json<SessionsCreated>)> {
    auth.require(&[Role::Analyst])?;
    state.store.subject(id).await?;
    let ctype = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    let essence = ctype.split(';').next().unwrap_or("").trim().to_string();
    let sessions = match essence.as_str() {
        "multipart/form-data" => {
            let mp = Multipart::from_request(req, &state)
                .await
                .map_err(|e| ApiError::invalid("body", format!("multipart: {e}")))?;
            from_multipart(mp).await?
        }
        "application/json" | "text/csv" => {
            let bytes = axum::body::to_bytes(req.into_body(), super::MAX_BODY_BYTES)
                .await
                .map_err(|e| ApiError::invalid("body", format!("body: {e}")))?;
            let text = text_of("body", &bytes)?;
            let s = if essence == "text/csv" {
                ingest::from_csv("body", &text)?
            } else {
                ingest::from_json("body", &text)?
            };
            vec![ingest::prepare(
                "body",
                if essence == "text/csv" { "csv" } else { "json" },
                &s,
            )?]
        }
        _ => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!("Content-Type {ctype:?}: expected application/json, text/csv or multipart/form-data"),
            )
            .with("field", "Content-Type"));
        }
    };
    let rows = state.store.insert_sessions(id, &sessions).await?;
    tracing::info!(subject = id, n = rows.len(), "sessions stored");
    Ok((
        StatusCode::CREATED,
        Json(SessionsCreated { sessions: rows }),
    ))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Vec<SessionSummary>), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_sessions(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path(id): Path<i64>,
) -> ApiResult<Json<Vec<SessionSummary>>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    Ok(Json(state.store.sessions(id).await?))
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions/{session_id}", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id")),
    responses((status = 200, body = SessionSummary), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_session(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path((id, sid)): Path<(i64, i64)>,
) -> ApiResult<Json<SessionSummary>> {
    auth.require(&[Role::Analyst, Role::Operator])?;
    Ok(Json(state.store.session(id, sid).await?))
}

/// `format=json` (default) or `csv`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
pub struct FramesQuery {
    pub format: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/sessions/{session_id}/frames", tag = "sessions",
    params(("id" = i64, Path, description = "Subject id"), ("session_id" = i64, Path, description = "Session id"), FramesQuery),
    responses((status = 200, description = "The whole session, byte for byte what the engine exports (`posetrack import --to x.json|x.csv`)",
                content((Object = "application/json"), (String = "text/csv"))),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn download_frames(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Path((id, sid)): Path<(i64, i64)>,
    Query(q): Query<FramesQuery>,
) -> ApiResult<Response> {
    auth.require(&[Role::Analyst])?;
    let body = state.store.session_body(id, sid).await?;
    let name = state.store.session(id, sid).await?.name;
    match q.format.as_deref().unwrap_or("json") {
        "json" => Ok((
            [
                (header::CONTENT_TYPE, "application/json".to_string()),
                (
                    header::CONTENT_DISPOSITION,
                    format!("attachment; filename=\"{name}.json\""),
                ),
            ],
            Body::from(body),
        )
            .into_response()),
        "csv" => {
            let s = session_from_json(&body)
                .map_err(|e| ApiError::internal(format!("stored session: {e}")))?;
            let csv = session_to_csv(&s).map_err(|e| {
                ApiError::invalid(
                    "format",
                    format!("this session cannot be written as CSV: {e}"),
                )
            })?;
            Ok((
                [
                    (header::CONTENT_TYPE, "text/csv".to_string()),
                    (
                        header::CONTENT_DISPOSITION,
                        format!("attachment; filename=\"{name}.csv\""),
                    ),
                ],
                Body::from(csv),
            )
                .into_response())
        }
        other => Err(ApiError::invalid(
            "format",
            format!("format must be json or csv, got {other:?}"),
        )),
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
    Path((id, sid)): Path<(i64, i64)>,
) -> ApiResult<StatusCode> {
    auth.require(&[Role::Analyst])?;
    state.store.delete_session(id, sid).await?;
    Ok(StatusCode::NO_CONTENT)
}
