//! Positions: the latest estimate of a subject or of all, and a subject's thinned history.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiPath, ApiQuery};
use crate::service::AppState;
use crate::service::live::Position;
use crate::storage::Role;
use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use utoipa::ToSchema;

const READERS: &[Role] = &[Role::Operator, Role::Analyst];

#[utoipa::path(get, path = "/api/v1/subjects/{id}/position", tag = "positions",
    params(("id" = i64, Path, description = "Subject id")),
    responses((status = 200, body = Position), (status = 404, body = ErrorBody, description = "No such subject, or no estimate yet"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn position(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Position>> {
    auth.require(READERS)?;
    state.store.subject(id).await?;
    state
        .hub
        .latest(id)
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("subject {id} has no position yet")))
}

#[utoipa::path(get, path = "/api/v1/positions", tag = "positions",
    responses((status = 200, body = Vec<Position>, description = "The latest position of every subject that has one"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn positions(
    State(state): State<Arc<AppState>>,
    auth: Auth,
) -> ApiResult<Json<Vec<Position>>> {
    auth.require(READERS)?;
    Ok(Json(state.hub.latest_all()))
}

/// Most points one track request returns; memory and time per request are bounded by it, not by
/// the history's length (about 100 bytes of JSON a point, so 10 MB at most).
pub const MAX_TRACK_POINTS: usize = 100_000;

/// History filters.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TrackQuery {
    /// Earliest sample time, seconds (inclusive); a finite number.
    pub from: Option<f64>,
    /// Latest sample time, seconds (inclusive); a finite number.
    pub to: Option<f64>,
    /// At most this many points, evenly thinned with both ends kept (default 1000), 1 to 100,000.
    #[param(minimum = 1, maximum = 100000)]
    pub max_points: Option<usize>,
    /// Only this stream.
    pub stream_id: Option<String>,
}

/// One point of a track.
#[derive(Debug, Serialize, ToSchema)]
pub struct TrackPoint {
    pub stream_id: String,
    pub seq: i64,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub heading: f64,
    pub cluster: Option<i64>,
    pub gap: bool,
    /// Radial RMS horizontal error the model expects, metres (0 for estimates stored before
    /// estimates carried their uncertainty).
    #[schema(minimum = 0.0)]
    pub sigma_m: f64,
    /// Horizontal position covariance `[xx, xy, yy]`, m^2.
    #[schema(min_items = 3, max_items = 3)]
    pub cov: [f64; 3],
    /// Distance to the nearest cluster centre over that cluster's RMS member distance.
    #[schema(minimum = 0.0)]
    pub novelty: f64,
    /// `novelty` above the model's threshold (unlike training).
    pub novel: bool,
}

/// A subject's history.
#[derive(Debug, Serialize, ToSchema)]
pub struct Track {
    pub subject_id: i64,
    /// Estimates in the range before thinning.
    pub total: usize,
    pub points: Vec<TrackPoint>,
}

#[utoipa::path(get, path = "/api/v1/subjects/{id}/track", tag = "positions",
    params(("id" = i64, Path, description = "Subject id"), TrackQuery),
    responses((status = 200, body = Track), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn track(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<TrackQuery>,
) -> ApiResult<Json<Track>> {
    auth.require(READERS)?;
    state.store.subject(id).await?;
    let max_points = q.max_points.unwrap_or(1000);
    if !(1..=MAX_TRACK_POINTS).contains(&max_points) {
        return Err(ApiError::invalid(
            "max_points",
            format!("max_points must be 1 to {MAX_TRACK_POINTS}"),
        ));
    }
    for (name, v) in [("from", q.from), ("to", q.to)] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(ApiError::invalid(
                name,
                format!("{name} must be a finite number"),
            ));
        }
    }
    // Everything published so far is in the database before reading.
    state.hub.flush().await;
    let (total, rows) = state
        .store
        .track(id, q.stream_id.as_deref(), q.from, q.to, max_points)
        .await?;
    let points = rows
        .iter()
        .map(|r| TrackPoint {
            stream_id: r.stream_id.clone(),
            seq: r.seq,
            t: r.t,
            x: r.x,
            y: r.y,
            z: r.z,
            heading: r.heading,
            cluster: r.cluster,
            gap: r.gap,
            sigma_m: r.sigma_m,
            cov: r.cov,
            novelty: r.novelty,
            novel: r.novel,
        })
        .collect();
    Ok(Json(Track {
        subject_id: id,
        total,
        points,
    }))
}
