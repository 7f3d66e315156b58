//! Contact odometry and the hybrid on a real body-worn recording (issue 11): x-io's IMU-Mocap
//! lower-body recording, seven x-IMU3 units, 18.6 s, no optical truth. The subject walks a small
//! loop and stands at both ends. The independent reference is the same recording's two foot
//! units run through the foot-mounted ZUPT filter (`core::zupt`, raw inertial data, nothing
//! learned): their horizontal paths, summed sample by sample as the pelvis tracks' are, are 5.1 and
//! 5.5 m (4.3 and 4.4 m from stance to stance), and each closes to within 0.15 m of its start.
//!
//! The models are trained on the 48 S16 trials (virtual `mems` sensors, seed 0, euler features),
//! as `posetrack train --s16 --method M` does, and track the recording after its calibration, as
//! `posetrack calibrate` and `posetrack track --calibration` do. The subject's segment lengths
//! are not known; the models carry S16's.
//!
//! Measured at the time of writing: path length manifold 7.44 m (+41 % against the feet's mean
//! of 5.28 m), contact 4.90 m (-7 %), hybrid 5.11 m (-3 %); the ends 1.17 m, 0.31 m and 0.23 m from
//! the start.

mod common;

use posetrack::core::calibration::{CalibrationOptions, calibrate};
use posetrack::core::features::FeatureEncoding;
use posetrack::core::model::{Method, TrainParams, train};
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::CaptureSession;
use posetrack::core::zupt::{ZuptParams, track_foot};
use posetrack::formats::assemble::{AssembleOptions, assemble};
use posetrack::formats::track::{TrackOptions, track_session};
use posetrack::formats::xio::read_ximu3_recording;

/// (path length, distance from start to end), horizontal, metres.
fn path_and_closure(xy: &[[f64; 2]]) -> (f64, f64) {
    let path = xy
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum();
    let (a, b) = (xy[0], xy[xy.len() - 1]);
    (path, (b[0] - a[0]).hypot(b[1] - a[1]))
}

#[test]
fn on_a_real_walk_contact_and_hybrid_agree_with_the_feet_and_the_manifold_does_not() {
    let dir = common::data_file("imu/xio_imu_mocap_logged_lower_body");
    let units = read_ximu3_recording(&dir).unwrap();
    // The reference: each foot unit's ZUPT track.
    let mut feet = Vec::new();
    for u in units
        .iter()
        .filter(|u| u.name.to_ascii_lowercase().contains("foot"))
    {
        let track =
            track_foot(&u.inertial_samples().unwrap(), &ZuptParams::for_rate(50.0)).unwrap();
        let xy: Vec<[f64; 2]> = track.position.iter().map(|p| [p.x, p.y]).collect();
        let (path, closure) = path_and_closure(&xy);
        eprintln!(
            "{}: ZUPT path {path:.2} m ({:.2} m from stance to stance), end {closure:.3} m from the start",
            u.name,
            track.distance_walked()
        );
        feet.push(path);
    }
    assert_eq!(feet.len(), 2);
    let foot_path = 0.5 * (feet[0] + feet[1]);

    let session: CaptureSession = assemble(&units, &AssembleOptions::default()).unwrap().0;
    let cal = calibrate(&session, &CalibrationOptions::default()).unwrap();
    let session = cal.apply(&session).unwrap();

    let s16 = common::s16_sessions(NoisePreset::Mems, 0);
    let refs: Vec<&CaptureSession> = s16.iter().collect();
    let mut result = Vec::new();
    for method in [Method::Manifold, Method::Contact, Method::Hybrid] {
        let params = TrainParams {
            method,
            ..TrainParams::default().features(FeatureEncoding::Euler)
        };
        let model = train(&refs, &params).unwrap();
        let track = track_session(
            &model,
            &session,
            &TrackOptions {
                initial_position: [0.0; 3],
                initial_heading: None,
            },
        )
        .unwrap();
        let xy: Vec<[f64; 2]> = track.points.iter().map(|p| [p.x, p.y]).collect();
        let (path, closure) = path_and_closure(&xy);
        let off = (path - foot_path).abs() / foot_path;
        eprintln!(
            "{method}: path {path:.2} m ({:+.0} % against the feet's {foot_path:.2} m), end {closure:.2} m from the start",
            100.0 * (path - foot_path) / foot_path
        );
        result.push((method, off, closure));
    }
    // The pelvis does not walk exactly the feet's path (it sways less, and cuts the turns), so
    // the bound is loose: within a quarter of it, and less than half the manifold's disagreement.
    let manifold_off = result[0].1;
    for &(method, off, closure) in &result[1..] {
        assert!(
            off < 0.25,
            "{method}: path {:.0} % off the feet's",
            100.0 * off
        );
        assert!(
            off < 0.5 * manifold_off,
            "{method}: {off:.2} against the manifold's {manifold_off:.2}"
        );
        // The loop closes better than the manifold's too.
        assert!(
            closure < result[0].2,
            "{method}: end {closure:.2} m from the start"
        );
    }
}
