//! Sites: settings (floors, scale, origin), the plan image, and zones. Admins and analysts
//! change them; operators read them (the live map draws on the plan).

use super::auth::Auth;
use super::error::{ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiPath, body_bytes};
use crate::formats::plan::MAX_PLAN_BYTES;
use crate::service::AppState;
use crate::service::sites::{self, Site, SiteRequest, ZoneRequest, ZoneView};
use crate::storage::Role;
use axum::Json;
use axum::extract::{Request, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use std::sync::Arc;

const READ: &[Role] = &[Role::Analyst, Role::Operator];
const WRITE: &[Role] = &[Role::Analyst];

#[utoipa::path(post, path = "/api/v1/sites", tag = "sites",
    request_body = SiteRequest,
    responses((status = 201, body = Site), (status = 409, body = ErrorBody, description = "A site of that name exists"),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_site(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiJson(r): ApiJson<SiteRequest>,
) -> ApiResult<(StatusCode, Json<Site>)> {
    auth.require(WRITE)?;
    Ok((StatusCode::CREATED, Json(sites::create(&state, r).await?)))
}

#[utoipa::path(get, path = "/api/v1/sites", tag = "sites",
    responses((status = 200, body = Vec<Site>), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_sites(
    State(state): State<Arc<AppState>>,
    auth: Auth,
) -> ApiResult<Json<Vec<Site>>> {
    auth.require(READ)?;
    Ok(Json(sites::list(&state).await?))
}

#[utoipa::path(get, path = "/api/v1/sites/{id}", tag = "sites",
    params(("id" = i64, Path, description = "Site id")),
    responses((status = 200, body = Site), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_site(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Site>> {
    auth.require(READ)?;
    Ok(Json(sites::get(&state, id).await?))
}

#[utoipa::path(put, path = "/api/v1/sites/{id}", tag = "sites",
    description = "Replaces the site's settings; its plan and zones stay. Refused when a zone is on a floor the new settings drop.",
    params(("id" = i64, Path, description = "Site id")),
    request_body = SiteRequest,
    responses((status = 200, body = Site), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn update_site(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    ApiJson(r): ApiJson<SiteRequest>,
) -> ApiResult<Json<Site>> {
    auth.require(WRITE)?;
    Ok(Json(sites::update(&state, id, r).await?))
}

#[utoipa::path(delete, path = "/api/v1/sites/{id}", tag = "sites",
    params(("id" = i64, Path, description = "Site id")),
    responses((status = 204, description = "Deleted with its plan and zones (their open zone alerts end)"),
              (status = 404, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn delete_site(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    auth.require(WRITE)?;
    sites::delete(&state, id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(put, path = "/api/v1/sites/{id}/plan", tag = "sites",
    description = "Stores the site's plan image (PNG, JPEG or SVG, at most 10 MiB and 20,000 pixels a side), replacing the one before. The image is checked: truncated files, another type than the Content-Type says, and SVG with script, event handlers, javascript: URLs, foreignObject or a DTD are refused.",
    params(("id" = i64, Path, description = "Site id")),
    request_body(description = "The image", content(
        (String = "image/png"), (String = "image/jpeg"), (String = "image/svg+xml"))),
    responses((status = 200, body = Site), (status = 404, body = ErrorBody),
              (status = 413, body = ErrorBody, description = "Over 10 MiB"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn put_plan(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    req: Request,
) -> ApiResult<Json<Site>> {
    auth.require(WRITE)?;
    let ctype = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let bytes = body_bytes(req, MAX_PLAN_BYTES).await?;
    Ok(Json(
        sites::set_plan(&state, id, ctype.as_deref(), &bytes).await?,
    ))
}

#[utoipa::path(get, path = "/api/v1/sites/{id}/plan", tag = "sites",
    params(("id" = i64, Path, description = "Site id")),
    responses((status = 200, description = "The plan image", content(
                  (String = "image/png"), (String = "image/jpeg"), (String = "image/svg+xml"))),
              (status = 404, body = ErrorBody, description = "No such site, or it has no plan"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_plan(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Response> {
    auth.require(READ)?;
    let (media_type, bytes) = sites::plan(&state, id).await?;
    let ctype =
        header::HeaderValue::from_str(&media_type).map_err(|e| super::error::internal_error(&e))?;
    Ok((
        [
            (header::CONTENT_TYPE, ctype),
            // An SVG opened directly must not run anything, nor load anything.
            (
                header::CONTENT_SECURITY_POLICY,
                header::HeaderValue::from_static(
                    "default-src 'none'; style-src 'unsafe-inline'; sandbox",
                ),
            ),
            (
                header::CACHE_CONTROL,
                header::HeaderValue::from_static("private, no-cache"),
            ),
        ],
        bytes,
    )
        .into_response())
}

#[utoipa::path(post, path = "/api/v1/sites/{id}/zones", tag = "sites",
    params(("id" = i64, Path, description = "Site id")),
    request_body = ZoneRequest,
    responses((status = 201, body = ZoneView), (status = 404, body = ErrorBody),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 409, body = ErrorBody, description = "The site has 1000 zones"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn create_zone(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
    ApiJson(r): ApiJson<ZoneRequest>,
) -> ApiResult<(StatusCode, Json<ZoneView>)> {
    auth.require(WRITE)?;
    Ok((
        StatusCode::CREATED,
        Json(sites::create_zone(&state, id, r).await?),
    ))
}

#[utoipa::path(put, path = "/api/v1/sites/{id}/zones/{zone_id}", tag = "sites",
    params(("id" = i64, Path, description = "Site id"), ("zone_id" = i64, Path, description = "Zone id")),
    request_body = ZoneRequest,
    responses((status = 200, body = ZoneView), (status = 404, body = ErrorBody),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn update_zone(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, zone_id)): ApiPath<(i64, i64)>,
    ApiJson(r): ApiJson<ZoneRequest>,
) -> ApiResult<Json<ZoneView>> {
    auth.require(WRITE)?;
    Ok(Json(sites::update_zone(&state, id, zone_id, r).await?))
}

#[utoipa::path(delete, path = "/api/v1/sites/{id}/zones/{zone_id}", tag = "sites",
    params(("id" = i64, Path, description = "Site id"), ("zone_id" = i64, Path, description = "Zone id")),
    responses((status = 204, description = "Deleted (its open zone alerts end)"), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn delete_zone(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath((id, zone_id)): ApiPath<(i64, i64)>,
) -> ApiResult<StatusCode> {
    auth.require(WRITE)?;
    sites::delete_zone(&state, id, zone_id).await?;
    Ok(StatusCode::NO_CONTENT)
}
