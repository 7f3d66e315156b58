//! `formats::import`: every real recording in the shared data imported by one call; the optical
//! root from named pelvis markers of the real C3D files; and the clock offset between an IMU and
//! an optical recording estimated on a simulated capture with a known offset.

mod common;

use posetrack::core::math::{quat_from_wxyz, quat_to_wxyz};
use posetrack::core::sensors::NoisePreset;
use posetrack::formats::c3d::read_c3d;
use posetrack::formats::import::{ImportError, ImportOptions, Vertical, import, marker_root};
use posetrack::formats::recording::{EarthFrame, ImuRecording, MarkerRecording, Series};
use posetrack::protocols::{LoadOptions, load_session};
use std::path::PathBuf;

fn imu(rel: &str) -> PathBuf {
    common::data_file(&format!("imu/{rel}"))
}

/// The mapping of the OpenSense example program (the data README), the back unit left out.
pub fn mtw_options() -> ImportOptions {
    let mut o = ImportOptions::default();
    for (serial, seg) in [
        ("00B42268", "ignore"),
        ("00B42279", "pelvis"),
        ("00B4227D", "rtibia"),
        ("00B4227C", "rfemur"),
        ("00B421ED", "ltibia"),
        ("00B421EE", "lfemur"),
        ("00B421EF", "rfoot"),
        ("00B421E6", "lfoot"),
    ] {
        o.assemble.segments.insert(serial.into(), seg.into());
    }
    o
}

#[test]
fn each_imu_recording_imports_with_one_call() {
    let x = import(
        &[imu("xio_imu_mocap_logged_lower_body")],
        &ImportOptions::default(),
    )
    .unwrap();
    assert_eq!(x.session.devices.len(), 7);
    assert_eq!(x.session.frames.len(), 931);
    assert_eq!(x.report.inputs[0].1, "x-IMU3 recording");
    let m = import(
        &[imu("xsens-opensense-walking/mtw_mt_manager")],
        &mtw_options(),
    )
    .unwrap();
    assert_eq!(m.session.devices.len(), 7, "{:?}", m.session.devices);
    assert!((m.report.assemble.grid.dt - 0.01).abs() < 1e-6);
    let d = import(
        &[imu("xsens-opensense-walking/dot_csv")],
        &ImportOptions::default(),
    )
    .unwrap();
    let names: Vec<&str> = d.session.devices.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(names, ["pelvis", "lfemur", "rfemur", "ltibia", "rtibia"]);
    // A Gait-Tracking CSV is one foot unit's raw inertial data, fused by the AHRS.
    let mut o = ImportOptions::default();
    o.assemble
        .segments
        .insert("short_walk".into(), "rfoot".into());
    let g = import(&[imu("xio_gait_tracking/short_walk.csv")], &o).unwrap();
    assert_eq!(g.report.assemble.devices[0].orientation_from, "ahrs");
    assert!(g.session.duration() > 40.0, "{}", g.session.duration());
    // The MTw files without the mapping: the error names the unit and says what to do.
    let e = import(
        &[imu("xsens-opensense-walking/mtw_mt_manager")],
        &ImportOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("00B421E6") && e.contains("segment mapping"),
        "{e}"
    );
}

#[test]
fn unknown_inputs_are_named() {
    let p = common::data_file("README.md");
    let e = import(std::slice::from_ref(&p), &ImportOptions::default()).unwrap_err();
    assert!(matches!(e, ImportError::Unknown(_)), "{e}");
    assert!(e.to_string().contains("README.md"), "{e}");
    let c = common::data_file("optical/c3d_vendor_samples/Qualisys.c3d");
    let e = import(&[c], &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("no inertial units"), "{e}");
}

/// Pelvis centroids of the real C3D files: the Qualisys file's `L_IAS`/`R_IAS`/`L_IPS`/`R_IPS`,
/// the Vicon file's `Daphnee:ASISl`.. found by default, in metres, Z up: the Qualisys subject
/// stands (pelvis about 0.87 m up), the Vicon subject sits (an upper-body marker set: pelvis about
/// 0.2 m up, its sternum markers about 0.64 m);
/// the Optotrak file (numbered markers only) refused with the labels it has.
#[test]
fn pelvis_marker_centroids_of_the_real_c3d_files() {
    let dir = common::data_dir().join("optical/c3d_vendor_samples");
    for (file, want, lo, hi) in [
        ("Qualisys.c3d", "L_IAS", 0.7, 1.2),
        ("Vicon.c3d", "Daphnee:ASISl", 0.1, 0.4),
    ] {
        let rec = read_c3d(&dir.join(file)).unwrap();
        let (root, used) = marker_root(&rec, None, Vertical::Z).unwrap();
        assert!(used.iter().any(|m| m == want), "{used:?}");
        let heights: Vec<f64> = root.iter().flatten().map(|r| r[2]).collect();
        assert!(
            heights.len() * 2 > root.len(),
            "{file}: {} of {}",
            heights.len(),
            root.len()
        );
        let mean = heights.iter().sum::<f64>() / heights.len() as f64;
        eprintln!(
            "{file}: {} frames with a root, mean height {mean:.3} m, markers {used:?}",
            heights.len()
        );
        assert!((lo..hi).contains(&mean), "{file}: pelvis at {mean} m");
        // The centroid by hand at the first complete frame.
        let f = root.iter().position(|r| r.is_some()).unwrap();
        let idx: Vec<usize> = used
            .iter()
            .map(|u| rec.labels.iter().position(|l| l == u).unwrap())
            .collect();
        let z: f64 = idx
            .iter()
            .map(|&i| rec.frames[f][i].unwrap()[2])
            .sum::<f64>()
            / 4.0
            * rec.metres_per_unit;
        assert!((root[f].unwrap()[2] - z).abs() < 1e-12);
    }
    let rec = read_c3d(&dir.join("Optotrak.c3d")).unwrap();
    let e = marker_root(&rec, None, Vertical::Z)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("Optotrak.c3d: pelvis_markers") && e.contains("Marker_1"),
        "{e}"
    );
    let e = marker_root(&rec, Some(&["Marker_1".into(), "LASI".into()]), Vertical::Z)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no marker \"LASI\""), "{e}");
}

/// A simulated capture (S16 trial 16_15, ideal sensors): seven units on their own clock starting
/// 0.2 s after the optical capture, the pelvis unit with an accelerometer, and four markers
/// around the root written to a TRC file (Y up). The import estimates the 0.2 s within 5 ms and
/// puts the optical root on the IMU frames.
#[test]
fn the_optical_offset_is_estimated_from_vertical_acceleration() {
    let p = common::data_file("cmu/subject16_snu_retargeted_30fps/16_15.bvh");
    let s = load_session(&p, &LoadOptions::with_noise(NoisePreset::Ideal, 0)).unwrap();
    let dt = s.frames[1].t - s.frames[0].t;
    let lag = 6; // frames: 0.2 s at 30 fps
    let mut units = Vec::new();
    for (d, dev) in s.devices.iter().enumerate() {
        let mut u = ImuRecording::named(dev.name.clone());
        let mut o = Series::new();
        let mut a = Series::new();
        for (k, f) in s.frames[lag..].iter().enumerate() {
            let t = 100.0 + k as f64 * dt;
            let q = quat_from_wxyz(match f.orientations[d] {
                posetrack::core::session::Orientation::Quat(q) => q,
                _ => unreachable!(),
            })
            .unwrap();
            o.t.push(t);
            o.v.push(quat_to_wxyz(&q));
            if d == 0 {
                let w = nalgebra::Vector3::from(f.acceleration.unwrap())
                    + nalgebra::Vector3::new(
                        0.0,
                        0.0,
                        posetrack::formats::recording::STANDARD_GRAVITY,
                    );
                let sf = q.inverse() * w;
                a.t.push(t);
                a.v.push([sf.x, sf.y, sf.z]);
            }
        }
        u.orientation = Some(o);
        u.earth_frame = Some(EarthFrame::Nwu);
        if d == 0 {
            u.accel = Some(a);
        }
        units.push(u);
    }
    let dir = std::env::temp_dir().join(format!("posetrack-import-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Markers in TRC's Y-up axes, millimetres: world (x, y, z) is TRC (y, z, x).
    let offs = [
        [0.1, 0.12, 0.0],
        [0.1, -0.12, 0.0],
        [-0.1, 0.08, 0.02],
        [-0.1, -0.08, 0.02],
    ];
    let rec = MarkerRecording {
        source: dir.join("root.trc"),
        rate_hz: 1.0 / dt,
        first_frame: 1,
        labels: ["L_IAS", "R_IAS", "L_IPS", "R_IPS"]
            .map(String::from)
            .to_vec(),
        unit: "mm".into(),
        metres_per_unit: 0.001,
        frames: s
            .frames
            .iter()
            .map(|f| {
                let r = f.position.unwrap();
                offs.iter()
                    .map(|o| {
                        let w = [r[0] + o[0], r[1] + o[1], r[2] + o[2]];
                        Some([w[1] * 1000.0, w[2] * 1000.0, w[0] * 1000.0])
                    })
                    .collect()
            })
            .collect(),
    };
    let trc = dir.join("root.trc");
    std::fs::write(&trc, posetrack::formats::trc::write_trc(&rec)).unwrap();
    // The units as an in-memory recording: import reads files, so join through the same path
    // the files take by writing nothing else: units plus the TRC.
    let got =
        posetrack::formats::import::import_units(units, &[trc], &ImportOptions::default()).unwrap();
    let o = got.report.optical.as_ref().unwrap();
    eprintln!(
        "offset {:+.4} s from {}, correlation {:?}, dropped {}",
        o.offset_s, o.offset_from, o.offset_correlation, o.frames_dropped
    );
    assert_eq!(o.offset_from, "estimated");
    assert!(
        (o.offset_s - lag as f64 * dt).abs() < 0.005,
        "{}",
        o.offset_s
    );
    // The root on frame k is the true root at mocap frame k + lag (the centroid of the markers
    // is the root plus their mean offset, (0, 0, 0.01)).
    for (k, f) in got.session.frames.iter().enumerate().step_by(10) {
        let want = s.frames[k + lag].position.unwrap();
        let p = f.position.unwrap();
        assert!(
            (p[0] - want[0]).abs() < 0.005 && (p[2] - want[2] - 0.01).abs() < 0.005,
            "{k}: {p:?} {want:?}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
