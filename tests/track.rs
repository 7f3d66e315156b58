//! Tracking without ground truth (issue 10, item 6): `posetrack track` on the built binary, and
//! track jobs of the service over real HTTP against a real server. The session tracked has its
//! optical positions stripped and a stretch of frames cut out (a gap); every answer is checked
//! against the engine's own run ([`track_session`]), bit for bit.

mod common;

use common::data_file;
use common::server::{TestServer, train, upload_bvh, wait_for_job};
use posetrack::core::calibration::Calibration;
use posetrack::core::model::{TrainParams, TranslationModel, train as train_model};
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::CaptureSession;
use posetrack::formats::import::{ImportOptions, import};
use posetrack::formats::json::session_to_json;
use posetrack::formats::track::{
    Origin, Track, TrackOptions, track_from_csv, track_from_json, track_session,
};
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};
use std::path::PathBuf;

const S16: &str = "cmu/subject16_snu_retargeted_30fps";
const TRAIN: [&str; 6] = ["16_11", "16_13", "16_15", "16_16", "16_17", "16_19"];
const WALK: &str = "snu_long_walks_30fps/walk_normal_left_135.bvh";

fn mems() -> LoadOptions {
    LoadOptions::with_noise(NoisePreset::Mems, 0)
}

/// A long walk through the virtual sensors with its optical positions (and the true initial
/// heading) taken away, and 2 s of frames (from 10 s on) cut out: a session as a field
/// recording would give it, with a packet-loss gap longer than the model's 1 s limit.
fn walk_without_positions() -> CaptureSession {
    let mut s = load_session(&data_file(WALK), &mems()).unwrap();
    assert!(s.has_ground_truth());
    s.name = "walk-no-gt".into();
    s.initial_heading = None;
    s.frames.retain(|f| !(10.0..12.0).contains(&f.t));
    for f in &mut s.frames {
        f.position = None;
    }
    assert!(!s.has_ground_truth());
    s.validate().unwrap();
    s
}

fn fresh_dir(name: &str) -> PathBuf {
    common::server::fresh_dir(name)
}

/// The path's horizontal extent, so a test can tell a drawn path from a standing one.
fn extent(t: &Track) -> f64 {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &t.points {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    (hi[0] - lo[0]).hypot(hi[1] - lo[1])
}

fn assert_same_track(got: &Track, want: &Track) {
    assert_eq!(got.points.len(), want.points.len());
    for (i, (a, b)) in got.points.iter().zip(&want.points).enumerate() {
        assert_eq!(a, b, "point {i}");
        assert_eq!(a.x.to_bits(), b.x.to_bits(), "point {i} x");
    }
}

/// `posetrack track` on a session without ground truth: CSV, JSON and GeoJSON files that read
/// back as the engine's track of the same session; the summary on stderr; GeoJSON without
/// `--origin` and a model of other devices refused with messages that say why.
#[test]
fn the_cli_tracks_a_session_without_ground_truth() {
    let dir = fresh_dir("track-cli");
    let train_sessions: Vec<CaptureSession> = TRAIN
        .iter()
        .map(|n| load_session(&data_file(&format!("{S16}/{n}.bvh")), &mems()).unwrap())
        .collect();
    let refs: Vec<&CaptureSession> = train_sessions.iter().collect();
    let model = train_model(&refs, &TrainParams::default()).unwrap();
    let model_path = dir.join("model.json");
    std::fs::write(&model_path, model.to_json()).unwrap();
    let session = walk_without_positions();
    let session_path = dir.join("session.json");
    std::fs::write(&session_path, session_to_json(&session)).unwrap();
    let want = track_session(&model, &session, &TrackOptions::default()).unwrap();
    assert!(want.summary().gaps >= 1, "the cut-out frames are a gap");
    assert!(extent(&want) > 1.0, "the walk moves");

    let run = |args: &[&str]| {
        let mut all = vec!["track"];
        all.extend_from_slice(args);
        posetrack(&all)
    };
    let s = session_path.to_str().unwrap();
    let m = model_path.to_str().unwrap();
    for ext in ["csv", "json"] {
        let to = dir.join(format!("walk.{ext}"));
        let (ok, _, err) = run(&[s, "--model", m, "--to", to.to_str().unwrap()]);
        assert!(ok, "{err}");
        let text = std::fs::read_to_string(&to).unwrap();
        let got = if ext == "csv" {
            track_from_csv(&text).unwrap()
        } else {
            track_from_json(&text).unwrap()
        };
        assert_same_track(&got, &want);
        let sm = want.summary();
        assert!(err.contains(&format!("{} frames", sm.frames)), "{err}");
        assert!(
            err.contains(&format!("path length {:.2} m", sm.path_length_m)),
            "{err}"
        );
        assert!(err.contains("mean speed"), "{err}");
    }
    // Standard output without --to: CSV.
    let (ok, out, err) = run(&[s, "--model", m]);
    assert!(ok, "{err}");
    assert_same_track(&track_from_csv(&out).unwrap(), &want);

    // GeoJSON: one position per frame, the first the origin.
    let geo = dir.join("walk.geojson");
    let (ok, _, err) = run(&[
        s,
        "--model",
        m,
        "--to",
        geo.to_str().unwrap(),
        "--origin",
        "55.9445,-3.1892,80",
    ]);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&geo).unwrap()).unwrap();
    let coords = v["features"][0]["geometry"]["coordinates"]
        .as_array()
        .unwrap();
    assert_eq!(coords.len(), want.points.len());
    let first: [f64; 3] = serde_json::from_value(coords[0].clone()).unwrap();
    assert_eq!(first, [-3.1892, 55.9445, 80.0]);
    let o: Origin = "55.9445,-3.1892,80".parse().unwrap();
    let last = want.points.last().unwrap();
    let [lon, lat, _] = o.to_wgs84(last.x, last.y, last.z);
    let c = coords.last().unwrap();
    assert!((c[0].as_f64().unwrap() - lon).abs() <= 5e-9, "{c}");
    assert!((c[1].as_f64().unwrap() - lat).abs() <= 5e-9, "{c}");

    // A start heading turns the whole path: the same length, another end.
    let (ok, out, err) = run(&[s, "--model", m, "--initial-heading", "-1.5"]);
    assert!(ok, "{err}");
    let turned = track_from_csv(&out).unwrap();
    let h = track_session(
        &model,
        &session,
        &TrackOptions {
            initial_heading: Some(-1.5),
            ..TrackOptions::default()
        },
    )
    .unwrap();
    assert_same_track(&turned, &h);
    assert!((turned.summary().path_length_m - want.summary().path_length_m).abs() < 1e-6);

    // Refusals.
    let (ok, _, err) = run(&[s, "--model", m, "--to", geo.to_str().unwrap()]);
    assert!(
        !ok && err.contains("origin") && err.contains("LAT,LON"),
        "{err}"
    );
    let mut fewer = session.clone();
    fewer.devices.truncate(3);
    for f in &mut fewer.frames {
        f.orientations.truncate(3);
    }
    let fewer_path = dir.join("fewer.json");
    std::fs::write(&fewer_path, session_to_json(&fewer)).unwrap();
    let (ok, _, err) = run(&[fewer_path.to_str().unwrap(), "--model", m]);
    assert!(!ok, "{err}");
    for d in ["ltibia", "rtibia", "lfoot", "rfoot"] {
        assert!(err.contains(d), "the missing device {d} is named: {err}");
    }
}

/// Runs the built binary with `args`: (success, stdout, stderr).
fn posetrack(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_posetrack"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A real recording without ground truth: x-io's IMU-Mocap capture (seven x-IMU3 units on the
/// pelvis, thighs, shanks and feet; standing, then walking with kicks and turns), calibrated by
/// `posetrack calibrate` and tracked by `posetrack track` straight from its unit folders with a
/// model trained on the S16 trials' virtual sensors (the same seven device names). The CSV is
/// the engine's track of the imported, calibrated session, bit for bit; the GeoJSON has one
/// position per frame.
#[test]
fn the_cli_tracks_the_x_io_recording() {
    let dir = fresh_dir("track-xio");
    let rec = data_file("imu/xio_imu_mocap_logged_lower_body");
    let sessions: Vec<CaptureSession> = TRAIN
        .iter()
        .map(|n| load_session(&data_file(&format!("{S16}/{n}.bvh")), &mems()).unwrap())
        .collect();
    let refs: Vec<&CaptureSession> = sessions.iter().collect();
    let model = train_model(&refs, &TrainParams::default()).unwrap();
    let m = dir.join("model.json");
    std::fs::write(&m, model.to_json()).unwrap();
    let cal = dir.join("calibration.json");
    let (r, m, c) = (
        rec.to_str().unwrap(),
        m.to_str().unwrap(),
        cal.to_str().unwrap(),
    );
    let (ok, _, err) = posetrack(&["calibrate", r, "--to", c]);
    assert!(ok, "{err}");
    let csv = dir.join("xio.csv");
    let (ok, _, err) = posetrack(&[
        "track",
        r,
        "--model",
        m,
        "--calibration",
        c,
        "--to",
        csv.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    eprintln!("{err}");

    let mut opts = ImportOptions::default();
    opts.assemble.name = "xio_imu_mocap_logged_lower_body".into();
    let session = import(std::slice::from_ref(&rec), &opts).unwrap().session;
    assert!(
        !session.has_ground_truth(),
        "the recording has no optical positions"
    );
    let calibration = Calibration::from_json(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    let calibrated = calibration.apply(&session).unwrap();
    let want = track_session(&model, &calibrated, &TrackOptions::default()).unwrap();
    let got = track_from_csv(&std::fs::read_to_string(&csv).unwrap()).unwrap();
    assert_same_track(&got, &want);
    let sm = got.summary();
    assert_eq!(sm.frames, session.frames.len());
    assert!(
        sm.path_length_m.is_finite() && sm.path_length_m > 0.1,
        "{sm:?}"
    );
    assert!(err.contains(&format!("{} frames", sm.frames)), "{err}");

    let geo = dir.join("xio.geojson");
    let (ok, _, err) = posetrack(&[
        "track",
        r,
        "--model",
        m,
        "--calibration",
        c,
        "--to",
        geo.to_str().unwrap(),
        "--origin",
        "55.9445,-3.1892",
    ]);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&geo).unwrap()).unwrap();
    let coords = v["features"][0]["geometry"]["coordinates"]
        .as_array()
        .unwrap();
    assert_eq!(coords.len(), sm.frames);
}

/// Devices matched by name: a session with the model's devices in another order, and one more
/// device, gives the same track.
#[test]
fn devices_are_matched_by_name_in_any_order() {
    let sessions: Vec<CaptureSession> = TRAIN[..3]
        .iter()
        .map(|n| load_session(&data_file(&format!("{S16}/{n}.bvh")), &mems()).unwrap())
        .collect();
    let refs: Vec<&CaptureSession> = sessions.iter().collect();
    let model = train_model(&refs, &TrainParams::default()).unwrap();
    let s = walk_without_positions();
    let want = track_session(&model, &s, &TrackOptions::default()).unwrap();
    let mut r = s.clone();
    r.devices.reverse();
    let mut extra = r.devices[0].clone();
    extra.name = "spare".into();
    r.devices.push(extra);
    for f in &mut r.frames {
        f.orientations.reverse();
        let o = f.orientations[0];
        f.orientations.push(o);
    }
    r.validate().unwrap();
    let got = track_session(&model, &r, &TrackOptions::default()).unwrap();
    assert_same_track(&got, &want);
}

/// With the true start (position and heading) the track of a session with ground truth is
/// exactly what evaluation's tracker gives.
#[test]
fn the_track_is_evaluations_tracker_run() {
    let sessions: Vec<CaptureSession> = TRAIN[..3]
        .iter()
        .map(|n| load_session(&data_file(&format!("{S16}/{n}.bvh")), &mems()).unwrap())
        .collect();
    let refs: Vec<&CaptureSession> = sessions.iter().collect();
    let model: TranslationModel = train_model(&refs, &TrainParams::default()).unwrap();
    let s = load_session(&data_file(WALK), &mems()).unwrap();
    let e = posetrack::core::eval::evaluate_session(&model, &s).unwrap();
    let t = track_session(
        &model,
        &s,
        &TrackOptions {
            initial_position: e.truth[0],
            initial_heading: s.initial_heading,
        },
    )
    .unwrap();
    let got: Vec<[f64; 3]> = t.points.iter().map(|p| [p.x, p.y, p.z]).collect();
    assert_eq!(got, e.manifold);
}

/// Uploads a session as its JSON; returns its id.
async fn upload_json(s: &TestServer, token: &str, subject: i64, session: &CaptureSession) -> i64 {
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
    assert_eq!(v["sessions"][0]["has_ground_truth"], json!(false), "{v}");
    v["sessions"][0]["id"].as_i64().unwrap()
}

async fn get_text(s: &TestServer, path: &str, token: &str) -> (u16, String, String) {
    let r = s
        .req(reqwest::Method::GET, path, token)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let ctype = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (status, ctype, r.text().await.unwrap())
}

/// The field an error names, with its status.
fn status_field((st, e): (u16, Value)) -> (u16, Value) {
    (st, e["error"]["details"]["field"].clone())
}

/// A server with a subject, a model trained on six S16 trials (version 1), and the long walk
/// without positions stored.
struct Fixture {
    s: TestServer,
    analyst: String,
    operator: String,
    subject: i64,
    walk_id: i64,
    walk: CaptureSession,
    training_job: i64,
}

async fn fixture() -> Fixture {
    let s = TestServer::start("track-job").await;
    let analyst = s.token("analyst", &[]).await;
    let operator = s.token("operator", &[]).await;
    let (_, subj) = s
        .post("/api/v1/subjects", &analyst, &json!({"name": "S16"}))
        .await;
    let subject = subj["id"].as_i64().unwrap();
    let files: Vec<PathBuf> = TRAIN
        .iter()
        .map(|n| data_file(&format!("{S16}/{n}.bvh")))
        .collect();
    let train_ids = upload_bvh(&s, &analyst, subject, &files).await;
    let trained = train(&s, &analyst, subject, &json!({"session_ids": train_ids})).await;
    assert_eq!(trained["status"], json!("done"), "{trained}");
    let walk = walk_without_positions();
    let walk_id = upload_json(&s, &analyst, subject, &walk).await;
    Fixture {
        training_job: trained["id"].as_i64().unwrap(),
        s,
        analyst,
        operator,
        subject,
        walk_id,
        walk,
    }
}

/// Starts a track job with `body` on session `session` and waits for it; returns its id.
async fn track_job(f: &Fixture, session: i64, body: &Value) -> i64 {
    let path = format!("/api/v1/subjects/{}/sessions/{session}/track", f.subject);
    let (st, job) = f.s.post(&path, &f.analyst, body).await;
    assert_eq!(st, 202, "{job}");
    assert_eq!(job["request"]["kind"], json!("track"), "{job}");
    let jid = job["id"].as_i64().unwrap();
    let done = wait_for_job(&f.s, &f.analyst, jid).await;
    assert_eq!(done["status"], json!("done"), "{done}");
    assert_eq!(done["progress"], json!(1.0), "{done}");
    jid
}

/// The engine's track of the walk as stored, with the stored model version 1.
async fn engine_track(f: &Fixture) -> Track {
    let r =
        f.s.req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{}/models/1/download", f.subject),
            &f.analyst,
        )
        .send()
        .await
        .unwrap();
    let model = TranslationModel::from_json(&r.text().await.unwrap()).unwrap();
    track_session(&model, &f.walk, &TrackOptions::default()).unwrap()
}

/// The result of job `jid` in the three formats, equal to `want`; the GeoJSON from the
/// request's origin or one given with the download.
async fn check_downloads(f: &Fixture, jid: i64, want: &Track) {
    let result = format!("/api/v1/jobs/{jid}/track");
    let (st, ctype, csv) = get_text(&f.s, &format!("{result}?format=csv"), &f.analyst).await;
    assert_eq!((st, ctype.as_str()), (200, "text/csv"), "{csv}");
    assert_same_track(&track_from_csv(&csv).unwrap(), want);
    let (st, ctype, text) = get_text(&f.s, &format!("{result}?format=json"), &f.analyst).await;
    assert_eq!((st, ctype.as_str()), (200, "application/json"), "{text}");
    assert_same_track(&track_from_json(&text).unwrap(), want);
    let (_, _, default) = get_text(&f.s, &result, &f.analyst).await;
    assert_eq!(default, csv, "CSV is the default");
    for (query, origin) in [
        ("", [55.9445, -3.1892, 0.0]),
        ("&lat=48.8584&lon=2.2945&height=35", [48.8584, 2.2945, 35.0]),
    ] {
        let url = format!("{result}?format=geojson{query}");
        let (st, ctype, geo) = get_text(&f.s, &url, &f.analyst).await;
        assert_eq!((st, ctype.as_str()), (200, "application/geo+json"), "{geo}");
        let v: Value = serde_json::from_str(&geo).unwrap();
        let c = v["features"][0]["geometry"]["coordinates"]
            .as_array()
            .unwrap();
        assert_eq!(c.len(), want.points.len());
        let first: [f64; 3] = serde_json::from_value(c[0].clone()).unwrap();
        assert_eq!(first, [origin[1], origin[0], origin[2]], "{query}");
    }
}

/// A track job on a stored session without positions: 202 and a job whose progress rises to
/// done, the result in CSV, JSON and GeoJSON equal to the engine's track, the subject's list.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_job_tracks_a_stored_session_without_positions() {
    let mut f = fixture().await;
    // No model version: the active one. The origin is kept for the GeoJSON.
    let origin = json!({"origin": {"lat": 55.9445, "lon": -3.1892}});
    let jid = track_job(&f, f.walk_id, &origin).await;
    let (_, job) = f.s.get(&format!("/api/v1/jobs/{jid}"), &f.analyst).await;
    assert_eq!(job["model_version"], json!(1), "{job}");
    assert_eq!(job["stage"], json!("done"), "{job}");
    let want = engine_track(&f).await;
    assert!(want.summary().gaps >= 1);
    check_downloads(&f, jid, &want).await;

    let (st, list) =
        f.s.get(
            &format!("/api/v1/subjects/{}/tracks", f.subject),
            &f.analyst,
        )
        .await;
    assert_eq!(st, 200, "{list}");
    let item = &list[0];
    let sm = want.summary();
    assert_eq!(item["job_id"], json!(jid));
    assert_eq!(item["session_id"], json!(f.walk_id));
    assert_eq!(item["session_name"], json!("walk-no-gt"));
    assert_eq!(item["frames"], json!(sm.frames));
    assert_eq!(item["gaps"], json!(sm.gaps));
    assert_eq!(item["path_length_m"].as_f64().unwrap(), sm.path_length_m);
    assert_eq!(item["origin"], json!([55.9445, -3.1892, 0.0]));
    f.s.stop().await;
}

/// Requests refused when made: unknown session, model version or calibration 404 naming the
/// field; a bad origin or an unknown field 400; an operator 403; a model whose devices the
/// session lacks 422 naming the missing devices.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn track_requests_are_checked_when_made() {
    let mut f = fixture().await;
    let (s, a, sub) = (&f.s, f.analyst.as_str(), f.subject);
    let path = format!("/api/v1/subjects/{sub}/sessions/{}/track", f.walk_id);
    let unknown = format!("/api/v1/subjects/{sub}/sessions/9999/track");
    for (url, body, want) in [
        (&unknown, json!({}), (404, json!("session_id"))),
        (
            &path,
            json!({"model_version": 7}),
            (404, json!("model_version")),
        ),
        (
            &path,
            json!({"calibration_id": 5}),
            (404, json!("calibration_id")),
        ),
        (
            &path,
            json!({"origin": {"lat": 95, "lon": 0}}),
            (400, json!("origin.lat")),
        ),
        (
            &path,
            json!({"initial_heading": 1e9}),
            (400, json!("initial_heading")),
        ),
        (&path, json!({"nope": 1}), (400, json!("nope"))),
    ] {
        assert_eq!(status_field(s.post(url, a, &body).await), want, "{body}");
    }
    let (st, e) = s.post(&path, &f.operator, &json!({})).await;
    assert_eq!(st, 403, "{e}");

    // A session with three of the model's seven devices.
    let mut fewer = f.walk.clone();
    fewer.name = "three-devices".into();
    fewer.devices.truncate(3);
    for fr in &mut fewer.frames {
        fr.orientations.truncate(3);
    }
    let fewer_id = upload_json(s, a, sub, &fewer).await;
    let url = format!("/api/v1/subjects/{sub}/sessions/{fewer_id}/track");
    let (st, e) = s.post(&url, a, &json!({"model_version": 1})).await;
    assert_eq!(st, 422, "{e}");
    assert_eq!(
        e["error"]["details"]["missing_devices"],
        json!(["ltibia", "rtibia", "lfoot", "rfoot"]),
        "{e}"
    );
    let message = e["error"]["message"].as_str().unwrap();
    assert!(message.contains("rfoot"), "{e}");
    f.s.stop().await;
}

/// Downloads refused: GeoJSON without any origin (or half of one) 422, a bad format or
/// coordinate 400, a training job's id or a missing job 404, an operator 403.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn track_downloads_are_checked() {
    let mut f = fixture().await;
    let jid = track_job(&f, f.walk_id, &json!({"initial_heading": 0.5})).await;
    let (s, a) = (&f.s, f.analyst.as_str());
    let result = format!("/api/v1/jobs/{jid}/track");
    for (query, want) in [
        ("?format=geojson", (422, json!("origin"))),
        ("?format=geojson&lat=1", (422, json!("lon"))),
        ("?format=kml", (400, json!("format"))),
        ("?lat=1&lon=200", (400, json!("lon"))),
    ] {
        let got = status_field(s.get(&format!("{result}{query}"), a).await);
        assert_eq!(got, want, "{query}");
    }
    // CSV and JSON do not read an origin.
    let (st, _, _) = get_text(s, &format!("{result}?lat=1"), a).await;
    assert_eq!(st, 200);
    let training = format!("/api/v1/jobs/{}/track", f.training_job);
    assert_eq!(s.get(&training, a).await.0, 404);
    assert_eq!(s.get("/api/v1/jobs/999/track", a).await.0, 404);
    assert_eq!(s.get(&result, &f.operator).await.0, 403);
    let list = format!("/api/v1/subjects/{}/tracks", f.subject);
    assert_eq!(s.get(&list, &f.operator).await.0, 403);
    let (st, list) = s.get(&list, a).await;
    assert_eq!((st, list.as_array().unwrap().len()), (200, 1), "{list}");
    f.s.stop().await;
}

/// A real recording without positions over HTTP: the x-io IMU-Mocap session (imported) stored,
/// calibrated by the service from its standing interval and walk, the calibration attached to it;
/// a track job without `calibration_id` applies the attached one, and its result is the engine's
/// track of the calibrated session, bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_recording_is_tracked_with_its_attached_calibration() {
    let mut f = fixture().await;
    let mut opts = ImportOptions::default();
    opts.assemble.name = "xio-imu-mocap".into();
    let rec = data_file("imu/xio_imu_mocap_logged_lower_body");
    let session = import(std::slice::from_ref(&rec), &opts).unwrap().session;
    let (s, a, sub) = (&f.s, f.analyst.as_str(), f.subject);
    let xio = upload_json(s, a, sub, &session).await;
    let (st, cal) = s
        .post(
            &format!("/api/v1/subjects/{sub}/sessions/{xio}/calibrate"),
            a,
            &json!({"accept_warnings": true}),
        )
        .await;
    assert_eq!(st, 201, "{cal}");
    let cal_id = cal["id"].as_i64().unwrap();
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::PUT,
                &format!("/api/v1/subjects/{sub}/sessions/{xio}/calibration"),
                a,
            )
            .json(&json!({"calibration_id": cal_id})),
        )
        .await;
    assert!((200..300).contains(&st), "{st} {v}");

    let jid = track_job(&f, xio, &json!({})).await;
    let (_, job) = f.s.get(&format!("/api/v1/jobs/{jid}"), a).await;
    assert_eq!(job["request"]["calibration_id"], json!(cal_id), "{job}");
    let calibration = Calibration::from_json(&cal["calibration"].to_string()).unwrap();
    let calibrated = calibration.apply(&session).unwrap();
    let r =
        f.s.req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sub}/models/1/download"),
            a,
        )
        .send()
        .await
        .unwrap();
    let model = TranslationModel::from_json(&r.text().await.unwrap()).unwrap();
    let want = track_session(&model, &calibrated, &TrackOptions::default()).unwrap();
    let (st, _, csv) = get_text(&f.s, &format!("/api/v1/jobs/{jid}/track"), a).await;
    assert_eq!(st, 200, "{csv}");
    assert_same_track(&track_from_csv(&csv).unwrap(), &want);
    let (_, list) = f.s.get(&format!("/api/v1/subjects/{sub}/tracks"), a).await;
    assert_eq!(list[0]["calibration_id"], json!(cal_id), "{list}");
    f.s.stop().await;
}
