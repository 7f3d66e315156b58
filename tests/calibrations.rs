//! Stored sensor-to-segment calibrations over real HTTP against a real server (issue 10, item 4):
//! a real recording (the x-io IMU-Mocap units, assembled) calibrated by the service, versioned,
//! listed, activated, attached; a copy with the thighs swapped refused with its reason; uploads
//! validated field by field; roles; and a training job and an evaluation that read a session
//! through its calibration, checked against the engine's own `Calibration::apply`, bit for bit.

mod common;

use common::server::{TestServer, train};
use common::{data_dir, data_file};
use nalgebra::{UnitQuaternion, Vector3};
use posetrack::core::calibration::{Calibration, CalibrationOptions, Interval, calibrate};
use posetrack::core::eval::evaluate_session;
use posetrack::core::math::quat_to_wxyz;
use posetrack::core::model::{TrainParams, train as train_model};
use posetrack::core::rng::Rng;
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::{CaptureSession, Orientation};
use posetrack::formats::assemble::{AssembleOptions, assemble};
use posetrack::formats::json::{session_from_json, session_to_json};
use posetrack::formats::xio::read_ximu3_recording;
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};

/// The x-io units of the logged lower-body recording, assembled into one session (raw device
/// orientations: standing for the first 1.9 s, then walking), as the service stores it.
fn xio() -> CaptureSession {
    let dir = data_dir().join("imu/xio_imu_mocap_logged_lower_body");
    let units = read_ximu3_recording(&dir).unwrap();
    let mut s = assemble(&units, &AssembleOptions::default()).unwrap().0;
    s.name = "xio-lower-body".into();
    session_from_json(&session_to_json(&s)).unwrap()
}

/// `s` with the devices of each pair swapped by name and segment (a strapping mistake).
fn swapped(s: &CaptureSession, a: &str, b: &str) -> CaptureSession {
    let mut out = s.clone();
    out.name = format!("{}-swapped", s.name);
    for d in &mut out.devices {
        let name = if d.name == a {
            b
        } else if d.name == b {
            a
        } else {
            continue;
        };
        d.name = name.to_string();
        d.segment = name.to_string();
    }
    out
}

async fn subject(s: &TestServer, token: &str, name: &str) -> i64 {
    let (st, v) = s
        .post("/api/v1/subjects", token, &json!({ "name": name }))
        .await;
    assert_eq!(st, 201, "{v}");
    v["id"].as_i64().unwrap()
}

/// Uploads a session as JSON; returns its id.
async fn upload(s: &TestServer, token: &str, subject: i64, session: &CaptureSession) -> i64 {
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::POST,
                &format!("/api/v1/subjects/{subject}/sessions"),
                token,
            )
            .header("Content-Type", "application/json")
            .body(session_to_json(session)),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    v["sessions"][0]["id"].as_i64().unwrap()
}

async fn put(s: &TestServer, path: &str, token: &str, body: &Value) -> (u16, Value) {
    s.call(s.req(reqwest::Method::PUT, path, token).json(body))
        .await
}

async fn delete(s: &TestServer, path: &str, token: &str) -> (u16, Value) {
    s.call(s.req(reqwest::Method::DELETE, path, token)).await
}

fn field(e: &Value) -> &str {
    e["error"]["details"]["field"].as_str().unwrap_or("")
}

/// The x-io recording calibrated by the service: 201, the heading from the knees, the same
/// calibration the engine computes from the stored session, versions 1 and 2 for two calls (an
/// Idempotency-Key retry creates nothing); the thighs swapped are refused with 422 and the
/// reason, storing nothing; list, get, activate; uploads validated and refused naming the
/// field; an operator may read but not write; attach and detach.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_recording_is_calibrated_versioned_and_a_swapped_copy_refused() {
    let mut s = TestServer::start("calibrations").await;
    let analyst = s.token("analyst", &[]).await;
    let operator = s.token("operator", &[]).await;
    let gateway = s.token("gateway", &[]).await;
    let sub = subject(&s, &analyst, "x-io").await;
    let session = xio();
    let sid = upload(&s, &analyst, sub, &session).await;
    let bad = swapped(&session, "lfemur", "rfemur");
    let bad_sid = upload(&s, &analyst, sub, &bad).await;
    let base = format!("/api/v1/subjects/{sub}");
    let want = calibrate(&session, &CalibrationOptions::default()).unwrap();
    want.check().unwrap();
    let accept = !want.findings.is_empty();
    eprintln!("local: {:?}", want.findings);

    // Calibrated: 201, version 1, the engine's calibration of the stored session.
    let calibrate_path = format!("{base}/sessions/{sid}/calibrate");
    let body = json!({ "accept_warnings": accept });
    let (st, c1) = s.post(&calibrate_path, &analyst, &body).await;
    assert_eq!(st, 201, "{c1}");
    assert_eq!(c1["version"], json!(1));
    assert_eq!(c1["subject_id"], json!(sub));
    assert_eq!(c1["session_id"], json!(sid));
    assert_eq!(c1["source"], json!("session"));
    assert_eq!(c1["active"], json!(false));
    assert_eq!(c1["calibration"]["heading_from"], json!("knees"));
    let got: Calibration = serde_json::from_value(c1["calibration"].clone()).unwrap();
    assert_eq!(got, want);
    // A second call: version 2, the same calibration.
    let (st, c2) = s.post(&calibrate_path, &analyst, &body).await;
    assert_eq!(st, 201, "{c2}");
    assert_eq!(c2["version"], json!(2));
    assert_eq!(c2["calibration"], c1["calibration"]);
    assert_ne!(c2["id"], c1["id"]);
    // With an Idempotency-Key: the retry answers the first answer and stores nothing more.
    let keyed = |k: &str| {
        s.req(reqwest::Method::POST, &calibrate_path, &analyst)
            .header("Idempotency-Key", k)
            .json(&body)
    };
    let (st, c3) = s.call(keyed("cal-3")).await;
    assert_eq!(st, 201, "{c3}");
    assert_eq!(c3["version"], json!(3));
    let r = keyed("cal-3").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 201);
    assert_eq!(r.headers()["idempotent-replayed"], "true");
    let replay: Value = r.json().await.unwrap();
    assert_eq!(replay["id"], c3["id"]);

    // The thighs swapped: the knees would bend backwards. 422 with the reason, nothing stored.
    let (st, e) = s
        .post(
            &format!("{base}/sessions/{bad_sid}/calibrate"),
            &analyst,
            &json!({ "accept_warnings": true }),
        )
        .await;
    assert_eq!(st, 422, "{e}");
    assert_eq!(field(&e), "session_id", "{e}");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(msg.contains("knee would bend backwards"), "{msg}");
    let findings = e["error"]["details"]["findings"].as_array().unwrap();
    assert!(
        findings
            .iter()
            .all(|f| f["severity"] == "error" && f["kind"] == "left_right_swap"),
        "{e}"
    );
    assert!(!findings.is_empty());
    assert!(
        e["error"]["details"]["reasons"][0]
            .as_str()
            .unwrap()
            .contains("bend backwards")
    );
    // Intervals that do not fit, and unknown fields, are named.
    for (body, status, name) in [
        (
            json!({"standing": {"start_s": 1.0, "end_s": 0.5}}),
            422,
            "standing",
        ),
        (
            json!({"standing": {"start_s": 500.0, "end_s": 501.0}}),
            422,
            "standing",
        ),
        (
            json!({"standing": {"start_s": 0.0, "end_s": 1.8}, "walk": {"start_s": 100.0, "end_s": 200.0}}),
            422,
            "walk",
        ),
        (json!({"standing": {"start_s": 0.0}}), 400, "standing"),
        (json!({"accept_warnings": "yes"}), 400, "accept_warnings"),
        (json!({"stand": {}}), 400, "stand"),
    ] {
        let (st, e) = s.post(&calibrate_path, &analyst, &body).await;
        assert_eq!(st, status, "{body}: {e}");
        assert_eq!(field(&e), name, "{body}: {e}");
    }
    let (st, e) = s
        .post(
            &format!("{base}/sessions/999999/calibrate"),
            &analyst,
            &json!({}),
        )
        .await;
    assert_eq!(st, 404, "{e}");
    assert_eq!(field(&e), "session_id", "{e}");

    // List and get: three versions, none active yet; an operator reads them, a gateway may not.
    let (st, list) = s.get(&format!("{base}/calibrations"), &operator).await;
    assert_eq!(st, 200, "{list}");
    let versions: Vec<i64> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["version"].as_i64().unwrap())
        .collect();
    assert_eq!(versions, vec![1, 2, 3]);
    assert!(
        list.as_array()
            .unwrap()
            .iter()
            .all(|c| c["active"] == false)
    );
    let (st, g) = s.get(&format!("{base}/calibrations/2"), &operator).await;
    assert_eq!(st, 200, "{g}");
    assert_eq!(g, c2);
    let (st, _) = s.get(&format!("{base}/calibrations/9"), &analyst).await;
    assert_eq!(st, 404);
    let (st, e) = s.get(&format!("{base}/calibrations/x"), &analyst).await;
    assert_eq!((st, field(&e)), (400, "version"), "{e}");
    let (st, _) = s.get(&format!("{base}/calibrations"), &gateway).await;
    assert_eq!(st, 403);

    // Activate version 1: it alone is active.
    let (st, a) = s
        .post(
            &format!("{base}/calibrations/1/activate"),
            &analyst,
            &json!({}),
        )
        .await;
    assert_eq!(st, 200, "{a}");
    assert_eq!(a["active"], json!(true));
    let (_, list) = s.get(&format!("{base}/calibrations"), &analyst).await;
    let active: Vec<bool> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["active"].as_bool().unwrap())
        .collect();
    assert_eq!(active, vec![true, false, false]);

    // An operator may not write.
    let upload_path = format!("{base}/calibrations");
    let cal_json: Value = serde_json::from_str(&want.to_json()).unwrap();
    for (st, e) in [
        s.post(&calibrate_path, &operator, &json!({})).await,
        s.post(&upload_path, &operator, &cal_json).await,
        s.post(
            &format!("{base}/calibrations/2/activate"),
            &operator,
            &json!({}),
        )
        .await,
        put(
            &s,
            &format!("{base}/sessions/{sid}/calibration"),
            &operator,
            &json!({"calibration_id": c1["id"]}),
        )
        .await,
        delete(&s, &format!("{base}/sessions/{sid}/calibration"), &operator).await,
    ] {
        assert_eq!(st, 403, "{e}");
        assert_eq!(e["error"]["code"], json!("forbidden"));
    }

    // Upload: the engine's JSON is stored as the next version; malformed ones are named.
    let q = if accept { "?accept_warnings=true" } else { "" };
    let (st, u) = s
        .post(&format!("{upload_path}{q}"), &analyst, &cal_json)
        .await;
    assert_eq!(st, 201, "{u}");
    assert_eq!(u["version"], json!(4));
    assert_eq!(u["source"], json!("upload"));
    assert_eq!(u["session_id"], Value::Null);
    assert_eq!(u["calibration"], c1["calibration"]);
    assert_eq!(u["digest"], c1["digest"]);
    let with = |f: &dyn Fn(&mut Value)| {
        let mut v = cal_json.clone();
        f(&mut v);
        v
    };
    let cases: Vec<(Value, u16, &str, &str)> = vec![
        (
            with(&|v| v["devices"][0]["mount"] = json!([2.0, 0.0, 0.0, 0.0])),
            422,
            "devices[0].mount",
            "unit quaternion",
        ),
        (
            with(&|v| v["format_version"] = json!(2)),
            422,
            "format_version",
            "unsupported version 2",
        ),
        (
            with(&|v| v["devices"][1]["device"] = v["devices"][0]["device"].clone()),
            422,
            "devices[1].device",
            "duplicate device",
        ),
        (
            with(&|v| v["devices"][2]["segment"] = json!(" ")),
            422,
            "devices[2].segment",
            "must not be empty",
        ),
        (
            with(&|v| v["devices"] = json!([])),
            422,
            "devices",
            "at least one device",
        ),
        (
            with(&|v| v["standing"] = json!({"start_s": 2.0, "end_s": 1.0})),
            422,
            "standing",
            "before end",
        ),
        (
            with(&|v| {
                v["findings"] = json!([{"kind": "left_right_swap", "severity": "error",
                    "devices": ["lfemur", "rfemur"], "message": "swapped, says the uploader"}])
            }),
            422,
            "findings",
            "swapped, says the uploader",
        ),
        (
            with(&|v| {
                v.as_object_mut().unwrap().remove("standing");
            }),
            400,
            "standing",
            "missing field",
        ),
        (
            with(&|v| v["devices"][0]["mount"] = json!([1.0, 0.0, 0.0])),
            400,
            "devices[0].mount",
            "",
        ),
        (
            with(&|v| v["heading_from"] = json!("compass")),
            400,
            "heading_from",
            "unknown variant",
        ),
        (json!([1, 2]), 400, "body", "object"),
    ];
    for (body, status, name, text) in cases {
        let (st, e) = s.post(&format!("{upload_path}{q}"), &analyst, &body).await;
        assert_eq!(st, status, "{body}: {e}");
        assert_eq!(field(&e), name, "{e}");
        assert!(
            e["error"]["message"].as_str().unwrap().contains(text),
            "{e}"
        );
    }
    // A warning is stored only when accepted.
    let warned = with(&|v| {
        v["findings"] = json!([{"kind": "heading_assumed", "severity": "warning",
            "devices": ["pelvis"], "message": "the heading is assumed"}])
    });
    let (st, e) = s.post(&upload_path, &analyst, &warned).await;
    assert_eq!((st, field(&e)), (422, "accept_warnings"), "{e}");
    assert_eq!(
        e["error"]["details"]["findings"][0]["kind"],
        "heading_assumed"
    );
    let (st, w) = s
        .post(
            &format!("{upload_path}?accept_warnings=true"),
            &analyst,
            &warned,
        )
        .await;
    assert_eq!(st, 201, "{w}");
    assert_eq!(w["version"], json!(5));
    let (st, e) = s
        .post(
            &format!("{upload_path}?accept_warnings=maybe"),
            &analyst,
            &warned,
        )
        .await;
    assert_eq!((st, field(&e)), (400, "accept_warnings"), "{e}");
    let (_, list) = s.get(&upload_path, &analyst).await;
    assert_eq!(list.as_array().unwrap().len(), 5, "refusals store nothing");

    // Attach: to the session, then read back; another subject's calibration is not found; a
    // session whose devices the calibration lacks is refused naming calibration_id.
    let attach = format!("{base}/sessions/{sid}/calibration");
    let (st, e) = s.get(&attach, &analyst).await;
    assert_eq!(st, 404, "{e}");
    let (st, at) = put(&s, &attach, &analyst, &json!({"calibration_id": c2["id"]})).await;
    assert_eq!(st, 200, "{at}");
    assert_eq!(at["id"], c2["id"]);
    let (st, at) = s.get(&attach, &operator).await;
    assert_eq!(st, 200, "{at}");
    assert_eq!(at["version"], json!(2));
    let other = subject(&s, &analyst, "other").await;
    let (st, oc) = s
        .post(
            &format!("/api/v1/subjects/{other}/calibrations{q}"),
            &analyst,
            &cal_json,
        )
        .await;
    assert_eq!(st, 201, "{oc}");
    assert_eq!(oc["version"], json!(1), "versions are per subject");
    let (st, e) = put(&s, &attach, &analyst, &json!({"calibration_id": oc["id"]})).await;
    assert_eq!((st, field(&e)), (404, "calibration_id"), "{e}");
    let mut renamed = session.clone();
    renamed.devices[0].name = "hip-unit".into();
    renamed.heading_device = "hip-unit".into();
    let renamed_sid = upload(&s, &analyst, sub, &renamed).await;
    let (st, e) = put(
        &s,
        &format!("{base}/sessions/{renamed_sid}/calibration"),
        &analyst,
        &json!({"calibration_id": c2["id"]}),
    )
    .await;
    assert_eq!((st, field(&e)), (422, "calibration_id"), "{e}");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("\"hip-unit\": not in the calibration"),
        "{e}"
    );
    let (st, e) = put(&s, &attach, &analyst, &json!({"calibration_id": "2"})).await;
    assert_eq!((st, field(&e)), (400, "calibration_id"), "{e}");
    // Detach: 204, then nothing attached.
    let (st, _) = delete(&s, &attach, &analyst).await;
    assert_eq!(st, 204);
    let (st, _) = s.get(&attach, &analyst).await;
    assert_eq!(st, 404);
    let (st, _) = delete(&s, &attach, &analyst).await;
    assert_eq!(st, 404);

    // Deleting the session (attached again) keeps its calibrations (session_id becomes null);
    // deleting the subject takes its calibrations with it, and only its own.
    let (st, e) = put(&s, &attach, &analyst, &json!({"calibration_id": c1["id"]})).await;
    assert_eq!(st, 200, "{e}");
    let (st, e) = delete(&s, &format!("{base}/sessions/{sid}"), &analyst).await;
    assert_eq!(st, 204, "{e}");
    let (_, g) = s.get(&format!("{base}/calibrations/1"), &analyst).await;
    assert_eq!(g["session_id"], Value::Null, "{g}");
    assert_eq!(g["calibration"], c1["calibration"]);
    assert_eq!(g["active"], json!(true));
    let (st, e) = delete(&s, &base, &analyst).await;
    assert_eq!(st, 204, "{e}");
    let (st, _) = s.get(&format!("{base}/calibrations"), &analyst).await;
    assert_eq!(st, 404);
    let (st, e) = put(
        &s,
        &format!("/api/v1/subjects/{other}/sessions/{sid}/calibration"),
        &analyst,
        &json!({"calibration_id": oc["id"]}),
    )
    .await;
    assert_eq!((st, field(&e)), (404, "session_id"), "{e}");
    let (_, list) = s
        .get(&format!("/api/v1/subjects/{other}/calibrations"), &analyst)
        .await;
    assert_eq!(list.as_array().unwrap().len(), 1, "{list}");
    s.stop().await;
}

/// Trial 16_15 through ideal virtual sensors after 2 s of standing in the zero pose, each device
/// mounted with a known random rotation: raw readings as a real unit would give them, with the
/// optical root for the heading and for training.
fn mounted_walk() -> CaptureSession {
    let p = data_file("cmu/subject16_snu_retargeted_30fps/16_15.bvh");
    let mut s = load_session(&p, &LoadOptions::with_noise(NoisePreset::Ideal, 0)).unwrap();
    let h0 = s.initial_heading.unwrap();
    let rz0 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), h0);
    let dt = s.frames[1].t - s.frames[0].t;
    let mut first = s.frames[0].clone();
    first.orientations = vec![Orientation::Quat(quat_to_wxyz(&rz0)); s.devices.len()];
    first.heading = None;
    let mut frames: Vec<_> = (0..(2.0 / dt) as usize).map(|_| first.clone()).collect();
    frames.extend(s.frames.iter().cloned().map(|mut f| {
        f.heading = None;
        f
    }));
    for (i, f) in frames.iter_mut().enumerate() {
        f.t = i as f64 * dt;
    }
    s.frames = frames;
    s.name = "16_15-mounted".into();
    let mut rng = Rng::for_stream(7, "mountings");
    let mis: Vec<UnitQuaternion<f64>> = (0..s.devices.len())
        .map(|_| {
            UnitQuaternion::from_euler_angles(
                rng.gauss(0.6),
                rng.gauss(0.6),
                rng.uniform() * std::f64::consts::TAU,
            )
        })
        .collect();
    for f in &mut s.frames {
        for (o, m) in f.orientations.iter_mut().zip(&mis) {
            let q = o.to_quaternion(&Default::default()).unwrap();
            *o = Orientation::Quat(quat_to_wxyz(&(q * m.inverse())));
        }
    }
    session_from_json(&session_to_json(&s)).unwrap()
}

/// A training job and an evaluation on a session with a calibration attached read it
/// calibrated: the model is, byte for byte, the one the engine trains on `Calibration::apply` of
/// the session (and not the one it trains on the raw readings), its digest differs from a model
/// of the same session without the calibration, and the evaluation's metrics are the engine's
/// on the calibrated session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_and_evaluation_read_a_session_through_its_calibration() {
    let mut s = TestServer::start("calibrations-train").await;
    let analyst = s.token("analyst", &[]).await;
    let sub = subject(&s, &analyst, "S16 mounted").await;
    let raw = mounted_walk();
    let sid = upload(&s, &analyst, sub, &raw).await;
    let base = format!("/api/v1/subjects/{sub}");

    // Trained without a calibration: the raw readings.
    let job = train(&s, &analyst, sub, &json!({"session_ids": [sid]})).await;
    assert_eq!(job["status"], json!("done"), "{job}");
    let (_, m1) = s.get(&format!("{base}/models/1"), &analyst).await;

    // Intervals given: the engine's calibration with the same options.
    let (st, given) = s
        .post(
            &format!("{base}/sessions/{sid}/calibrate"),
            &analyst,
            &json!({"standing": {"start_s": 0.2, "end_s": 1.8}, "walk": {"start_s": 2.1, "end_s": 8.0},
                    "accept_warnings": true}),
        )
        .await;
    assert_eq!(st, 201, "{given}");
    assert_eq!(given["version"], json!(1));
    let opts = CalibrationOptions {
        standing: Some(Interval {
            start_s: 0.2,
            end_s: 1.8,
        }),
        walk: Some(Interval {
            start_s: 2.1,
            end_s: 8.0,
        }),
        ..CalibrationOptions::default()
    };
    let local = calibrate(&raw, &opts).unwrap();
    let got: Calibration = serde_json::from_value(given["calibration"].clone()).unwrap();
    assert_eq!(got, local);
    assert_eq!(
        given["options"]["standing"],
        json!({"start_s": 0.2, "end_s": 1.8})
    );

    let (st, c) = s
        .post(
            &format!("{base}/sessions/{sid}/calibrate"),
            &analyst,
            &json!({"accept_warnings": true}),
        )
        .await;
    assert_eq!(st, 201, "{c}");
    assert_eq!(c["version"], json!(2));
    assert_eq!(c["calibration"]["heading_from"], json!("optical"));
    let cal: Calibration = serde_json::from_value(c["calibration"].clone()).unwrap();
    let (st, e) = put(
        &s,
        &format!("{base}/sessions/{sid}/calibration"),
        &analyst,
        &json!({"calibration_id": c["id"]}),
    )
    .await;
    assert_eq!(st, 200, "{e}");
    let job = train(&s, &analyst, sub, &json!({"session_ids": [sid]})).await;
    assert_eq!(job["status"], json!("done"), "{job}");
    assert_eq!(job["model_version"], json!(2));
    let (_, m2) = s.get(&format!("{base}/models/2"), &analyst).await;
    assert_ne!(
        m1["digest"], m2["digest"],
        "the calibration is part of what was trained on"
    );

    let calibrated = cal.apply(&raw).unwrap();
    let params = TrainParams::default();
    let want = train_model(&[&calibrated], &params).unwrap();
    let raw_model = train_model(&[&raw], &params).unwrap();
    let download = |v: i64| {
        let s = &s;
        let analyst = &analyst;
        let base = &base;
        async move {
            s.req(
                reqwest::Method::GET,
                &format!("{base}/models/{v}/download"),
                analyst,
            )
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
        }
    };
    assert_eq!(
        download(2).await,
        want.to_json(),
        "trained on the calibrated session"
    );
    assert_eq!(
        download(1).await,
        raw_model.to_json(),
        "trained on the raw session"
    );
    assert_ne!(want.to_json(), raw_model.to_json());

    // The evaluation of model 2 on the session reads it calibrated too.
    let (st, ev) = s
        .post(
            "/api/v1/evaluations",
            &analyst,
            &json!({"subject_id": sub, "model_version": 2, "session_ids": [sid]}),
        )
        .await;
    assert_eq!(st, 201, "{ev}");
    let local = evaluate_session(&want, &calibrated).unwrap();
    let got = &ev["result"]["sessions"][0]["manifold"];
    let want_metrics = serde_json::to_value(&local.manifold_metrics).unwrap();
    assert_eq!(got, &want_metrics, "{ev}");
    let on_raw = evaluate_session(&want, &raw).unwrap();
    assert_ne!(
        serde_json::to_value(&on_raw.manifold_metrics).unwrap(),
        want_metrics,
        "the raw session would evaluate differently"
    );
    s.stop().await;
}
