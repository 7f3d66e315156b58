//! Safety alerts end to end (issue 13): a real server with short alert thresholds, a gateway
//! replaying a real S16 walk over a real WebSocket (then frozen, rotated to lying, silent and cut
//! off), an operator receiving each alert live and acknowledging it, the REST listing, the
//! metrics, zones on a site plan, and a restart on the same database.
//!
//! The thresholds are stream-time seconds (the samples' clock), so the test sends seconds of
//! frozen or lying samples at once; only stream-lost (silence) waits in real time.

mod common;

use common::data_file;
use common::server::{METRICS_TOKEN, TestServer, Ws, fresh_db, recv, send_valid};
use nalgebra::{UnitQuaternion, Vector3};
use posetrack::core::alerts::AlertConfig;
use posetrack::core::model::TranslationModel;
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::{CaptureSession, Orientation};
use posetrack::core::tracker::{Sample, Tracker, TrackerConfig};
use posetrack::http::ServerConfig;
use posetrack::protocols::{LoadOptions, load_session};
use posetrack::service::safety::SafetyConfig;
use serde_json::{Value, json};
use std::time::Duration;

/// The walk through the zone (held out of training).
const WALK: &str = "cmu/subject16_snu_retargeted_30fps/16_15.bvh";
/// The walk that freezes, falls and goes silent: long enough for every step (a minute).
const LONG_WALK: &str = "snu_long_walks_30fps/walk_normal_style_1.bvh";

/// Pre-alert after 3 s still, alarm after 4 s, lying after 2 s, stream lost after 1 s silent;
/// novel motion effectively off (walking has novel moments that are not what this tests).
fn short(c: &mut ServerConfig) {
    c.safety = SafetyConfig {
        alerts: AlertConfig {
            motionless_pre_s: 3.0,
            motionless_alarm_s: 4.0,
            fall_window_s: 2.0,
            lying_s: 2.0,
            novel_s: 3600.0,
            ..AlertConfig::default()
        },
        stream_lost_s: 1.0,
    };
}

/// A subject with a model trained on two S16 walks, and the walk `walk` to replay.
async fn subject(s: &TestServer, walk: &str) -> (i64, CaptureSession) {
    let (sid, _, _) = common::server::trained_s16(s, "Firefighter 1").await;
    let walk = load_session(
        &data_file(walk),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();
    (sid, walk)
}

/// A sample message of `orientations` at `t`.
fn sample(t: f64, orientations: &[Orientation], heading: Option<f64>) -> Value {
    json!({"t": t, "orientations": serde_json::to_value(orientations).unwrap(), "heading": heading})
}

/// Sends samples in batches of 10 and returns the estimates.
async fn stream(gw: &mut Ws, samples: &[Value]) -> Vec<Value> {
    let mut out = Vec::new();
    for chunk in samples.chunks(10) {
        send_valid(gw, &json!({"type": "samples", "samples": chunk})).await;
        let m = recv(gw).await;
        assert_eq!(m["type"], json!("estimates"), "{m}");
        let es = m["estimates"].as_array().unwrap();
        assert_eq!(es.len(), chunk.len(), "{m}");
        out.extend(es.iter().cloned());
    }
    out
}

/// The walk's frames `from..to`, shifted by `dt` seconds.
fn walk_samples(walk: &CaptureSession, from: usize, to: usize, dt: f64) -> Vec<Value> {
    walk.frames[from..to]
        .iter()
        .map(|f| sample(f.t + dt, &f.orientations, f.heading))
        .collect()
}

/// The operator's next alert message of `kind` and `event`, skipping estimates (and other
/// alerts, which are returned too, in order).
async fn next_alert(live: &mut Ws, kind: &str, event: &str) -> (Value, Vec<Value>) {
    let mut others = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    loop {
        assert!(
            tokio::time::Instant::now() < deadline,
            "no {kind} {event} within 20 s; other alerts: {others:?}"
        );
        let m = recv(live).await;
        if m["type"] == json!("alert") {
            if m["alert"]["kind"] == json!(kind) && m["event"] == json!(event) {
                return (m["alert"].clone(), others);
            }
            others.push(m);
        }
    }
}

/// The operator's next alert messages matching each `(kind, event)` of `wanted`, in any order
/// of arrival (one stream time's changes arrive in the detector's order), returned in `wanted`'s.
async fn next_alerts(live: &mut Ws, wanted: &[(&str, &str)]) -> Vec<Value> {
    let mut found: Vec<Option<Value>> = vec![None; wanted.len()];
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while found.iter().any(Option::is_none) {
        assert!(
            tokio::time::Instant::now() < deadline,
            "not all of {wanted:?} within 20 s: {found:?}"
        );
        let m = recv(live).await;
        if m["type"] != json!("alert") {
            continue;
        }
        let i = wanted.iter().zip(&found).position(|((k, e), f)| {
            f.is_none() && m["alert"]["kind"] == json!(k) && m["event"] == json!(e)
        });
        if let Some(i) = i {
            found[i] = Some(m["alert"].clone());
        }
    }
    found.into_iter().map(Option::unwrap).collect()
}

async fn operator_token(s: &TestServer, label: &str) -> String {
    let (st, v) = s
        .post(
            "/api/v1/tokens",
            &s.admin,
            &json!({"role": "operator", "label": label}),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    v["token"].as_str().unwrap().to_string()
}

async fn metric(s: &TestServer, name: &str, kind: &str) -> f64 {
    let text = s
        .http
        .get(s.url("/metrics"))
        .bearer_auth(METRICS_TOKEN)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let prefix = format!("{name}{{kind=\"{kind}\"}} ");
    text.lines()
        .find_map(|l| l.strip_prefix(&prefix))
        .map_or(0.0, |v| v.trim().parse().unwrap())
}

/// Rotates every orientation by `r` (the whole body turned in the world).
fn turned(
    o: &[Orientation],
    devices: &[posetrack::core::session::Device],
    r: &UnitQuaternion<f64>,
) -> Vec<Orientation> {
    o.iter()
        .zip(devices)
        .map(|(o, d)| {
            let q = r * o.to_quaternion(&d.euler).unwrap();
            Orientation::Quat([q.w, q.i, q.j, q.k])
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn motionless_fall_lying_and_lost_streams_reach_the_operator_and_survive_a_restart() {
    let db = fresh_db("alerts").await;
    let mut s = TestServer::start_configured(db.clone(), short).await;
    let admin = s.admin.clone();
    let (sid, walk) = subject(&s, LONG_WALK).await;
    let fps = 1.0 / (walk.frames[1].t - walk.frames[0].t);
    assert!((fps - 30.0).abs() < 0.5, "{fps}");
    let dt = 1.0 / fps;
    let operator = operator_token(&s, "Cmdr Vega").await;
    let mut live = s.ws("/api/v1/ws/live", &operator).await;
    let snap = recv(&mut live).await;
    assert_eq!(
        (snap["type"].clone(), snap["alerts"].clone()),
        (json!("snapshot"), json!([]))
    );

    let gateway = s.token("gateway", &[sid]).await;
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    let start = walk.frames[0].position.unwrap();
    send_valid(&mut gw, &json!({"type": "open", "subject_id": sid, "initial_position": start, "initial_heading": walk.initial_heading})).await;
    let opened = recv(&mut gw).await;
    assert_eq!(opened["type"], json!("opened"), "{opened}");
    let stream_id = opened["stream_id"].as_str().unwrap().to_string();

    // 1. Three seconds of walking: walking posture, an upright stick figure, no alert.
    let walked = stream(&mut gw, &walk_samples(&walk, 0, 90, 0.0)).await;
    let mut last_pos = None;
    while let Ok(m) = tokio::time::timeout(Duration::from_millis(300), recv(&mut live)).await {
        assert_ne!(m["type"], json!("alert"), "an alert while walking: {m}");
        if m["type"] == json!("estimate") {
            last_pos = Some(m);
        }
    }
    let p = last_pos.expect("the operator sees the walk");
    assert_eq!(p["posture"]["posture"], json!("walking"), "{p}");
    let trunk = &p["posture"]["figure"]["trunk"];
    assert!(trunk[2].as_f64().unwrap() > 0.9, "upright trunk: {trunk}");
    assert!(
        walked.iter().all(|e| e.get("posture").is_none()),
        "gateways get no posture"
    );

    // 2. The samples freeze for 5 s: the pre-alert 3 s and the alarm 4 s after the last motion.
    let t_walk = walk.frames[89].t;
    let frozen: Vec<Value> = (1..=150)
        .map(|i| {
            sample(
                t_walk + i as f64 * dt,
                &walk.frames[89].orientations,
                walk.frames[89].heading,
            )
        })
        .collect();
    stream(&mut gw, &frozen).await;
    let (pre, _) = next_alert(&mut live, "motionless_pre", "raised").await;
    let (alarm, _) = next_alert(&mut live, "motionless_alarm", "raised").await;
    let t0 = pre["started_t"].as_f64().unwrap() - 3.0;
    assert!(
        t0 <= t_walk + 1e-9 && t0 >= t_walk - 1.0,
        "last motion at {t0}, walk ended {t_walk}"
    );
    assert!(
        (alarm["started_t"].as_f64().unwrap() - (t0 + 4.0)).abs() < 1e-9,
        "{alarm}"
    );
    assert_eq!(
        (pre["subject_id"].clone(), pre["stream_id"].clone()),
        (json!(sid), json!(stream_id))
    );
    assert_eq!(pre["active"], json!(true));
    assert!(pre["acknowledgement"].is_null());

    // 3. Motion resumes: both clear within the first second of walking.
    let shift = 5.0;
    let t_resume = walk.frames[90].t + shift;
    stream(&mut gw, &walk_samples(&walk, 90, 150, shift)).await;
    let ends = next_alerts(
        &mut live,
        &[
            ("motionless_pre", "cleared"),
            ("motionless_alarm", "cleared"),
        ],
    )
    .await;
    let (pre_end, alarm_end) = (&ends[0], &ends[1]);
    let ended = pre_end["ended_t"].as_f64().unwrap();
    assert!(
        ended >= t_resume - 1e-9 && ended <= t_resume + 1.0,
        "cleared at {ended}, resumed {t_resume}"
    );
    assert_eq!(alarm_end["ended_t"], pre_end["ended_t"]);
    assert_eq!(pre_end["id"], pre["id"]);

    // 4. The body turns over to lying within half a second (a fall) and stays: fall, then
    // lying 2 s after the posture became lying; the stick figure lies.
    let k = 149;
    let base = &walk.frames[k];
    let t_fall = base.t + shift;
    let axis = Vector3::x_axis();
    let mut falling = Vec::new();
    for i in 1..=15 {
        let r = UnitQuaternion::from_axis_angle(&axis, (90.0f64 * i as f64 / 15.0).to_radians());
        falling.push(sample(
            t_fall + i as f64 * dt,
            &turned(&base.orientations, &walk.devices, &r),
            base.heading,
        ));
    }
    let r = UnitQuaternion::from_axis_angle(&axis, 90f64.to_radians());
    let lying_o = turned(&base.orientations, &walk.devices, &r);
    let t_down = t_fall + 15.0 * dt;
    for i in 1..=75 {
        falling.push(sample(t_down + i as f64 * dt, &lying_o, base.heading));
    }
    stream(&mut gw, &falling).await;
    let (fall, _) = next_alert(&mut live, "fall", "raised").await;
    let (lying, _) = next_alert(&mut live, "lying", "raised").await;
    let tf = fall["started_t"].as_f64().unwrap();
    assert!(
        tf > t_fall && tf <= t_down + 0.5,
        "fall at {tf} (turning {t_fall} to {t_down})"
    );
    let tl = lying["started_t"].as_f64().unwrap();
    assert!((tl - (tf + 2.0)).abs() < 0.5, "lying at {tl}, fall at {tf}");
    let (st, p) = s
        .get(&format!("/api/v1/subjects/{sid}/position"), &operator)
        .await;
    assert_eq!(st, 200, "{p}");
    assert!(
        p["posture"]["posture"]
            .as_str()
            .unwrap()
            .starts_with("lying"),
        "{p}"
    );
    let trunk = p["posture"]["figure"]["trunk"][2].as_f64().unwrap();
    assert!(trunk.abs() < 0.3, "a lying trunk is horizontal: {p}");

    // 5. The operator acknowledges the fall: everyone watching sees who and when; a second
    // acknowledgement does not replace the first; analysts cannot acknowledge.
    let fall_id = fall["id"].as_i64().unwrap();
    let (st, acked) = s
        .post(
            &format!("/api/v1/alerts/{fall_id}/acknowledge"),
            &operator,
            &json!({}),
        )
        .await;
    assert_eq!(st, 200, "{acked}");
    assert_eq!(acked["acknowledgement"]["label"], json!("Cmdr Vega"));
    let (ack_msg, _) = next_alert(&mut live, "fall", "acknowledged").await;
    assert_eq!(ack_msg["acknowledgement"], acked["acknowledgement"]);
    let other = operator_token(&s, "Lt Reyes").await;
    let (st, again) = s
        .post(
            &format!("/api/v1/alerts/{fall_id}/acknowledge"),
            &other,
            &json!({}),
        )
        .await;
    assert_eq!(
        (st, again["acknowledgement"].clone()),
        (200, acked["acknowledgement"].clone())
    );
    let analyst = s.token("analyst", &[]).await;
    let (st, e) = s
        .post(
            &format!("/api/v1/alerts/{fall_id}/acknowledge"),
            &analyst,
            &json!({}),
        )
        .await;
    assert_eq!(st, 403, "{e}");
    let (st, e) = s
        .post("/api/v1/alerts/999999/acknowledge", &operator, &json!({}))
        .await;
    assert_eq!(st, 404, "{e}");

    // 6. Standing up and walking on clears fall and lying.
    let shift2 = t_down + 75.0 * dt + dt - walk.frames[150].t;
    stream(&mut gw, &walk_samples(&walk, 150, 210, shift2)).await;
    next_alerts(&mut live, &[("fall", "cleared"), ("lying", "cleared")]).await;

    // 7. The gateway goes silent for 2.5 s: stream lost (silent); the next samples clear it.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let (lost, _) = next_alert(&mut live, "stream_lost", "raised").await;
    assert_eq!(lost["detail"]["reason"], json!("silent"), "{lost}");
    stream(&mut gw, &walk_samples(&walk, 210, 220, shift2)).await;
    next_alert(&mut live, "stream_lost", "cleared").await;

    // 8. The connection is cut (no close): stream lost at once, reason disconnected.
    drop(gw);
    let (cut, _) = next_alert(&mut live, "stream_lost", "raised").await;
    assert_eq!(cut["detail"]["reason"], json!("disconnected"), "{cut}");
    let cut_id = cut["id"].as_i64().unwrap();

    // The listing and its filters; bad filters name the field.
    let (st, all) = s
        .get(&format!("/api/v1/alerts?subject_id={sid}"), &operator)
        .await;
    assert_eq!(st, 200, "{all}");
    let kinds: Vec<&str> = all
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["kind"].as_str().unwrap())
        .collect();
    assert_eq!(
        kinds,
        [
            "stream_lost",
            "stream_lost",
            "lying",
            "fall",
            "motionless_alarm",
            "motionless_pre"
        ],
        "newest first"
    );
    let (_, active) = s.get("/api/v1/alerts?active=true", &operator).await;
    assert_eq!(active.as_array().unwrap().len(), 1, "{active}");
    assert_eq!(active[0]["id"], json!(cut_id));
    let (_, acked_only) = s.get("/api/v1/alerts?acknowledged=true", &operator).await;
    assert_eq!(acked_only.as_array().unwrap().len(), 1);
    let (_, page) = s
        .get(
            &format!("/api/v1/alerts?limit=2&before={cut_id}"),
            &operator,
        )
        .await;
    assert_eq!(page.as_array().unwrap().len(), 2);
    assert_eq!(page[0]["kind"], json!("stream_lost"));
    assert_eq!(page[1]["kind"], json!("lying"));
    for (q, field) in [
        ("limit=0", "limit"),
        ("kind=asleep", "kind"),
        ("active=maybe", "active"),
    ] {
        let (st, e) = s.get(&format!("/api/v1/alerts?{q}"), &operator).await;
        assert_eq!(st, 400, "{q}: {e}");
        assert_eq!(e["error"]["details"]["field"], json!(field), "{q}: {e}");
    }
    let (st, _) = s.get("/api/v1/alerts", &gateway).await;
    assert_eq!(st, 403);
    for (kind, n) in [
        ("motionless_pre", 1.0),
        ("fall", 1.0),
        ("lying", 1.0),
        ("stream_lost", 2.0),
    ] {
        assert_eq!(
            metric(&s, "posetrack_alerts_raised_total", kind).await,
            n,
            "{kind}"
        );
    }
    assert_eq!(
        metric(&s, "posetrack_alerts_cleared_total", "stream_lost").await,
        1.0
    );
    assert_eq!(
        metric(&s, "posetrack_alerts_acknowledged_total", "fall").await,
        1.0
    );

    // 9. A restart on the same database: every alert and acknowledgement is there, the open
    // one is in a new operator's snapshot, and resuming the stream clears it.
    drop(live);
    s.stop().await;
    let mut s = TestServer::start_configured(db.clone(), short).await;
    s.admin = admin;
    let (_, after) = s
        .get(&format!("/api/v1/alerts?subject_id={sid}"), &operator)
        .await;
    assert_eq!(after, all, "the alerts survive the restart");
    let mut live = s.ws("/api/v1/ws/live", &operator).await;
    let snap = recv(&mut live).await;
    assert_eq!(snap["alerts"].as_array().unwrap().len(), 1, "{snap}");
    assert_eq!(snap["alerts"][0]["id"], json!(cut_id));
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send_valid(&mut gw, &json!({"type": "resume", "stream_id": stream_id})).await;
    let resumed = recv(&mut gw).await;
    assert_eq!(resumed["resumed"], json!(true), "{resumed}");
    let next = resumed["next_seq"].as_u64().unwrap() as usize;
    assert_eq!(next, 90 + 150 + 60 + 90 + 60 + 10);
    stream(&mut gw, &walk_samples(&walk, 220, 230, shift2)).await;
    let (cleared, _) = next_alert(&mut live, "stream_lost", "cleared").await;
    assert_eq!(cleared["id"], json!(cut_id));
    // A clean close raises nothing (and ends what is open).
    send_valid(&mut gw, &json!({"type": "close"})).await;
    assert_eq!(recv(&mut gw).await["type"], json!("closed"));
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (_, active) = s.get("/api/v1/alerts?active=true", &operator).await;
    assert_eq!(active, json!([]));
    s.stop().await;
}

/// A minimal PNG of `w` x `h` (signature, IHDR, IEND; the service checks structure, not CRCs).
fn png(w: u32, h: u32) -> Vec<u8> {
    let mut b = b"\x89PNG\r\n\x1a\n".to_vec();
    b.extend(13u32.to_be_bytes());
    b.extend(b"IHDR");
    b.extend(w.to_be_bytes());
    b.extend(h.to_be_bytes());
    b.extend([8, 2, 0, 0, 0, 0, 0, 0, 0]);
    b.extend(0u32.to_be_bytes());
    b.extend(b"IEND");
    b.extend([0xAE, 0x42, 0x60, 0x82]);
    b
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_walk_through_a_zone_raises_entry_and_clears_at_exit() {
    let db = fresh_db("zones").await;
    let mut s = TestServer::start_configured(db, short).await;
    let (sid, walk) = subject(&s, WALK).await;
    let analyst = s.token("analyst", &[]).await;
    let operator = operator_token(&s, "Cmdr Vega").await;

    // Where the walk goes, by the engine with the subject's model.
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sid}/models/1/download"),
            &analyst,
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let model = TranslationModel::from_json(&r.text().await.unwrap()).unwrap();
    let start = walk.frames[0].position.unwrap();
    let mut engine = Tracker::new(
        &model,
        TrackerConfig {
            initial_position: start,
            initial_heading: walk.initial_heading,
            max_gap_s: model.params.max_gap_s,
        },
    )
    .unwrap();
    let path: Vec<[f64; 3]> = walk
        .frames
        .iter()
        .map(|f| {
            engine
                .step(&Sample {
                    t: f.t,
                    orientations: &f.orientations,
                    heading: f.heading,
                })
                .unwrap()
                .position
        })
        .collect();
    let n = path.len();
    let mid = path[n / 2];
    let far = |p: [f64; 3]| (p[0] - mid[0]).hypot(p[1] - mid[1]);
    assert!(
        far(path[0]) > 2.0 && far(path[n - 1]) > 2.0,
        "the walk passes the middle and goes on"
    );

    // A site: two floors, the walk on the ground floor; a plan; a 1 m square zone around the
    // middle of the walk.
    let (st, site) = s
        .post(
            "/api/v1/sites",
            &analyst,
            &json!({"name": "Warehouse 7", "scale_m": 0.05, "origin_px": [200.0, 400.0],
                    "floors": [{"name": "Ground", "base_m": -5.0, "height_m": 8.0},
                               {"name": "First", "base_m": 3.0, "height_m": 3.0}]}),
        )
        .await;
    assert_eq!(st, 201, "{site}");
    let site_id = site["id"].as_i64().unwrap();
    let (st, e) = s
        .post(
            "/api/v1/sites",
            &analyst,
            &json!({"name": "Bad", "scale_m": 0.05, "origin_px": [0.0, 0.0],
                    "floors": [{"name": "A", "base_m": 0.0, "height_m": 4.0}, {"name": "B", "base_m": 3.0, "height_m": 3.0}]}),
        )
        .await;
    assert_eq!(
        (st, e["error"]["details"]["field"].clone()),
        (400, json!("floors[1]")),
        "{e}"
    );
    let put = |bytes: Vec<u8>, ctype: &'static str| {
        s.req(
            reqwest::Method::PUT,
            &format!("/api/v1/sites/{site_id}/plan"),
            &analyst,
        )
        .header("content-type", ctype)
        .body(bytes)
    };
    let (st, with_plan) = s.call(put(png(800, 600), "image/png")).await;
    assert_eq!(st, 200, "{with_plan}");
    assert_eq!(with_plan["plan"]["width_px"], json!(800));
    let (st, e) = s.call(put(png(800, 600)[..20].to_vec(), "image/png")).await;
    assert_eq!(
        (st, e["error"]["details"]["field"].clone()),
        (400, json!("body")),
        "{e}"
    );
    let (st, e) = s
        .call(put(
            b"<svg width='9' height='9' onload='x()'></svg>".to_vec(),
            "image/svg+xml",
        ))
        .await;
    assert_eq!(st, 400, "{e}");
    let (st, e) = s.call(put(png(8, 8), "image/gif")).await;
    assert_eq!(
        (st, e["error"]["details"]["field"].clone()),
        (400, json!("Content-Type")),
        "{e}"
    );
    let plan = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/sites/{site_id}/plan"),
            &operator,
        )
        .send()
        .await
        .unwrap();
    assert_eq!(plan.headers()["content-type"], "image/png");
    assert_eq!(plan.bytes().await.unwrap().to_vec(), png(800, 600));
    let square = json!([
        [mid[0] - 0.5, mid[1] - 0.5],
        [mid[0] + 0.5, mid[1] - 0.5],
        [mid[0] + 0.5, mid[1] + 0.5],
        [mid[0] - 0.5, mid[1] + 0.5]
    ]);
    let (st, e) = s
        .post(&format!("/api/v1/sites/{site_id}/zones"), &analyst,
              &json!({"name": "Bow tie", "floor": 0, "polygon": [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]}))
        .await;
    assert_eq!(
        (st, e["error"]["details"]["field"].clone()),
        (400, json!("polygon")),
        "{e}"
    );
    let (st, e) = s
        .post(
            &format!("/api/v1/sites/{site_id}/zones"),
            &analyst,
            &json!({"name": "Up", "floor": 2, "polygon": square}),
        )
        .await;
    assert_eq!(
        (st, e["error"]["details"]["field"].clone()),
        (400, json!("floor")),
        "{e}"
    );
    let (st, e) = s
        .post(
            &format!("/api/v1/sites/{site_id}/zones"),
            &operator,
            &json!({"name": "X", "floor": 0, "polygon": square}),
        )
        .await;
    assert_eq!(st, 403, "{e}");
    let (st, zone) = s
        .post(
            &format!("/api/v1/sites/{site_id}/zones"),
            &analyst,
            &json!({"name": "Stairwell B", "floor": 0, "polygon": square}),
        )
        .await;
    assert_eq!(st, 201, "{zone}");
    let zone_id = zone["id"].as_i64().unwrap();

    // The walk through it: entered once, left once, with the zone's names.
    let mut live = s
        .ws(&format!("/api/v1/ws/live?subjects={sid}"), &operator)
        .await;
    recv(&mut live).await;
    let gateway = s.token("gateway", &[sid]).await;
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send_valid(&mut gw, &json!({"type": "open", "subject_id": sid, "initial_position": start, "initial_heading": walk.initial_heading})).await;
    assert_eq!(recv(&mut gw).await["type"], json!("opened"));
    let got = stream(&mut gw, &walk_samples(&walk, 0, n, 0.0)).await;
    for (g, w) in got.iter().zip(&path) {
        assert_eq!(
            g["x"].as_f64().unwrap(),
            w[0],
            "the service tracks as the engine does"
        );
    }
    let (entered, _) = next_alert(&mut live, "zone", "raised").await;
    let (left, others) = next_alert(&mut live, "zone", "cleared").await;
    assert!(others.is_empty(), "{others:?}");
    assert_eq!(entered["detail"]["zone"], json!("Stairwell B"));
    assert_eq!(entered["detail"]["floor"], json!("Ground"));
    assert_eq!(entered["detail"]["zone_id"], json!(zone_id));
    let inside = |p: &[f64; 3]| (p[0] - mid[0]).abs() <= 0.5 && (p[1] - mid[1]).abs() <= 0.5;
    let first_in = path.iter().position(inside).unwrap();
    assert_eq!(
        entered["started_t"].as_f64().unwrap(),
        walk.frames[first_in].t
    );
    let p = entered["position"].as_array().unwrap();
    assert_eq!(p[0].as_f64().unwrap(), path[first_in][0]);
    // Left once more than 0.25 m outside the square, after the last sample inside.
    let last_in = path.iter().rposition(inside).unwrap();
    let t_left = left["ended_t"].as_f64().unwrap();
    assert!(t_left > walk.frames[last_in].t, "left at {t_left}");
    let j = walk.frames.iter().position(|f| f.t == t_left).unwrap();
    let q = path[j];
    let outside = ((q[0] - mid[0]).abs() - 0.5).max((q[1] - mid[1]).abs() - 0.5);
    assert!(outside > 0.25 - 1e-9, "left {outside} m outside");

    // Deleting a zone the subject is in ends its alert; the site lists what is left.
    send_valid(&mut gw, &json!({"type": "close"})).await;
    assert_eq!(recv(&mut gw).await["type"], json!("closed"));
    let (st, _) = s
        .call(s.req(
            reqwest::Method::DELETE,
            &format!("/api/v1/sites/{site_id}/zones/{zone_id}"),
            &analyst,
        ))
        .await;
    assert_eq!(st, 204);
    let (_, site) = s.get(&format!("/api/v1/sites/{site_id}"), &operator).await;
    assert_eq!(site["zones"], json!([]));
    assert_eq!(
        site["plan"]["url"],
        json!(format!("/api/v1/sites/{site_id}/plan"))
    );
    let (_, zone_alerts) = s.get("/api/v1/alerts?kind=zone", &operator).await;
    assert_eq!(zone_alerts.as_array().unwrap().len(), 1);
    assert_eq!(zone_alerts[0]["active"], json!(false));
    s.stop().await;
}
