//! The gateway WebSocket, `/api/v1/ws/gateway`: a gateway opens (or resumes) a stream for a
//! subject and sends posture samples; every sample is answered with its estimate, in order.
//! The message formats and close codes are documented in the README ("Gateway WebSocket").

use super::auth::Auth;
use super::error::{ApiResult, ErrorBody, serde_error_field};
use crate::core::session::Orientation;
use crate::core::tracker::{Sample, Tracker, TrackerConfig};
use crate::service::live::{Position, StreamCore};
use crate::service::{AppState, new_stream_id};
use crate::storage::{Role, TokenInfo};
use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use serde::Deserialize;
use serde_json::{Value, json};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Largest message accepted (a batch of samples), bytes.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;
/// Time allowed for the first message.
const OPEN_TIMEOUT: Duration = Duration::from_secs(30);

/// Close codes of the gateway socket.
pub mod close {
    /// The gateway sent `close`; everything is stored.
    pub const NORMAL: u16 = 1000;
    /// The server is shutting down (reconnect and resume).
    pub const GOING_AWAY: u16 = 1001;
    /// A binary message: only JSON text is spoken.
    pub const UNSUPPORTED: u16 = 1003;
    /// Protocol violation: first message not `open`/`resume`, a second `open`, an unknown type.
    pub const PROTOCOL: u16 = 4400;
    /// The gateway token is not bound to the subject.
    pub const FORBIDDEN: u16 = 4403;
    /// Unknown subject or stream.
    pub const NOT_FOUND: u16 = 4404;
    /// No `open` or `resume` within 30 s.
    pub const TIMEOUT: u16 = 4408;
    /// The subject has no model, or a newer connection took the stream over.
    pub const CONFLICT: u16 = 4409;
    /// The stream was closed by its gateway and cannot be resumed.
    pub const GONE: u16 = 4410;
}

#[utoipa::path(get, path = "/api/v1/ws/gateway", tag = "live",
    description = "WebSocket upgrade for gateways (token in `Authorization` or `?token=`). Messages: see the README, section \"Gateway WebSocket\".",
    params(("token" = Option<String>, Query, description = "The token, for clients that cannot set headers")),
    responses((status = 101, description = "Switching protocols"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody, description = "Not a gateway (or admin) token")),
    security(("bearer" = [])))]
pub async fn gateway_ws(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    auth.require(&[Role::Gateway])?;
    let info = auth.0.clone();
    // The role is checked before the upgrade headers, so a wrong token is a 403 either way.
    let ws = ws.map_err(upgrade_error)?;
    Ok(ws
        .max_message_size(MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| connection(state, info, socket)))
}

/// A request that is not a WebSocket upgrade, as an API error.
pub fn upgrade_error(e: WebSocketUpgradeRejection) -> super::error::ApiError {
    super::error::ApiError::new(e.status(), "not_websocket", e.body_text())
}

struct Closing(u16, String);

fn closing(code: u16, reason: impl Into<String>) -> Closing {
    Closing(code, reason.into())
}

async fn send_json(socket: &mut WebSocket, v: &Value) -> bool {
    socket
        .send(Message::Text(v.to_string().into()))
        .await
        .is_ok()
}

async fn close_with(socket: &mut WebSocket, c: Closing) {
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code: c.0,
            reason: c.1.into(),
        })))
        .await;
}

fn may_stream(info: &TokenInfo, subject_id: i64) -> bool {
    info.role == Role::Admin || info.subjects.contains(&subject_id)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OpenMsg {
    #[allow(dead_code)]
    r#type: String,
    subject_id: i64,
    initial_position: Option<[f64; 3]>,
    initial_heading: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ResumeMsg {
    #[allow(dead_code)]
    r#type: String,
    stream_id: String,
}

/// A posture sample as the gateway sends it.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SampleMsg {
    t: f64,
    orientations: Vec<Orientation>,
    #[serde(default)]
    heading: Option<f64>,
}

/// Opens or resumes the stream named by the first message.
async fn first(
    state: &Arc<AppState>,
    info: &TokenInfo,
    generation: u64,
    v: &Value,
) -> Result<(Arc<Mutex<StreamCore>>, bool), Closing> {
    match v.get("type").and_then(Value::as_str) {
        Some("open") => {
            let m: OpenMsg = serde_json::from_value(v.clone())
                .map_err(|e| closing(close::PROTOCOL, format!("open: {e}")))?;
            if state.store.subject(m.subject_id).await.is_err() {
                return Err(closing(
                    close::NOT_FOUND,
                    format!("subject {} not found", m.subject_id),
                ));
            }
            if !may_stream(info, m.subject_id) {
                return Err(closing(
                    close::FORBIDDEN,
                    format!("this token may not stream for subject {}", m.subject_id),
                ));
            }
            let version = match state.store.active_version(m.subject_id).await {
                Ok(Some(v)) => v,
                _ => {
                    return Err(closing(
                        close::CONFLICT,
                        format!("subject {} has no model to track with", m.subject_id),
                    ));
                }
            };
            let model = state
                .model(m.subject_id, version)
                .await
                .map_err(|e| closing(1011, e.message))?;
            let tracker = Tracker::new(
                &model,
                TrackerConfig {
                    initial_position: m.initial_position.unwrap_or([0.0; 3]),
                    initial_heading: m.initial_heading,
                    max_gap_s: model.params.max_gap_s,
                },
            )
            .map_err(|e| closing(close::PROTOCOL, format!("open: {e}")))?;
            let id = new_stream_id();
            state
                .store
                .insert_stream(&id, m.subject_id, version)
                .await
                .map_err(|e| closing(1011, e.to_string()))?;
            let core = StreamCore {
                id,
                subject_id: m.subject_id,
                model_version: version,
                model,
                tracker,
                next_seq: 0,
                last: None,
                owner: generation,
            };
            Ok((state.hub.insert_stream(core), false))
        }
        Some("resume") => {
            let m: ResumeMsg = serde_json::from_value(v.clone())
                .map_err(|e| closing(close::PROTOCOL, format!("resume: {e}")))?;
            if let Some(s) = state.hub.stream(&m.stream_id) {
                {
                    let mut core = s.lock().expect("stream lock");
                    if !may_stream(info, core.subject_id) {
                        return Err(closing(
                            close::FORBIDDEN,
                            "this token may not stream for that subject",
                        ));
                    }
                    core.owner = generation;
                }
                return Ok((s, true));
            }
            // Not in memory (the service restarted): continue from the last stored estimate.
            let row = state
                .store
                .stream(&m.stream_id)
                .await
                .map_err(|e| closing(1011, e.to_string()))?
                .ok_or_else(|| {
                    closing(
                        close::NOT_FOUND,
                        format!("stream {} not found", m.stream_id),
                    )
                })?;
            if row.closed {
                return Err(closing(
                    close::GONE,
                    format!("stream {} was closed", m.stream_id),
                ));
            }
            if !may_stream(info, row.subject_id) {
                return Err(closing(
                    close::FORBIDDEN,
                    "this token may not stream for that subject",
                ));
            }
            let model = state
                .model(row.subject_id, row.model_version)
                .await
                .map_err(|e| closing(1011, e.message))?;
            let last = state
                .store
                .last_estimate_of_stream(&row.id)
                .await
                .map_err(|e| closing(1011, e.to_string()))?;
            let (pos, heading, next_seq) = match &last {
                Some(l) => ([l.x, l.y, l.z], Some(l.heading), l.seq + 1),
                None => ([0.0; 3], None, 0),
            };
            let tracker = Tracker::new(
                &model,
                TrackerConfig {
                    initial_position: pos,
                    initial_heading: heading,
                    max_gap_s: model.params.max_gap_s,
                },
            )
            .map_err(|e| closing(1011, e.to_string()))?;
            let core = StreamCore {
                id: row.id.clone(),
                subject_id: row.subject_id,
                model_version: row.model_version,
                model,
                tracker,
                next_seq,
                last: last
                    .as_ref()
                    .map(|l| Position::from_row(l, row.model_version)),
                owner: generation,
            };
            Ok((state.hub.insert_stream(core), true))
        }
        Some(other) => Err(closing(
            close::PROTOCOL,
            format!("the first message must be open or resume, got {other:?}"),
        )),
        None => Err(closing(
            close::PROTOCOL,
            "the first message must be a JSON object with type open or resume",
        )),
    }
}

fn error_msg(code: &str, message: String, field: String, index: Option<usize>) -> Value {
    let mut v = json!({"type": "error", "code": code, "message": message, "field": field});
    if let Some(i) = index {
        v["sample_index"] = i.into();
    }
    v
}

fn estimate_json(p: &Position) -> Value {
    json!({
        "seq": p.seq, "t": p.t, "x": p.x, "y": p.y, "z": p.z,
        "heading": p.heading, "cluster": p.cluster, "gap": p.gap,
    })
}

/// Steps the samples through the stream's tracker. Returns the positions and the error messages,
/// or `Err` when a newer connection owns the stream.
fn step_samples(
    stream: &Mutex<StreamCore>,
    generation: u64,
    samples: Vec<Value>,
    batch: bool,
) -> Result<(Vec<Position>, Vec<Value>), Closing> {
    let mut core = stream.lock().expect("stream lock");
    if core.owner != generation {
        return Err(closing(
            close::CONFLICT,
            "a newer connection resumed this stream",
        ));
    }
    let mut out = Vec::with_capacity(samples.len());
    let mut errors = Vec::new();
    for (i, mut v) in samples.into_iter().enumerate() {
        let index = batch.then_some(i);
        if let Some(o) = v.as_object_mut() {
            o.remove("type");
        }
        let s: SampleMsg = match serde_json::from_value(v) {
            Ok(s) => s,
            Err(e) => {
                let m = e.to_string();
                errors.push(error_msg(
                    "bad_sample",
                    format!("sample: {m}"),
                    serde_error_field(&m).unwrap_or("").to_string(),
                    index,
                ));
                continue;
            }
        };
        match core.tracker.step(&Sample {
            t: s.t,
            orientations: &s.orientations,
            heading: s.heading,
        }) {
            Ok(e) => out.push(core.position(&e)),
            Err(e) => errors.push(error_msg(
                "bad_sample",
                format!("sample: {e}"),
                e.field(),
                index,
            )),
        }
    }
    Ok((out, errors))
}

async fn connection(state: Arc<AppState>, info: TokenInfo, mut socket: WebSocket) {
    let generation = state.hub.next_generation();
    let mut shutdown = state.shutdown.clone();
    // The first message opens or resumes a stream.
    let first_text = match tokio::time::timeout(OPEN_TIMEOUT, socket.recv()).await {
        Err(_) => {
            return close_with(
                &mut socket,
                closing(close::TIMEOUT, "no open or resume within 30 s"),
            )
            .await;
        }
        Ok(None) | Ok(Some(Err(_))) => return,
        Ok(Some(Ok(Message::Text(t)))) => t,
        Ok(Some(Ok(Message::Close(_)))) => return,
        Ok(Some(Ok(_))) => {
            return close_with(
                &mut socket,
                closing(close::UNSUPPORTED, "only JSON text messages"),
            )
            .await;
        }
    };
    let v: Value = match serde_json::from_str(first_text.as_str()) {
        Ok(v) => v,
        Err(e) => {
            return close_with(
                &mut socket,
                closing(close::PROTOCOL, format!("first message: {e}")),
            )
            .await;
        }
    };
    let (stream, resumed) = match first(&state, &info, generation, &v).await {
        Ok(s) => s,
        Err(c) => return close_with(&mut socket, c).await,
    };
    let (id, subject_id, version, next_seq, last, devices) = {
        let c = stream.lock().expect("stream lock");
        (
            c.id.clone(),
            c.subject_id,
            c.model_version,
            c.next_seq,
            c.last.clone(),
            c.model
                .features
                .devices
                .iter()
                .map(|d| d.name.clone())
                .collect::<Vec<_>>(),
        )
    };
    tracing::info!(stream = %id, subject = subject_id, resumed, "gateway stream open");
    let opened = json!({
        "type": "opened", "stream_id": id, "subject_id": subject_id, "model_version": version,
        "resumed": resumed, "next_seq": next_seq, "devices": devices,
        "last": last.as_ref().map(estimate_json),
    });
    if !send_json(&mut socket, &opened).await {
        return;
    }
    loop {
        let msg = tokio::select! {
            _ = stopped(&mut shutdown) => {
                state.hub.flush().await;
                close_with(&mut socket, closing(close::GOING_AWAY, "the service is shutting down; resume later")).await;
                break;
            }
            m = socket.recv() => m,
        };
        let text = match msg {
            None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break,
            Some(Ok(Message::Text(t))) => t,
            Some(Ok(Message::Binary(_))) => {
                close_with(
                    &mut socket,
                    closing(close::UNSUPPORTED, "only JSON text messages"),
                )
                .await;
                break;
            }
            Some(Ok(_)) => continue,
        };
        let v: Value = match serde_json::from_str(text.as_str()) {
            Ok(v) => v,
            Err(e) => {
                let m = error_msg("bad_message", format!("not JSON: {e}"), String::new(), None);
                if !send_json(&mut socket, &m).await {
                    break;
                }
                continue;
            }
        };
        let mut v = v;
        let kind = v.get("type").and_then(Value::as_str).map(str::to_owned);
        let (samples, batch): (Vec<Value>, bool) = match kind.as_deref() {
            Some("sample") => (vec![v], false),
            Some("samples") => match v.get_mut("samples").map(Value::take) {
                Some(Value::Array(a)) => (a, true),
                _ => {
                    let m = error_msg(
                        "bad_message",
                        "samples: expected an array of samples".into(),
                        "samples".into(),
                        None,
                    );
                    if !send_json(&mut socket, &m).await {
                        break;
                    }
                    continue;
                }
            },
            Some("close") => {
                state.hub.flush().await;
                let _ = state.store.close_stream(&id).await;
                state.hub.remove_stream(&id);
                let n = stream.lock().expect("stream lock").next_seq;
                let _ = send_json(
                    &mut socket,
                    &json!({"type": "closed", "stream_id": id, "estimates": n}),
                )
                .await;
                close_with(&mut socket, closing(close::NORMAL, "stream closed")).await;
                tracing::info!(stream = %id, estimates = n, "gateway stream closed");
                return;
            }
            Some(t @ ("open" | "resume")) => {
                close_with(
                    &mut socket,
                    closing(close::PROTOCOL, format!("{t}: the stream is already open")),
                )
                .await;
                break;
            }
            other => {
                close_with(
                    &mut socket,
                    closing(
                        close::PROTOCOL,
                        format!(
                            "unknown message type {other:?}; expected sample, samples or close"
                        ),
                    ),
                )
                .await;
                break;
            }
        };
        let (positions, errors) = match step_samples(&stream, generation, samples, batch) {
            Ok(r) => r,
            Err(c) => {
                close_with(&mut socket, c).await;
                break;
            }
        };
        let mut ok = true;
        for e in &errors {
            ok &= send_json(&mut socket, e).await;
        }
        let reply = if batch {
            json!({"type": "estimates", "estimates": positions.iter().map(estimate_json).collect::<Vec<_>>()})
        } else if let Some(p) = positions.first() {
            let mut e = estimate_json(p);
            e["type"] = "estimate".into();
            e
        } else {
            Value::Null
        };
        for p in positions {
            state.hub.publish(p).await;
        }
        if !reply.is_null() {
            ok &= send_json(&mut socket, &reply).await;
        }
        if !ok {
            break;
        }
    }
    tracing::info!(stream = %id, "gateway disconnected; the stream can be resumed");
}

/// Resolves once the service is stopping.
async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
