//! The posture classifier on real recordings (issue 13, item 1): a long walk reads as walking
//! and its rests as standing, and the same walk with the body turned onto its back part-way
//! (and lying still from then on) reads as lying supine from 0.3 s after the turn.

mod common;

use common::data_file;
use nalgebra::{UnitQuaternion, Vector3};
use posetrack::core::contact::leg_devices;
use posetrack::core::posture::{Posture, classify_session, label_frames};
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::Orientation;
use posetrack::protocols::{LoadOptions, load_session};

fn walk() -> posetrack::core::session::CaptureSession {
    load_session(
        &data_file("snu_long_walks_30fps/walk_normal_right_180.bvh"),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap()
}

/// Share of the frames labelled `label` that the classifier put in `label`.
fn recall(label: Posture) -> (f64, usize) {
    let s = walk();
    let legs = leg_devices(&s.devices).unwrap();
    let labels = label_frames(&s, Posture::Walking);
    let states = classify_session(&s, &legs);
    let (mut n, mut right) = (0usize, 0usize);
    for (l, st) in labels.iter().zip(&states) {
        if *l == Some(label) {
            n += 1;
            right += usize::from(st.unwrap().posture == label);
        }
    }
    (right as f64 / n as f64, n)
}

#[test]
fn a_long_walk_reads_as_walking_and_its_rests_as_standing() {
    let (walking, n) = recall(Posture::Walking);
    assert!(n > 1000, "{n} walking frames");
    assert!(walking > 0.9, "walking recall {walking}");
    let (standing, n) = recall(Posture::Standing);
    assert!(n > 20, "{n} standing frames");
    assert!(standing > 0.6, "standing recall {standing}");
}

#[test]
fn a_walk_turned_onto_its_back_reads_as_lying_supine_after_the_hold() {
    let mut s = walk();
    let legs = leg_devices(&s.devices).unwrap();
    // From frame 300 on, every orientation is pre-multiplied by a 90-degree rotation about the
    // body's left axis at that frame (horizontal, square to its heading): it falls backwards,
    // its front turning up.
    let k = 300;
    let pelvis = s.frames[k].orientations[legs[0]]
        .to_quaternion(&s.devices[legs[0]].euler)
        .unwrap();
    let front = pelvis * Vector3::x();
    let front = Vector3::new(front.x, front.y, 0.0).normalize();
    let left = nalgebra::Unit::new_normalize(Vector3::z().cross(&front));
    let fall = UnitQuaternion::from_axis_angle(&left, -std::f64::consts::FRAC_PI_2);
    let t_fall = s.frames[k].t;
    // The body then lies still: every later frame has frame k's orientations, turned.
    let lying: Vec<Orientation> = s.frames[k]
        .orientations
        .iter()
        .zip(&s.devices)
        .map(|(o, d)| {
            let q = fall * o.to_quaternion(&d.euler).unwrap();
            Orientation::Quat([q.w, q.i, q.j, q.k])
        })
        .collect();
    for f in &mut s.frames[k..] {
        f.orientations = lying.clone();
    }
    let states = classify_session(&s, &legs);
    let before = states[k - 1].unwrap().posture;
    assert!(!before.is_lying(), "{before:?} before the fall");
    let first = states[k..]
        .iter()
        .position(|st| st.unwrap().posture == Posture::LyingSupine)
        .expect("lying supine after the fall");
    let t_first = s.frames[k + first].t;
    // It holds once 0.3 s of samples said so (the first one at the fall), at 30 fps.
    assert!(
        (t_first - t_fall - 0.3).abs() < 0.034,
        "{t_first} - {t_fall}"
    );
    assert_eq!(states[k + first].unwrap().since, t_fall);
    assert!(
        states[k + first..]
            .iter()
            .all(|st| st.unwrap().posture == Posture::LyingSupine)
    );
}
