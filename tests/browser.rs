//! The dashboard in a real browser: headless Chromium (Debian's `chromium`) driven by
//! playwright-core scripts in `tests/browser/`, against a real server with a gateway replaying a
//! real trial. `scripts/test` installs both (Chromium from Debian, playwright-core from npm) before
//! `cargo test`. Screenshots go to `target/browser/`.

mod common;

use common::server::{TestServer, fresh_db, train, upload_bvh};
use common::{data_dir, data_file};
use posetrack::core::sensors::NoisePreset;
use posetrack::protocols::{LoadOptions, Protocol, load_session};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Duration;

const S16: &str = "cmu/subject16_snu_retargeted_30fps";

fn chromium() -> String {
    let c = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    assert!(
        std::path::Path::new(&c).exists(),
        "Chromium not found at {c}: run scripts/test, which installs Debian's chromium (or set CHROMIUM)"
    );
    c
}

fn browser_dir() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/browser");
    assert!(
        d.join("node_modules/playwright-core").is_dir(),
        "playwright-core is not installed: run scripts/test (npm ci in tests/browser)"
    );
    d
}

fn shot_dir() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/browser");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs a script with node; returns its last stdout line as JSON.
async fn node(script: &str, env: &[(&str, String)]) -> Value {
    let dir = browser_dir();
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(dir.join(script))
        .current_dir(&dir)
        .env("CHROMIUM", chromium())
        .env("SHOT_DIR", shot_dir());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = tokio::time::timeout(Duration::from_secs(300), cmd.output())
        .await
        .expect("the browser script finishes within 5 minutes")
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{script} failed ({:?})\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
    let last = stdout
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'));
    let v: Value = serde_json::from_str(last.expect("a JSON result line")).unwrap();
    assert_eq!(v["ok"], json!(true), "{v}");
    v
}

/// Trains a model on the sessions and checks the job finished.
async fn train_on(s: &TestServer, sid: i64, ids: &[i64]) {
    let job = train(s, &s.admin, sid, &json!({"session_ids": ids})).await;
    assert_eq!(job["status"], json!("done"), "{job}");
}

/// The live marker follows a replayed trial and agrees with `GET .../position` within 1 cm; the
/// evaluation page draws both error curves and the trajectories; a bad upload shows the
/// server's error; a missing token shows the sign-in message; nothing is fetched from outside.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_in_a_real_browser() {
    let mut s = TestServer::start("browser").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S16"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let split = &Protocol::A.splits(&data_dir())[0];
    let train_ids = upload_bvh(&s, &s.admin, sid, &split.train).await;
    let test_ids = upload_bvh(&s, &s.admin, sid, &split.test[..3]).await;
    train_on(&s, sid, &train_ids).await;
    let (st, ev) = s
        .post(
            "/api/v1/evaluations",
            &s.admin,
            &json!({"subject_id": sid, "session_ids": test_ids}),
        )
        .await;
    assert_eq!(st, 201, "{ev}");

    // A gateway replays a long walk at real time, over and over, while the browser looks.
    let walk = load_session(
        &data_file("snu_long_walks_30fps/walk_normal_left_135.bvh"),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();
    let gateway = s.token("gateway", &[sid]).await;
    let url = format!("{}/api/v1/ws/gateway?token={gateway}", s.ws_base);
    let replay = tokio::spawn(async move {
        loop {
            posetrack::client::replay_session(&url, sid, &walk, 1.0)
                .await
                .unwrap();
        }
    });
    tokio::time::sleep(Duration::from_secs(2)).await;

    let v = node(
        "dashboard.mjs",
        &[
            ("BASE_URL", s.base.clone()),
            ("TOKEN", s.admin.clone()),
            ("SUBJECT_ID", sid.to_string()),
            ("EVALUATION_ID", ev["id"].to_string()),
        ],
    )
    .await;
    println!("dashboard: {v}");
    replay.abort();
    for shot in [
        "signin.png",
        "live.png",
        "evaluation.png",
        "history.png",
        "models.png",
        "upload-error.png",
    ] {
        assert!(shot_dir().join(shot).is_file(), "{shot} saved");
    }
    s.stop().await;
}

/// 20 subjects streaming at 100 Hz each: the live view's frame rate and update latency, written
/// to `target/browser/perf.json` (the README reports them).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_frame_rate_with_20_subjects_at_100_hz() {
    let mut s = TestServer::start("browser-perf").await;
    let files: Vec<PathBuf> = ["16_11", "16_13"]
        .iter()
        .map(|n| data_file(&format!("{S16}/{n}.bvh")))
        .collect();
    let mut subjects = Vec::new();
    for k in 0..20 {
        let (_, subj) = s
            .post(
                "/api/v1/subjects",
                &s.admin,
                &json!({"name": format!("Runner {:02}", k + 1)}),
            )
            .await;
        let sid = subj["id"].as_i64().unwrap();
        let ids = upload_bvh(&s, &s.admin, sid, &files).await;
        train_on(&s, sid, &ids).await;
        subjects.push(sid);
    }
    let walk = load_session(
        &data_file("snu_long_walks_30fps/walk_normal_style_1.bvh"),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();
    let duration_s = 10.0;
    // 30 fps frames at 10/3 x real time: 100 samples a second per subject.
    let speed = 100.0 / 30.0;
    let mut tasks = Vec::new();
    for (k, &sid) in subjects.iter().enumerate() {
        let url = format!("{}/api/v1/ws/gateway?token={}", s.ws_base, s.admin);
        let mut w = walk.clone();
        // Spread the subjects over the floor.
        for f in &mut w.frames {
            if let Some(p) = f.position.as_mut() {
                p[0] += 4.0 * (k % 5) as f64;
                p[1] += 4.0 * (k / 5) as f64;
            }
        }
        tasks.push(tokio::spawn(async move {
            loop {
                posetrack::client::replay_session(&url, sid, &w, speed)
                    .await
                    .unwrap();
            }
        }));
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let v = node(
        "perf.mjs",
        &[
            ("BASE_URL", s.base.clone()),
            ("TOKEN", s.admin.clone()),
            ("DURATION_S", duration_s.to_string()),
        ],
    )
    .await;
    for t in tasks {
        t.abort();
    }
    println!("perf: {v}");
    assert!(v["subjects"].as_u64().unwrap() >= 20, "{v}");
    let fps = v["fps"].as_f64().unwrap();
    assert!(fps > 0.0, "{v}");
    std::fs::write(
        shot_dir().join("perf.json"),
        serde_json::to_string_pretty(&v).unwrap(),
    )
    .unwrap();
    s.stop().await;
}

/// Issue 13 in the browser: a site with a plan (the demo's, src/cli/demo-plan.svg) and two floors, a
/// gateway walking and, once the page is ready, falling; the alert panel shows the fall within a
/// second of the server raising it, the stick figure and badge follow the posture, the operator
/// acknowledges, the floor selector and the plan work, an analyst-level token draws and deletes
/// a zone, and the history timeline marks the alerts. Screenshots: target/browser/{alerts,
/// posture,plan}.png.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alerts_posture_and_site_plans_in_a_real_browser() {
    use posetrack::core::alerts::AlertConfig;
    use posetrack::service::safety::SafetyConfig;
    let db = fresh_db("browser-alerts").await;
    let mut s = TestServer::start_configured(db, |c| {
        c.safety = SafetyConfig {
            alerts: AlertConfig {
                fall_window_s: 2.0,
                lying_s: 2.0,
                ..AlertConfig::default()
            },
            stream_lost_s: 5.0,
        }
    })
    .await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S16"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let files: Vec<PathBuf> = ["16_11", "16_13"]
        .iter()
        .map(|n| data_file(&format!("{S16}/{n}.bvh")))
        .collect();
    let ids = upload_bvh(&s, &s.admin, sid, &files).await;
    train_on(&s, sid, &ids).await;
    let (st, op) = s
        .post(
            "/api/v1/tokens",
            &s.admin,
            &json!({"role": "operator", "label": "Cmdr Vega"}),
        )
        .await;
    assert_eq!(st, 201, "{op}");
    let operator = op["token"].as_str().unwrap().to_string();

    // The site: 0.02 m per plan pixel, the map origin at plan pixel (400, 350).
    let (st, site) = s
        .post(
            "/api/v1/sites",
            &s.admin,
            &json!({"name": "Station 7", "scale_m": 0.02, "origin_px": [400.0, 350.0],
                    "floors": [{"name": "Ground", "base_m": -5.0, "height_m": 8.0},
                               {"name": "First", "base_m": 3.0, "height_m": 3.0}]}),
        )
        .await;
    assert_eq!(st, 201, "{site}");
    let site_id = site["id"].as_i64().unwrap();
    let svg = include_bytes!("../src/cli/demo-plan.svg").to_vec();
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::PUT,
                &format!("/api/v1/sites/{site_id}/plan"),
                &s.admin,
            )
            .header("content-type", "image/svg+xml")
            .body(svg),
        )
        .await;
    assert_eq!(st, 200, "{v}");
    let (st, v) = s
        .post(
            &format!("/api/v1/sites/{site_id}/zones"),
            &s.admin,
            &json!({"name": "Corridor north", "floor": 0,
                    "polygon": [[-1.0, 1.5], [2.4, 1.5], [2.4, 6.0], [-1.0, 6.0]]}),
        )
        .await;
    assert_eq!(st, 201, "{v}");

    // The gateway: two-second walks, over and over, until the page is ready; then a walk that
    // ends in a fall (half a second), 10 s lying still and getting up; then walks again.
    let walk = load_session(
        &data_file("snu_long_walks_30fps/walk_normal_style_1.bvh"),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();
    let mut short = walk.clone();
    short.frames.truncate(60);
    let mut falls = short.frames.clone();
    falls.extend(posetrack::client::fall_frames(&short, 10.0));
    let ready = shot_dir().join("alerts-ready");
    let _ = std::fs::remove_file(&ready);
    let gateway = s.token("gateway", &[sid]).await;
    let url = format!("{}/api/v1/ws/gateway?token={gateway}", s.ws_base);
    let ready_seen = ready.clone();
    let replay = tokio::spawn(async move {
        let mut fallen = false;
        loop {
            let frames = if !fallen && ready_seen.exists() {
                fallen = true;
                &falls
            } else {
                &short.frames
            };
            posetrack::client::replay_frames(&url, sid, &short, frames, 1.0)
                .await
                .unwrap();
        }
    });
    tokio::time::sleep(Duration::from_secs(2)).await;

    let v = node(
        "alerts.mjs",
        &[
            ("BASE_URL", s.base.clone()),
            ("TOKEN", s.admin.clone()),
            ("OPERATOR_TOKEN", operator),
            ("SUBJECT_ID", sid.to_string()),
            ("SITE_ID", site_id.to_string()),
            ("READY_FILE", ready.display().to_string()),
        ],
    )
    .await;
    println!("alerts: {v}");
    replay.abort();
    let latency = v["alert_latency_ms"].as_f64().unwrap();
    assert!((0.0..1000.0).contains(&latency), "{v}");
    for shot in ["alerts.png", "posture.png", "plan.png"] {
        assert!(shot_dir().join(shot).is_file(), "{shot} saved");
    }
    // The server agrees with what the page showed: one fall, acknowledged by the operator.
    let (_, falls) = s.get("/api/v1/alerts?kind=fall", &s.admin).await;
    assert_eq!(falls.as_array().unwrap().len(), 1, "{falls}");
    assert_eq!(falls[0]["acknowledgement"]["label"], json!("Cmdr Vega"));
    s.stop().await;
}
