//! A minimal gateway client: replays a capture session through the gateway WebSocket as a field
//! gateway would stream it. Used by `posetrack demo` and the browser tests.

use crate::core::session::CaptureSession;
use futures_util::{SinkExt, StreamExt};
use serde_json::json;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

/// Streams one session through the gateway socket at `speed` times real time, from its true
/// start, in batches of what is due every 20 ms.
pub async fn replay_session(
    ws_url: &str,
    subject_id: i64,
    s: &CaptureSession,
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
    let t0 = s.frames[0].t;
    let clock = Instant::now();
    let mut i = 0;
    while i < s.frames.len() {
        let now = clock.elapsed().as_secs_f64() * speed + t0;
        let mut batch = Vec::new();
        while i < s.frames.len() && s.frames[i].t <= now {
            let f = &s.frames[i];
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
