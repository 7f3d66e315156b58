//! Alerts: list and filter, show, acknowledge. The live feed is the operator WebSocket.

use super::auth::Auth;
use super::error::{ApiResult, ErrorBody};
use super::extract::{ApiPath, ApiQuery};
use crate::service::AppState;
use crate::service::alerts::{self, Alert, ListQuery};
use crate::storage::Role;
use axum::Json;
use axum::extract::State;
use serde::Deserialize;
use std::sync::Arc;

/// Filters of the alert list; all optional.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AlertsQuery {
    pub subject_id: Option<i64>,
    /// `motionless_pre`, `motionless_alarm`, `fall`, `lying`, `novel`, `stream_lost` or `zone`.
    #[param(value_type = Option<crate::service::alerts::AlertKindName>)]
    pub kind: Option<String>,
    /// `true`: not cleared yet; `false`: cleared.
    pub active: Option<bool>,
    /// `true`: acknowledged; `false`: not yet.
    pub acknowledged: Option<bool>,
    /// Only alerts with a smaller id (the next page: the last id of this one).
    pub before: Option<i64>,
    /// 1 to 1000 (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/alerts", tag = "alerts",
    description = "Alerts, newest first.",
    params(AlertsQuery),
    responses((status = 200, body = Vec<Alert>), (status = 400, body = ErrorBody, description = "A filter does not parse or is out of range (`details.field` names it)"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn list_alerts(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiQuery(q): ApiQuery<AlertsQuery>,
) -> ApiResult<Json<Vec<Alert>>> {
    auth.require(&[Role::Operator, Role::Analyst])?;
    let q = ListQuery {
        subject_id: q.subject_id,
        kind: q.kind,
        active: q.active,
        acknowledged: q.acknowledged,
        before: q.before,
        limit: q.limit,
    };
    Ok(Json(alerts::list(&state, q).await?))
}

#[utoipa::path(get, path = "/api/v1/alerts/{id}", tag = "alerts",
    params(("id" = i64, Path, description = "Alert id")),
    responses((status = 200, body = Alert), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn get_alert(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Alert>> {
    auth.require(&[Role::Operator, Role::Analyst])?;
    Ok(Json(alerts::get(&state, id).await?))
}

#[utoipa::path(post, path = "/api/v1/alerts/{id}/acknowledge", tag = "alerts",
    description = "Acknowledges an alert as the calling operator (its token and label). The first acknowledgement stands; acknowledging again returns the alert unchanged.",
    params(("id" = i64, Path, description = "Alert id")),
    responses((status = 200, body = Alert), (status = 404, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn acknowledge_alert(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Alert>> {
    let who = auth.require(&[Role::Operator])?;
    Ok(Json(alerts::acknowledge(&state, id, who).await?))
}
