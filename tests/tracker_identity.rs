//! The tracker's answers are bit-identical to a plain reference of its step: a straightforward copy
//! of `Tracker::step` as it was before the step was optimised (throughput issue, target 4), kept
//! here so that every later change to the fast path is checked against it. The reference uses only
//! the public model data and the session's own conversions (`Orientation::to_euler`,
//! `to_quaternion`, `yaw`), a plain scan of every centre for the nearest one and nalgebra for the
//! kinematic posture.
//!
//! Over real trials (the 48 S16 trials and the 8 long walks of protocol L, `mems` and `ideal`),
//! quaternion and Euler-angle samples, models with the paper's encoding and the kinematic one,
//! centred and with intercept, and one with more centres than the nearest-centre index scans (its
//! k-d tree path): every estimate's time, position, heading, cluster, distance and gap flag must
//! agree to the last bit.

mod common;

use nalgebra::{UnitQuaternion, Vector3};
use posetrack::core::features::{FeatureEncoding, FeatureSpec, KINEMATIC_JOINTS};
use posetrack::core::math::{Axis, heading_of};
use posetrack::core::model::{ClusterCount, TrainParams, TranslationModel, train};
use posetrack::core::sensors::{NoisePreset, OrientationForm, VirtualSensorSpec};
use posetrack::core::session::{CaptureSession, Frame, Orientation};
use posetrack::core::tracker::{Estimate, Sample, Tracker, TrackerConfig};
use posetrack::protocols::{self, LoadOptions, Protocol};
use std::f64::consts::PI;

fn wrap_angle(a: f64) -> f64 {
    if (-PI..=PI).contains(&a) || !a.is_finite() {
        return a;
    }
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Today's `FeatureSpec::heading`.
fn heading(spec: &FeatureSpec, o: &[Orientation], h: Option<f64>) -> f64 {
    let d = spec.heading_device;
    h.or_else(|| o[d].yaw(&spec.devices[d].euler))
        .unwrap_or(f64::NAN)
}

/// Today's `FeatureSpec::posture_into`.
fn posture(spec: &FeatureSpec, o: &[Orientation], out: &mut [f64]) {
    match spec.encoding {
        FeatureEncoding::Euler => {
            for (k, (o, dev)) in o.iter().zip(&spec.devices).enumerate() {
                let e = o.to_euler(&dev.euler);
                out[3 * k..3 * k + 3].copy_from_slice(&e);
            }
        }
        FeatureEncoding::Kinematic => {
            let idx = spec.kinematic_devices.unwrap();
            let len = spec.segment_lengths.unwrap();
            let q = |i: usize| -> UnitQuaternion<f64> {
                let d = idx[i];
                o[d].to_quaternion(&spec.devices[d].euler)
                    .unwrap_or_else(UnitQuaternion::identity)
            };
            let pelvis = q(0);
            let thigh = Vector3::new(0.0, 0.0, -len.thigh);
            let shank = Vector3::new(0.0, 0.0, -len.shank);
            let foot = Vector3::new(len.foot, 0.0, 0.0);
            let yaw = if spec.heading_device == idx[0] {
                heading_of(&pelvis)
            } else {
                let d = spec.heading_device;
                o[d].yaw(&spec.devices[d].euler).unwrap_or(0.0)
            };
            let to_heading = Axis::Z.rotation(-yaw);
            let mut k = 0;
            for (side, base) in [(1.0, 1usize), (-1.0, 4usize)] {
                let hip = pelvis * Vector3::new(0.0, side * 0.5 * len.hip_width, 0.0);
                let knee = hip + q(base) * thigh;
                let ankle = knee + q(base + 1) * shank;
                let toe = ankle + q(base + 2) * foot;
                for j in [hip, knee, ankle, toe] {
                    let j = to_heading * j;
                    out[k..k + 3].copy_from_slice(&[j.x, j.y, j.z]);
                    k += 3;
                }
            }
            out[k] = yaw;
        }
    }
}

/// Today's `FeatureSpec::diff_into`.
fn diff(spec: &FeatureSpec, prev: &[f64], cur: &[f64], dt: f64, out: &mut [f64]) {
    let inv = 1.0 / dt;
    match spec.encoding {
        FeatureEncoding::Euler => {
            for ((o, p), c) in out.iter_mut().zip(prev).zip(cur) {
                *o = wrap_angle(c - p) * inv;
            }
        }
        FeatureEncoding::Kinematic => {
            let n = 3 * KINEMATIC_JOINTS;
            for ((o, p), c) in out[..n].iter_mut().zip(&prev[..n]).zip(&cur[..n]) {
                *o = (c - p) * inv;
            }
            let len = spec.segment_lengths.unwrap();
            out[n] = wrap_angle(cur[n] - prev[n]) * inv * (len.thigh + len.shank);
        }
    }
}

/// Today's step, for valid samples only.
struct Reference<'m> {
    model: &'m TranslationModel,
    config: TrackerConfig,
    position: [f64; 3],
    heading_offset: f64,
    started: bool,
    prev_t: f64,
    prev_heading: f64,
    prev: Vec<f64>,
}

impl<'m> Reference<'m> {
    fn new(model: &'m TranslationModel, config: TrackerConfig) -> Self {
        Reference {
            model,
            config,
            position: config.initial_position,
            heading_offset: 0.0,
            started: false,
            prev_t: f64::NAN,
            prev_heading: 0.0,
            prev: vec![0.0; model.pca.dim_in],
        }
    }

    // Indexed as the step was written, on purpose.
    #[allow(clippy::needless_range_loop)]
    fn step(&mut self, s: &Sample) -> Estimate {
        let m = self.model;
        let spec = &m.features;
        let raw_heading = heading(spec, s.orientations, s.heading);
        assert!(raw_heading.is_finite());
        if !self.started {
            self.heading_offset = match self.config.initial_heading {
                Some(h) => h - raw_heading,
                None => 0.0,
            };
        }
        let heading = wrap_angle(raw_heading + self.heading_offset);
        let mut cur = vec![0.0; m.pca.dim_in];
        posture(spec, s.orientations, &mut cur);
        let mut est = Estimate {
            t: s.t,
            position: self.position,
            heading,
            cluster: None,
            distance: 0.0,
            gap: false,
            cov: [0.0; 3],
            sigma_m: 0.0,
            novelty: 0.0,
            novel: false,
        };
        if self.started {
            let dt = s.t - self.prev_t;
            if dt > self.config.max_gap_s {
                est.gap = true;
            } else {
                let (dim, d, p) = (m.pca.dim_in, m.pca.dim_out, m.map_width());
                let mut x = vec![0.0; dim];
                diff(spec, &self.prev, &cur, dt, &mut x);
                let mut phi = vec![0.0; d];
                for r in 0..dim {
                    let xr = if m.params.centre {
                        x[r] - m.pca.mean[r]
                    } else {
                        x[r]
                    };
                    for (o, b) in phi.iter_mut().zip(&m.pca.basis[r * d..(r + 1) * d]) {
                        *o += xr * b;
                    }
                }
                // The nearest centre by a plain scan, ties to the lowest index.
                let mut best = (usize::MAX, f64::INFINITY);
                for (i, c) in m.clusters.iter().enumerate() {
                    let mut s2 = 0.0;
                    for (a, b) in c.centre.iter().zip(&phi) {
                        s2 += (a - b) * (a - b);
                    }
                    if s2 < best.1 {
                        best = (i, s2);
                    }
                }
                let (c, d2) = best;
                let w = &m.clusters[c].weights;
                let mut v = [0.0; 3];
                for (a, out) in v.iter_mut().enumerate() {
                    let row = &w[a * p..(a + 1) * p];
                    let mut s: f64 = row[..d].iter().zip(&phi).map(|(w, x)| w * x).sum();
                    if p > d {
                        s += row[d];
                    }
                    *out = s;
                }
                let (sn, cs) = self.prev_heading.sin_cos();
                self.position[0] += dt * (cs * v[0] - sn * v[1]);
                self.position[1] += dt * (sn * v[0] + cs * v[1]);
                self.position[2] += dt * v[2];
                est.position = self.position;
                est.cluster = Some(c as u32);
                est.distance = d2.sqrt();
            }
        }
        self.prev = cur;
        self.prev_t = s.t;
        self.prev_heading = heading;
        self.started = true;
        est
    }
}

fn bits(e: &Estimate) -> ([u64; 6], Option<u32>, bool) {
    (
        [
            e.t.to_bits(),
            e.position[0].to_bits(),
            e.position[1].to_bits(),
            e.position[2].to_bits(),
            e.heading.to_bits(),
            e.distance.to_bits(),
        ],
        e.cluster,
        e.gap,
    )
}

/// Runs the tracker and the reference side by side over `frames`; returns the steps compared.
fn compare(model: &TranslationModel, config: TrackerConfig, frames: &[Frame], what: &str) -> usize {
    let mut fast = Tracker::new(model, config).unwrap();
    // The portable paths (no AVX2), which machines without it run, must answer alike.
    let mut portable = Tracker::new(model, config).unwrap().portable();
    let mut slow = Reference::new(model, config);
    for (i, f) in frames.iter().enumerate() {
        let s = Sample {
            t: f.t,
            orientations: &f.orientations,
            heading: f.heading,
        };
        let a = fast.step(&s).unwrap();
        let b = slow.step(&s);
        assert_eq!(bits(&a), bits(&b), "{what}: step {i}: {a:?} vs {b:?}");
        let c = portable.step(&s).unwrap();
        assert_eq!(
            bits(&c),
            bits(&b),
            "{what}: portable, step {i}: {c:?} vs {b:?}"
        );
        if i == frames.len() / 2 {
            // The checkpoint is still the posture vector of the reference.
            assert_eq!(
                fast.state().prev,
                slow.prev,
                "{what}: checkpoint at step {i}"
            );
        }
    }
    frames.len()
}

fn load(
    paths: &[std::path::PathBuf],
    noise: NoisePreset,
    form: OrientationForm,
) -> Vec<CaptureSession> {
    let mut opts = LoadOptions::with_noise(noise, 0);
    opts.sensors = VirtualSensorSpec {
        form,
        ..opts.sensors
    };
    paths
        .iter()
        .map(|p| protocols::load_session(p, &opts).expect("trial"))
        .collect()
}

#[test]
fn the_tracker_answers_bit_for_bit_as_the_reference_step_over_the_protocol_trials() {
    let split = &Protocol::L.splits(&common::data_dir())[0];
    let all: Vec<_> = split.train.iter().chain(&split.test).cloned().collect();
    let mut steps = 0;
    for noise in [NoisePreset::Mems, NoisePreset::Ideal] {
        let quat = load(&all, noise, OrientationForm::Quat);
        let euler = load(&all, noise, OrientationForm::Euler);
        let train_on: Vec<&CaptureSession> = quat[..split.train.len()].iter().collect();
        let mut variants = vec![
            ("euler", TrainParams::default()),
            (
                "kinematic",
                TrainParams::default()
                    .features(FeatureEncoding::Kinematic)
                    .latent_dim(6),
            ),
        ];
        if matches!(noise, NoisePreset::Mems) {
            let mut centred = TrainParams::default().latent_dim(5);
            centred.centre = true;
            centred.intercept = true;
            variants.push(("euler centred d5 intercept", centred));
            variants.push((
                "euler k300 (tree)",
                TrainParams::default().clusters(ClusterCount::Fixed(300)),
            ));
            let mut wide = TrainParams::default().latent_dim(10);
            wide.intercept = true;
            variants.push(("euler d10 intercept", wide));
        }
        for (name, params) in variants {
            let model = train(&train_on, &params).unwrap();
            for (form, sessions) in [("quat", &quat), ("euler", &euler)] {
                for s in sessions.iter() {
                    let what = format!("{name} / {noise:?} / {form} samples / {}", s.name);
                    let config = TrackerConfig {
                        initial_position: s.frames[0].position.unwrap_or([0.0; 3]),
                        initial_heading: s.initial_heading,
                        max_gap_s: model.params.max_gap_s,
                    };
                    steps += compare(&model, config, &s.frames, &what);
                }
                // Gaps, and samples without an explicit heading (the device's yaw instead).
                let s = &sessions[sessions.len() - 1];
                let mut frames: Vec<Frame> = s.frames.clone();
                frames.drain(100..250);
                for f in frames.iter_mut().skip(400).step_by(3) {
                    f.heading = None;
                }
                steps += compare(
                    &model,
                    TrackerConfig::at(&model, [1.0, 2.0, 3.0]),
                    &frames,
                    &format!("{name} / {noise:?} / {form} samples / gaps"),
                );
            }
        }
    }
    eprintln!("{steps} steps bit-identical");
    assert!(steps > 100_000);
}
