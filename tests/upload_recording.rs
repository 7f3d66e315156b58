//! A real recording uploaded over HTTP as its vendor files (multipart `recording` parts named by
//! their path inside the recording): stored as one session exactly as `posetrack import` reads
//! the same files from disk; bad paths, unmapped units and a broken file refused with the file
//! named, and nothing stored.

mod common;

use common::server::TestServer;
use posetrack::formats::import::{ImportOptions, import};
use serde_json::{Value, json};
use std::path::Path;

/// Every file under `dir` as a `recording` part named by its path relative to `base`.
fn parts(form: reqwest::multipart::Form, base: &Path, dir: &Path) -> reqwest::multipart::Form {
    let mut form = form;
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            form = parts(form, base, &p);
        } else {
            let rel = p.strip_prefix(base).unwrap().to_string_lossy().into_owned();
            form = form.part(
                "recording",
                reqwest::multipart::Part::bytes(std::fs::read(&p).unwrap()).file_name(rel),
            );
        }
    }
    form
}

async fn upload(s: &TestServer, subject: i64, form: reqwest::multipart::Form) -> (u16, Value) {
    s.call(
        s.req(
            reqwest::Method::POST,
            &format!("/api/v1/subjects/{subject}/sessions"),
            &s.admin,
        )
        .multipart(form),
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_recording_uploads_as_one_session() {
    let mut s = TestServer::start("upload-recording").await;
    let (st, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "x-io"}))
        .await;
    assert_eq!(st, 201, "{subj}");
    let id = subj["id"].as_i64().unwrap();
    let imu = common::data_dir().join("imu");

    // The x-io IMU-Mocap recording: seven unit folders, 21 files.
    let xio = imu.join("xio_imu_mocap_logged_lower_body");
    let form = parts(
        reqwest::multipart::Form::new().text("name", "xio"),
        &xio,
        &xio,
    );
    let (st, v) = upload(&s, id, form).await;
    assert_eq!(st, 201, "{v}");
    let row = &v["sessions"][0];
    assert_eq!(row["source"], json!("recording"), "{v}");
    let local = import(std::slice::from_ref(&xio), &ImportOptions::default())
        .unwrap()
        .session;
    assert_eq!(row["frames"], json!(local.frames.len()), "{v}");
    assert_eq!(row["devices"].as_array().unwrap().len(), 7);
    // The stored body is the same session as the local import (the name aside).
    let sid = row["id"].as_i64().unwrap();
    let (st, stored) = s
        .get(
            &format!("/api/v1/subjects/{id}/sessions/{sid}/frames"),
            &s.admin,
        )
        .await;
    assert_eq!(st, 200, "{stored}");
    let first = &stored["frames"][10]["orientations"][3]["quat"];
    let want: Vec<f64> = match local.frames[10].orientations[3] {
        posetrack::core::session::Orientation::Quat(q) => q.to_vec(),
        _ => unreachable!(),
    };
    let got: Vec<f64> = first
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(got, want);

    // The MTw files need the serial-to-segment mapping; without it, 400 naming the unit.
    let mtw = imu.join("xsens-opensense-walking/mtw_mt_manager");
    let (st, e) = upload(&s, id, parts(reqwest::multipart::Form::new(), &mtw, &mtw)).await;
    assert_eq!(st, 400, "{e}");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("00B421E6") && msg.contains("segment mapping"),
        "{e}"
    );
    assert_eq!(e["error"]["details"]["field"], json!("recording"), "{e}");
    let map = "00B42268=ignore,00B42279=pelvis,00B4227D=rtibia,00B4227C=rfemur,00B421ED=ltibia,\
               00B421EE=lfemur,00B421EF=rfoot,00B421E6=lfoot";
    let form = parts(
        reqwest::multipart::Form::new().text("segments", map),
        &mtw,
        &mtw,
    );
    let (st, v) = upload(&s, id, form).await;
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["sessions"][0]["frames"], json!(2432), "{v}");

    // A path leaving the recording, and a broken file: 400, the part named, nothing stored.
    let evil = reqwest::multipart::Form::new().part(
        "recording",
        reqwest::multipart::Part::bytes(b"x".to_vec()).file_name("../escape.csv"),
    );
    let (st, e) = upload(&s, id, evil).await;
    assert_eq!(st, 400, "{e}");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("relative path"),
        "{e}"
    );
    // A file where another part needs a folder: 400, not a server error.
    let clash = reqwest::multipart::Form::new()
        .part(
            "recording",
            reqwest::multipart::Part::bytes(b"x".to_vec()).file_name("a.csv"),
        )
        .part(
            "recording",
            reqwest::multipart::Part::bytes(b"y".to_vec()).file_name("a.csv/b.csv"),
        );
    let (st, e) = upload(&s, id, clash).await;
    assert_eq!(st, 400, "{e}");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("cannot be placed"),
        "{e}"
    );
    let unit = xio.join("Left Foot 64F0EBCE (UDP)");
    let mut form = reqwest::multipart::Form::new();
    for f in ["Command.json", "Inertial.csv", "Magnetometer.csv"] {
        form = form.part(
            "recording",
            reqwest::multipart::Part::bytes(std::fs::read(unit.join(f)).unwrap())
                .file_name(format!("Left Foot 64F0EBCE (UDP)/{f}")),
        );
    }
    let mut q = std::fs::read_to_string(unit.join("Quaternion.csv")).unwrap();
    q.push_str("1.0,not a number,0,0,0\n");
    form = form.part(
        "recording",
        reqwest::multipart::Part::bytes(q.into_bytes())
            .file_name("Left Foot 64F0EBCE (UDP)/Quaternion.csv"),
    );
    let (st, e) = upload(&s, id, form).await;
    assert_eq!(st, 400, "{e}");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(
        msg.starts_with("Left Foot 64F0EBCE (UDP)/Quaternion.csv"),
        "{e}"
    );
    let (_, list) = s
        .get(&format!("/api/v1/subjects/{id}/sessions"), &s.admin)
        .await;
    assert_eq!(list.as_array().unwrap().len(), 2, "{list}");
    // Mixed with mocap files: refused.
    let mixed = reqwest::multipart::Form::new()
        .part(
            "recording",
            reqwest::multipart::Part::bytes(b"x".to_vec()).file_name("a.csv"),
        )
        .part(
            "file",
            reqwest::multipart::Part::bytes(b"x".to_vec()).file_name("b.bvh"),
        );
    let (st, e) = upload(&s, id, mixed).await;
    assert_eq!(st, 400, "{e}");
    s.stop().await;
}

/// A session file whose times are microseconds (as a gateway's device clock writes them) is
/// refused with the unit named, instead of every interval becoming a gap.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn microsecond_times_are_refused_with_the_unit() {
    let mut s = TestServer::start("upload-us").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "us"}))
        .await;
    let id = subj["id"].as_i64().unwrap();
    let p = common::data_file("cmu/subject16_snu_retargeted_30fps/16_15.bvh");
    let opts = posetrack::protocols::LoadOptions::default();
    let mut session = posetrack::protocols::load_session(&p, &opts).unwrap();
    for f in &mut session.frames {
        f.t *= 1e6;
    }
    let body: Value =
        serde_json::from_str(&posetrack::formats::json::session_to_json(&session)).unwrap();
    let (st, e) = s
        .post(&format!("/api/v1/subjects/{id}/sessions"), &s.admin, &body)
        .await;
    assert_eq!(st, 400, "{e}");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(msg.contains("looks like microseconds"), "{e}");
    assert_eq!(e["error"]["details"]["field"], json!("frames[].t"), "{e}");
    s.stop().await;
}
