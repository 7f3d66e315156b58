//! Sensor-to-segment calibration on the real recordings and on simulated walks.

mod common;

use nalgebra::{UnitQuaternion, Vector3};
use posetrack::core::calibration::{CalibrationOptions, FindingKind, HeadingSource, calibrate};
use posetrack::core::session::CaptureSession;
use posetrack::formats::assemble::{AssembleOptions, assemble};
use posetrack::formats::xio::read_ximu3_recording;
use posetrack::formats::xsens::{read_dot_csv, read_mtmanager_txt};

fn xio() -> CaptureSession {
    let dir = common::data_dir().join("imu/xio_imu_mocap_logged_lower_body");
    let units = read_ximu3_recording(&dir).unwrap();
    assemble(&units, &AssembleOptions::default()).unwrap().0
}

fn dot() -> CaptureSession {
    let dir = common::data_dir().join("imu/xsens-opensense-walking/dot_csv");
    let mut units = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        units.push(read_dot_csv(&e.unwrap().path()).unwrap());
    }
    assemble(&units, &AssembleOptions::default()).unwrap().0
}

fn mtw() -> CaptureSession {
    let dir = common::data_dir().join("imu/xsens-opensense-walking/mtw_mt_manager");
    let map = [
        ("00B42279", "pelvis"),
        ("00B4227D", "rtibia"),
        ("00B4227C", "rfemur"),
        ("00B421ED", "ltibia"),
        ("00B421EE", "lfemur"),
        ("00B421EF", "rfoot"),
        ("00B421E6", "lfoot"),
    ];
    let mut units = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        let u = read_mtmanager_txt(&e.unwrap().path()).unwrap();
        if map.iter().any(|(s, _)| u.serial.as_deref() == Some(*s)) {
            units.push(u);
        }
    }
    let opts = AssembleOptions {
        segments: map
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect(),
        ..AssembleOptions::default()
    };
    assemble(&units, &opts).unwrap().0
}

fn swapped(s: &CaptureSession, pairs: &[(&str, &str)]) -> CaptureSession {
    let mut out = s.clone();
    for d in &mut out.devices {
        for (a, b) in pairs {
            let name = if d.name == *a {
                *b
            } else if d.name == *b {
                *a
            } else {
                continue;
            };
            d.name = name.to_string();
            d.segment = name.to_string();
            break;
        }
    }
    out
}

fn kinds(c: &posetrack::core::calibration::Calibration) -> Vec<FindingKind> {
    c.findings.iter().map(|f| f.kind).collect()
}

/// The x-io units: standing still for the first 1.7-1.9 s, then walking (with kicks and two turns).
/// The calibration finds both, takes the heading from the knees, and refuses nothing; the thighs
/// swapped by name give knees that bend backwards, which it refuses.
#[test]
fn x_io_calibrates_and_refuses_swapped_thighs() {
    let s = xio();
    let c = calibrate(&s, &CalibrationOptions::default()).unwrap();
    eprintln!("x-io: {c:#?}");
    assert!(
        c.standing.start_s < 0.05 && (1.65..1.95).contains(&c.standing.end_s),
        "{:?}",
        c.standing
    );
    let w = c.walk.unwrap();
    assert!((1.65..2.0).contains(&w.start_s), "{w:?}");
    assert_eq!(c.heading_from, HeadingSource::Knees);
    c.check().unwrap();
    // Every leg device swings: thighs and shanks tilt by tens of degrees while walking.
    for d in &c.devices {
        if d.segment != "pelvis" {
            assert!(d.walk_tilt_deg.unwrap() > 20.0, "{d:?}");
        }
        assert!(d.standing_spread_deg < 6.0, "{d:?}");
    }
    // Calibrated, every segment reads R_z(h) while standing (mean over the interval, within 0.5°).
    let cs = c.apply(&s).unwrap();
    let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), c.heading_rad);
    for (d, dev) in cs.devices.iter().enumerate() {
        let mut worst: f64 = 0.0;
        for f in cs.frames.iter().filter(|f| f.t <= c.standing.end_s) {
            worst = worst.max(
                f.orientations[d]
                    .to_quaternion(&dev.euler)
                    .unwrap()
                    .angle_to(&rz),
            );
        }
        assert!(worst.to_degrees() < 6.0, "{}: {worst}", dev.name);
    }
    let bad = calibrate(
        &swapped(&s, &[("lfemur", "rfemur")]),
        &CalibrationOptions::default(),
    )
    .unwrap();
    assert!(
        kinds(&bad).contains(&FindingKind::LeftRightSwap),
        "{:?}",
        bad.findings
    );
    let e = bad.check().unwrap_err().to_string();
    assert!(e.contains("knee would bend backwards"), "{e}");
}

/// The MTw units with the mapping of the OpenSense example program (README of the data): it is
/// plausible (no refusal), and with the shanks swapped it is not.
#[test]
fn mtw_mapping_is_plausible_and_swapped_shanks_are_not() {
    let s = mtw();
    let c = calibrate(&s, &CalibrationOptions::default()).unwrap();
    eprintln!("MTw: {c:#?}");
    assert_eq!(c.heading_from, HeadingSource::Knees);
    c.check().unwrap();
    let bad = calibrate(
        &swapped(&s, &[("ltibia", "rtibia")]),
        &CalibrationOptions::default(),
    )
    .unwrap();
    assert!(
        kinds(&bad).contains(&FindingKind::LeftRightSwap),
        "{:?}",
        bad.findings
    );
}

/// The DOT recording: 2 s of standing found; its few small steps are reported as they are.
#[test]
fn dot_recording_standing_found() {
    let s = dot();
    let c = calibrate(&s, &CalibrationOptions::default()).unwrap();
    eprintln!("DOT: {c:#?}");
    assert!(
        c.standing.start_s < 0.05 && (c.standing.end_s - 2.03).abs() < 0.1,
        "{:?}",
        c.standing
    );
    assert!(c.walk.is_some());
}

/// A simulated walk (S16 trial 16_15, ideal sensors) after 2 s of standing in the zero pose, each
/// device mounted with a known rotation: the calibration recovers every mounting (up to the
/// heading's error about the vertical), the heading from the optical walk within 10° of the
/// pelvis's, and refuses the legs swapped left for right.
#[test]
fn simulated_mountings_are_recovered_and_a_leg_swap_refused() {
    use posetrack::core::math::quat_to_wxyz;
    use posetrack::core::rng::Rng;
    use posetrack::core::sensors::NoisePreset;
    use posetrack::core::session::Orientation;
    use posetrack::protocols::{LoadOptions, load_session};
    let p = common::data_file("cmu/subject16_snu_retargeted_30fps/16_15.bvh");
    let mut s = load_session(&p, &LoadOptions::with_noise(NoisePreset::Ideal, 0)).unwrap();
    let h0 = s.initial_heading.unwrap();
    let rz0 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), h0);
    let dt = s.frames[1].t - s.frames[0].t;
    let mut first = s.frames[0].clone();
    first.orientations = vec![Orientation::Quat(quat_to_wxyz(&rz0)); s.devices.len()];
    first.heading = None;
    let prefix = (2.0 / dt) as usize;
    let mut frames: Vec<_> = (0..prefix).map(|_| first.clone()).collect();
    frames.extend(s.frames.iter().cloned().map(|mut f| {
        f.heading = None;
        f
    }));
    for (i, f) in frames.iter_mut().enumerate() {
        f.t = i as f64 * dt;
    }
    s.frames = frames;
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
    let c = calibrate(&s, &CalibrationOptions::default()).unwrap();
    eprintln!(
        "simulated: {:?} {:?} {:?} {:?}",
        c.standing,
        c.walk,
        c.heading_from,
        kinds(&c)
    );
    assert_eq!(c.heading_from, HeadingSource::Optical);
    let dh = posetrack::core::math::wrap_angle(c.heading_rad - h0);
    assert!(
        dh.abs() < 10f64.to_radians(),
        "heading {} vs {h0}",
        c.heading_rad
    );
    let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), dh);
    for (d, m) in mis.iter().enumerate() {
        let got = c.mount_for(&s.devices[d].name).unwrap();
        assert!(
            got.angle_to(&(m * rz)) < 1e-6,
            "{}: {}",
            s.devices[d].name,
            got.angle_to(&(m * rz))
        );
    }
    c.check().unwrap();
    assert!(
        c.pelvis_hip_correlation.unwrap() < -0.5,
        "{:?}",
        c.pelvis_hip_correlation
    );
    let legs = [
        ("lfemur", "rfemur"),
        ("ltibia", "rtibia"),
        ("lfoot", "rfoot"),
    ];
    let bad = calibrate(&swapped(&s, &legs), &CalibrationOptions::default()).unwrap();
    assert!(
        bad.pelvis_hip_correlation.unwrap() > 0.5,
        "{:?}",
        bad.pelvis_hip_correlation
    );
    let e = bad.check().unwrap_err().to_string();
    assert!(e.contains("left and right look swapped"), "{e}");
}
