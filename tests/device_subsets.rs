//! Models on device subsets: a model trained for the Xsens DOT layout (pelvis, thighs, shanks;
//! no feet) tracks a session that has all seven devices, in any order, exactly as it tracks the
//! same session cut to its five; a session lacking devices the model needs is refused with the
//! missing devices listed.

mod common;

use posetrack::core::eval::evaluate_session;
use posetrack::core::model::{TrainParams, train};
use posetrack::core::sensors::NoisePreset;
use posetrack::protocols::{LoadOptions, load_session};

const DOT: [&str; 5] = ["pelvis", "lfemur", "rfemur", "ltibia", "rtibia"];

fn load(trial: &str, devices: Option<&[&str]>) -> posetrack::core::session::CaptureSession {
    let mut o = LoadOptions::with_noise(NoisePreset::Mems, 0);
    if let Some(d) = devices {
        o.sensors.devices = d.iter().map(|s| s.to_string()).collect();
    }
    let p = common::data_file(&format!("cmu/subject16_snu_retargeted_30fps/{trial}.bvh"));
    load_session(&p, &o).unwrap()
}

#[test]
fn a_five_device_model_tracks_a_seven_device_session_by_name() {
    let train_sessions: Vec<_> = ["16_15", "16_16", "16_21", "16_31", "16_32"]
        .iter()
        .map(|t| load(t, Some(&DOT)))
        .collect();
    let refs: Vec<_> = train_sessions.iter().collect();
    let model = train(&refs, &TrainParams::default()).unwrap();
    let names: Vec<&str> = model
        .features
        .devices
        .iter()
        .map(|d| d.name.as_str())
        .collect();
    assert_eq!(names, DOT);

    let five = load("16_35", Some(&DOT));
    // All seven devices, in another order: the same noise stream is drawn per device in order,
    // so cut the seven-device session itself rather than comparing with `five`.
    let order = [
        "rfoot", "rtibia", "lfoot", "pelvis", "ltibia", "rfemur", "lfemur",
    ];
    let seven = load("16_35", Some(&order));
    let mut cut = seven.clone();
    let keep: Vec<usize> = DOT
        .iter()
        .map(|n| seven.devices.iter().position(|d| d.name == *n).unwrap())
        .collect();
    cut.devices = keep.iter().map(|&i| seven.devices[i].clone()).collect();
    for f in &mut cut.frames {
        f.orientations = keep.iter().map(|&i| f.orientations[i]).collect();
    }
    let a = evaluate_session(&model, &seven).unwrap();
    let b = evaluate_session(&model, &cut).unwrap();
    assert_eq!(a.manifold, b.manifold);
    assert!(
        evaluate_session(&model, &five)
            .unwrap()
            .manifold_metrics
            .pde_percent
            .is_finite()
    );

    // The seven-device model against the five-device session: both feet are missing.
    let seven_train: Vec<_> = ["16_15", "16_16"].iter().map(|t| load(t, None)).collect();
    let refs: Vec<_> = seven_train.iter().collect();
    let full = train(&refs, &TrainParams::default()).unwrap();
    let e = evaluate_session(&full, &five).unwrap_err().to_string();
    assert!(
        e.contains("needs devices lfoot, rfoot that the session lacks"),
        "{e}"
    );
}
