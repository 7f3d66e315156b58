//! The service end to end: a real server on port 0 with a fresh database per test, driven over
//! HTTP and real WebSocket connections. The main test follows an analyst, a gateway and an
//! operator through protocol A of BENCHMARK.md and checks every number against the engine.

mod common;

use common::server::{TestServer, Ws, close_code, recv, send, send_valid, train, upload_bvh};
use common::{data_dir, data_file};
use posetrack::core::model::TranslationModel;
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::CaptureSession;
use posetrack::core::tracker::{Estimate, Sample, Tracker, TrackerConfig};
use posetrack::protocols::{LoadOptions, Protocol, load_session};
use serde_json::{Value, json};
use std::time::Duration;

const S16: &str = "cmu/subject16_snu_retargeted_30fps";

/// A subject with the given S16 trials uploaded (mems, seed 0) and a model trained on them.
async fn trained_subject(s: &TestServer, trials: &[&str]) -> (i64, Vec<std::path::PathBuf>) {
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let files: Vec<_> = trials
        .iter()
        .map(|n| data_file(&format!("{S16}/{n}.bvh")))
        .collect();
    let ids = upload_bvh(s, &s.admin, sid, &files).await;
    let job = train(s, &s.admin, sid, &json!({"session_ids": ids})).await;
    assert_eq!(job["status"], json!("done"), "{job}");
    (sid, files)
}

fn sample_json(f: &posetrack::core::session::Frame) -> Value {
    json!({
        "t": f.t,
        "orientations": serde_json::to_value(&f.orientations).unwrap(),
        "heading": f.heading,
    })
}

fn assert_estimate(got: &Value, want: &Estimate, seq: usize) {
    assert_eq!(got["seq"].as_u64().unwrap() as usize, seq, "{got}");
    assert_eq!(got["t"].as_f64().unwrap(), want.t, "seq {seq}");
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        assert_eq!(
            got[axis].as_f64().unwrap(),
            want.position[k],
            "seq {seq} {axis}: {got}"
        );
    }
    assert_eq!(
        got["heading"].as_f64().unwrap(),
        want.heading,
        "seq {seq} heading"
    );
    assert_eq!(
        got["cluster"].as_u64().map(|c| c as u32),
        want.cluster,
        "seq {seq} cluster"
    );
    assert_eq!(got["gap"].as_bool().unwrap(), want.gap);
    assert_uncertainty(got, want, &format!("seq {seq}"));
}

/// The uncertainty of an estimate as the service sent or stored it against the engine's: within
/// 1e-12 (what the service forwards are the tracker's own f64s).
fn assert_uncertainty(got: &Value, want: &Estimate, what: &str) {
    let near = |g: &Value, w: f64, name: &str| {
        let g = g
            .as_f64()
            .unwrap_or_else(|| panic!("{what}: {name} missing: {got}"));
        assert!((g - w).abs() <= 1e-12, "{what}: {name} {g} vs engine {w}");
    };
    near(&got["sigma_m"], want.sigma_m, "sigma_m");
    near(&got["novelty"], want.novelty, "novelty");
    let cov = got["cov"].as_array().expect("cov is an array");
    assert_eq!(cov.len(), 3, "{what}: cov {got}");
    for (k, c) in cov.iter().enumerate() {
        near(c, want.cov[k], &format!("cov[{k}]"));
    }
    assert_eq!(
        got["novel"].as_bool(),
        Some(want.novel),
        "{what}: novel {got}"
    );
}

/// Reads estimates from the gateway until `n` have arrived; panics on an error message.
async fn read_estimates(ws: &mut Ws, n: usize) -> Vec<Value> {
    let mut out = Vec::new();
    while out.len() < n {
        let m = recv(ws).await;
        match m["type"].as_str().unwrap() {
            "estimate" => out.push(m),
            "estimates" => out.extend(m["estimates"].as_array().unwrap().iter().cloned()),
            other => panic!("unexpected {other}: {m}"),
        }
    }
    assert_eq!(out.len(), n);
    out
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-9, "{what}: service {a} vs engine {b}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_a_through_the_service_matches_the_engine() {
    let mut s = TestServer::start("flow").await;
    let analyst = s.token("analyst", &[]).await;
    let operator = s.token("operator", &[]).await;

    // An analyst creates a subject and uploads protocol A's S16 trials as BVH with mems sensors.
    let (st, subject) = s
        .post(
            "/api/v1/subjects",
            &analyst,
            &json!({"name": "S16", "metadata": {"source": "CMU"}}),
        )
        .await;
    assert_eq!(st, 201, "{subject}");
    let sid = subject["id"].as_i64().unwrap();
    let split = &Protocol::A.splits(&data_dir())[0];
    let train_ids = upload_bvh(&s, &analyst, sid, &split.train).await;
    let test_ids = upload_bvh(&s, &analyst, sid, &split.test).await;
    let (_, listed) = s
        .get(&format!("/api/v1/subjects/{sid}/sessions"), &analyst)
        .await;
    assert_eq!(listed.as_array().unwrap().len(), 23);

    // The stored session is exactly what the engine makes of the file.
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let engine_test: Vec<CaptureSession> = split
        .test
        .iter()
        .map(|p| load_session(p, &opts).unwrap())
        .collect();
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sid}/sessions/{}/frames", test_ids[0]),
            &analyst,
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        r.text().await.unwrap(),
        posetrack::formats::json::session_to_json(&engine_test[0])
    );
    let r = s
        .req(
            reqwest::Method::GET,
            &format!(
                "/api/v1/subjects/{sid}/sessions/{}/frames?format=csv",
                test_ids[0]
            ),
            &analyst,
        )
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.text().await.unwrap(),
        posetrack::formats::csv::session_to_csv(&engine_test[0]).unwrap()
    );
    let (_, summary) = s
        .get(
            &format!("/api/v1/subjects/{sid}/sessions/{}", test_ids[0]),
            &analyst,
        )
        .await;
    assert_eq!(
        summary["frames"].as_u64().unwrap() as usize,
        engine_test[0].frames.len()
    );
    assert_eq!(summary["has_ground_truth"], json!(true));
    close(
        summary["distance_m"].as_f64().unwrap(),
        engine_test[0].distance_travelled(),
        "distance",
    );

    // Train (the engine's defaults, seed 0), poll the job.
    let job = train(
        &s,
        &analyst,
        sid,
        &json!({"session_ids": train_ids, "seed": 0}),
    )
    .await;
    assert_eq!(job["status"], json!("done"), "{job}");
    assert_eq!(job["model_version"], json!(1));
    let (st, model) = s
        .get(&format!("/api/v1/subjects/{sid}/models/1"), &operator)
        .await;
    assert_eq!(st, 200, "{model}");
    assert_eq!(model["active"], json!(true));
    assert_eq!(model["session_ids"], json!(train_ids));
    assert!(model["summary"]["points"].as_u64().unwrap() > 100);
    assert!(model["summary"]["explained_variance"].as_f64().unwrap() > 0.0);

    // A session a model was trained on cannot be deleted.
    let (st, err) = s
        .call(s.req(
            reqwest::Method::DELETE,
            &format!("/api/v1/subjects/{sid}/sessions/{}", train_ids[0]),
            &analyst,
        ))
        .await;
    assert_eq!(st, 409, "{err}");
    assert_eq!(err["error"]["code"], json!("conflict"));

    // Evaluate on the test trials; compare with `posetrack eval` on the same files and seed.
    let (st, ev) = s
        .post("/api/v1/evaluations", &analyst, &json!({"subject_id": sid, "model_version": 1, "session_ids": test_ids, "max_points": 50}))
        .await;
    assert_eq!(st, 201, "{ev}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_posetrack"))
        .arg("eval")
        .arg("--train")
        .args(&split.train)
        .arg("--test")
        .args(&split.test)
        .args(["--noise", "mems", "--seed", "0", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cli: Value = serde_json::from_slice(&out.stdout).unwrap();
    let (_, stored) = s
        .get(&format!("/api/v1/evaluations/{}", ev["id"]), &analyst)
        .await;
    let sessions = stored["result"]["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 12);
    for ((got, want), session) in sessions
        .iter()
        .zip(cli["trials"].as_array().unwrap())
        .zip(&engine_test)
    {
        assert_eq!(got["trial"], want["trial"]);
        close(
            got["duration_s"].as_f64().unwrap(),
            want["duration_s"].as_f64().unwrap(),
            "duration",
        );
        close(
            got["distance_m"].as_f64().unwrap(),
            want["distance_m"].as_f64().unwrap(),
            "distance",
        );
        for method in ["manifold", "double_integration"] {
            for m in [
                "cumulative_error_m",
                "final_error_m",
                "pde_percent",
                "ate_m",
                "rte_1s_m",
                "rte_10s_m",
                "loop_closure_m",
            ] {
                close(
                    got[method][m].as_f64().unwrap(),
                    want[method][m].as_f64().unwrap(),
                    &format!("{} {method} {m}", want["trial"]),
                );
            }
        }
        let curves = &got["curves"];
        let kept = 50.min(session.frames.len());
        for c in [
            "index",
            "t",
            "manifold_error_m",
            "double_integration_error_m",
            "manifold",
            "double_integration",
        ] {
            assert_eq!(curves[c].as_array().unwrap().len(), kept, "{c}");
        }
        assert_eq!(
            curves["index"][kept - 1].as_u64().unwrap() as usize,
            session.frames.len() - 1
        );
        assert_eq!(
            curves["truth"].as_array().unwrap().len(),
            curves["t"].as_array().unwrap().len()
        );
    }
    for key in [
        "manifold_wins_final_error",
        "manifold_wins_cumulative_error",
        "trials",
    ] {
        assert_eq!(
            stored["result"]["summary"][key], cli["summary"][key],
            "{key}"
        );
    }
    close(
        stored["result"]["summary"]["manifold"]["median_pde_percent"]
            .as_f64()
            .unwrap(),
        cli["summary"]["manifold"]["median_pde_percent"]
            .as_f64()
            .unwrap(),
        "median PDE",
    );
    let (_, list) = s
        .get(&format!("/api/v1/subjects/{sid}/evaluations"), &analyst)
        .await;
    assert_eq!(list.as_array().unwrap().len(), 1);

    // The engine's tracker with the stored model, from the trial's true start.
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sid}/models/1/download"),
            &operator,
        )
        .send()
        .await
        .unwrap();
    let model = TranslationModel::from_json(&r.text().await.unwrap()).unwrap();
    // The longest test trial, held out of training.
    let trial = engine_test.iter().max_by_key(|t| t.frames.len()).unwrap();
    let start = trial.frames[0].position.unwrap();
    let mut engine = Tracker::new(
        &model,
        TrackerConfig {
            initial_position: start,
            initial_heading: trial.initial_heading,
            max_gap_s: model.params.max_gap_s,
        },
    )
    .unwrap();
    let want: Vec<Estimate> = trial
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
        })
        .collect();
    let n = want.len();
    // The engine's error model: sigma starts at 0 (the known start), never shrinks and has grown
    // by the end; the posture changes have novelty scores (so the comparisons below are of
    // non-trivial values).
    assert_eq!(want[0].sigma_m, 0.0);
    assert!(want.windows(2).all(|w| w[1].sigma_m >= w[0].sigma_m));
    assert!(
        want[n - 1].sigma_m > want[n / 2].sigma_m && want[n / 2].sigma_m > 0.0,
        "sigma {} at the middle, {} at the end",
        want[n / 2].sigma_m,
        want[n - 1].sigma_m
    );
    assert!(want.iter().any(|e| e.novelty > 0.0));
    assert!(want.iter().all(|e| e.cov[0] >= 0.0 && e.cov[2] >= 0.0));

    // An operator watches this subject live.
    let mut live = s
        .ws_query(&format!("/api/v1/ws/live?subjects={sid}"), &operator)
        .await;
    let snap = recv(&mut live).await;
    assert_eq!(snap["type"], json!("snapshot"));
    assert_eq!(snap["positions"], json!([]));

    // A gateway bound to the subject streams the held-out trial: single samples, then batches.
    let gateway = s.token("gateway", &[sid]).await;
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send_valid(&mut gw, &json!({"type": "open", "subject_id": sid, "initial_position": start, "initial_heading": trial.initial_heading})).await;
    let opened = recv(&mut gw).await;
    assert_eq!(opened["type"], json!("opened"), "{opened}");
    assert_eq!(opened["model_version"], json!(1));
    assert_eq!(opened["resumed"], json!(false));
    let stream_id = opened["stream_id"].as_str().unwrap().to_string();
    let half = n / 2;
    let mut got = Vec::new();
    for f in &trial.frames[..20] {
        let mut m = sample_json(f);
        m["type"] = json!("sample");
        send_valid(&mut gw, &m).await;
        got.extend(read_estimates(&mut gw, 1).await);
    }
    for chunk in trial.frames[20..half].chunks(7) {
        let batch: Vec<Value> = chunk.iter().map(sample_json).collect();
        send_valid(&mut gw, &json!({"type": "samples", "samples": batch})).await;
        got.extend(read_estimates(&mut gw, chunk.len()).await);
    }
    // The connection drops; the gateway reconnects with its stream id and resumes.
    drop(gw);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send_valid(&mut gw, &json!({"type": "resume", "stream_id": stream_id})).await;
    let resumed = recv(&mut gw).await;
    assert_eq!(resumed["type"], json!("opened"), "{resumed}");
    assert_eq!(resumed["resumed"], json!(true));
    assert_eq!(resumed["next_seq"].as_u64().unwrap() as usize, half);
    assert_estimate(&resumed["last"], &want[half - 1], half - 1);
    for chunk in trial.frames[half..].chunks(16) {
        let batch: Vec<Value> = chunk.iter().map(sample_json).collect();
        send_valid(&mut gw, &json!({"type": "samples", "samples": batch})).await;
        got.extend(read_estimates(&mut gw, chunk.len()).await);
    }
    assert_eq!(got.len(), n);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_estimate(g, w, i);
    }

    // The operator saw every estimate, in order, as it happened, and the dropped connection as
    // a stream-lost alert raised (disconnected) and cleared by the resumed stream.
    let mut alerts = Vec::new();
    for (i, w) in want.iter().enumerate() {
        let mut m = recv(&mut live).await;
        while m["type"] == json!("alert") {
            alerts.push(m);
            m = recv(&mut live).await;
        }
        assert_eq!(m["type"], json!("estimate"), "{m}");
        assert_eq!(m["subject_id"].as_i64().unwrap(), sid);
        assert_eq!(m["stream_id"].as_str().unwrap(), stream_id);
        assert_estimate(&m, w, i);
    }
    while alerts.len() < 2 {
        alerts.push(recv(&mut live).await);
    }
    let seen: Vec<_> = alerts
        .iter()
        .map(|a| {
            (
                a["event"].clone(),
                a["alert"]["kind"].clone(),
                a["alert"]["detail"]["reason"].clone(),
            )
        })
        .collect();
    assert_eq!(
        seen,
        [
            (json!("raised"), json!("stream_lost"), json!("disconnected")),
            (
                json!("cleared"),
                json!("stream_lost"),
                json!("disconnected")
            ),
        ],
        "{alerts:?}"
    );

    // A new subscription (all subjects) answers with a snapshot holding the latest position.
    send_valid(&mut live, &json!({"type": "subscribe", "subjects": null})).await;
    let snap = recv(&mut live).await;
    assert_eq!(snap["type"], json!("snapshot"), "{snap}");
    assert_eq!(snap["subjects"], Value::Null);
    assert_estimate(&snap["positions"][0], &want[n - 1], n - 1);

    // Latest position and the thinned track.
    let (st, pos) = s
        .get(&format!("/api/v1/subjects/{sid}/position"), &operator)
        .await;
    assert_eq!(st, 200, "{pos}");
    assert_estimate(&pos, &want[n - 1], n - 1);
    assert_eq!(pos["model_version"], json!(1));
    assert_eq!(pos["stream_id"].as_str().unwrap(), stream_id);
    let (_, all) = s.get("/api/v1/positions", &operator).await;
    assert_eq!(all.as_array().unwrap().len(), 1);
    let (st, track) = s
        .get(
            &format!("/api/v1/subjects/{sid}/track?max_points=10"),
            &operator,
        )
        .await;
    assert_eq!(st, 200, "{track}");
    assert_eq!(track["total"].as_u64().unwrap() as usize, n);
    let pts = track["points"].as_array().unwrap();
    assert_eq!(pts.len(), 10);
    let idx = posetrack::core::metrics::downsample_indices(n, 10);
    for (p, &i) in pts.iter().zip(&idx) {
        assert_estimate(p, &want[i], i);
    }
    let (t_from, t_to) = (want[10].t, want[30].t);
    let (_, part) = s
        .get(
            &format!("/api/v1/subjects/{sid}/track?from={t_from}&to={t_to}&max_points=1000"),
            &operator,
        )
        .await;
    assert_eq!(part["total"].as_u64().unwrap(), 21, "{part}");

    // Closing the stream stores everything and ends it for good.
    send_valid(&mut gw, &json!({"type": "close"})).await;
    let closed = recv(&mut gw).await;
    assert_eq!(closed["type"], json!("closed"));
    assert_eq!(closed["estimates"].as_u64().unwrap() as usize, n);
    assert_eq!(close_code(&mut gw).await.0, 1000);
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send_valid(&mut gw, &json!({"type": "resume", "stream_id": stream_id})).await;
    assert_eq!(close_code(&mut gw).await.0, 4410);

    // A second model version; activation chooses what live tracking uses.
    let job2 = train(
        &s,
        &analyst,
        sid,
        &json!({"session_ids": train_ids[..6], "clusters": 5}),
    )
    .await;
    assert_eq!(job2["model_version"], json!(2), "{job2}");
    let (_, models) = s
        .get(&format!("/api/v1/subjects/{sid}/models"), &operator)
        .await;
    let active: Vec<bool> = models
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["active"].as_bool().unwrap())
        .collect();
    assert_eq!(active, vec![false, true], "the newest is active by default");
    let (st, _) = s
        .post(
            &format!("/api/v1/subjects/{sid}/models/1/activate"),
            &analyst,
            &json!({}),
        )
        .await;
    assert_eq!(st, 200);
    let mut gw = s.ws_query("/api/v1/ws/gateway", &gateway).await;
    send_valid(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    assert_eq!(recv(&mut gw).await["model_version"], json!(1));

    // Deleting the subject needs force while it has models.
    let (st, _) = s
        .call(s.req(
            reqwest::Method::DELETE,
            &format!("/api/v1/subjects/{sid}"),
            &analyst,
        ))
        .await;
    assert_eq!(st, 409);
    drop(gw);
    drop(live);
    let (st, _) = s
        .call(s.req(
            reqwest::Method::DELETE,
            &format!("/api/v1/subjects/{sid}?force=true"),
            &analyst,
        ))
        .await;
    assert_eq!(st, 204);
    let (st, _) = s.get(&format!("/api/v1/subjects/{sid}"), &analyst).await;
    assert_eq!(st, 404);
    s.stop().await;
}

/// 401 without a valid token, 403 for the wrong role, `/healthz` open; WebSockets take the token
/// in the header or the query.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_and_roles_gate_every_route() {
    let mut s = TestServer::start("auth").await;
    let r = s.http.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let health: Value = r.json().await.unwrap();
    assert_eq!(health["journal_mode"], json!("wal"), "{health}");
    assert_eq!(health["foreign_keys"], json!(true), "{health}");
    let r = s.http.get(s.url("/api/v1/subjects")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], json!("unauthorized"));
    let (st, _) = s.get("/api/v1/subjects", "pt_not_a_token").await;
    assert_eq!(st, 401);
    let (st, e) = s.get("/api/v1/no/such/route", &s.admin).await;
    assert_eq!(st, 404);
    assert_eq!(e["error"]["code"], json!("not_found"), "{e}");
    // The token query parameter is for WebSockets only.
    let r = s
        .http
        .get(s.url(&format!("/api/v1/subjects?token={}", s.admin)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 401);

    let operator = s.token("operator", &[]).await;
    let (st, _) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "A"}))
        .await;
    assert_eq!(st, 201);
    let (st, e) = s
        .post("/api/v1/subjects", &operator, &json!({"name": "B"}))
        .await;
    assert_eq!(st, 403, "{e}");
    assert_eq!(e["error"]["code"], json!("forbidden"));
    let (st, _) = s.get("/api/v1/subjects", &operator).await;
    assert_eq!(st, 200);
    let gateway = s.token("gateway", &[1]).await;
    for path in [
        "/api/v1/subjects",
        "/api/v1/positions",
        "/api/v1/subjects/1/position",
    ] {
        let (st, _) = s.get(path, &gateway).await;
        assert_eq!(st, 403, "{path}");
    }
    let (st, _) = s
        .post("/api/v1/tokens", &operator, &json!({"role": "admin"}))
        .await;
    assert_eq!(st, 403);
    // A gateway token may not watch, an operator may not stream.
    let r = s
        .http
        .get(s.url(&format!("/api/v1/ws/live?token={gateway}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = s.http.get(s.url("/api/v1/ws/live")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let mut live = s.ws_query("/api/v1/ws/live", &operator).await;
    assert_eq!(recv(&mut live).await["type"], json!("snapshot"));
    // The gateway may not stream for a subject it is not bound to.
    let (st, _) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "C"}))
        .await;
    assert_eq!(st, 201);
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send(&mut gw, &json!({"type": "open", "subject_id": 2})).await;
    assert_eq!(close_code(&mut gw).await.0, 4403);
    // Subject 1 has no model yet.
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send(&mut gw, &json!({"type": "open", "subject_id": 1})).await;
    assert_eq!(close_code(&mut gw).await.0, 4409);
    // Anything but open/resume first is a protocol violation.
    let mut gw = s.ws("/api/v1/ws/gateway", &gateway).await;
    send(
        &mut gw,
        &json!({"type": "sample", "t": 0.0, "orientations": []}),
    )
    .await;
    assert_eq!(close_code(&mut gw).await.0, 4400);
    s.stop().await;
}

/// Uploads are validated first and stored all or nothing; errors name the field and the frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_name_the_field_and_frame_and_store_nothing() {
    let mut s = TestServer::start("upload").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let path = format!("/api/v1/subjects/{sid}/sessions");
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let good = load_session(&data_file(&format!("{S16}/16_12.bvh")), &opts).unwrap();

    // Time going backwards at frame 5, as JSON.
    let mut bad = good.clone();
    bad.frames[5].t = bad.frames[4].t;
    let text = posetrack::formats::json::session_to_json(&bad);
    let (st, e) = s
        .call(
            s.req(reqwest::Method::POST, &path, &s.admin)
                .header("Content-Type", "application/json")
                .body(text),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["code"], json!("invalid"));
    assert_eq!(e["error"]["details"]["frame_index"], json!(5), "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("frames[5].t"), "{e}");

    // A CSV with a non-number in frame 2.
    let mut csv = posetrack::formats::csv::session_to_csv(&good).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    // Metadata lines start with '#', then the header row, then one row per frame.
    let header_row = lines.iter().position(|l| !l.starts_with('#')).unwrap();
    let mut changed: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    let row = header_row + 1 + 2;
    let mut cells: Vec<String> = changed[row].split(',').map(str::to_string).collect();
    cells[0] = "oops".into();
    changed[row] = cells.join(",");
    csv = changed.join("\n") + "\n";
    let (st, e) = s
        .call(
            s.req(reqwest::Method::POST, &path, &s.admin)
                .header("Content-Type", "text/csv")
                .body(csv),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["details"]["frame_index"], json!(2), "{e}");

    // A multipart batch with one broken BVH stores nothing.
    let form = reqwest::multipart::Form::new()
        .part(
            "file",
            reqwest::multipart::Part::bytes(
                std::fs::read(data_file(&format!("{S16}/16_12.bvh"))).unwrap(),
            )
            .file_name("16_12.bvh"),
        )
        .part(
            "file",
            reqwest::multipart::Part::bytes(b"HIERARCHY\nROOT Hips\n{\n".to_vec())
                .file_name("broken.bvh"),
        );
    let (st, e) = s
        .call(
            s.req(reqwest::Method::POST, &path, &s.admin)
                .multipart(form),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["details"]["file"], json!("broken.bvh"), "{e}");
    // An unknown device segment names the devices field.
    let form = reqwest::multipart::Form::new()
        .text("devices", "pelvis,nose")
        .part(
            "file",
            reqwest::multipart::Part::bytes(
                std::fs::read(data_file(&format!("{S16}/16_12.bvh"))).unwrap(),
            )
            .file_name("16_12.bvh"),
        );
    let (st, e) = s
        .call(
            s.req(reqwest::Method::POST, &path, &s.admin)
                .multipart(form),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("devices"), "{e}");
    let (_, list) = s.get(&path, &s.admin).await;
    assert_eq!(list, json!([]), "nothing stored");

    // ASF + AMC with options; the session equals the engine's import of the same files.
    let dir = data_dir().join("cmu/subject16_original");
    let form = reqwest::multipart::Form::new()
        .text("noise", "ideal")
        .part(
            "asf",
            reqwest::multipart::Part::bytes(std::fs::read(dir.join("16.asf")).unwrap())
                .file_name("16.asf"),
        )
        .part(
            "amc",
            reqwest::multipart::Part::bytes(std::fs::read(dir.join("16_15.amc")).unwrap())
                .file_name("16_15.amc"),
        );
    let (st, v) = s
        .call(
            s.req(reqwest::Method::POST, &path, &s.admin)
                .multipart(form),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["sessions"][0]["id"].as_i64().unwrap();
    assert_eq!(v["sessions"][0]["source"], json!("asf_amc"));
    let engine = load_session(&dir.join("16_15.amc"), &LoadOptions::default()).unwrap();
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("{path}/{id}/frames"),
            &s.admin,
        )
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.text().await.unwrap(),
        posetrack::formats::json::session_to_json(&engine)
    );

    // Wrong content type, bad subject fields.
    let (st, e) = s
        .call(
            s.req(reqwest::Method::POST, &path, &s.admin)
                .header("Content-Type", "application/xml")
                .body("<x/>"),
        )
        .await;
    assert_eq!(st, 415, "{e}");
    let (st, e) = s.post("/api/v1/subjects", &s.admin, &json!({"name": "X", "segment_lengths": {"hip_width": 0.2, "thigh": -1.0, "shank": 0.4, "foot": 0.1}})).await;
    assert_eq!(st, 400, "{e}");
    assert!(
        e["error"]["details"]["field"]
            .as_str()
            .unwrap()
            .starts_with("segment_lengths"),
        "{e}"
    );
    let (st, e) = s
        .post(
            "/api/v1/subjects",
            &s.admin,
            &json!({"name": "X", "colour": "red"}),
        )
        .await;
    assert_eq!(st, 400);
    assert_eq!(e["error"]["details"]["field"], json!("colour"), "{e}");
    let (st, e) = s
        .post(
            &format!("/api/v1/subjects/{sid}/models"),
            &s.admin,
            &json!({"session_ids": [id], "latent_dim": 0}),
        )
        .await;
    assert_eq!(st, 400);
    assert_eq!(e["error"]["details"]["field"], json!("latent_dim"), "{e}");
    let (st, e) = s
        .post(
            &format!("/api/v1/subjects/{sid}/models"),
            &s.admin,
            &json!({"session_ids": [id, 999]}),
        )
        .await;
    assert_eq!(st, 404, "{e}");
    assert_eq!(
        e["error"]["details"]["field"],
        json!("session_ids[1]"),
        "{e}"
    );
    s.stop().await;
}

/// Malformed samples get an error and the stream goes on; estimates and streams survive a
/// restart of the service, and a stream resumes from its last stored estimate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_survive_bad_samples_and_a_restart() {
    let mut s = TestServer::start("restart").await;
    let (sid, _) = trained_subject(&s, &["16_11", "16_13", "16_15"]).await;
    let trial = load_session(
        &data_file(&format!("{S16}/16_12.bvh")),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();

    let mut gw = s.ws("/api/v1/ws/gateway", &s.admin).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    let opened = recv(&mut gw).await;
    let stream_id = opened["stream_id"].as_str().unwrap().to_string();
    assert_eq!(opened["devices"].as_array().unwrap().len(), 7);
    let batch: Vec<Value> = trial.frames[..10].iter().map(sample_json).collect();
    send(&mut gw, &json!({"type": "samples", "samples": batch})).await;
    assert_eq!(read_estimates(&mut gw, 10).await.len(), 10);
    // A sample with 6 orientations, one with time going back, one missing t, and not JSON.
    let mut short = sample_json(&trial.frames[10]);
    short["orientations"].as_array_mut().unwrap().pop();
    let back = sample_json(&trial.frames[3]);
    let no_t = json!({"orientations": []});
    send(
        &mut gw,
        &json!({"type": "samples", "samples": [short, back, no_t, sample_json(&trial.frames[10])]}),
    )
    .await;
    let mut errors = Vec::new();
    loop {
        let m = recv(&mut gw).await;
        if m["type"] == json!("error") {
            errors.push(m);
            continue;
        }
        assert_eq!(m["type"], json!("estimates"), "{m}");
        assert_eq!(m["estimates"].as_array().unwrap().len(), 1);
        break;
    }
    assert_eq!(errors.len(), 3, "{errors:?}");
    assert_eq!(errors[0]["field"], json!("orientations"));
    assert_eq!(errors[0]["sample_index"], json!(0));
    assert_eq!(errors[1]["field"], json!("t"));
    assert_eq!(errors[2]["field"], json!("t"));
    assert_eq!(errors[2]["sample_index"], json!(2));
    send_raw(&mut gw, "{not json").await;
    assert_eq!(recv(&mut gw).await["code"], json!("bad_message"));
    let mut one = sample_json(&trial.frames[11]);
    one["type"] = json!("sample");
    send(&mut gw, &one).await;
    let last = recv(&mut gw).await;
    assert_eq!(last["seq"], json!(11));

    // The service stops (the gateway is told to go away) and starts again on the same file.
    s.stop().await;
    assert_eq!(close_code(&mut gw).await.0, 1001);
    let db = s.db.clone();
    let s2 = TestServer::start_on(db).await;
    assert!(s2.admin.is_empty(), "no second admin token");
    let admin = s.admin.clone();
    let (st, pos) = s2
        .get(&format!("/api/v1/subjects/{sid}/position"), &admin)
        .await;
    assert_eq!(st, 200, "{pos}");
    assert_eq!(pos["seq"], json!(11));
    assert_eq!(pos["x"], last["x"]);
    // The latest position after a restart is the stored block's: its uncertainty is what the
    // gateway was answered.
    for k in ["sigma_m", "cov", "novelty", "novel"] {
        assert_eq!(pos[k], last[k], "{k} after a restart");
    }
    assert!(pos["sigma_m"].as_f64().unwrap() > 0.0, "{pos}");
    let mut gw = s2.ws("/api/v1/ws/gateway", &admin).await;
    send(&mut gw, &json!({"type": "resume", "stream_id": stream_id})).await;
    let r = recv(&mut gw).await;
    assert_eq!(r["resumed"], json!(true), "{r}");
    assert_eq!(r["next_seq"], json!(12));
    assert_eq!(
        r["durable_seq"],
        json!(11),
        "a graceful stop stores everything"
    );
    // After a restart the stream continues from its checkpoint exactly as if never cut: the
    // estimate equals an uninterrupted tracker's on the same samples.
    let mut m = sample_json(&trial.frames[12]);
    m["type"] = json!("sample");
    send(&mut gw, &m).await;
    let e = recv(&mut gw).await;
    assert_eq!(e["seq"], json!(12));
    let body = s2
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sid}/models/1/download"),
            &admin,
        )
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let model = TranslationModel::from_json(&body).unwrap();
    let mut t = Tracker::new(&model, TrackerConfig::at(&model, [0.0; 3])).unwrap();
    let want: Vec<Estimate> = trial.frames[..13]
        .iter()
        .map(|f| {
            t.step(&Sample {
                t: f.t,
                orientations: &f.orientations,
                heading: f.heading,
            })
            .unwrap()
        })
        .collect();
    assert_estimate(&e, &want[12], 12);
    // The restored tracker went on from the checkpoint's covariance: sigma grew past the last
    // answer before the restart.
    assert!(
        e["sigma_m"].as_f64().unwrap() > last["sigma_m"].as_f64().unwrap(),
        "{e} after {last}"
    );
    // The history after the restart, from the stored blocks (written before and after it):
    // every estimate with the engine's uncertainty.
    let (_, track) = s2
        .get(&format!("/api/v1/subjects/{sid}/track"), &admin)
        .await;
    assert_eq!(track["total"], json!(13));
    for (i, p) in track["points"].as_array().unwrap().iter().enumerate() {
        assert_estimate(p, &want[i], i);
    }
    let mut s2 = s2;
    s2.stop().await;
}

/// Training over HTTP takes `method`: an unknown one is a 400 naming the field; `contact` and
/// `hybrid` need a device on every lower-body segment and segment lengths in every training
/// session, else a 422 naming the session and what it lacks (before any job is queued); the
/// model list and detail show each version's method.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_methods_are_chosen_at_training_and_shown_with_each_version() {
    let mut s = TestServer::start("methods").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let files: Vec<_> = ["16_11", "16_13"]
        .iter()
        .map(|n| data_file(&format!("{S16}/{n}.bvh")))
        .collect();
    let full = upload_bvh(&s, &s.admin, sid, &files).await;
    // The same trial with the feet left out of the virtual sensors.
    let form = reqwest::multipart::Form::new()
        .text("noise", "mems")
        .text("seed", "0")
        .text("devices", "pelvis,lfemur,rfemur,ltibia,rtibia")
        .part(
            "file",
            reqwest::multipart::Part::bytes(std::fs::read(&files[0]).unwrap())
                .file_name("16_11.bvh"),
        );
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::POST,
                &format!("/api/v1/subjects/{sid}/sessions"),
                &s.admin,
            )
            .multipart(form),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let no_feet = v["sessions"][0]["id"].as_i64().unwrap();
    // And one with every device but no segment lengths and no optical positions (to fit the
    // lengths from), as JSON; and one without lengths but with positions.
    let mut bare = load_session(&files[1], &LoadOptions::with_noise(NoisePreset::Mems, 0)).unwrap();
    assert!(
        bare.segment_lengths.is_some(),
        "BVH sessions carry the skeleton's lengths"
    );
    bare.segment_lengths = None;
    let mut optical = bare.clone();
    optical.name = "16_13 with positions".into();
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::POST,
                &format!("/api/v1/subjects/{sid}/sessions"),
                &s.admin,
            )
            .header("Content-Type", "application/json")
            .body(posetrack::formats::json::session_to_json(&optical)),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let fit_lengths = v["sessions"][0]["id"].as_i64().unwrap();
    for f in &mut bare.frames {
        f.position = None;
    }
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::POST,
                &format!("/api/v1/subjects/{sid}/sessions"),
                &s.admin,
            )
            .header("Content-Type", "application/json")
            .body(posetrack::formats::json::session_to_json(&bare)),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let no_lengths = v["sessions"][0]["id"].as_i64().unwrap();
    let models = format!("/api/v1/subjects/{sid}/models");

    let (st, e) = s
        .post(
            &models,
            &s.admin,
            &json!({"session_ids": full, "method": "walking"}),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("method"), "{e}");
    assert!(
        e["error"]["message"].as_str().unwrap().contains("walking"),
        "{e}"
    );

    for method in ["contact", "hybrid"] {
        let (st, e) = s
            .post(
                &models,
                &s.admin,
                &json!({"session_ids": [full[0], no_feet], "method": method}),
            )
            .await;
        assert_eq!(st, 422, "{e}");
        let d = &e["error"]["details"];
        assert_eq!(d["field"], json!("session_ids[1]"), "{e}");
        assert_eq!(d["missing_segments"], json!(["lfoot", "rfoot"]), "{e}");
        assert_eq!(d["missing_segment_lengths"], json!(false), "{e}");
        let m = e["error"]["message"].as_str().unwrap();
        assert!(m.contains(method) && m.contains("lfoot, rfoot"), "{m}");
    }
    let (st, e) = s
        .post(
            &models,
            &s.admin,
            &json!({"session_ids": [no_lengths], "method": "contact"}),
        )
        .await;
    assert_eq!(st, 422, "{e}");
    assert_eq!(
        e["error"]["details"]["field"],
        json!("session_ids[0]"),
        "{e}"
    );
    assert_eq!(e["error"]["details"]["missing_segments"], json!([]), "{e}");
    assert_eq!(
        e["error"]["details"]["missing_segment_lengths"],
        json!(true),
        "{e}"
    );
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("optical positions to fit segment lengths"),
        "{e}"
    );
    // The session ids are checked as for any training first.
    let (st, e) = s
        .post(
            &models,
            &s.admin,
            &json!({"session_ids": [full[0], 999_999], "method": "hybrid"}),
        )
        .await;
    assert_eq!(st, 404, "{e}");
    assert_eq!(
        e["error"]["details"]["field"],
        json!("session_ids[1]"),
        "{e}"
    );
    // Nothing was queued by the refusals.
    let (_, listed) = s.get(&models, &s.admin).await;
    assert_eq!(listed, json!([]));
    let (_, jobs_none) = s.get("/api/v1/jobs/1", &s.admin).await;
    assert_eq!(
        jobs_none["error"]["code"],
        json!("not_found"),
        "{jobs_none}"
    );

    // Without lengths but with optical positions, the engine fits them.
    let job = train(
        &s,
        &s.admin,
        sid,
        &json!({"session_ids": [fit_lengths], "method": "contact", "clusters": 5}),
    )
    .await;
    assert_eq!(job["status"], json!("done"), "{job}");
    // The subject's lengths fill in for the session's, as in training.
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::PATCH,
                &format!("/api/v1/subjects/{sid}"),
                &s.admin,
            )
            .json(&json!({"segment_lengths": {"hip_width": 0.2, "thigh": 0.45, "shank": 0.42, "foot": 0.15}})),
        )
        .await;
    assert_eq!(st, 200, "{v}");
    let (st, job) = s
        .post(
            &models,
            &s.admin,
            &json!({"session_ids": [no_lengths], "method": "contact", "clusters": 5}),
        )
        .await;
    assert_eq!(st, 202, "{job}");
    assert_eq!(
        job["request"]["params"]["method"],
        json!("contact"),
        "{job}"
    );
    // What the engine itself refuses is the job's error: every training session needs its
    // optical positions, whatever the method.
    let job = common::server::wait_for_job(&s, &s.admin, job["id"].as_i64().unwrap()).await;
    assert_eq!(job["status"], json!("failed"), "{job}");
    assert!(
        job["error"].as_str().unwrap().contains("optical position"),
        "{job}"
    );

    let job = train(
        &s,
        &s.admin,
        sid,
        &json!({"session_ids": full, "method": "hybrid", "clusters": 5}),
    )
    .await;
    assert_eq!(job["status"], json!("done"), "{job}");
    let job = train(
        &s,
        &s.admin,
        sid,
        &json!({"session_ids": full, "clusters": 5}),
    )
    .await;
    assert_eq!(job["status"], json!("done"), "{job}");
    let (_, listed) = s.get(&models, &s.admin).await;
    let methods: Vec<&str> = listed
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods, ["contact", "hybrid", "manifold"], "{listed}");
    let (_, v2) = s.get(&format!("{models}/2"), &s.admin).await;
    assert_eq!(v2["method"], json!("hybrid"), "{v2}");
    assert_eq!(v2["params"]["method"], json!("hybrid"), "{v2}");
    // The paper's method is left out of the stored parameters (models from before read back
    // unchanged) and shown as manifold.
    let (_, v3) = s.get(&format!("{models}/3"), &s.admin).await;
    assert_eq!(v3["method"], json!("manifold"), "{v3}");
    assert!(v3["params"].get("method").is_none(), "{v3}");
    // The downloaded model says so too.
    let body = s
        .req(
            reqwest::Method::GET,
            &format!("{models}/2/download"),
            &s.admin,
        )
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let m = TranslationModel::from_json(&body).unwrap();
    assert_eq!(m.params.method, posetrack::core::model::Method::Hybrid);
    s.stop().await;
}

/// An operator that does not read while a gateway streams fast falls behind; the gateway is
/// never held up, and the operator skips ahead, told how many estimates it missed: what it
/// received plus what it missed is everything, and it ends on the newest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_operator_skips_ahead_and_is_told_how_many_it_missed() {
    let mut s = TestServer::start("lag").await;
    let (sid, files) = trained_subject(&s, &["16_11", "16_13"]).await;
    let trial = load_session(&files[0], &LoadOptions::with_noise(NoisePreset::Mems, 0)).unwrap();

    let mut live = s.ws_small_buffer("/api/v1/ws/live", &s.admin).await;
    assert_eq!(recv(&mut live).await["type"], json!("snapshot"));
    let mut gw = s.ws("/api/v1/ws/gateway", &s.admin).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    recv(&mut gw).await;
    // 60,000 samples (the trial over and over, time running on) in batches of 1,000, while the
    // operator reads nothing.
    let (total, per_batch) = (60_000usize, 1000usize);
    let dur = trial.frames.last().unwrap().t - trial.frames[0].t + 1.0 / 30.0;
    let mut k = 0usize;
    while k < total {
        let batch: Vec<Value> = (k..k + per_batch)
            .map(|i| {
                let f = &trial.frames[i % trial.frames.len()];
                let mut v = sample_json(f);
                v["t"] = json!(f.t + (i / trial.frames.len()) as f64 * dur);
                v
            })
            .collect();
        send(&mut gw, &json!({"type": "samples", "samples": batch})).await;
        assert_eq!(read_estimates(&mut gw, per_batch).await.len(), per_batch);
        k += per_batch;
    }
    let (mut received, mut missed, mut lags) = (0usize, 0usize, 0usize);
    loop {
        let m = recv(&mut live).await;
        match m["type"].as_str().unwrap() {
            "estimate" => {
                received += 1;
                if m["seq"].as_u64().unwrap() as usize == total - 1 {
                    break;
                }
            }
            "lagged" => {
                lags += 1;
                missed += m["missed"].as_u64().unwrap() as usize;
            }
            other => panic!("unexpected {other}"),
        }
    }
    assert!(lags >= 1, "the operator fell behind ({received} received)");
    assert!(missed > 0);
    assert_eq!(
        received + missed,
        total,
        "received {received} + missed {missed}"
    );
    s.stop().await;
}

/// The binary: `posetrack serve` creates the database, prints an admin token on the first start
/// only, answers with it, and exits cleanly on SIGTERM.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_prints_one_admin_token_and_stops_on_sigterm() {
    use tokio::io::AsyncBufReadExt;
    let db = common::server::fresh_db("sigterm").await;
    for first in [true, false] {
        let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_posetrack"))
            .arg("serve")
            .arg("--db")
            .arg(&db)
            .args(["--bind", "127.0.0.1:0"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .unwrap();
        let mut lines = tokio::io::BufReader::new(child.stdout.take().unwrap()).lines();
        let (mut token, mut addr) = (None, None);
        while let Some(l) = tokio::time::timeout(Duration::from_secs(30), lines.next_line())
            .await
            .unwrap()
            .unwrap()
        {
            if l.starts_with("pt_") {
                token = Some(l.clone());
            }
            if let Some(a) = l.strip_prefix("posetrack listening on ") {
                addr = Some(a.to_string());
                break;
            }
        }
        let addr = addr.expect("the listening line");
        assert!(!common::server::db_is_empty(&db).await);
        if first {
            let token = token.expect("an admin token on the first start");
            let r = reqwest::Client::new()
                .get(format!("{addr}/api/v1/subjects"))
                .bearer_auth(&token)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 200);
        } else {
            assert!(token.is_none(), "no second admin token");
        }
        let pid = child.id().unwrap().to_string();
        assert!(
            std::process::Command::new("kill")
                .args(["-TERM", &pid])
                .status()
                .unwrap()
                .success()
        );
        let status = tokio::time::timeout(Duration::from_secs(30), child.wait())
            .await
            .expect("exits after SIGTERM")
            .unwrap();
        assert!(status.success(), "{status:?}");
    }
}

/// Uploads, training jobs and evaluations at the same time on one database: every one succeeds
/// (write transactions take the lock up front instead of failing with "database is locked").
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_uploads_and_training_all_succeed() {
    let s = TestServer::start("concurrent").await;
    let (sid, files) = trained_subject(&s, &["16_11", "16_13"]).await;
    let s = std::sync::Arc::new(s);
    let mut tasks = Vec::new();
    for k in 0..6 {
        let s = s.clone();
        let files = files.clone();
        tasks.push(tokio::spawn(async move {
            if k % 2 == 0 {
                let ids = upload_bvh(&s, &s.admin, sid, &files).await;
                let job = train(&s, &s.admin, sid, &json!({"session_ids": ids})).await;
                assert_eq!(job["status"], json!("done"), "{job}");
            } else {
                for _ in 0..3 {
                    upload_bvh(&s, &s.admin, sid, &files).await;
                    let (st, e) = s
                        .post(
                            "/api/v1/evaluations",
                            &s.admin,
                            &json!({"subject_id": sid, "session_ids": [1]}),
                        )
                        .await;
                    assert_eq!(st, 201, "{e}");
                }
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    let (_, models) = s
        .get(&format!("/api/v1/subjects/{sid}/models"), &s.admin)
        .await;
    let versions: Vec<i64> = models
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["version"].as_i64().unwrap())
        .collect();
    assert_eq!(versions, vec![1, 2, 3, 4], "versions are consecutive");
    let mut s = std::sync::Arc::try_unwrap(s).ok().expect("tasks done");
    s.stop().await;
}

async fn send_raw(ws: &mut Ws, t: &str) {
    use futures_util::SinkExt;
    ws.send(tokio_tungstenite::tungstenite::Message::Text(
        t.to_string().into(),
    ))
    .await
    .unwrap();
}

/// The committed OpenAPI document is the one the code generates, and the server serves it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_committed_openapi_document_is_current() {
    let generated = posetrack::http::openapi_json();
    let committed =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json"))
            .expect("openapi/openapi.json is committed");
    assert!(
        committed == generated,
        "openapi/openapi.json is out of date: run `cargo run -- openapi > openapi/openapi.json`"
    );
    let mut s = TestServer::start("openapi").await;
    let served: Value = s
        .http
        .get(s.url("/api/v1/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(served, serde_json::from_str::<Value>(&generated).unwrap());
    for p in [
        "/api/v1/subjects/{id}/sessions",
        "/api/v1/jobs/{id}",
        "/api/v1/evaluations",
        "/api/v1/subjects/{id}/track",
        "/api/v1/ws/gateway",
    ] {
        assert!(served["paths"].get(p).is_some(), "{p} documented");
    }
    let docs = s.http.get(s.url("/docs/")).send().await.unwrap();
    assert_eq!(docs.status().as_u16(), 200);
    let html = docs.text().await.unwrap();
    assert!(html.contains("swagger"), "the Swagger UI page");
    assert!(
        !html.contains("https://"),
        "the docs page loads nothing from the internet"
    );
    let index = s
        .http
        .get(s.url("/"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(index.contains("posetrack"));
    s.stop().await;
}

/// The message schema's checker accepts the documented shapes and rejects others, so the checks
/// on every received message (in `recv`) can fail.
#[test]
fn the_websocket_schema_rejects_what_it_does_not_describe() {
    use common::schema::check_message;
    let est = json!({"type": "estimate", "seq": 3, "t": 0.1, "x": 1.0, "y": 2.0, "z": 0.9,
                     "heading": 0.5, "cluster": 7, "gap": false, "sigma_m": 0.3,
                     "cov": [0.05, 0.001, 0.04], "novelty": 0.8, "novel": false, "durable_seq": 2});
    assert!(check_message("service_to_gateway", &est).is_ok());
    // The uncertainty: every field required, cov three numbers, sigma and novelty not negative.
    for k in ["sigma_m", "cov", "novelty", "novel"] {
        let mut without = est.clone();
        without.as_object_mut().unwrap().remove(k);
        assert!(
            check_message("service_to_gateway", &without).is_err(),
            "{k}"
        );
    }
    for (k, v) in [
        ("cov", json!([0.05, 0.04])),
        ("cov", json!([0.05, 0.0, 0.04, 0.0])),
        ("sigma_m", json!(-0.1)),
        ("novelty", json!(-1)),
        ("novel", json!(1)),
    ] {
        let mut bad = est.clone();
        bad[k] = v;
        assert!(
            check_message("service_to_gateway", &bad).is_err(),
            "{k}: {bad}"
        );
    }
    let mut missing = est.clone();
    missing.as_object_mut().unwrap().remove("gap");
    assert!(check_message("service_to_gateway", &missing).is_err());
    let mut extra = est.clone();
    extra["speed"] = json!(1.0);
    assert!(check_message("service_to_gateway", &extra).is_err());
    let mut wrong = est.clone();
    wrong["cluster"] = json!("seven");
    assert!(check_message("service_to_gateway", &wrong).is_err());
    let sample = json!({"type": "sample", "t": 0.0, "orientations": [{"quat": [1.0, 0.0, 0.0, 0.0]}, {"euler": [0.1, 0.2, 0.3]}]});
    assert!(check_message("gateway_to_service", &sample).is_ok());
    let short_quat =
        json!({"type": "sample", "t": 0.0, "orientations": [{"quat": [1.0, 0.0, 0.0]}]});
    assert!(check_message("gateway_to_service", &short_quat).is_err());
    assert!(check_message("gateway_to_service", &json!({"type": "jump"})).is_err());
    assert!(
        check_message(
            "service_to_operator",
            &json!({"type": "lagged", "missed": 12})
        )
        .is_ok()
    );
}
