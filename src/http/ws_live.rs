//! The operator WebSocket, `/api/v1/ws/live`: a snapshot of the latest positions, then every new
//! estimate as it happens. An operator too slow to keep up skips ahead to the newest estimate of
//! each subject and is told how many it missed; gateways never wait for operators.

use super::auth::Auth;
use super::error::{ApiError, ApiResult, ErrorBody};
use crate::service::AppState;
use crate::service::live::Position;
use crate::storage::Role;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::response::Response;
use serde::Deserialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::sync::Arc;
use tokio::sync::broadcast::error::{RecvError, TryRecvError};

/// `subjects=1,2,3` (default: all).
#[derive(Debug, Deserialize, utoipa::IntoParams)]
pub struct LiveQuery {
    /// Comma-separated subject ids; all subjects when absent.
    pub subjects: Option<String>,
    /// The token, for browsers.
    pub token: Option<String>,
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
    description = "WebSocket upgrade for operators. Messages: see the README, section \"Operator WebSocket\".",
    params(LiveQuery),
    responses((status = 101, description = "Switching protocols"), (status = 400, body = ErrorBody),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn live_ws(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    Query(q): Query<LiveQuery>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    auth.require(&[Role::Operator, Role::Analyst])?;
    let filter = match &q.subjects {
        Some(s) => Some(parse_subjects(s).map_err(|m| ApiError::invalid("subjects", m))?),
        None => None,
    };
    let ws = ws.map_err(super::ws_gateway::upgrade_error)?;
    Ok(ws.on_upgrade(move |socket| connection(state, filter, socket)))
}

fn position_msg(p: &Position) -> Value {
    let mut v = serde_json::to_value(p).unwrap_or(Value::Null);
    v["type"] = "estimate".into();
    v
}

async fn send(socket: &mut WebSocket, v: &Value) -> bool {
    socket
        .send(Message::Text(v.to_string().into()))
        .await
        .is_ok()
}

async fn snapshot(state: &AppState, socket: &mut WebSocket, filter: &Option<Vec<i64>>) -> bool {
    let positions = state.hub.latest_all(filter.as_deref());
    send(
        socket,
        &json!({"type": "snapshot", "subjects": filter, "positions": positions}),
    )
    .await
}

async fn connection(state: Arc<AppState>, mut filter: Option<Vec<i64>>, mut socket: WebSocket) {
    // Subscribe before the snapshot, so nothing falls between them.
    let mut rx = state.hub.subscribe();
    let mut shutdown = state.shutdown.clone();
    if !snapshot(&state, &mut socket, &filter).await {
        return;
    }
    let wanted =
        |f: &Option<Vec<i64>>, p: &Position| f.as_ref().is_none_or(|s| s.contains(&p.subject_id));
    loop {
        tokio::select! {
            _ = stopped(&mut shutdown) => {
                let _ = socket.send(Message::Close(Some(CloseFrame { code: 1001, reason: "the service is shutting down".into() }))).await;
                break;
            }
            m = socket.recv() => match m {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break,
                Some(Ok(Message::Text(t))) => {
                    let v: Value = serde_json::from_str(t.as_str()).unwrap_or(Value::Null);
                    if v.get("type").and_then(Value::as_str) != Some("subscribe") {
                        let e = json!({"type": "error", "code": "bad_message", "message": "expected {\"type\":\"subscribe\",\"subjects\":[ids] or null}", "field": "type"});
                        if !send(&mut socket, &e).await { break; }
                        continue;
                    }
                    filter = match v.get("subjects") {
                        None | Some(Value::Null) => None,
                        Some(Value::Array(a)) if a.iter().all(|x| x.as_i64().is_some()) => {
                            Some(a.iter().filter_map(Value::as_i64).collect())
                        }
                        Some(_) => {
                            let e = json!({"type": "error", "code": "bad_message", "message": "subjects: expected an array of subject ids or null", "field": "subjects"});
                            if !send(&mut socket, &e).await { break; }
                            continue;
                        }
                    };
                    if !snapshot(&state, &mut socket, &filter).await { break; }
                }
                Some(Ok(_)) => {}
            },
            r = rx.recv() => match r {
                Ok(p) => {
                    if wanted(&filter, &p) && !send(&mut socket, &position_msg(&p)).await {
                        break;
                    }
                }
                Err(RecvError::Lagged(n)) => {
                    // Skip ahead: drain what is queued, keep each subject's newest.
                    let mut missed = n;
                    let mut newest: BTreeMap<i64, Arc<Position>> = BTreeMap::new();
                    loop {
                        match rx.try_recv() {
                            Ok(p) => {
                                if wanted(&filter, &p) {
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
                    if !send(&mut socket, &json!({"type": "lagged", "missed": missed})).await {
                        break;
                    }
                    let mut ok = true;
                    for p in newest.values() {
                        ok &= send(&mut socket, &position_msg(p)).await;
                    }
                    if !ok { break; }
                }
                Err(RecvError::Closed) => break,
            },
        }
    }
}

/// Resolves once the service is stopping.
async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
