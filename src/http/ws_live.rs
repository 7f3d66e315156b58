//! The operator WebSocket, `/api/v1/ws/live`: a snapshot of the latest positions, then every new
//! estimate as it happens. An operator too slow to keep up skips ahead to the newest estimate of
//! each subject and is told how many it missed; gateways never wait for operators.
//!
//! The subscription is a hash set, so the cost per estimate does not depend on how many ids an
//! operator named; messages and subscriptions are capped
//! ([`MAX_OPERATOR_MESSAGE_BYTES`], [`crate::service::messages::MAX_SUBSCRIPTION`]).

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::ApiQuery;
use super::ws_gateway::{close_with, send, stopped, too_big, upgrade_error};
use crate::service::AppState;
use crate::service::live::Position;
use crate::service::messages::{
    ErrorMsg, MAX_OPERATOR_MESSAGE_BYTES, OperatorOut, READ_BUFFER_BYTES, check_subscription,
    close, parse_operator, to_text,
};
use crate::storage::Role;
use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use serde::Deserialize;
use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;
use tokio::sync::broadcast::error::{RecvError, TryRecvError};

/// `subjects=1,2,3` (default: all).
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct LiveQuery {
    /// Comma-separated subject ids (at most 10,000); all subjects when absent.
    pub subjects: Option<String>,
    /// The token, for browsers.
    pub token: Option<String>,
}

/// An operator's subscription: `None` is every subject.
struct Filter(Option<HashSet<i64>>);

impl Filter {
    fn new(ids: Option<Vec<i64>>) -> Result<Filter, String> {
        check_subscription(ids.as_deref())?;
        Ok(Filter(ids.map(|v| v.into_iter().collect())))
    }
    fn wants(&self, p: &Position) -> bool {
        self.has(p.subject_id)
    }
    fn has(&self, subject_id: i64) -> bool {
        self.0.as_ref().is_none_or(|s| s.contains(&subject_id))
    }
    fn ids(&self) -> Option<Vec<i64>> {
        self.0.as_ref().map(|s| {
            let mut v: Vec<i64> = s.iter().copied().collect();
            v.sort_unstable();
            v
        })
    }
}

fn parse_subjects(s: &str) -> Result<Vec<i64>, String> {
    s.split(',')
        .filter(|p| !p.trim().is_empty())
        .map(|p| {
            p.trim()
                .parse::<i64>()
                .map_err(|_| format!("subjects: {p:?} is not a subject id"))
        })
        .collect()
}

#[utoipa::path(get, path = "/api/v1/ws/live", tag = "live",
    description = "WebSocket upgrade for operators. Messages: see the README, section \"Operator WebSocket\", and openapi/websocket-messages.schema.json.",
    params(LiveQuery),
    responses((status = 101, description = "Switching protocols"),
              (status = 400, body = ErrorBody, description = "A bad `subjects` list, or not a WebSocket upgrade request (`not_websocket`)"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn live_ws(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ApiQuery(q): ApiQuery<LiveQuery>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    auth.require(&[Role::Operator, Role::Analyst])?;
    let ids = match &q.subjects {
        Some(s) => Some(parse_subjects(s).map_err(|m| ApiError::invalid("subjects", m))?),
        None => None,
    };
    let filter = Filter::new(ids).map_err(|m| ApiError::invalid("subjects", m))?;
    let ws = ws.map_err(upgrade_error)?;
    Ok(ws
        .max_message_size(MAX_OPERATOR_MESSAGE_BYTES)
        .max_frame_size(MAX_OPERATOR_MESSAGE_BYTES)
        .read_buffer_size(READ_BUFFER_BYTES)
        .on_upgrade(move |socket| connection(state, filter, socket)))
}

async fn snapshot(state: &AppState, socket: &mut WebSocket, filter: &Filter) -> bool {
    let positions = state
        .hub
        .latest_all()
        .into_iter()
        .filter(|p| filter.wants(p))
        .collect();
    let alerts = match crate::service::alerts::open(state).await {
        Ok(a) => a.into_iter().filter(|a| filter.has(a.subject_id)).collect(),
        Err(e) => {
            tracing::error!(error = %e, "reading the open alerts for a snapshot failed");
            Vec::new()
        }
    };
    send(
        socket,
        to_text(&OperatorOut::Snapshot {
            subjects: filter.ids(),
            positions,
            alerts,
        }),
    )
    .await
}

/// A new subscription from an operator's text frame, or the error to send back.
fn subscription(text: &str) -> Result<Filter, ErrorMsg> {
    let ids = parse_operator(text)?;
    Filter::new(ids).map_err(|m| ErrorMsg::bad_message(m, "subjects"))
}

async fn connection(state: Arc<AppState>, filter: Filter, mut socket: WebSocket) {
    state.metrics.operators_connected.inc();
    serve_operator(&state, filter, &mut socket).await;
    state.metrics.operators_connected.dec();
}

async fn serve_operator(state: &AppState, mut filter: Filter, socket: &mut WebSocket) {
    // Subscribe before the snapshot, so nothing falls between them.
    let mut rx = state.hub.subscribe();
    let mut alerts = state.hub.subscribe_alerts();
    let mut shutdown = state.shutdown.clone();
    if !snapshot(state, socket, &filter).await {
        return;
    }
    loop {
        tokio::select! {
            _ = stopped(&mut shutdown) => {
                close_with(socket, close::GOING_AWAY, "the service is shutting down").await;
                break;
            }
            m = socket.recv() => match m {
                None | Some(Ok(Message::Close(_))) => break,
                Some(Err(e)) => {
                    if too_big(&e) {
                        close_with(socket, close::TOO_BIG, "message over the size limit").await;
                    }
                    break;
                }
                Some(Ok(Message::Text(t))) => match subscription(t.as_str()) {
                    Ok(f) => {
                        filter = f;
                        if !snapshot(state, socket, &filter).await { break; }
                    }
                    Err(e) => {
                        if !send(socket, to_text(&OperatorOut::Error(e))).await { break; }
                    }
                },
                Some(Ok(_)) => {}
            },
            r = rx.recv() => match r {
                Ok(p) => {
                    if filter.wants(&p) && !send(socket, to_text(&OperatorOut::Estimate((*p).clone()))).await {
                        break;
                    }
                }
                Err(RecvError::Lagged(n)) => {
                    if !skip_ahead(state, socket, &filter, &mut rx, n).await { break; }
                }
                Err(RecvError::Closed) => break,
            },
            a = alerts.recv() => match a {
                Ok(n) => {
                    if filter.has(n.alert.subject_id) && !send(socket, to_text(&OperatorOut::Alert((*n).clone()))).await {
                        break;
                    }
                }
                // Alerts are never skipped: an operator that fell behind gets the snapshot
                // again, with every open alert.
                Err(RecvError::Lagged(_)) => {
                    if !snapshot(state, socket, &filter).await { break; }
                }
                Err(RecvError::Closed) => break,
            },
        }
    }
}

/// After a lag: drain what is queued, keep each subject's newest, tell the operator how many it
/// missed and send the newest of each.
async fn skip_ahead(
    state: &AppState,
    socket: &mut WebSocket,
    filter: &Filter,
    rx: &mut tokio::sync::broadcast::Receiver<Arc<Position>>,
    lagged: u64,
) -> bool {
    let mut missed = lagged;
    let mut newest: BTreeMap<i64, Arc<Position>> = BTreeMap::new();
    loop {
        match rx.try_recv() {
            Ok(p) => {
                if filter.wants(&p) {
                    if newest.insert(p.subject_id, p).is_some() {
                        missed += 1;
                    }
                } else {
                    missed += 1;
                }
            }
            Err(TryRecvError::Lagged(m)) => missed += m,
            Err(_) => break,
        }
    }
    state.metrics.operator_lag_dropped.inc_by(missed);
    if !send(socket, to_text(&OperatorOut::Lagged { missed })).await {
        return false;
    }
    for p in newest.values() {
        if !send(socket, to_text(&OperatorOut::Estimate((**p).clone()))).await {
            return false;
        }
    }
    true
}
