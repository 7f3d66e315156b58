//! `posetrack serve` as a child process (what kill -9 needs): start it, read its admin token
//! and address from stdout, and talk to it over real sockets.
#![allow(dead_code)]

use super::server::Ws;
use serde_json::{Value, json};
use std::time::Duration;

pub struct Child {
    pub child: tokio::process::Child,
    pub addr: String,
    /// The first admin token, printed by the first start on an empty database.
    pub token: Option<String>,
}

/// Starts `posetrack serve --db <db> --bind 127.0.0.1:0 <extra...>` and waits for its listening
/// line (60 s at most); `log` sets `POSETRACK_LOG`. Returns the child and its stderr.
pub async fn spawn_server(
    db: &str,
    extra: &[&str],
    log: Option<&str>,
) -> (Child, tokio::process::ChildStderr) {
    use tokio::io::AsyncBufReadExt;
    let mut cmd = tokio::process::Command::new(env!("CARGO_BIN_EXE_posetrack"));
    cmd.arg("serve")
        .arg("--db")
        .arg(db)
        .args(["--bind", "127.0.0.1:0"])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true);
    if let Some(l) = log {
        cmd.env("POSETRACK_LOG", l);
    }
    let mut child = cmd.spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut lines = tokio::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let (mut token, mut addr) = (None, None);
    while let Some(l) = tokio::time::timeout(Duration::from_secs(60), lines.next_line())
        .await
        .unwrap()
        .unwrap()
    {
        if l.starts_with("pt_") {
            token = Some(l.clone());
        }
        if let Some(a) = l.strip_prefix("posetrack listening on http://") {
            addr = Some(a.to_string());
            break;
        }
    }
    (
        Child {
            child,
            addr: addr.expect("the listening line"),
            token,
        },
        stderr,
    )
}

/// A WebSocket to `ws://addr/path` with the token in the Authorization header.
pub async fn ws_to(addr: &str, path: &str, token: &str) -> Ws {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = format!("ws://{addr}{path}").into_client_request().unwrap();
    req.headers_mut()
        .insert("Authorization", format!("Bearer {token}").parse().unwrap());
    tokio_tungstenite::connect_async(req).await.unwrap().0
}

/// A frame as a gateway's `sample` message (protocol 1).
pub fn sample_json(f: &posetrack::core::session::Frame) -> Value {
    json!({"type": "sample", "t": f.t,
           "orientations": serde_json::to_value(&f.orientations).unwrap(), "heading": f.heading})
}
