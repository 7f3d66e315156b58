//! A minimal gateway client: replays a capture session through the gateway WebSocket as a field
//! gateway would stream it. Used by `posetrack demo` and the browser tests.

use crate::core::session::{CaptureSession, Frame, Orientation};
use futures_util::{SinkExt, StreamExt};
use nalgebra::{Unit, UnitQuaternion, Vector3};
use serde_json::json;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

/// How long a simulated fall takes: the body turns from upright to lying in half a second.
pub const FALL_S: f64 = 0.5;

/// Frames of the session's subject falling after its last frame: the whole body turns forward
/// by 90 degrees about the horizontal axis across its heading within [`FALL_S`] (onto the front),
/// lies still for `lie_s` seconds and gets up again (its last upright frame, held for a second),
/// at the session's frame rate. Every orientation is given as a quaternion.
pub fn fall_frames(s: &CaptureSession, lie_s: f64) -> Vec<Frame> {
    let (Some(last), Some(prev)) = (s.frames.last(), s.frames.iter().rev().nth(1)) else {
        return Vec::new();
    };
    let dt = (last.t - prev.t).max(1e-3);
    // The heading's forward direction from the heading device (its yaw), and the axis across it.
    let h = s
        .devices
        .iter()
        .position(|d| d.name == s.heading_device)
        .and_then(|i| last.orientations.get(i)?.to_quaternion(&s.devices[i].euler))
        .map_or(0.0, |q| {
            let f = q * Vector3::x();
            f.y.atan2(f.x)
        });
    let across = Unit::new_normalize(Vector3::new(-h.sin(), h.cos(), 0.0));
    let turned = |deg: f64| -> Vec<Orientation> {
        let r = UnitQuaternion::from_axis_angle(&across, deg.to_radians());
        last.orientations
            .iter()
            .zip(&s.devices)
            .map(|(o, d)| match o.to_quaternion(&d.euler) {
                Some(q) => {
                    let q = r * q;
                    Orientation::Quat([q.w, q.i, q.j, q.k])
                }
                None => *o,
            })
            .collect()
    };
    let frame = |t: f64, orientations: Vec<Orientation>| Frame {
        t,
        position: None,
        orientations,
        heading: last.heading,
        acceleration: None,
    };
    let turn = (FALL_S / dt).ceil() as usize;
    let lie = (lie_s / dt).ceil() as usize;
    let up = (1.0 / dt).ceil() as usize;
    let mut out = Vec::with_capacity(turn + lie + up);
    let mut t = last.t;
    for i in 1..=turn {
        t += dt;
        out.push(frame(t, turned(90.0 * i as f64 / turn as f64)));
    }
    let down = turned(90.0);
    for _ in 0..lie {
        t += dt;
        out.push(frame(t, down.clone()));
    }
    for _ in 0..up {
        t += dt;
        out.push(frame(t, last.orientations.clone()));
    }
    out
}

/// Streams one session through the gateway socket at `speed` times real time, from its true
/// start, in batches of what is due every 20 ms.
pub async fn replay_session(
    ws_url: &str,
    subject_id: i64,
    s: &CaptureSession,
    speed: f64,
) -> Result<(), String> {
    replay_frames(ws_url, subject_id, s, &s.frames, speed).await
}

/// [`replay_session`] of `frames` (the session's, or more), opened at the session's start.
pub async fn replay_frames(
    ws_url: &str,
    subject_id: i64,
    s: &CaptureSession,
    frames: &[Frame],
    speed: f64,
) -> Result<(), String> {
    let (mut ws, _) = tokio_tungstenite::connect_async(ws_url)
        .await
        .map_err(|e| e.to_string())?;
    let start = s.frames[0].position.unwrap_or([0.0; 3]);
    let open = json!({"type": "open", "subject_id": subject_id, "initial_position": start,
                      "initial_heading": s.initial_heading});
    ws.send(Message::Text(open.to_string().into()))
        .await
        .map_err(|e| e.to_string())?;
    let (mut tx, mut rx) = ws.split();
    // Read the replies (estimates) so the socket never backs up.
    let reader = tokio::spawn(async move {
        while let Some(Ok(m)) = rx.next().await {
            if let Message::Text(t) = m
                && t.as_str().contains("\"type\":\"error\"")
            {
                eprintln!("gateway error: {t}");
            }
        }
    });
    let Some(t0) = frames.first().map(|f| f.t) else {
        return Ok(());
    };
    let clock = Instant::now();
    let mut i = 0;
    while i < frames.len() {
        let now = clock.elapsed().as_secs_f64() * speed + t0;
        let mut batch = Vec::new();
        while i < frames.len() && frames[i].t <= now {
            let f = &frames[i];
            batch.push(json!({"t": f.t, "orientations": f.orientations, "heading": f.heading}));
            i += 1;
        }
        if !batch.is_empty() {
            tx.send(Message::Text(
                json!({"type": "samples", "samples": batch})
                    .to_string()
                    .into(),
            ))
            .await
            .map_err(|e| e.to_string())?;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tx.send(Message::Text(json!({"type": "close"}).to_string().into()))
        .await
        .map_err(|e| e.to_string())?;
    let _ = tokio::time::timeout(Duration::from_secs(10), reader).await;
    Ok(())
}
