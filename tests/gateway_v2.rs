//! Protocol 2 of the gateway socket end to end: a real server on port 0 with a fresh database
//! per test, a model trained as tests/service.rs trains one, and a gateway over a real
//! WebSocket sending named devices, per-device samples on their own clocks, raw inertial
//! samples and a calibration. Where the service's answer can be derived offline (the same
//! resampling and the same AHRS through the engine's tracker), it is checked bit for bit.

mod common;

use common::server::{TestServer, Ws, close_code, recv, send, send_valid};
use common::{data_dir, data_file};
use futures_util::{SinkExt, StreamExt};
use posetrack::core::model::TranslationModel;
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::{CaptureSession, Orientation};
use posetrack::core::sync::{Grid, resample_quat, resample_quat_at, resample_vec3_at};
use posetrack::core::tracker::{Estimate, Sample, Tracker, TrackerConfig};
use posetrack::formats::assemble::{AssembleOptions, assemble, segment_of};
use posetrack::formats::recording::ImuRecording;
use posetrack::formats::xio::read_ximu3_recording;
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

const S16: &str = "cmu/subject16_snu_retargeted_30fps";
const XIO: &str = "imu/xio_imu_mocap_logged_lower_body";

/// A subject with a model trained on two S16 walks: [`common::server::trained_s16`].
async fn trained(s: &TestServer) -> (i64, String, TranslationModel) {
    common::server::trained_s16(s, "S").await
}

fn s16(name: &str) -> CaptureSession {
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    load_session(&data_file(&format!("{S16}/{name}.bvh")), &opts).unwrap()
}

fn quat(o: &Orientation) -> [f64; 4] {
    match o {
        Orientation::Quat(q) => *q,
        Orientation::Euler(_) => panic!("virtual sensors write quaternions"),
    }
}

/// The engine's estimates for frames of quaternions (model device order) at times `t`.
fn engine(model: &TranslationModel, t: &[f64], q: &[Vec<[f64; 4]>]) -> Vec<Estimate> {
    let mut tr = Tracker::new(model, TrackerConfig::at(model, [0.0; 3])).unwrap();
    t.iter()
        .zip(q)
        .map(|(&t, q)| {
            let o: Vec<Orientation> = q.iter().map(|q| Orientation::Quat(*q)).collect();
            tr.step(&Sample {
                t,
                orientations: &o,
                heading: None,
            })
            .unwrap()
        })
        .collect()
}

/// The estimate fields bit for bit.
fn assert_same(got: &Value, want: &Estimate, what: &str) {
    assert_eq!(got["t"].as_f64().unwrap(), want.t, "{what}: t {got}");
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        assert_eq!(
            got[axis].as_f64().unwrap(),
            want.position[k],
            "{what}: {axis} {got}"
        );
    }
    assert_eq!(got["heading"].as_f64().unwrap(), want.heading, "{what}");
    assert_eq!(
        got["cluster"].as_u64().map(|c| c as u32),
        want.cluster,
        "{what}"
    );
    assert_eq!(got["gap"].as_bool().unwrap(), want.gap, "{what}");
    // The uncertainty, as the tracker gave it (within 1e-12; forwarded, so in fact exact).
    let near = |name: &str, g: &Value, w: f64| {
        let g = g
            .as_f64()
            .unwrap_or_else(|| panic!("{what}: {name} missing: {got}"));
        assert!((g - w).abs() <= 1e-12, "{what}: {name} {g} vs engine {w}");
    };
    near("sigma_m", &got["sigma_m"], want.sigma_m);
    near("novelty", &got["novelty"], want.novelty);
    let cov = got["cov"].as_array().expect("cov");
    assert_eq!(cov.len(), 3, "{what}: {got}");
    for (c, w) in cov.iter().zip(want.cov) {
        near("cov", c, w);
    }
    assert_eq!(
        got["novel"].as_bool(),
        Some(want.novel),
        "{what}: novel {got}"
    );
}

/// Opens a stream; returns the socket and the `opened` message.
async fn open(s: &TestServer, token: &str, open: Value) -> (Ws, Value) {
    let mut ws = s.ws("/api/v1/ws/gateway", token).await;
    send_valid(&mut ws, &open).await;
    let opened = recv(&mut ws).await;
    assert_eq!(opened["type"], "opened", "{opened}");
    (ws, opened)
}

/// Sends every message (each checked against the schema), then `close`, reading concurrently
/// (the answers do not come one per message); returns every message received before `closed`.
async fn stream_all(ws: Ws, msgs: Vec<Value>) -> Vec<Value> {
    let (mut tx, mut rx) = ws.split();
    let reader = tokio::spawn(async move {
        let mut got = Vec::new();
        loop {
            let m = tokio::time::timeout(Duration::from_secs(60), rx.next())
                .await
                .expect("a message within 60 s")
                .expect("socket open")
                .expect("no socket error");
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            common::schema::assert_from_service(&v);
            if v["type"] == "closed" {
                return got;
            }
            got.push(v);
        }
    });
    for m in msgs
        .iter()
        .chain(std::iter::once(&json!({"type": "close"})))
    {
        let g = common::schema::check_message("gateway_to_service", m);
        assert!(g.is_ok(), "{g:?}");
        tx.send(Message::Text(m.to_string().into())).await.unwrap();
    }
    reader.await.unwrap()
}

/// The estimates among received messages (panics on an error message).
fn estimates(msgs: &[Value]) -> Vec<Value> {
    let mut out = Vec::new();
    for m in msgs {
        match m["type"].as_str().unwrap() {
            "estimates" => out.extend(m["estimates"].as_array().unwrap().iter().cloned()),
            "calibration" => {}
            other => panic!("unexpected {other}: {m}"),
        }
    }
    out
}

fn devices_of(model: &TranslationModel) -> Vec<String> {
    model
        .features
        .devices
        .iter()
        .map(|d| d.name.clone())
        .collect()
}

/// A model device missing from `open` is refused with an error that lists it, before the close
/// (4400); so are protocol 2's fields on a protocol-1 open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_without_every_model_device_is_refused_listing_the_missing_ones() {
    let mut s = TestServer::start("v2-missing").await;
    let (sid, gw, _) = trained(&s).await;
    let mut ws = s.ws("/api/v1/ws/gateway", &gw).await;
    send_valid(
        &mut ws,
        &json!({"type": "open", "subject_id": sid, "protocol": 2,
                "devices": ["pelvis", {"name": "lfemur", "segment": "lfemur"}, "rfemur", "lfoot"]}),
    )
    .await;
    let e = recv(&mut ws).await;
    assert_eq!(e["type"], "error", "{e}");
    assert_eq!(e["field"], "devices", "{e}");
    let m = e["message"].as_str().unwrap();
    assert!(m.contains("missing ltibia, rtibia, rfoot"), "{m}");
    assert_eq!(close_code(&mut ws).await.0, 4400);
    // A segment that is not the model's.
    let mut ws = s.ws("/api/v1/ws/gateway", &gw).await;
    send(
        &mut ws,
        &json!({"type": "open", "subject_id": sid, "protocol": 2,
                "devices": [{"name": "lfemur", "segment": "rfemur"}]}),
    )
    .await;
    let e = recv(&mut ws).await;
    assert_eq!(e["field"], "devices[0].segment", "{e}");
    assert_eq!(close_code(&mut ws).await.0, 4400);
    // Protocol 2's fields without protocol 2.
    let mut ws = s.ws("/api/v1/ws/gateway", &gw).await;
    send(
        &mut ws,
        &json!({"type": "open", "subject_id": sid, "time_unit": "us"}),
    )
    .await;
    let e = recv(&mut ws).await;
    assert_eq!(e["field"], "time_unit", "{e}");
    assert_eq!(close_code(&mut ws).await.0, 4400);
    s.stop().await;
}

/// The same frames as protocol 1's samples and as protocol 2's named device samples (devices
/// in another order, an extra device the model does not use, quaternions as `xyzw`) give the
/// same estimates bit for bit: on a grid whose times are the samples' times, protocol 2's
/// resampling takes every sample as it is.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn named_devices_in_any_order_and_xyzw_give_protocol_1s_estimates() {
    let mut s = TestServer::start("v2-named").await;
    let (sid, gw, model) = trained(&s).await;
    let session = s16("16_15");
    let names = devices_of(&model);
    assert_eq!(
        session
            .devices
            .iter()
            .map(|d| d.name.clone())
            .collect::<Vec<_>>(),
        names
    );
    let dt = 1.0 / 30.0;
    let t: Vec<f64> = (0..session.frames.len()).map(|i| i as f64 * dt).collect();
    let q: Vec<Vec<[f64; 4]>> = session
        .frames
        .iter()
        .map(|f| f.orientations.iter().map(quat).collect())
        .collect();

    // Protocol 1.
    let (v1, _) = open(&s, &gw, json!({"type": "open", "subject_id": sid})).await;
    let msgs: Vec<Value> = t
        .iter()
        .zip(&q)
        .map(|(t, q)| {
            let o: Vec<Value> = q.iter().map(|q| json!({"quat": q})).collect();
            json!({"type": "sample", "t": t, "orientations": o})
        })
        .collect();
    let got1: Vec<Value> = stream_all(v1, msgs)
        .await
        .into_iter()
        .map(|m| {
            assert_eq!(m["type"], "estimate", "{m}");
            m
        })
        .collect();
    let want = engine(&model, &t, &q);
    assert_eq!(got1.len(), want.len());

    // Protocol 2: reversed order, an ignored extra device, xyzw.
    let mut declared: Vec<Value> = names.iter().rev().map(|n| json!(n)).collect();
    declared.insert(3, json!({"name": "lhand"}));
    let (v2, opened) = open(
        &s,
        &gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": declared,
               "quaternion_order": "xyzw", "rate_hz": 30.0}),
    )
    .await;
    assert_eq!(opened["protocol"], 2);
    assert_eq!(opened["ignored_devices"], json!(["lhand"]));
    assert_eq!(opened["calibrated"], false);
    let mut msgs = Vec::new();
    for (t, q) in t.iter().zip(&q) {
        let mut samples: Vec<Value> = names
            .iter()
            .zip(q)
            .rev()
            .map(|(n, q)| json!({"device": n, "t": t, "q": [q[1], q[2], q[3], q[0]]}))
            .collect();
        samples.push(json!({"device": "lhand", "t": t, "q": [0.0, 0.0, 0.0, 1.0]}));
        msgs.push(json!({"type": "device_samples", "samples": samples}));
    }
    let got2 = estimates(&stream_all(v2, msgs).await);
    assert_eq!(got2.len(), want.len());
    for (i, ((a, b), w)) in got1.iter().zip(&got2).zip(&want).enumerate() {
        assert_same(a, w, &format!("protocol 1, frame {i}"));
        assert_same(b, w, &format!("protocol 2, frame {i}"));
        assert_eq!(b["seq"].as_u64().unwrap() as usize, i);
        assert_eq!(b["calibrated"], false);
    }
    s.stop().await;
}

/// Each device on its own clock (device k samples 4k ms after the pelvis), one packet of one
/// device lost (bridged: its neighbours are 67 ms apart) and 0.33 s of another lost (a gap:
/// those grid times get no estimate), sent one `device_sample` at a time: the estimates are the
/// engine's on the same frames resampled offline (`core::sync`, as `formats::assemble` does),
/// bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn asynchronous_samples_with_lost_packets_are_aligned_onto_the_grid() {
    let mut s = TestServer::start("v2-async").await;
    let (sid, gw, model) = trained(&s).await;
    let session = s16("16_15");
    let names = devices_of(&model);
    let st: Vec<f64> = session.frames.iter().map(|f| f.t).collect();
    let n = st.len();
    // Each device's own samples: its orientation at its clock's times.
    let mut dev_t = Vec::new();
    let mut dev_q = Vec::new();
    for d in 0..names.len() {
        let sq: Vec<[f64; 4]> = session
            .frames
            .iter()
            .map(|f| quat(&f.orientations[d]))
            .collect();
        let lost = |i: usize| (d == 2 && i == 40) || (d == 4 && (60..70).contains(&i));
        let times: Vec<f64> = (0..n - 1)
            .filter(|&i| !lost(i))
            .map(|i| st[i] + d as f64 * 0.004)
            .collect();
        let q: Vec<[f64; 4]> = resample_quat_at(&st, &sq, &times, 1.0)
            .into_iter()
            .map(Option::unwrap)
            .collect();
        dev_t.push(times);
        dev_q.push(q);
    }
    // Offline: the grid from the latest first sample at the stream's rate, each device
    // resampled with lost packets up to 0.1 s bridged, frames with a device in a gap left out.
    let rate = 30.0;
    let times: Vec<&[f64]> = dev_t.iter().map(|t| t.as_slice()).collect();
    let grid = Grid::over_overlap(&times, rate).unwrap();
    let per_dev: Vec<Vec<Option<[f64; 4]>>> = (0..names.len())
        .map(|d| resample_quat(&dev_t[d], &dev_q[d], &grid, 0.1))
        .collect();
    let (mut gt, mut gq) = (Vec::new(), Vec::new());
    for k in 0..grid.n {
        if let Some(q) = per_dev.iter().map(|r| r[k]).collect::<Option<Vec<_>>>() {
            gt.push(grid.time(k));
            gq.push(q);
        }
    }
    let left_out = grid.n - gt.len();
    assert!(
        (9..=11).contains(&left_out),
        "{left_out} grid times in the gap"
    );
    let want = engine(&model, &gt, &gq);

    let (ws, _) = open(
        &s,
        &gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": names,
               "rate_hz": rate}),
    )
    .await;
    // In arrival order: every device's samples merged by time, one message each.
    let mut all: Vec<(f64, usize, [f64; 4])> = Vec::new();
    for d in 0..names.len() {
        all.extend(dev_t[d].iter().zip(&dev_q[d]).map(|(&t, &q)| (t, d, q)));
    }
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    let msgs: Vec<Value> = all
        .iter()
        .map(|(t, d, q)| json!({"type": "device_sample", "device": names[*d], "t": t, "q": q}))
        .collect();
    let got = estimates(&stream_all(ws, msgs).await);
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_same(g, w, &format!("frame {i}"));
    }
    // The bridged packet's grid time has its estimate; the gap's do not.
    let lost_at = dev_t[2][39] + 0.01;
    assert!(
        got.iter()
            .any(|e| (e["t"].as_f64().unwrap() - lost_at).abs() < 0.02)
    );
    s.stop().await;
}

/// The x-io units with their orientations removed, so that the AHRS must make them.
fn xio_raw() -> Vec<ImuRecording> {
    let mut units = read_ximu3_recording(&data_dir().join(XIO)).unwrap();
    for u in &mut units {
        u.orientation = None;
    }
    units
}

/// One raw inertial sample per gyroscope sample with an accelerometer value, with the
/// magnetometer at that time, as `formats::assemble` feeds its AHRS; `t` in microseconds.
fn raw_samples(u: &ImuRecording, device: &str) -> Vec<(f64, Value)> {
    let (g, a) = (u.gyro.as_ref().unwrap(), u.accel.as_ref().unwrap());
    let accel_at = resample_vec3_at(&a.t, &a.v, &g.t, 0.1);
    let mag_at = u
        .mag
        .as_ref()
        .map(|m| resample_vec3_at(&m.t, &m.v, &g.t, 0.2));
    let mut out = Vec::new();
    for (i, (&t, gyro)) in g.t.iter().zip(&g.v).enumerate() {
        let Some(accel) = accel_at[i] else { continue };
        let us = (t * 1e6).round();
        let mut v = json!({"device": device, "t": us, "gyro": gyro, "accel": accel});
        if let Some(m) = mag_at.as_ref().and_then(|m| m[i]) {
            v["mag"] = json!(m);
        }
        out.push((t, v));
    }
    out
}

/// Batches of every unit's samples within each 0.1 s, grouped by unit within a batch (the
/// service sorts them by time).
fn batches(per_unit: Vec<Vec<(f64, Value)>>, window_s: f64) -> Vec<Value> {
    let mut all: Vec<(f64, usize, Value)> = Vec::new();
    for (k, u) in per_unit.into_iter().enumerate() {
        all.extend(u.into_iter().map(|(t, v)| (t, k, v)));
    }
    let t0 = all.iter().map(|a| a.0).fold(f64::INFINITY, f64::min);
    all.sort_by(|a, b| {
        let (wa, wb) = (
            ((a.0 - t0) / window_s) as u64,
            ((b.0 - t0) / window_s) as u64,
        );
        wa.cmp(&wb).then(a.1.cmp(&b.1)).then(a.0.total_cmp(&b.0))
    });
    let mut out: Vec<Value> = Vec::new();
    let mut cur: Vec<Value> = Vec::new();
    let mut win = 0;
    for (t, _, v) in all {
        let w = ((t - t0) / window_s) as u64;
        if w != win && !cur.is_empty() {
            out.push(json!({"type": "device_samples", "samples": std::mem::take(&mut cur)}));
        }
        win = w;
        cur.push(v);
    }
    out.push(json!({"type": "device_samples", "samples": cur}));
    out
}

/// The x-io recording's raw gyroscope, accelerometer and magnetometer samples (microsecond
/// timestamps, seven units on their own clocks, lost packets) fused on the server, one AHRS per
/// device: the estimates are the engine's on `formats::assemble`'s session of the same raw
/// units, bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_inertial_samples_are_fused_by_the_services_ahrs() {
    let mut s = TestServer::start("v2-raw").await;
    let (sid, gw, model) = trained(&s).await;
    let units = xio_raw();
    let rate = 50.0;
    let (session, report) = assemble(
        &units,
        &AssembleOptions {
            rate_hz: Some(rate),
            ..AssembleOptions::default()
        },
    )
    .unwrap();
    let names = devices_of(&model);
    let order: Vec<usize> = names
        .iter()
        .map(|n| session.devices.iter().position(|d| &d.name == n).unwrap())
        .collect();
    let t: Vec<f64> = session
        .frames
        .iter()
        .map(|f| report.grid.t0 + f.t)
        .collect();
    let q: Vec<Vec<[f64; 4]>> = session
        .frames
        .iter()
        .map(|f| order.iter().map(|&k| quat(&f.orientations[k])).collect())
        .collect();
    let want = engine(&model, &t, &q);

    let (ws, opened) = open(
        &s,
        &gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": names,
               "time_unit": "us", "rate_hz": rate}),
    )
    .await;
    assert_eq!(opened["time_unit"], "us");
    let per_unit: Vec<Vec<(f64, Value)>> = units
        .iter()
        .map(|u| raw_samples(u, segment_of(&u.name).unwrap()))
        .collect();
    let got = estimates(&stream_all(ws, batches(per_unit, 0.1)).await);
    assert!(want.len() > 800, "{}", want.len());
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_same(g, w, &format!("frame {i}"));
    }
    s.stop().await;
}

/// The x-io units' microsecond timestamps sent as seconds (the default unit): refused with an
/// error naming the unit they are in, and the stream is closed for good.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn microsecond_timestamps_declared_as_seconds_are_refused_with_the_reason() {
    let mut s = TestServer::start("v2-unit").await;
    let (sid, gw, model) = trained(&s).await;
    let units = xio_raw();
    let (mut ws, opened) = open(
        &s,
        &gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": devices_of(&model)}),
    )
    .await;
    // The model's rate, from its training sessions (30 fps BVH).
    assert!(
        (opened["rate_hz"].as_f64().unwrap() - 30.0).abs() < 0.01,
        "{opened}"
    );
    let per_unit: Vec<Vec<(f64, Value)>> = units
        .iter()
        .map(|u| raw_samples(u, segment_of(&u.name).unwrap()))
        .collect();
    // 0.3 s of samples: more than the 8 per device the unit is judged by. The service closes
    // the socket on the error, so sends after it may fail.
    for b in batches(per_unit, 0.1).iter().take(3) {
        let _ = ws.send(Message::Text(b.to_string().into())).await;
    }
    let e = recv(&mut ws).await;
    assert_eq!(e["code"], "bad_time_unit", "{e}");
    assert_eq!(e["field"], "t", "{e}");
    let msg = e["message"].as_str().unwrap();
    assert!(
        msg.contains("microseconds") && msg.contains("\"time_unit\": \"us\""),
        "{msg}"
    );
    let (code, _) = close_code(&mut ws).await;
    assert_eq!(code, 4400);
    let stream_id = opened["stream_id"].as_str().unwrap();
    let mut again = s.ws("/api/v1/ws/gateway", &gw).await;
    send(
        &mut again,
        &json!({"type": "resume", "stream_id": stream_id}),
    )
    .await;
    assert_eq!(close_code(&mut again).await.0, 4410);
    s.stop().await;
}

/// Each unit's own orientations as `xyzw` device samples (seconds), named by `name` from the
/// unit's segment.
fn xio_orientations(
    units: &[ImuRecording],
    name: impl Fn(&str) -> String,
) -> Vec<Vec<(f64, Value)>> {
    units
        .iter()
        .map(|u| {
            let device = name(segment_of(&u.name).unwrap());
            let o = u.orientation.as_ref().unwrap();
            o.t.iter()
                .zip(&o.v)
                .map(|(&t, q)| {
                    let v = json!({"device": device, "t": t, "q": [q[1], q[2], q[3], q[0]]});
                    (t, v)
                })
                .collect()
        })
        .collect()
}

/// Renames the left leg's `parts` to the right leg's and back.
fn swap_sides(seg: &str, parts: &[&str]) -> String {
    for p in parts {
        if seg == format!("l{p}") {
            return format!("r{p}");
        }
        if seg == format!("r{p}") {
            return format!("l{p}");
        }
    }
    seg.to_string()
}

/// Streams `per_unit` (`xyzw` device samples) with a `calibrate` of `standing` after 2.5 s;
/// returns the calibration messages and the estimates.
async fn calibrated_stream(
    s: &TestServer,
    gw: &str,
    sid: i64,
    model: &TranslationModel,
    rate: f64,
    per_unit: Vec<Vec<(f64, Value)>>,
    standing: (f64, f64),
) -> (Vec<Value>, Vec<Value>) {
    let (ws, opened) = open(
        s,
        gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2,
               "devices": devices_of(model), "quaternion_order": "xyzw", "rate_hz": rate}),
    )
    .await;
    assert_eq!(opened["calibrated"], false);
    let mut msgs = batches(per_unit, 0.1);
    // Sent once the gateway has sent the standing interval's samples (2.5 s of them).
    let calibrate = json!({"type": "calibrate",
                           "standing": {"start": standing.0, "end": standing.1}});
    msgs.insert(25, calibrate);
    let got = stream_all(ws, msgs).await;
    let cal: Vec<Value> = got
        .iter()
        .filter(|m| m["type"] == "calibration")
        .cloned()
        .collect();
    (cal, estimates(&got))
}

fn refusal_kinds(cal: &Value) -> Vec<String> {
    cal["findings"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["severity"] == "error")
        .map(|f| f["kind"].as_str().unwrap().to_string())
        .collect()
}

/// A simulated walk: 2 s standing in the zero pose (at the walk's initial heading), then the
/// long straight walk of the SNU set (35 s, mems sensors; from where it starts moving), every
/// device mounted with a known
/// rotation; `name` renames devices by segment. Device samples per unit, and the standing
/// interval.
#[allow(clippy::type_complexity)]
fn simulated_walk(
    name: impl Fn(&str) -> String,
) -> (
    Vec<Vec<(f64, Value)>>,
    (f64, f64),
    Vec<nalgebra::UnitQuaternion<f64>>,
    f64,
) {
    use nalgebra::{UnitQuaternion, Vector3};
    use posetrack::core::math::{quat_from_wxyz, quat_to_wxyz};
    use posetrack::core::rng::Rng;
    let p = data_file("snu_long_walks_30fps/walk_slow_stright.bvh");
    let s = load_session(&p, &LoadOptions::with_noise(NoisePreset::Mems, 0)).unwrap();
    let dt = 1.0 / 30.0;
    // The capture begins with the subject standing in a stance of its own: the walk starts
    // where a device first turns at over 1 rad/s (over 0.2 s), a few frames before.
    let qa = |i: usize, d: usize| quat_from_wxyz(quat(&s.frames[i].orientations[d])).unwrap();
    let moving = |i: usize| (0..s.devices.len()).any(|d| qa(i, d).angle_to(&qa(i + 6, d)) > 0.2);
    let skip = (0..s.frames.len() - 6)
        .find(|&i| moving(i))
        .unwrap()
        .saturating_sub(3);
    let h0 = posetrack::core::math::heading_of(&qa(skip, 0));
    let rz0 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), h0);
    let prefix = 60;
    let mut rng = Rng::for_stream(7, "mountings");
    let mounts: Vec<UnitQuaternion<f64>> = (0..s.devices.len())
        .map(|_| {
            UnitQuaternion::from_euler_angles(
                rng.gauss(0.6),
                rng.gauss(0.6),
                rng.uniform() * std::f64::consts::TAU,
            )
        })
        .collect();
    let per_unit = s
        .devices
        .iter()
        .enumerate()
        .map(|(d, dev)| {
            let device = name(&dev.segment);
            let segment = (0..prefix).map(|_| rz0).chain(
                s.frames[skip..]
                    .iter()
                    .map(|f| quat_from_wxyz(quat(&f.orientations[d])).unwrap()),
            );
            segment
                .enumerate()
                .map(|(i, q)| {
                    let t = i as f64 * dt;
                    let r = quat_to_wxyz(&(q * mounts[d].inverse()));
                    (
                        t,
                        json!({"device": device, "t": t, "q": [r[1], r[2], r[3], r[0]]}),
                    )
                })
                .collect()
        })
        .collect();
    (per_unit, (0.1, 1.9), mounts, h0)
}

/// The x-io units' own orientations (as `xyzw`), the subject standing for the first 1.9 s and
/// then walking: `calibrate` with the standing interval gives the standing pass's mounting,
/// applied from the next frame (the tracker's posture reference restarts there), then after 10 s
/// of walking the final pass (heading from the knees, no refusal); estimates say when they are
/// calibrated. A simulated walk with known mountings: the final pass recovers each one (up to
/// the heading's error about the vertical, as `core::calibration` does offline).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_phase_applies_the_mountings_and_estimates_say_so() {
    let mut s = TestServer::start("v2-calibrate").await;
    let (sid, gw, model) = trained(&s).await;
    let units = read_ximu3_recording(&data_dir().join(XIO)).unwrap();
    let start = units
        .iter()
        .map(|u| u.orientation.as_ref().unwrap().t[0])
        .fold(f64::NEG_INFINITY, f64::max);
    let per_unit = xio_orientations(&units, str::to_string);
    let standing = (start + 0.05, start + 1.8);
    let (cal, est) = calibrated_stream(&s, &gw, sid, &model, 50.0, per_unit, standing).await;
    assert_eq!(cal.len(), 2, "{cal:?}");
    assert_eq!(cal[0]["stage"], "standing");
    assert_eq!(cal[0]["applied"], true, "{}", cal[0]);
    assert_eq!(cal[1]["stage"], "final");
    assert_eq!(cal[1]["applied"], true, "{}", cal[1]);
    assert!(refusal_kinds(&cal[1]).is_empty(), "{}", cal[1]);
    assert_eq!(cal[1]["devices"].as_array().unwrap().len(), 7);
    let walk = &cal[1]["walk"];
    assert!(walk["start_s"].as_f64().unwrap() >= start + 1.8, "{walk}");
    let m = cal[1]["message"].as_str().unwrap();
    assert!(m.contains("heading from the walk"), "{m}");
    let first = est
        .iter()
        .position(|e| e["calibrated"] == true)
        .expect("calibrated estimates");
    assert!(est[first]["t"].as_f64().unwrap() >= start + 1.8);
    assert!(est[first]["cluster"].is_null(), "{}", est[first]);
    assert!(est[..first].iter().all(|e| e["calibrated"] == false));
    assert!(est[first..].iter().all(|e| e["calibrated"] == true));

    let (per_unit, standing, mounts, h0) = simulated_walk(str::to_string);
    let (cal, est) = calibrated_stream(&s, &gw, sid, &model, 30.0, per_unit, standing).await;
    assert_eq!(cal[1]["applied"], true, "{}", cal[1]);
    assert!(cal[1]["walk"].is_object(), "{}", cal[1]);
    assert_eq!(est.last().unwrap()["calibrated"], true);
    let dh = posetrack::core::math::wrap_angle(cal[1]["heading_rad"].as_f64().unwrap() - h0);
    assert!(
        dh.abs() < 10f64.to_radians(),
        "heading off by {dh} rad: {}",
        cal[1]
    );
    let rz = nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), dh);
    for (d, m) in cal[1]["devices"].as_array().unwrap().iter().enumerate() {
        let q: Vec<f64> = serde_json::from_value(m["mount"].clone()).unwrap();
        let got = posetrack::core::math::quat_from_wxyz([q[0], q[1], q[2], q[3]]).unwrap();
        let err = got.angle_to(&(mounts[d] * rz));
        assert!(err < 1e-6, "{}: {err}", m["device"]);
    }
    s.stop().await;
}

/// Left and right swapped by name (the x-io units with the thighs' names swapped: each knee
/// would bend backwards) are flagged by the final pass, which is then not applied; the stream
/// goes back to uncalibrated and says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_left_right_swap_is_flagged_and_not_applied() {
    let mut s = TestServer::start("v2-swap").await;
    let (sid, gw, model) = trained(&s).await;
    let units = read_ximu3_recording(&data_dir().join(XIO)).unwrap();
    let start = units
        .iter()
        .map(|u| u.orientation.as_ref().unwrap().t[0])
        .fold(f64::NEG_INFINITY, f64::max);
    let per_unit = xio_orientations(&units, |seg| swap_sides(seg, &["femur"]));
    let standing = (start + 0.05, start + 1.8);
    let (cal, est) = calibrated_stream(&s, &gw, sid, &model, 50.0, per_unit, standing).await;
    assert_eq!(cal.len(), 2, "{cal:?}");
    assert_eq!(cal[0]["applied"], true, "{}", cal[0]);
    assert_eq!(cal[1]["stage"], "final");
    assert_eq!(cal[1]["applied"], false, "{}", cal[1]);
    assert_eq!(cal[1]["calibrated"], false);
    let kinds = refusal_kinds(&cal[1]);
    assert_eq!(kinds, ["left_right_swap", "left_right_swap"], "{}", cal[1]);
    let m = cal[1]["message"].as_str().unwrap();
    assert!(
        m.contains("knee would bend backwards") && m.contains("the stream goes on uncalibrated"),
        "{m}"
    );
    // Calibrated from the standing pass (applied when `calibrate` came, after the standing
    // interval) until the refused final pass, uncalibrated after it.
    let t_final = start + 1.8 + 10.0;
    let first = est.iter().position(|e| e["calibrated"] == true).unwrap();
    for e in &est[first..] {
        let t = e["t"].as_f64().unwrap();
        if t < t_final - 0.05 {
            assert_eq!(e["calibrated"], true, "{e}");
        }
        if t > t_final + 0.05 {
            assert_eq!(e["calibrated"], false, "{e}");
        }
    }
    s.stop().await;
}

/// A calibration computed offline on the x-io units' orientations, uploaded, and named at
/// `open`: every estimate is calibrated from the first frame, and they are the engine's on the
/// same frames resampled and calibrated offline, bit for bit. An unknown id refuses the open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stored_calibration_named_at_open_is_applied_from_the_first_frame() {
    use posetrack::core::calibration::{CalibrationOptions, calibrate};
    use posetrack::core::math::{quat_from_wxyz, quat_to_wxyz};
    use posetrack::core::session::{Frame, SESSION_FORMAT_VERSION};
    let mut s = TestServer::start("v2-stored").await;
    let (sid, gw, model) = trained(&s).await;
    let names = devices_of(&model);
    let units = read_ximu3_recording(&data_dir().join(XIO)).unwrap();
    // Offline: the units in the model's order, resampled onto the 50 Hz grid over their overlap.
    let by_name: Vec<&ImuRecording> = names
        .iter()
        .map(|n| {
            units
                .iter()
                .find(|u| segment_of(&u.name) == Some(n.as_str()))
                .unwrap()
        })
        .collect();
    let times: Vec<&[f64]> = by_name
        .iter()
        .map(|u| u.orientation.as_ref().unwrap().t.as_slice())
        .collect();
    let grid = Grid::over_overlap(&times, 50.0).unwrap();
    let per_dev: Vec<Vec<Option<[f64; 4]>>> = by_name
        .iter()
        .map(|u| {
            let o = u.orientation.as_ref().unwrap();
            resample_quat(&o.t, &o.v, &grid, 0.1)
        })
        .collect();
    let mut frames = Vec::new();
    for k in 0..grid.n {
        if let Some(q) = per_dev.iter().map(|r| r[k]).collect::<Option<Vec<_>>>() {
            frames.push(Frame {
                t: grid.time(k),
                position: None,
                orientations: q.into_iter().map(Orientation::Quat).collect(),
                heading: None,
                acceleration: None,
            });
        }
    }
    let session = CaptureSession {
        format_version: SESSION_FORMAT_VERSION,
        name: "x-io".into(),
        devices: model.features.devices.clone(),
        heading_device: names[model.features.heading_device].clone(),
        acceleration_frame: Default::default(),
        segment_lengths: None,
        initial_heading: None,
        frames,
    };
    let cal = calibrate(&session, &CalibrationOptions::default()).unwrap();
    cal.check().unwrap();
    let t: Vec<f64> = session.frames.iter().map(|f| f.t).collect();
    let q: Vec<Vec<[f64; 4]>> = session
        .frames
        .iter()
        .map(|f| {
            f.orientations
                .iter()
                .zip(&names)
                .map(|(o, n)| {
                    let r = quat_from_wxyz(quat(o)).unwrap();
                    quat_to_wxyz(&(r * cal.mount_for(n).unwrap()))
                })
                .collect()
        })
        .collect();
    let want = engine(&model, &t, &q);

    let (st, stored) = s
        .call(
            s.req(
                reqwest::Method::POST,
                &format!("/api/v1/subjects/{sid}/calibrations?accept_warnings=true"),
                &s.admin,
            )
            .header("Content-Type", "application/json")
            .body(cal.to_json()),
        )
        .await;
    assert_eq!(st, 201, "{stored}");
    let id = stored["id"].as_i64().unwrap();
    let (ws, opened) = open(
        &s,
        &gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": names,
               "quaternion_order": "xyzw", "rate_hz": 50.0, "calibration_id": id}),
    )
    .await;
    assert_eq!(opened["calibrated"], true);
    let got =
        estimates(&stream_all(ws, batches(xio_orientations(&units, str::to_string), 0.1)).await);
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_same(g, w, &format!("frame {i}"));
        assert_eq!(g["calibrated"], true);
    }
    // An id that is not one of the subject's.
    let mut ws = s.ws("/api/v1/ws/gateway", &gw).await;
    send(
        &mut ws,
        &json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": names,
                "calibration_id": id + 100}),
    )
    .await;
    let e = recv(&mut ws).await;
    assert_eq!(e["field"], "calibration_id", "{e}");
    assert_eq!(close_code(&mut ws).await.0, 4400);
    s.stop().await;
}

/// One frame of every model device as a `device_samples` message (wxyz).
fn frame_msg(names: &[String], t: f64, q: &[[f64; 4]]) -> Value {
    let samples: Vec<Value> = names
        .iter()
        .zip(q)
        .map(|(n, q)| json!({"device": n, "t": t, "q": q}))
        .collect();
    json!({"type": "device_samples", "samples": samples})
}

/// Sends frames `range` one message each, then reads until `n` estimates have come (a
/// device's first 8 samples are held until their unit is confirmed, so the first frames come
/// late and together).
async fn send_frames(
    ws: &mut Ws,
    names: &[String],
    (t, q): (&[f64], &[Vec<[f64; 4]>]),
    range: std::ops::Range<usize>,
    n: usize,
) -> Vec<Value> {
    for i in range {
        send_valid(ws, &frame_msg(names, t[i], &q[i])).await;
    }
    let mut out = Vec::new();
    while out.len() < n {
        let m = recv(ws).await;
        assert_eq!(m["type"], "estimates", "{m}");
        out.extend(m["estimates"].as_array().unwrap().iter().cloned());
    }
    assert_eq!(out.len(), n);
    out
}

/// A protocol-2 stream resumed after a reconnect goes on exactly where it was (the gateway's
/// resent samples are skipped quietly: the estimates are those of an uninterrupted stream, bit
/// for bit); resumed after a restart of the service it goes on from its last stored estimate
/// (next seq, the grid after its time, its position).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_protocol_2_stream_resumes_after_a_reconnect_and_a_restart() {
    let mut s = TestServer::start("v2-resume").await;
    let (sid, gw, model) = trained(&s).await;
    let session = s16("16_15");
    let names = devices_of(&model);
    let dt = 1.0 / 30.0;
    let t: Vec<f64> = (0..session.frames.len()).map(|i| i as f64 * dt).collect();
    let q: Vec<Vec<[f64; 4]>> = session
        .frames
        .iter()
        .map(|f| f.orientations.iter().map(quat).collect())
        .collect();
    let want = engine(&model, &t, &q);
    let open_msg = json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": names,
                          "rate_hz": 30.0});
    let (mut ws, opened) = open(&s, &gw, open_msg).await;
    let id = opened["stream_id"].as_str().unwrap().to_string();
    let mut got = send_frames(&mut ws, &names, (&t, &q), 0..40, 40).await;
    drop(ws);
    let mut ws = s.ws("/api/v1/ws/gateway", &gw).await;
    send_valid(&mut ws, &json!({"type": "resume", "stream_id": id})).await;
    let opened = recv(&mut ws).await;
    assert_eq!(opened["resumed"], true);
    assert_eq!(opened["protocol"], 2);
    assert_eq!(opened["next_seq"], 40);
    // The gateway resends what it kept (frames 35-39): no answer, no error.
    for i in 35..40 {
        send_valid(&mut ws, &frame_msg(&names, t[i], &q[i])).await;
    }
    got.extend(send_frames(&mut ws, &names, (&t, &q), 40..80, 40).await);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_same(g, w, &format!("frame {i}"));
        assert_eq!(g["seq"].as_u64().unwrap() as usize, i);
    }
    drop(ws);
    // A restart: everything answered was stored by the shutdown.
    s.stop().await;
    let mut s = TestServer::start_on(s.db.clone()).await;
    let mut ws = s.ws("/api/v1/ws/gateway", &gw).await;
    send_valid(&mut ws, &json!({"type": "resume", "stream_id": id})).await;
    let opened = recv(&mut ws).await;
    assert_eq!(opened["resumed"], true);
    assert_eq!(opened["next_seq"], 80);
    assert_eq!(opened["durable_seq"], 79);
    assert_eq!(opened["last"]["seq"], 79);
    // The gateway resends from the last stored estimate's time on.
    send_valid(&mut ws, &frame_msg(&names, t[79], &q[79])).await;
    let after = send_frames(&mut ws, &names, (&t, &q), 80..90, 10).await;
    assert_eq!(after[0]["seq"], 80);
    assert_eq!(after[0]["t"].as_f64().unwrap(), t[80]);
    // The posture reference restarts; the position goes on from the stored one.
    assert!(after[0]["cluster"].is_null());
    assert_eq!(after[0]["x"], got[79]["x"]);
    assert_eq!(after[0]["y"], got[79]["y"]);
    // ... and so does its uncertainty: the stored checkpoint's covariance, held over the
    // restarted reference (not reset to zero as if the position were known again).
    assert_eq!(after[0]["cov"], got[79]["cov"]);
    assert_eq!(after[0]["sigma_m"], got[79]["sigma_m"]);
    let sigma = |v: &Value| v["sigma_m"].as_f64().unwrap();
    assert!(sigma(&got[79]) > sigma(&got[40]) && sigma(&got[40]) > 0.0);
    assert!(
        sigma(&after[9]) > sigma(&after[0]),
        "it grows on after the restart"
    );
    s.stop().await;
}

/// A device that never sends holds every other device's samples back until their buffers are
/// full: then samples are dropped with an error naming whom they wait for (memory per stream
/// stays bounded).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_device_fills_a_bounded_buffer_and_the_error_names_it() {
    let mut s = TestServer::start("v2-full").await;
    let (sid, gw, model) = trained(&s).await;
    let names = devices_of(&model);
    let (mut ws, _) = open(
        &s,
        &gw,
        json!({"type": "open", "subject_id": sid, "protocol": 2, "devices": names}),
    )
    .await;
    // Every device but the last, 2100 samples each at 100 Hz.
    let samples: Vec<Value> = (0..2100)
        .flat_map(|i| {
            names[..names.len() - 1]
                .iter()
                .map(move |n| json!({"device": n, "t": i as f64 * 0.01, "q": [1.0, 0.0, 0.0, 0.0]}))
        })
        .collect();
    send_valid(
        &mut ws,
        &json!({"type": "device_samples", "samples": samples}),
    )
    .await;
    let mut full = 0;
    for _ in 0..names.len() - 1 {
        let e = recv(&mut ws).await;
        assert_eq!(e["code"], "buffer_full", "{e}");
        let m = e["message"].as_str().unwrap();
        assert!(
            m.contains("52 samples") && m.contains(names.last().unwrap().as_str()),
            "{m}"
        );
        full += 1;
    }
    assert_eq!(full, 6);
    s.stop().await;
}
