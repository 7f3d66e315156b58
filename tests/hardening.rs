//! Hardening: each test reproduces one finding of the hardening issue against a real server
//! (HTTP and WebSockets on port 0, a fresh database each) and checks the fix: no input kills the
//! service, nothing acknowledged is lost, every error is the API's own JSON.

mod common;

use common::process::{sample_json, spawn_server, ws_to};
use common::server::{METRICS_TOKEN, TestServer, close_code, recv, send, train, upload_bvh};
use common::{data_dir, data_file};
use futures_util::SinkExt;
use posetrack::core::sensors::NoisePreset;
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

const S16: &str = "cmu/subject16_snu_retargeted_30fps";

async fn subject(s: &TestServer, name: &str) -> i64 {
    let (st, v) = s
        .post("/api/v1/subjects", &s.admin, &json!({ "name": name }))
        .await;
    assert_eq!(st, 201, "{v}");
    v["id"].as_i64().unwrap()
}

/// A subject with the given S16 trials uploaded (mems, seed 0) and a model trained on them.
async fn trained_subject(s: &TestServer, trials: &[&str]) -> i64 {
    let sid = subject(s, "S").await;
    let files: Vec<_> = trials
        .iter()
        .map(|n| data_file(&format!("{S16}/{n}.bvh")))
        .collect();
    let ids = upload_bvh(s, &s.admin, sid, &files).await;
    let job = train(s, &s.admin, sid, &json!({"session_ids": ids})).await;
    assert_eq!(job["status"], json!("done"), "{job}");
    sid
}

/// An S16 trial through `mems` virtual sensors, seed 0 (as the uploads make it).
fn mems_trial(name: &str) -> posetrack::core::session::CaptureSession {
    load_session(
        &data_file(&format!("{S16}/{name}.bvh")),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap()
}

/// Uploads one file as a multipart `file` part; returns (status, body).
async fn upload_file(s: &TestServer, sid: i64, name: &str, bytes: Vec<u8>) -> (u16, Value) {
    let form = reqwest::multipart::Form::new().part(
        "file",
        reqwest::multipart::Part::bytes(bytes).file_name(name.to_string()),
    );
    s.call(
        s.req(
            reqwest::Method::POST,
            &format!("/api/v1/subjects/{sid}/sessions"),
            &s.admin,
        )
        .multipart(form),
    )
    .await
}

fn bvh_with_frames(frames: &str) -> String {
    format!(
        "HIERARCHY\nROOT Hips\n{{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition \
         Zrotation Xrotation Yrotation\n  End Site\n  {{\n    OFFSET 0 10 0\n  }}\n}}\nMOTION\n\
         Frames: {frames}\nFrame Time: 0.01\n0 0 0 0 0 0\n0 0 0 0 0 0\n"
    )
}

async fn healthy(s: &TestServer) {
    let (st, h) = s.get("/healthz", "").await;
    assert_eq!(st, 200, "{h}");
}

// ----- 1. One upload kills the process -----

/// A header count never sizes an allocation: `Frames: 1000000000000` made the parser reserve
/// 24 TB (the process aborted), `Frames: 18446744073709551615` panicked.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_frame_count_in_a_bvh_header_is_an_error_not_an_abort() {
    let mut s = TestServer::start("huge-frames").await;
    let sid = subject(&s, "S").await;
    for frames in [
        "1000000000000",
        "18446744073709551615",
        "99999999999999999999999",
    ] {
        let (st, e) = upload_file(&s, sid, "huge.bvh", bvh_with_frames(frames).into_bytes()).await;
        assert_eq!(st, 400, "Frames: {frames}: {e}");
        assert_eq!(e["error"]["details"]["file"], json!("huge.bvh"), "{e}");
        assert!(e["error"]["details"]["line"].is_u64(), "{e}");
        healthy(&s).await;
    }
    let (_, list) = s
        .get(&format!("/api/v1/subjects/{sid}/sessions"), &s.admin)
        .await;
    assert_eq!(list, json!([]), "nothing stored");
    s.stop().await;
}

/// A panic in a request handler is the API's 500 with an incident id, and the server goes on.
#[tokio::test]
async fn a_panic_in_a_handler_is_a_500_and_the_server_goes_on() {
    use axum::routing::get;
    let app = axum::Router::new()
        .route(
            "/boom",
            get(|| async {
                if std::hint::black_box(true) {
                    panic!("deliberate");
                }
                "never"
            }),
        )
        .route("/ok", get(|| async { "ok" }))
        .layer(axum::middleware::from_fn(
            posetrack::http::middleware::catch_panics,
        ));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await });
    let c = reqwest::Client::new();
    let r = c.get(format!("http://{addr}/boom")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 500);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], json!("internal"));
    assert!(v["error"]["details"]["incident"].is_string(), "{v}");
    assert!(
        !v.to_string().contains("deliberate"),
        "the cause stays in the log"
    );
    let r = c.get(format!("http://{addr}/ok")).send().await.unwrap();
    assert_eq!(r.text().await.unwrap(), "ok");
}

// ----- 2. Non-finite numbers -----

/// `1e308` in a position overflowed the distance to infinity; it is refused at the edge with
/// the field named.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_position_whose_arithmetic_overflows_is_refused_naming_the_field() {
    let mut s = TestServer::start("overflow").await;
    let sid = subject(&s, "S").await;
    let trial = mems_trial("16_11");
    let mut v: Value =
        serde_json::from_str(&posetrack::formats::json::session_to_json(&trial)).unwrap();
    v["frames"][0]["position"][0] = json!(1e308);
    let (st, e) = s
        .post(&format!("/api/v1/subjects/{sid}/sessions"), &s.admin, &v)
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(
        e["error"]["details"]["field"],
        json!("frames[0].position[0]"),
        "{e}"
    );
    assert_eq!(e["error"]["details"]["frame_index"], json!(0), "{e}");
    s.stop().await;
}

/// A stored model with a non-finite number (one stored before the fix, or by a bug) is never
/// tracked with: activating it is a 409, a gateway `open` closes with 4409, an evaluation is a
/// 409 naming the version; never a 500 or a 1011.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stored_model_with_a_non_finite_number_is_never_used() {
    let mut s = TestServer::start("broken-model").await;
    let sid = trained_subject(&s, &["16_11", "16_13"]).await;
    let body = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sid}/models/1/download"),
            &s.admin,
        )
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let mut m: Value = serde_json::from_str(&body).unwrap();
    m["clusters"][0]["weights"][0] = Value::Null;
    // Written behind the service's back, as a model stored by an older version would be.
    let store = posetrack::storage::Store::open(&s.db).await.unwrap();
    store
        .insert_model(sid, &json!({}), &json!({}), "x", &m.to_string(), &[1], None)
        .await
        .unwrap();
    store.close().await;
    let (st, e) = s
        .post(
            &format!("/api/v1/subjects/{sid}/models/2/activate"),
            &s.admin,
            &json!({}),
        )
        .await;
    assert_eq!(st, 409, "{e}");
    let mut gw = s.ws("/api/v1/ws/gateway", &s.admin).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    assert_eq!(close_code(&mut gw).await.0, 4409);
    let (st, e) = s
        .post(
            "/api/v1/evaluations",
            &s.admin,
            &json!({"subject_id": sid, "model_version": 2, "session_ids": [1]}),
        )
        .await;
    assert_eq!(st, 409, "{e}");
    s.stop().await;
}

// ----- 4. Uploads off the runtime -----

/// A big BVH: a real trial's frames repeated to about `mb` megabytes.
fn big_bvh(mb: usize) -> Vec<u8> {
    let text = std::fs::read_to_string(data_file(&format!("{S16}/16_15.bvh"))).unwrap();
    let (head, motion) = text.split_once("MOTION").unwrap();
    let mut lines = motion.lines().filter(|l| !l.trim().is_empty());
    lines.next(); // Frames:
    let frame_time = lines.next().unwrap().to_string();
    let frames: Vec<&str> = lines.collect();
    let mut body = String::new();
    let mut n = 0;
    while body.len() < mb << 20 {
        for f in &frames {
            body.push_str(f);
            body.push('\n');
            n += 1;
        }
    }
    format!("{head}MOTION\nFrames: {n}\n{frame_time}\n{body}").into_bytes()
}

/// Parsing runs off the async runtime: on a single-threaded runtime, `/healthz` is answered
/// while a 40 MB BVH is being parsed (it waited for the parse when parsing ran on the runtime).
#[tokio::test(flavor = "current_thread")]
async fn health_is_answered_while_a_big_upload_is_parsed() {
    let s = TestServer::start("upload-runtime").await;
    let sid = subject(&s, "S").await;
    let bytes = big_bvh(40);
    let s = std::sync::Arc::new(s);
    let up = {
        let s = s.clone();
        tokio::spawn(async move {
            let r = upload_file(&s, sid, "big.bvh", bytes).await;
            (r, std::time::Instant::now())
        })
    };
    // Give the upload time to arrive and its parse to start.
    tokio::time::sleep(Duration::from_millis(400)).await;
    healthy(&s).await;
    let healthy_at = std::time::Instant::now();
    let ((st, v), uploaded_at) = up.await.unwrap();
    assert_eq!(st, 201, "{v}");
    assert!(
        healthy_at < uploaded_at,
        "/healthz was answered only after the upload"
    );
    let mut s = std::sync::Arc::try_unwrap(s).ok().unwrap();
    s.stop().await;
}

// ----- 5. Operators -----

/// An operator's messages and subscriptions are capped: 10,001 ids is refused (the socket goes
/// on), a 300 KB message closes with 1009, and the query form is capped the same way.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_messages_and_subscriptions_are_capped() {
    let mut s = TestServer::start("operator-caps").await;
    let op = s.token("operator", &[]).await;
    let mut live = s.ws("/api/v1/ws/live", &op).await;
    assert_eq!(recv(&mut live).await["type"], json!("snapshot"));
    let many: Vec<i64> = (0..10_001).collect();
    send(&mut live, &json!({"type": "subscribe", "subjects": many})).await;
    let e = recv(&mut live).await;
    assert_eq!(e["type"], json!("error"), "{e}");
    assert_eq!(e["field"], json!("subjects"));
    let ok: Vec<i64> = (0..10_000).collect();
    send(&mut live, &json!({"type": "subscribe", "subjects": ok})).await;
    let snap = recv(&mut live).await;
    assert_eq!(snap["type"], json!("snapshot"));
    assert_eq!(snap["subjects"].as_array().unwrap().len(), 10_000);
    let huge = format!(
        r#"{{"type":"subscribe","subjects":[{}]}}"#,
        vec!["1"; 150_000].join(",")
    );
    live.send(Message::Text(huge.into())).await.unwrap();
    assert_eq!(close_code(&mut live).await.0, 1009);
    let ids: Vec<String> = (0..10_001).map(|i| i.to_string()).collect();
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/ws/live?subjects={}", ids.join(",")),
            &op,
        )
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    s.stop().await;
}

// ----- 6. Acknowledged estimates survive a crash -----

/// kill -9 mid-stream: every estimate the gateway was told is durable is stored, and after a
/// restart the gateway replays from `next_seq` and gets exactly the estimates it had already
/// received for those seqs (a seq never names two different estimates); in the end every seq is
/// stored once, equal to what the gateway received.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_estimates_survive_kill_9_and_a_seq_never_names_two_estimates() {
    let db = common::server::fresh_db("kill9").await;
    let (mut srv, _err) = spawn_server(&db, &[], None).await;
    let admin = srv.token.clone().unwrap();
    // Train through a TestServer-like client against the child.
    let base = format!("http://{}", srv.addr);
    let c = reqwest::Client::new();
    let sid = c
        .post(format!("{base}/api/v1/subjects"))
        .bearer_auth(&admin)
        .json(&json!({"name": "S"}))
        .send()
        .await
        .unwrap()
        .json::<Value>()
        .await
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    let mut form = reqwest::multipart::Form::new().text("noise", "mems");
    for n in ["16_11", "16_13"] {
        let f = data_file(&format!("{S16}/{n}.bvh"));
        form = form.part(
            "file",
            reqwest::multipart::Part::bytes(std::fs::read(&f).unwrap())
                .file_name(format!("{n}.bvh")),
        );
    }
    let up: Value = c
        .post(format!("{base}/api/v1/subjects/{sid}/sessions"))
        .bearer_auth(&admin)
        .multipart(form)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let ids: Vec<i64> = up["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["id"].as_i64().unwrap())
        .collect();
    let job: Value = c
        .post(format!("{base}/api/v1/subjects/{sid}/models"))
        .bearer_auth(&admin)
        .json(&json!({"session_ids": ids}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let job_id = job["id"].as_i64().unwrap();
    loop {
        let j: Value = c
            .get(format!("{base}/api/v1/jobs/{job_id}"))
            .bearer_auth(&admin)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if j["status"] == json!("done") {
            break;
        }
        assert_ne!(j["status"], json!("failed"), "{j}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let trial = mems_trial("16_12");
    let samples: Vec<Value> = trial.frames.iter().map(sample_json).collect();
    let mut gw = ws_to(&srv.addr, "/api/v1/ws/gateway", &admin).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    let opened = recv(&mut gw).await;
    let stream_id = opened["stream_id"].as_str().unwrap().to_string();
    assert_eq!(opened["durable_seq"], json!(-1));
    // Stream fast without waiting, then read every answer; kill -9 right after.
    let first_part = 150.min(samples.len() - 55);
    let mut received: std::collections::BTreeMap<i64, Value> = Default::default();
    let mut durable = -1i64;
    for smp in &samples[..first_part] {
        send(&mut gw, smp).await;
    }
    for _ in 0..first_part {
        let e = recv(&mut gw).await;
        durable = durable.max(e["durable_seq"].as_i64().unwrap());
        received.insert(e["seq"].as_i64().unwrap(), e);
    }
    // The writer stores every 250 ms: after a pause, the next answers tell a durable seq, and
    // the kill lands with some estimates durable (resumed from the checkpoint) and some not
    // (replayed).
    tokio::time::sleep(Duration::from_millis(400)).await;
    for smp in &samples[first_part..first_part + 5] {
        send(&mut gw, smp).await;
        let e = recv(&mut gw).await;
        durable = durable.max(e["durable_seq"].as_i64().unwrap());
        received.insert(e["seq"].as_i64().unwrap(), e);
    }
    assert!(durable >= 0, "nothing durable after 400 ms");
    srv.child.start_kill().unwrap();
    srv.child.wait().await.unwrap();
    drop(gw);

    let (mut srv2, _err2) = spawn_server(&db, &[], None).await;
    assert!(srv2.token.is_none(), "no second admin token");
    let mut gw = ws_to(&srv2.addr, "/api/v1/ws/gateway", &admin).await;
    send(&mut gw, &json!({"type": "resume", "stream_id": stream_id})).await;
    let r = recv(&mut gw).await;
    let next = r["next_seq"].as_i64().unwrap();
    let durable2 = r["durable_seq"].as_i64().unwrap();
    assert_eq!(next, durable2 + 1, "{r}");
    assert!(
        durable2 >= durable,
        "the service forgot an estimate it had called durable: {durable2} < {durable}"
    );
    // Replay from next_seq to the end of the trial.
    for smp in &samples[next as usize..] {
        send(&mut gw, smp).await;
    }
    for seq in next..samples.len() as i64 {
        let e = recv(&mut gw).await;
        assert_eq!(e["seq"], json!(seq), "{e}");
        if let Some(before) = received.get(&seq) {
            for k in ["t", "x", "y", "z", "heading", "cluster", "gap"] {
                assert_eq!(e[k], before[k], "seq {seq} named two estimates ({k})");
            }
        }
        received.insert(seq, e);
    }
    send(&mut gw, &json!({"type": "close"})).await;
    assert_eq!(recv(&mut gw).await["type"], json!("closed"));
    let (st, track) = {
        let r = c
            .get(format!(
                "http://{}/api/v1/subjects/{sid}/track?max_points=100000&stream_id={stream_id}",
                srv2.addr
            ))
            .bearer_auth(&admin)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.json::<Value>().await.unwrap())
    };
    assert_eq!(st, 200, "{track}");
    let points = track["points"].as_array().unwrap();
    assert_eq!(points.len(), samples.len(), "every seq stored once");
    for (i, p) in points.iter().enumerate() {
        assert_eq!(p["seq"], json!(i as i64));
        let got = &received[&(i as i64)];
        for k in ["t", "x", "y", "z", "heading"] {
            assert_eq!(
                p[k], got[k],
                "stored seq {i} differs from the received ({k})"
            );
        }
    }
    srv2.child.start_kill().unwrap();
}

// ----- 7. Idempotency -----

/// The same Idempotency-Key with the same body answers the first answer again and creates
/// nothing more; with another body it is a 422; after a crash between the commit and the
/// response (the recorded answer lost), the retry answers from what was created.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_make_creating_posts_safe_to_retry() {
    let mut s = TestServer::start("idempotency").await;
    let post = |key: &'static str, body: Value| {
        s.call(
            s.req(reqwest::Method::POST, "/api/v1/subjects", &s.admin)
                .header("Idempotency-Key", key)
                .json(&body),
        )
    };
    let (st1, a) = post("k-1", json!({"name": "Alice"})).await;
    let (st2, b) = post("k-1", json!({"name": "Alice"})).await;
    assert_eq!((st1, st2), (201, 201));
    assert_eq!(a, b, "the first answer again");
    let (st, e) = post("k-1", json!({"name": "Bob"})).await;
    assert_eq!(st, 422, "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("Idempotency-Key"));
    let (_, list) = s.get("/api/v1/subjects", &s.admin).await;
    assert_eq!(list.as_array().unwrap().len(), 1, "one subject");
    // A crash after the commit, before the answer was recorded.
    let (st, c1) = post("k-2", json!({"name": "Carol"})).await;
    assert_eq!(st, 201);
    common::server::raw_exec(
        &s.db,
        "UPDATE idempotency SET status = NULL, response = NULL WHERE key = 'k-2'",
    )
    .await;
    let (st, c2) = post("k-2", json!({"name": "Carol"})).await;
    assert_eq!(st, 201, "{c2}");
    assert_eq!(c1["id"], c2["id"]);
    let (_, list) = s.get("/api/v1/subjects", &s.admin).await;
    assert_eq!(list.as_array().unwrap().len(), 2);
    // Tokens: the retry gets the same secret, which works.
    let tok = |key: &'static str| {
        s.call(
            s.req(reqwest::Method::POST, "/api/v1/tokens", &s.admin)
                .header("Idempotency-Key", key)
                .json(&json!({"role": "operator"})),
        )
    };
    let (_, t1) = tok("t-1").await;
    let (_, t2) = tok("t-1").await;
    assert_eq!(t1["token"], t2["token"]);
    let (st, _) = s
        .get("/api/v1/subjects", t1["token"].as_str().unwrap())
        .await;
    assert_eq!(st, 200);
    // Keys are per token: another token's same key is a new request.
    let analyst = s.token("analyst", &[]).await;
    let (st, d) = s
        .call(
            s.req(reqwest::Method::POST, "/api/v1/subjects", &analyst)
                .header("Idempotency-Key", "k-1")
                .json(&json!({"name": "Dan"})),
        )
        .await;
    assert_eq!(st, 201, "{d}");
    let (st, e) = s
        .call(
            s.req(reqwest::Method::POST, "/api/v1/subjects", &s.admin)
                .header("Idempotency-Key", "bad key")
                .json(&json!({"name": "E"})),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    s.stop().await;
}

/// Uploads too: a retried multipart upload (a new boundary, the same files) stores nothing more.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_upload_with_its_key_is_stored_once() {
    let mut s = TestServer::start("idem-upload").await;
    let sid = subject(&s, "S").await;
    let bytes = std::fs::read(data_file(&format!("{S16}/16_11.bvh"))).unwrap();
    let mut answers = Vec::new();
    for _ in 0..2 {
        let form = reqwest::multipart::Form::new().text("noise", "mems").part(
            "file",
            reqwest::multipart::Part::bytes(bytes.clone()).file_name("16_11.bvh"),
        );
        answers.push(
            s.call(
                s.req(
                    reqwest::Method::POST,
                    &format!("/api/v1/subjects/{sid}/sessions"),
                    &s.admin,
                )
                .header("Idempotency-Key", "upload-1")
                .multipart(form),
            )
            .await,
        );
    }
    assert_eq!(answers[0].0, 201, "{}", answers[0].1);
    assert_eq!(answers[0], answers[1]);
    let (_, list) = s
        .get(&format!("/api/v1/subjects/{sid}/sessions"), &s.admin)
        .await;
    assert_eq!(list.as_array().unwrap().len(), 1);
    s.stop().await;
}

// ----- 8. Smaller holes -----

/// Names with CR/LF are refused (they made the download answer 500); a `"` in a name no longer
/// injects into Content-Disposition.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn names_are_validated_and_downloads_encode_them() {
    let mut s = TestServer::start("names").await;
    let sid = subject(&s, "S").await;
    let trial = mems_trial("16_11");
    let mut v: Value =
        serde_json::from_str(&posetrack::formats::json::session_to_json(&trial)).unwrap();
    v["name"] = json!("walk\r\nSet-Cookie: x=1");
    let (st, e) = s
        .post(&format!("/api/v1/subjects/{sid}/sessions"), &s.admin, &v)
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("name"));
    v["name"] = json!("walk\"; filename=evil.exe");
    let (st, created) = s
        .post(&format!("/api/v1/subjects/{sid}/sessions"), &s.admin, &v)
        .await;
    assert_eq!(st, 201, "{created}");
    let id = created["sessions"][0]["id"].as_i64().unwrap();
    for format in ["json", "csv"] {
        let r = s
            .req(
                reqwest::Method::GET,
                &format!("/api/v1/subjects/{sid}/sessions/{id}/frames?format={format}"),
                &s.admin,
            )
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        let cd = r.headers()["content-disposition"]
            .to_str()
            .unwrap()
            .to_string();
        assert!(
            cd.starts_with(&format!(
                "attachment; filename=\"walk__ filename_evil.exe.{format}\""
            )),
            "{cd}"
        );
        assert!(
            cd.contains("filename*=UTF-8''walk%22%3B%20filename%3Devil%2Eexe"),
            "{cd}"
        );
    }
    for (name, status) in [
        ("x".repeat(201), 400),
        (" ".into(), 400),
        ("tab\there".into(), 400),
    ] {
        let (st, e) = s
            .post("/api/v1/subjects", &s.admin, &json!({ "name": name }))
            .await;
        assert_eq!(st, status, "{name:?}: {e}");
        assert_eq!(e["error"]["details"]["field"], json!("name"));
    }
    let (st, e) = s
        .post(
            "/api/v1/subjects",
            &s.admin,
            &json!({"name": "M", "metadata": {"notes": "x".repeat(20_000)}}),
        )
        .await;
    assert_eq!(st, 413, "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("metadata"));
    // A body over the JSON limit is a 413, not a 400.
    let (st, e) = s
        .post(
            "/api/v1/subjects",
            &s.admin,
            &json!({"name": "x".repeat(2 << 20)}),
        )
        .await;
    assert_eq!(st, 413, "{e}");
    assert_eq!(e["error"]["code"], json!("too_large"));
    s.stop().await;
}

/// Path and query parse errors answer the JSON error naming the parameter (they were
/// `400 text/plain`), and a JSON body must be an object.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn parse_errors_are_the_apis_json_naming_the_parameter() {
    let mut s = TestServer::start("parse").await;
    let sid = subject(&s, "S").await;
    for (path, field) in [
        ("/api/v1/subjects/99999999999999999999".to_string(), "id"),
        ("/api/v1/subjects/abc".to_string(), "id"),
        (format!("/api/v1/subjects/{sid}/track?to=null"), "to"),
        (
            format!("/api/v1/subjects/{sid}/track?max_points=-1"),
            "max_points",
        ),
        (format!("/api/v1/subjects/{sid}/track?nope=1"), "nope"),
        (
            format!("/api/v1/subjects/{sid}/sessions/1/frames?format=xml"),
            "format",
        ),
    ] {
        let r = s
            .req(reqwest::Method::GET, &path, &s.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 400, "{path}");
        assert_eq!(
            r.headers()["content-type"].to_str().unwrap(),
            "application/json",
            "{path}"
        );
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["error"]["details"]["field"], json!(field), "{path}: {v}");
    }
    let (st, e) = s
        .call(s.req(
            reqwest::Method::DELETE,
            &format!("/api/v1/subjects/{sid}?force=null"),
            &s.admin,
        ))
        .await;
    assert_eq!(st, 400, "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("force"));
    let (st, e) = s
        .call(
            s.req(
                reqwest::Method::PATCH,
                &format!("/api/v1/subjects/{sid}"),
                &s.admin,
            )
            .json(&json!(["renamed", {}])),
        )
        .await;
    assert_eq!(st, 400, "{e}");
    let (_, subj) = s.get(&format!("/api/v1/subjects/{sid}"), &s.admin).await;
    assert_eq!(subj["name"], json!("S"), "not renamed by an array");
    let (st, e) = s
        .post("/api/v1/tokens", &s.admin, &json!(["analyst"]))
        .await;
    assert_eq!(st, 400, "{e}");
    s.stop().await;
}

/// A gateway frame over the limit closes with 1009 (it dropped TCP); a gateway token does not
/// learn whether a subject exists (4403 for every subject it is not bound to).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gateway_sockets_close_cleanly_and_leak_nothing() {
    let mut s = TestServer::start("gw-holes").await;
    let sid = trained_subject(&s, &["16_11", "16_13"]).await;
    let gwt = s.token("gateway", &[sid]).await;
    for other in [sid + 1, 999_999] {
        let mut gw = s.ws("/api/v1/ws/gateway", &gwt).await;
        send(&mut gw, &json!({"type": "open", "subject_id": other})).await;
        assert_eq!(close_code(&mut gw).await.0, 4403, "subject {other}");
    }
    let mut gw = s.ws("/api/v1/ws/gateway", &gwt).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    assert_eq!(recv(&mut gw).await["type"], json!("opened"));
    // The gateway writes a 10 MB frame while it reads, as a client with a sender and a receiver
    // task does; it is told 1009 (the write itself may then fail: the server stops reading).
    let big = format!(
        r#"{{"type":"sample","t":0,"pad":"{}"}}"#,
        "x".repeat(10 << 20)
    );
    let (mut tx, mut rx) = futures_util::StreamExt::split(gw);
    let writer = tokio::spawn(async move { tx.send(Message::Text(big.into())).await });
    let code = loop {
        match tokio::time::timeout(
            Duration::from_secs(30),
            futures_util::StreamExt::next(&mut rx),
        )
        .await
        .expect("an answer within 30 s")
        {
            Some(Ok(Message::Close(Some(f)))) => break u16::from(f.code),
            Some(Ok(_)) => continue,
            other => panic!("no close frame: {other:?}"),
        }
    };
    assert_eq!(code, 1009);
    let _ = writer.await;
    healthy(&s).await;
    s.stop().await;
}

/// `/` and `/docs` send a Content-Security-Policy with frame-ancestors, nosniff and a
/// referrer policy.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_send_security_headers() {
    let mut s = TestServer::start("headers").await;
    for path in ["/", "/docs/", "/api/v1/subjects"] {
        let r = s.http.get(s.url(path)).send().await.unwrap();
        let h = r.headers();
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("frame-ancestors 'none'"), "{path}: {csp}");
        assert!(csp.contains("default-src 'self'"), "{path}: {csp}");
        assert_eq!(h["x-content-type-options"], "nosniff", "{path}");
        assert_eq!(h["referrer-policy"], "no-referrer", "{path}");
    }
    s.stop().await;
}

/// With `POSETRACK_LOG=trace` a `?token=` never reaches the log.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_in_urls_never_reach_the_log() {
    use tokio::io::AsyncReadExt;
    let db = common::server::fresh_db("redact").await;
    let (mut srv, mut err) = spawn_server(&db, &[], Some("trace")).await;
    let token = srv.token.clone().unwrap();
    let url = format!("ws://{}/api/v1/ws/live?token={token}", srv.addr);
    let (mut live, _) = tokio_tungstenite::connect_async(url).await.unwrap();
    let snap = recv(&mut live).await;
    assert_eq!(snap["type"], json!("snapshot"));
    drop(live);
    let r = reqwest::Client::new()
        .get(format!("http://{}/api/v1/subjects?token={token}", srv.addr))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 401, "?token= only on WebSockets");
    tokio::time::sleep(Duration::from_millis(300)).await;
    srv.child.start_kill().unwrap();
    srv.child.wait().await.unwrap();
    let mut log = String::new();
    err.read_to_string(&mut log).await.unwrap();
    assert!(log.contains("REDACTED"), "the request was logged");
    assert!(
        !log.contains(&token[3..]),
        "the token appears in the log:\n{}",
        log.lines()
            .filter(|l| l.contains(&token[3..]))
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// Upload errors carry `line` and `frame_index` in `details`, as the README says.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_errors_carry_line_and_frame_in_details() {
    let mut s = TestServer::start("details").await;
    let sid = subject(&s, "S").await;
    let text =
        bvh_with_frames("2").replace("0 0 0 0 0 0\n0 0 0 0 0 0\n", "0 0 0 0 0 0\n0 0 x 0 0 0\n");
    let (st, e) = upload_file(&s, sid, "bad.bvh", text.into_bytes()).await;
    assert_eq!(st, 400, "{e}");
    let d = &e["error"]["details"];
    assert_eq!(d["line"], json!(15), "{e}");
    assert_eq!(d["frame_index"], json!(1), "{e}");
    assert_eq!(d["file"], json!("bad.bvh"));
    s.stop().await;
}

// ----- 9. The schema says what the code checks -----

#[test]
fn the_openapi_document_states_every_constraint_and_status() {
    let doc: Value = serde_json::from_str(&posetrack::http::openapi_json()).unwrap();
    let param = |path: &str, method: &str, name: &str| -> Value {
        doc["paths"][path][method]["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == json!(name))
            .unwrap_or_else(|| panic!("{method} {path}: no parameter {name}"))
            .clone()
    };
    let mp = param("/api/v1/subjects/{id}/track", "get", "max_points");
    assert_eq!(mp["schema"]["minimum"], json!(1), "{mp}");
    assert_eq!(mp["schema"]["maximum"], json!(100000), "{mp}");
    let schemas = &doc["components"]["schemas"];
    assert_eq!(
        schemas["TrainRequest"]["properties"]["latent_dim"]["minimum"],
        json!(1)
    );
    assert_eq!(
        schemas["NewSubject"]["properties"]["name"]["minLength"],
        json!(1)
    );
    assert_eq!(
        schemas["NewSubject"]["properties"]["name"]["maxLength"],
        json!(200)
    );
    let f = param(
        "/api/v1/subjects/{id}/sessions/{session_id}/frames",
        "get",
        "format",
    );
    assert_eq!(f["in"], json!("query"), "{f}");
    assert!(f.to_string().contains(r#""enum":["json","csv"]"#), "{f}");
    for (path, name) in [
        ("/api/v1/subjects/{id}/track", "max_points"),
        ("/api/v1/subjects/{id}", "force"),
        ("/api/v1/ws/live", "subjects"),
    ] {
        let method = if name == "force" { "delete" } else { "get" };
        assert_eq!(
            param(path, method, name)["in"],
            json!("query"),
            "{path} {name}"
        );
    }
    // Every $ref resolves.
    let text = doc.to_string();
    for r in text.split("\"$ref\":\"#/components/schemas/").skip(1) {
        let name = r.split('"').next().unwrap();
        assert!(schemas.get(name).is_some(), "dangling $ref {name}");
    }
    for (path, method, status) in [
        ("/api/v1/tokens", "post", "404"),
        ("/api/v1/tokens", "post", "422"),
        ("/api/v1/ws/gateway", "get", "400"),
        ("/api/v1/subjects", "post", "413"),
        ("/api/v1/subjects/{id}/sessions", "post", "503"),
    ] {
        assert!(
            doc["paths"][path][method]["responses"]
                .get(status)
                .is_some(),
            "{method} {path} documents {status}"
        );
    }
}

// ----- 10. First start -----

/// A start that cannot bind creates no database; a first admin token that was never shown is
/// replaced (and printed) at the next start, so nobody is locked out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_first_start_does_not_lock_the_operator_out() {
    use posetrack::http::{Server, ServerConfig};
    let db = common::server::fresh_db("first-start").await;
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    for bind in [addr.as_str(), "not an address"] {
        let r = Server::start(ServerConfig::new(&db, bind)).await;
        assert!(r.is_err(), "{bind}");
        assert!(
            common::server::db_is_empty(&db).await,
            "{bind}: no database created"
        );
    }
    // A start whose token never reached its operator (not marked shown).
    let s1 = Server::start(ServerConfig::new(&db, "127.0.0.1:0"))
        .await
        .unwrap();
    let lost = s1.admin_token.clone().unwrap();
    s1.shutdown().await;
    if common::server::is_pg(&db) {
        // On PostgreSQL an unshown token younger than the grace may be another replica's, being
        // printed at this moment: a start within it keeps it and prints none. Once it is older,
        // a start replaces it (the operator waits a minute at most, never locked out).
        let s = Server::start(ServerConfig::new(&db, "127.0.0.1:0"))
            .await
            .unwrap();
        assert!(s.admin_token.is_none(), "a young unshown token is kept");
        s.shutdown().await;
        common::server::raw_exec(
            &db,
            &format!(
                "UPDATE tokens SET created_at = created_at - {} WHERE unshown",
                posetrack::storage::UNSHOWN_GRACE_MS + 1
            ),
        )
        .await;
    }
    let s2 = Server::start(ServerConfig::new(&db, "127.0.0.1:0"))
        .await
        .unwrap();
    let fresh = s2.admin_token.clone().expect("a new first admin token");
    assert_ne!(fresh, lost);
    s2.admin_token_shown().await.unwrap();
    let c = reqwest::Client::new();
    let st = |t: String| {
        let url = format!("http://{}/api/v1/subjects", s2.addr);
        let c = c.clone();
        async move {
            c.get(url)
                .bearer_auth(t)
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };
    assert_eq!(st(fresh.clone()).await, 200);
    assert_eq!(st(lost).await, 401, "the unshown token was replaced");
    s2.shutdown().await;
    let s3 = Server::start(ServerConfig::new(&db, "127.0.0.1:0"))
        .await
        .unwrap();
    assert!(s3.admin_token.is_none(), "shown once, never again");
    s3.shutdown().await;
}

// ----- Metrics -----

/// `/metrics` with the metrics token (or admin) is OpenMetrics text that a Prometheus parser
/// reads, counting what happened: samples, open streams, HTTP requests by route.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_are_scraped_and_parsed() {
    let mut s = TestServer::start("metrics").await;
    let sid = trained_subject(&s, &["16_11", "16_13"]).await;
    let trial = mems_trial("16_12");
    let mut gw = s.ws("/api/v1/ws/gateway", &s.admin).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    recv(&mut gw).await;
    for f in &trial.frames[..25] {
        send(&mut gw, &sample_json(f)).await;
        recv(&mut gw).await;
    }
    let scrape = |t: &'static str| {
        let r = s.http.get(s.url("/metrics")).bearer_auth(t).send();
        async move {
            let r = r.await.unwrap();
            (r.status().as_u16(), r.text().await.unwrap())
        }
    };
    let (st, text) = scrape(METRICS_TOKEN).await;
    assert_eq!(st, 200, "{text}");
    let lines: Vec<String> = text
        .lines()
        .filter(|l| *l != "# EOF")
        .map(str::to_string)
        .collect();
    let parsed = prometheus_parse::Scrape::parse(lines.into_iter().map(Ok)).unwrap();
    let value = |name: &str, label: Option<(&str, &str)>| -> f64 {
        parsed
            .samples
            .iter()
            .filter(|m| m.metric == name)
            .filter(|m| label.is_none_or(|(k, v)| m.labels.get(k) == Some(v)))
            .map(|m| match m.value {
                prometheus_parse::Value::Counter(v)
                | prometheus_parse::Value::Gauge(v)
                | prometheus_parse::Value::Untyped(v) => v,
                _ => 0.0,
            })
            .sum()
    };
    assert_eq!(value("posetrack_samples_total", None), 25.0);
    assert_eq!(value("posetrack_streams_open", None), 1.0);
    assert!(
        value(
            "posetrack_http_requests_total",
            Some(("route", "/api/v1/subjects/:id/sessions"))
        ) >= 1.0,
        "{text}"
    );
    assert_eq!(value("posetrack_jobs_total", Some(("status", "done"))), 1.0);
    assert!(
        parsed
            .samples
            .iter()
            .any(|m| m.metric == "posetrack_estimate_latency_seconds_count"
                || m.metric == "posetrack_estimate_latency_seconds"),
        "the latency histogram"
    );
    // This replica's own scrape: its id as /healthz names it, its backend, no NATS (and so no
    // NATS counters).
    let (_, h) = s.get("/healthz", &s.admin).await;
    let backend = if common::server::is_pg(&s.db) {
        "postgres"
    } else {
        "sqlite"
    };
    let info = format!(
        "posetrack_replica_info{{replica={},backend=\"{backend}\",nats=\"false\"}} 1",
        h["replica"]
    );
    assert!(text.lines().any(|l| l == info), "{info} in\n{text}");
    assert!(!text.contains("posetrack_nats_"), "{text}");
    let op = s.token("operator", &[]).await;
    let r = s
        .http
        .get(s.url("/metrics"))
        .bearer_auth(&op)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = s.http.get(s.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let _ = data_dir();
    s.stop().await;
}

// ----- Typed messages and the committed schema agree -----

/// Every message type serialises to what the JSON Schema describes, and every message the
/// schema's gateway and operator directions describe parses into the types.
#[test]
fn the_typed_messages_and_the_committed_schema_agree() {
    use common::schema::check_message;
    use posetrack::service::live::Position;
    use posetrack::service::messages::*;
    let est = EstimateMsg {
        seq: 3,
        t: 0.5,
        x: 1.0,
        y: -2.0,
        z: 0.9,
        heading: 0.25,
        cluster: Some(4),
        gap: false,
        sigma_m: 0.125,
        cov: [0.01, 0.002, 0.005625],
        novelty: 2.5,
        novel: true,
    };
    let pos = Position {
        subject_id: 1,
        stream_id: "ab".into(),
        seq: 3,
        model_version: 2,
        t: 0.5,
        x: 1.0,
        y: 2.0,
        z: 0.0,
        heading: 0.1,
        cluster: None,
        gap: true,
        sigma_m: 0.0,
        cov: [0.0; 3],
        novelty: 0.0,
        novel: false,
        posture: None,
    };
    let mut lying = pos.clone();
    lying.posture = Some(posetrack::service::safety::PostureView {
        posture: posetrack::core::posture::Posture::LyingSide,
        confidence: 0.9,
        since: 0.25,
        figure: posetrack::service::safety::FigureView {
            trunk: [0.0, 1.0, 0.0],
            thighs: [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
            shins: [[0.0, 0.0, -1.0]; 2],
        },
    });
    use posetrack::service::alerts::{
        Acknowledgement, Alert, AlertChange, AlertKindName, AlertNotice,
    };
    let alert = Alert {
        id: 4,
        subject_id: 1,
        stream_id: "ab".into(),
        kind: AlertKindName::StreamLost,
        detail: Some(json!({"reason": "disconnected", "last_t": 0.5})),
        started_t: 0.5,
        started_at: 1_700_000_000_000,
        ended_t: None,
        ended_at: None,
        active: true,
        position: [1.0, 2.0, 0.0],
        acknowledgement: Some(Acknowledgement {
            token_id: 2,
            label: Some("Cmdr Vega".into()),
            at: 1_700_000_001_000,
        }),
    };
    let mut cleared = alert.clone();
    cleared.kind = AlertKindName::Zone;
    cleared.ended_t = Some(1.5);
    cleared.ended_at = Some(1_700_000_002_000);
    cleared.active = false;
    cleared.acknowledgement = None;
    let to_gateway = [
        GatewayOut::Opened {
            stream_id: "ab".into(),
            subject_id: 1,
            model_version: 2,
            resumed: true,
            next_seq: 4,
            durable_seq: 3,
            devices: vec!["pelvis".into()],
            last: Some(est.clone()),
        },
        GatewayOut::Estimate {
            estimate: est.clone(),
            durable_seq: -1,
        },
        GatewayOut::Estimates {
            estimates: vec![est.clone(), est.clone()],
            durable_seq: 2,
        },
        GatewayOut::Error(ErrorMsg {
            code: "bad_sample",
            message: "m".into(),
            field: "t".into(),
            sample_index: Some(1),
        }),
        GatewayOut::Error(ErrorMsg::bad_message("m", "")),
        GatewayOut::Shed {
            samples: 10,
            reason: ShedReason::Late,
            message: ShedReason::Late.message(),
        },
        GatewayOut::Shed {
            samples: 1,
            reason: ShedReason::Storage,
            message: ShedReason::Storage.message(),
        },
        GatewayOut::Closed {
            stream_id: "ab".into(),
            estimates: 9,
        },
    ];
    for m in &to_gateway {
        let v: Value = serde_json::from_str(&to_text(m)).unwrap();
        check_message("service_to_gateway", &v).unwrap_or_else(|e| panic!("{e}: {v}"));
    }
    let to_operator = [
        OperatorOut::Snapshot {
            subjects: Some(vec![1, 2]),
            positions: vec![pos.clone(), lying.clone()],
            alerts: vec![alert.clone()],
        },
        OperatorOut::Snapshot {
            subjects: None,
            positions: vec![],
            alerts: vec![],
        },
        OperatorOut::Estimate(pos.clone()),
        OperatorOut::Estimate(lying),
        OperatorOut::Alert(AlertNotice {
            event: AlertChange::Raised,
            alert,
        }),
        OperatorOut::Alert(AlertNotice {
            event: AlertChange::Cleared,
            alert: cleared,
        }),
        OperatorOut::Lagged { missed: 7 },
        OperatorOut::Error(ErrorMsg::bad_message("m", "subjects")),
    ];
    for m in &to_operator {
        let v: Value = serde_json::from_str(&to_text(m)).unwrap();
        check_message("service_to_operator", &v).unwrap_or_else(|e| panic!("{e}: {v}"));
    }
    let from_gateway = [
        json!({"type": "open", "subject_id": 1}),
        json!({"type": "open", "subject_id": 1, "initial_position": [1.0, 2.0, 0.0], "initial_heading": 0.5}),
        json!({"type": "resume", "stream_id": "ab"}),
        json!({"type": "sample", "t": 0.1, "orientations": [{"quat": [1.0, 0.0, 0.0, 0.0]}, {"euler": [0.1, 0.2, 0.3]}], "heading": null}),
        json!({"type": "samples", "samples": [{"t": 0.1, "orientations": []}]}),
        json!({"type": "close"}),
    ];
    for v in &from_gateway {
        check_message("gateway_to_service", v).unwrap_or_else(|e| panic!("{e}: {v}"));
        serde_json::from_value::<GatewayIn>(v.clone()).unwrap_or_else(|e| panic!("{e}: {v}"));
    }
    for v in [
        json!({"type": "subscribe", "subjects": [1, 2]}),
        json!({"type": "subscribe", "subjects": null}),
        json!({"type": "subscribe"}),
    ] {
        check_message("operator_to_service", &v).unwrap_or_else(|e| panic!("{e}: {v}"));
        serde_json::from_value::<OperatorIn>(v.clone()).unwrap_or_else(|e| panic!("{e}: {v}"));
    }
    // Each direction's alternatives in the schema are exactly the types' variants.
    let doc = common::schema::document();
    let count = |dir: &str| doc["properties"][dir]["oneOf"].as_array().unwrap().len();
    assert_eq!(count("gateway_to_service"), GatewayIn::TYPES.len());
    assert_eq!(count("service_to_gateway"), 6);
    assert_eq!(count("operator_to_service"), 1);
    assert_eq!(count("service_to_operator"), 5);
}
