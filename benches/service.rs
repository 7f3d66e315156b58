//! Throughput of the live path, end to end: gateways stream posture samples over real WebSocket
//! connections into `posetrack serve` (in-process, on a fresh SQLite file), each sample is
//! tracked, answered, published to a watching operator and stored. Figures in BENCHMARKS.md.
//!
//! `cargo bench --bench service` (`POSETRACK_DATA` as for the tests). Prints, per run, the
//! estimates per second the gateways got back and how many the operator and the database saw.

use futures_util::{SinkExt, StreamExt};
use posetrack::core::sensors::NoisePreset;
use posetrack::http::{Server, ServerConfig};
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

const GATEWAYS: usize = 8;
const SAMPLES_PER_GATEWAY: usize = 20_000;
const BATCH: usize = 50;

fn data_dir() -> PathBuf {
    std::env::var_os("POSETRACK_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

async fn json_call(rb: reqwest::RequestBuilder) -> Value {
    let r = rb.send().await.unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    r.json().await.unwrap()
}

async fn run() {
    let dir = std::env::temp_dir().join(format!("posetrack-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let server = Server::start(ServerConfig {
        db: dir.join("posetrack.db").display().to_string(),
        bind: "127.0.0.1:0".into(),
        static_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("static"),
        metrics_token: None,
        shed_after_ms: posetrack::service::DEFAULT_SHED_AFTER_MS,
        retention_days: None,
        nats: None,
        safety: Default::default(),
    })
    .await
    .unwrap();
    let admin = server.admin_token.clone().unwrap();
    let base = format!("http://{}", server.addr);
    let http = reqwest::Client::new();
    let s16 = data_dir().join("cmu/subject16_snu_retargeted_30fps");
    let files = ["16_11", "16_13", "16_15"];
    let mut subjects = Vec::new();
    for g in 0..GATEWAYS {
        let subj = json_call(
            http.post(format!("{base}/api/v1/subjects"))
                .bearer_auth(&admin)
                .json(&json!({"name": format!("bench {g}")})),
        )
        .await;
        let sid = subj["id"].as_i64().unwrap();
        let mut form = reqwest::multipart::Form::new().text("noise", "mems");
        for f in files {
            let bytes = std::fs::read(s16.join(format!("{f}.bvh"))).unwrap();
            form = form.part(
                "file",
                reqwest::multipart::Part::bytes(bytes).file_name(format!("{f}.bvh")),
            );
        }
        let up = json_call(
            http.post(format!("{base}/api/v1/subjects/{sid}/sessions"))
                .bearer_auth(&admin)
                .multipart(form),
        )
        .await;
        let ids: Vec<i64> = up["sessions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["id"].as_i64().unwrap())
            .collect();
        let job = json_call(
            http.post(format!("{base}/api/v1/subjects/{sid}/models"))
                .bearer_auth(&admin)
                .json(&json!({"session_ids": ids})),
        )
        .await;
        loop {
            let j = json_call(
                http.get(format!("{base}/api/v1/jobs/{}", job["id"]))
                    .bearer_auth(&admin),
            )
            .await;
            if j["status"] == "done" {
                break;
            }
            assert_ne!(j["status"], "failed", "{j}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        subjects.push(sid);
    }
    let trial = load_session(
        &s16.join("16_12.bvh"),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();
    let dur = trial.frames.last().unwrap().t + 1.0 / 30.0;
    let samples: Vec<Value> = (0..SAMPLES_PER_GATEWAY)
        .map(|i| {
            let f = &trial.frames[i % trial.frames.len()];
            json!({"t": f.t + (i / trial.frames.len()) as f64 * dur,
                   "orientations": f.orientations, "heading": f.heading})
        })
        .collect();
    let batches: Vec<String> = samples
        .chunks(BATCH)
        .map(|c| json!({"type": "samples", "samples": c}).to_string())
        .collect();

    // An operator watches everything.
    let (mut live, _) = tokio_tungstenite::connect_async(format!(
        "ws://{}/api/v1/ws/live?token={admin}",
        server.addr
    ))
    .await
    .unwrap();
    let operator = tokio::spawn(async move {
        let (mut got, mut missed) = (0usize, 0usize);
        while let Some(Ok(m)) = live.next().await {
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                match v["type"].as_str() {
                    Some("estimate") => got += 1,
                    Some("lagged") => missed += v["missed"].as_u64().unwrap() as usize,
                    _ => {}
                }
                if got + missed >= GATEWAYS * SAMPLES_PER_GATEWAY {
                    break;
                }
            }
        }
        (got, missed)
    });

    let start = Instant::now();
    let mut tasks = Vec::new();
    for &sid in &subjects {
        let url = format!("ws://{}/api/v1/ws/gateway?token={admin}", server.addr);
        let batches = batches.clone();
        tasks.push(tokio::spawn(async move {
            let (ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
            let (mut tx, mut rx) = ws.split();
            tx.send(Message::Text(
                json!({"type": "open", "subject_id": sid})
                    .to_string()
                    .into(),
            ))
            .await
            .unwrap();
            // Replies are read concurrently while the batches go out as fast as the socket takes them.
            let reader = tokio::spawn(async move {
                let mut n = 0usize;
                while let Some(Ok(m)) = rx.next().await {
                    if let Message::Text(t) = &m {
                        let v: Value = serde_json::from_str(t.as_str()).unwrap();
                        if v["type"] == "estimates" {
                            n += v["estimates"].as_array().unwrap().len();
                            if n >= SAMPLES_PER_GATEWAY {
                                break;
                            }
                        }
                    }
                }
                n
            });
            for b in batches {
                tx.send(Message::Text(b.into())).await.unwrap();
            }
            let n = reader.await.unwrap();
            let _ = tx
                .send(Message::Text(json!({"type": "close"}).to_string().into()))
                .await;
            n
        }));
    }
    let mut answered = 0;
    for t in tasks {
        answered += t.await.unwrap();
    }
    let elapsed = start.elapsed().as_secs_f64();
    let (seen, missed) = tokio::time::timeout(Duration::from_secs(30), operator)
        .await
        .map(|r| r.unwrap())
        .unwrap_or((0, 0));
    // Everything stored: the track totals after the writer's flush.
    let mut stored = 0;
    for &sid in &subjects {
        let t = json_call(
            http.get(format!("{base}/api/v1/subjects/{sid}/track?max_points=1"))
                .bearer_auth(&admin),
        )
        .await;
        stored += t["total"].as_u64().unwrap() as usize;
    }
    let total = GATEWAYS * SAMPLES_PER_GATEWAY;
    assert_eq!(answered, total);
    println!(
        "{GATEWAYS} gateways x {SAMPLES_PER_GATEWAY} samples in batches of {BATCH}: {total} estimates in {elapsed:.2} s = {:.0} estimates/s answered; operator saw {seen} (+{missed} skipped as lagged); {stored} stored",
        total as f64 / elapsed
    );
    server.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    for _ in 0..3 {
        rt.block_on(run());
    }
}
