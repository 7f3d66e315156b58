//! The gateway WebSocket, `/api/v1/ws/gateway`: authenticates, parses each text frame into a
//! [`GatewayIn`], hands it to the use cases in [`crate::service::gateway`], and serialises the
//! answers. The message formats and close codes are in [`crate::service::messages`] (and the
//! README, "Gateway WebSocket").

use super::auth::Auth;
use super::error::{ApiResult, ErrorBody};
use crate::service::AppState;
use crate::service::gateway::{self, Attached, OpenParams, Outcome};
use crate::service::messages::{
    GatewayIn, GatewayOut, Incoming, MAX_GATEWAY_MESSAGE_BYTES, READ_BUFFER_BYTES, SampleItem,
    close, parse_gateway, to_text,
};
use crate::service::metrics::ShedLabels;
use crate::storage::{Role, TokenInfo};
use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Time allowed for the first message.
const OPEN_TIMEOUT: Duration = Duration::from_secs(30);

#[utoipa::path(get, path = "/api/v1/ws/gateway", tag = "live",
    description = "WebSocket upgrade for gateways (token in `Authorization` or `?token=`). Messages: see the README, section \"Gateway WebSocket\", and openapi/websocket-messages.schema.json.",
    params(("token" = Option<String>, Query, description = "The token, for clients that cannot set headers")),
    responses((status = 101, description = "Switching protocols"),
              (status = 400, body = ErrorBody, description = "Not a WebSocket upgrade request (`not_websocket`)"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody, description = "Not a gateway (or admin) token")),
    security(("bearer" = [])))]
pub async fn gateway_ws(
    State(state): State<Arc<AppState>>,
    auth: Auth,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    auth.require(&[Role::Gateway])?;
    let info = auth.info.clone();
    // The role is checked before the upgrade headers, so a wrong token is a 403 either way.
    let ws = ws.map_err(upgrade_error)?;
    Ok(ws
        .max_message_size(MAX_GATEWAY_MESSAGE_BYTES)
        .max_frame_size(MAX_GATEWAY_MESSAGE_BYTES)
        .read_buffer_size(READ_BUFFER_BYTES)
        .on_upgrade(move |socket| connection(state, info, socket)))
}

/// A request that is not a WebSocket upgrade, as an API error (always 400 `not_websocket`).
pub fn upgrade_error(e: WebSocketUpgradeRejection) -> super::error::ApiError {
    super::error::ApiError::new(
        axum::http::StatusCode::BAD_REQUEST,
        "not_websocket",
        e.body_text(),
    )
}

pub(super) async fn send(socket: &mut WebSocket, text: String) -> bool {
    socket.send(Message::Text(text.into())).await.is_ok()
}

pub(super) async fn close_with(socket: &mut WebSocket, code: u16, reason: impl Into<String>) {
    let mut reason: String = reason.into();
    // A close reason is at most 123 bytes (RFC 6455, 5.5: 125 less the code).
    if reason.len() > 123 {
        let mut cut = 120;
        while !reason.is_char_boundary(cut) {
            cut -= 1;
        }
        reason.truncate(cut);
        reason.push_str("...");
    }
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        })))
        .await;
}

/// A receive error that is a message over the size limit (answered with 1009).
pub(super) fn too_big(e: &axum::Error) -> bool {
    use std::error::Error;
    let mut cur: Option<&(dyn Error + 'static)> = Some(e);
    while let Some(c) = cur {
        if let Some(t) = c.downcast_ref::<tokio_tungstenite::tungstenite::Error>() {
            return matches!(t, tokio_tungstenite::tungstenite::Error::Capacity(_));
        }
        cur = c.source();
    }
    false
}

/// The first frame: `open` or `resume`, else the close code and reason.
async fn first(
    state: &AppState,
    info: &TokenInfo,
    socket: &mut WebSocket,
) -> Result<Attached, (u16, String)> {
    let text = match tokio::time::timeout(OPEN_TIMEOUT, socket.recv()).await {
        Err(_) => return Err((close::TIMEOUT, "no open or resume within 30 s".into())),
        Ok(None) | Ok(Some(Ok(Message::Close(_)))) => return Err((0, String::new())),
        Ok(Some(Err(e))) if too_big(&e) => {
            return Err((close::TOO_BIG, "message over the size limit".into()));
        }
        Ok(Some(Err(_))) => return Err((0, String::new())),
        Ok(Some(Ok(Message::Text(t)))) => t,
        Ok(Some(Ok(_))) => return Err((close::UNSUPPORTED, "only JSON text messages".into())),
    };
    let generation = state.hub.next_generation();
    let r = match parse_gateway(text.as_str()) {
        Incoming::Msg(GatewayIn::Open {
            subject_id,
            initial_position,
            initial_heading,
        }) => {
            let p = OpenParams {
                initial_position,
                initial_heading,
            };
            gateway::open(state, info, generation, subject_id, p).await
        }
        Incoming::Msg(GatewayIn::Resume { stream_id }) => {
            gateway::resume(state, info, generation, &stream_id).await
        }
        Incoming::Bad(e) => return Err((close::PROTOCOL, format!("first message: {}", e.message))),
        _ => {
            return Err((
                close::PROTOCOL,
                "the first message must be a JSON object with type open or resume".into(),
            ));
        }
    };
    r.map_err(|e| (e.close_code(), e.reason()))
}

async fn connection(state: Arc<AppState>, info: TokenInfo, mut socket: WebSocket) {
    let stream = match first(&state, &info, &mut socket).await {
        Ok(s) => s,
        Err((0, _)) => return,
        Err((code, reason)) => return close_with(&mut socket, code, reason).await,
    };
    if !send(&mut socket, to_text(&stream.opened)).await {
        return;
    }
    let id = stream.id();
    tracing::info!(stream = %id, "gateway stream open");
    state.metrics.streams_open.inc();
    serve_stream(&state, &stream, &mut socket).await;
    state.metrics.streams_open.dec();
}

/// The loop of an attached stream, until the gateway closes it or goes away.
async fn serve_stream(state: &AppState, stream: &Attached, socket: &mut WebSocket) {
    let mut shutdown = state.shutdown.clone();
    // One future for the whole connection (not one per message).
    let stop = stopped(&mut shutdown);
    tokio::pin!(stop);
    loop {
        let msg = tokio::select! {
            _ = &mut stop => {
                state.hub.flush().await;
                close_with(socket, close::GOING_AWAY, "the service is shutting down; resume later").await;
                return;
            }
            m = socket.recv() => m,
        };
        let arrived = Instant::now();
        let text = match msg {
            None | Some(Ok(Message::Close(_))) => break,
            Some(Err(e)) => {
                if too_big(&e) {
                    close_with(socket, close::TOO_BIG, "message over the size limit").await;
                }
                break;
            }
            Some(Ok(Message::Text(t))) => t,
            Some(Ok(Message::Binary(_))) => {
                close_with(socket, close::UNSUPPORTED, "only JSON text messages").await;
                break;
            }
            Some(Ok(_)) => continue,
        };
        let (samples, batch) = match parse_gateway(text.as_str()) {
            Incoming::Msg(GatewayIn::Sample(s)) => (vec![SampleItem::Ok(s)], false),
            Incoming::Msg(GatewayIn::Samples { samples }) => (samples, true),
            Incoming::Msg(GatewayIn::Close {}) => {
                match stream.close(state).await {
                    Ok(n) => {
                        let closed = GatewayOut::Closed {
                            stream_id: stream.id(),
                            estimates: n,
                        };
                        let _ = send(socket, to_text(&closed)).await;
                        close_with(socket, close::NORMAL, "stream closed").await;
                        tracing::info!(stream = %stream.id(), estimates = n, "gateway stream closed");
                    }
                    Err(e) => close_with(socket, e.close_code(), e.reason()).await,
                }
                return;
            }
            Incoming::Msg(GatewayIn::Open { .. } | GatewayIn::Resume { .. }) => {
                close_with(socket, close::PROTOCOL, "the stream is already open").await;
                break;
            }
            Incoming::Bad(e) => {
                if !send(socket, to_text(&GatewayOut::Error(e))).await {
                    break;
                }
                continue;
            }
            Incoming::Unknown(m) => {
                close_with(socket, close::PROTOCOL, m).await;
                break;
            }
        };
        let at = state.hub.secs_at(arrived);
        let mut stepped = match stream.step(state, samples, batch, at) {
            Ok(Outcome::Stepped(s)) => s,
            Ok(Outcome::Shed { samples, reason }) => {
                state
                    .metrics
                    .shed_samples
                    .get_or_create(&ShedLabels {
                        reason: reason.as_str().into(),
                    })
                    .inc_by(samples as u64);
                state.hub.note_shed();
                let shed = GatewayOut::Shed {
                    samples,
                    reason,
                    message: reason.message(),
                };
                if !send(socket, to_text(&shed)).await {
                    break;
                }
                continue;
            }
            Err(e) => {
                close_with(socket, e.close_code(), e.reason()).await;
                break;
            }
        };
        let mut ok = true;
        for e in std::mem::take(&mut stepped.errors) {
            ok &= send(socket, to_text(&GatewayOut::Error(e))).await;
        }
        // Counted before the reply goes out: a gateway that has its answer finds it in /metrics.
        state.metrics.samples.inc_by(stepped.positions.len() as u64);
        let durable = stream.durable_seq();
        if let Some(reply) = stepped.publish(state, batch, durable) {
            ok &= send(socket, to_text(&reply)).await;
        }
        state
            .metrics
            .estimate_latency
            .observe(arrived.elapsed().as_secs_f64());
        if !ok {
            break;
        }
    }
    tracing::info!(stream = %stream.id(), "gateway disconnected; the stream can be resumed");
}

/// Resolves once the service is stopping.
pub(super) async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
