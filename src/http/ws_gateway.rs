//! The gateway WebSocket, `/api/v1/ws/gateway`: authenticates, parses each text frame into a
//! [`GatewayIn`], hands it to the use cases in [`crate::service::gateway`], and serialises the
//! answers. The message formats and close codes are in [`crate::service::messages`] (and the
//! README, "Gateway WebSocket"); each stream speaks the protocol it was opened with (1 or 2), and
//! a message of the other one is answered with an error.

use super::auth::Auth;
use super::error::{ApiResult, ErrorBody};
use crate::service::AppState;
use crate::service::gateway::{self, Attached, OpenRequest, Outcome, StreamError};
use crate::service::gateway_v2;
use crate::service::messages::{
    DeviceItem, ErrorMsg, GatewayIn, GatewayOut, Incoming, MAX_GATEWAY_MESSAGE_BYTES,
    READ_BUFFER_BYTES, SampleItem, ShedReason, close, parse_gateway, to_text,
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

/// Why the first frame did not attach a stream: the close code (0: the gateway went away), the
/// reason, and an `error` to send before the close (a refused protocol-2 `open`, whose message
/// lists more than a close reason can hold).
type Refusal = (u16, String, Option<ErrorMsg>);

/// The first frame: `open` or `resume`, else the refusal.
async fn first(
    state: &AppState,
    info: &TokenInfo,
    socket: &mut WebSocket,
) -> Result<Attached, Refusal> {
    let text = match tokio::time::timeout(OPEN_TIMEOUT, socket.recv()).await {
        Err(_) => return Err((close::TIMEOUT, "no open or resume within 30 s".into(), None)),
        Ok(None) | Ok(Some(Ok(Message::Close(_)))) => return Err((0, String::new(), None)),
        Ok(Some(Err(e))) if too_big(&e) => {
            return Err((close::TOO_BIG, "message over the size limit".into(), None));
        }
        Ok(Some(Err(_))) => return Err((0, String::new(), None)),
        Ok(Some(Ok(Message::Text(t)))) => t,
        Ok(Some(Ok(_))) => {
            return Err((close::UNSUPPORTED, "only JSON text messages".into(), None));
        }
    };
    let generation = state.hub.next_generation();
    let r = match parse_gateway(text.as_str()) {
        Incoming::Msg(m @ GatewayIn::Open { .. }) => match OpenRequest::from_message(m) {
            Ok(req) => gateway::open(state, info, generation, req).await,
            Err(e) => Err(e),
        },
        Incoming::Msg(GatewayIn::Resume { stream_id }) => {
            gateway::resume(state, info, generation, &stream_id).await
        }
        Incoming::Bad(e) => {
            let reason = format!("first message: {}", e.message);
            return Err((close::PROTOCOL, reason, Some(e)));
        }
        _ => {
            return Err((
                close::PROTOCOL,
                "the first message must be a JSON object with type open or resume".into(),
                None,
            ));
        }
    };
    r.map_err(|e| {
        let error = match &e {
            StreamError::Refused(m) => Some(m.clone()),
            _ => None,
        };
        (e.close_code(), e.reason(), error)
    })
}

async fn connection(state: Arc<AppState>, info: TokenInfo, mut socket: WebSocket) {
    let stream = match first(&state, &info, &mut socket).await {
        Ok(s) => s,
        Err((0, _, _)) => return,
        Err((code, reason, error)) => {
            if let Some(e) = error {
                let _ = send(&mut socket, to_text(&GatewayOut::Error(e))).await;
            }
            return close_with(&mut socket, code, reason).await;
        }
    };
    if !send(&mut socket, to_text(&stream.opened)).await {
        return;
    }
    let id = stream.id();
    tracing::info!(stream = %id, protocol = stream.protocol, "gateway stream open");
    state.metrics.streams_open.inc();
    let lost = serve_stream(&state, &stream, &mut socket).await;
    stream.detach(&state, lost);
    state.metrics.streams_open.dec();
}

/// What the loop does after a message.
enum Flow {
    Continue,
    Stop,
}

/// The loop of an attached stream, until the gateway closes it or goes away. True when it went
/// away without `close` (neither closed nor the service stopping): the stream is lost.
async fn serve_stream(state: &AppState, stream: &Attached, socket: &mut WebSocket) -> bool {
    let mut shutdown = state.shutdown.clone();
    // One future for the whole connection (not one per message).
    let stop = stopped(&mut shutdown);
    tokio::pin!(stop);
    loop {
        let msg = tokio::select! {
            _ = &mut stop => {
                state.hub.flush().await;
                close_with(socket, close::GOING_AWAY, "the service is shutting down; resume later").await;
                return false;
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
        let flow = match (stream.protocol, parse_gateway(text.as_str())) {
            (1, Incoming::Msg(GatewayIn::Sample(s))) => {
                samples(
                    state,
                    stream,
                    socket,
                    vec![SampleItem::Ok(s)],
                    false,
                    arrived,
                )
                .await
            }
            (1, Incoming::Msg(GatewayIn::Samples { samples: s })) => {
                samples(state, stream, socket, s, true, arrived).await
            }
            (2, Incoming::Msg(GatewayIn::DeviceSample(s))) => {
                let items = vec![DeviceItem::Ok(s)];
                devices(state, stream, socket, items, false, arrived).await
            }
            (2, Incoming::Msg(GatewayIn::DeviceSamples { samples: s })) => {
                devices(state, stream, socket, s, true, arrived).await
            }
            (2, Incoming::Msg(GatewayIn::Calibrate { standing })) => {
                match stream.calibrate(standing) {
                    Ok(fx) => effects(socket, fx).await,
                    Err(e) => {
                        close_with(socket, e.close_code(), e.reason()).await;
                        Flow::Stop
                    }
                }
            }
            (_, Incoming::Msg(GatewayIn::Close {})) => {
                close_stream(state, stream, socket).await;
                return false;
            }
            (_, Incoming::Msg(GatewayIn::Open { .. } | GatewayIn::Resume { .. })) => {
                close_with(socket, close::PROTOCOL, "the stream is already open").await;
                Flow::Stop
            }
            (p, Incoming::Msg(m)) => {
                // A known message of the other protocol: an error, the stream goes on.
                let e = ErrorMsg::bad_message(other_protocol(p, &m), "type");
                reply(socket, &GatewayOut::Error(e)).await
            }
            (_, Incoming::Bad(e)) => reply(socket, &GatewayOut::Error(e)).await,
            (_, Incoming::Unknown(m)) => {
                close_with(socket, close::PROTOCOL, m).await;
                Flow::Stop
            }
        };
        if let Flow::Stop = flow {
            break;
        }
    }
    tracing::info!(stream = %stream.id(), "gateway disconnected; the stream can be resumed");
    true
}

/// Why a message of the other protocol is refused.
fn other_protocol(protocol: u32, m: &GatewayIn) -> String {
    let kind = match m {
        GatewayIn::Sample(_) => "sample",
        GatewayIn::Samples { .. } => "samples",
        GatewayIn::DeviceSample(_) => "device_sample",
        GatewayIn::DeviceSamples { .. } => "device_samples",
        GatewayIn::Calibrate { .. } => "calibrate",
        _ => "message",
    };
    if protocol == 2 {
        format!("{kind}: this stream speaks protocol 2: send device_sample or device_samples")
    } else {
        format!("{kind}: protocol 2 only (open the stream with \"protocol\": 2)")
    }
}

async fn reply(socket: &mut WebSocket, m: &GatewayOut) -> Flow {
    if send(socket, to_text(m)).await {
        Flow::Continue
    } else {
        Flow::Stop
    }
}

/// `close`: everything stored, `closed`, and the socket closed.
async fn close_stream(state: &AppState, stream: &Attached, socket: &mut WebSocket) {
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
}

/// Tells the gateway its message was shed (and counts it).
async fn shed(
    state: &AppState,
    socket: &mut WebSocket,
    samples: usize,
    reason: ShedReason,
) -> Flow {
    state
        .metrics
        .shed_samples
        .get_or_create(&ShedLabels {
            reason: reason.as_str().into(),
        })
        .inc_by(samples as u64);
    state.hub.note_shed();
    let m = GatewayOut::Shed {
        samples,
        reason,
        message: reason.message(),
    };
    reply(socket, &m).await
}

/// Protocol 1: a `sample` or `samples` message.
async fn samples(
    state: &AppState,
    stream: &Attached,
    socket: &mut WebSocket,
    samples: Vec<SampleItem>,
    batch: bool,
    arrived: Instant,
) -> Flow {
    let at = state.hub.secs_at(arrived);
    let mut stepped = match stream.step(state, samples, batch, at) {
        Ok(Outcome::Stepped(s)) => s,
        Ok(Outcome::Shed { samples, reason }) => return shed(state, socket, samples, reason).await,
        Err(e) => {
            close_with(socket, e.close_code(), e.reason()).await;
            return Flow::Stop;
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
    if ok { Flow::Continue } else { Flow::Stop }
}

/// Protocol 2: a `device_sample` or `device_samples` message.
async fn devices(
    state: &AppState,
    stream: &Attached,
    socket: &mut WebSocket,
    items: Vec<DeviceItem>,
    batch: bool,
    arrived: Instant,
) -> Flow {
    let at = state.hub.secs_at(arrived);
    let mut fx = match stream.step_devices(state, items, batch, at) {
        Ok(Outcome::Stepped(fx)) => fx,
        Ok(Outcome::Shed { samples, reason }) => return shed(state, socket, samples, reason).await,
        Err(e) => {
            close_with(socket, e.close_code(), e.reason()).await;
            return Flow::Stop;
        }
    };
    state.metrics.samples.inc_by(fx.positions.len() as u64);
    let durable = stream.durable_seq();
    let estimates = fx.publish(state, durable);
    let fatal = fx.fatal.take();
    if let Flow::Stop = effects(socket, fx).await {
        return Flow::Stop;
    }
    if let Some(m) = estimates {
        if !send(socket, to_text(&m)).await {
            return Flow::Stop;
        }
        state
            .metrics
            .estimate_latency
            .observe(arrived.elapsed().as_secs_f64());
    }
    if let Some(e) = fatal {
        // Timestamps in another unit than declared: the stream cannot go on, and is closed
        // for good (its unit is fixed at open).
        let reason = e.message.clone();
        let _ = send(socket, to_text(&GatewayOut::Error(e))).await;
        match stream.close(state).await {
            Ok(_) => close_with(socket, close::PROTOCOL, reason).await,
            Err(e) => close_with(socket, e.close_code(), e.reason()).await,
        }
        return Flow::Stop;
    }
    Flow::Continue
}

/// Sends a protocol-2 message's errors and calibration results.
async fn effects(socket: &mut WebSocket, fx: gateway_v2::Effects) -> Flow {
    for e in fx.errors {
        if !send(socket, to_text(&GatewayOut::Error(e))).await {
            return Flow::Stop;
        }
    }
    for c in fx.calibrations {
        if !send(socket, to_text(&GatewayOut::Calibration(Box::new(c)))).await {
            return Flow::Stop;
        }
    }
    Flow::Continue
}

/// Resolves once the service is stopping.
pub(super) async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
