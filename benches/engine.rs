//! Criterion benchmarks of the engine (figures recorded in BENCHMARKS.md):
//! - training on 100,000 synthetic frames of 7 devices, d = 3, k = 2 % (2,000 clusters);
//! - the tracker's step with the protocol-L models (48 S16 trials, `mems`, seed 0; Euler-angle
//!   samples for the `euler` model, quaternions for `kinematic`), and with the k = 2,000 model.
//!
//! The real data is read from `$POSETRACK_DATA` (default `../shared/data`).

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use posetrack::core::features::FeatureEncoding;
use posetrack::core::math::EulerConvention;
use posetrack::core::model::{ClusterCount, TrainParams, TranslationModel, train};
use posetrack::core::rng::Rng;
use posetrack::core::sensors::{NoisePreset, OrientationForm, VirtualSensorSpec};
use posetrack::core::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
};
use posetrack::core::tracker::{Sample, Tracker, TrackerConfig};
use posetrack::protocols::{self, LoadOptions, Protocol};
use std::hint::black_box;
use std::path::PathBuf;

fn data_dir() -> PathBuf {
    std::env::var_os("POSETRACK_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

/// A synthetic gait: a phase advancing at a varying cadence drives 7 devices' Euler angles
/// (sinusoids with per-device amplitude and lag, plus noise), the body moves forward at a speed
/// proportional to the cadence, and the heading wanders. Deterministic for the seed.
fn synthetic_session(frames: usize, seed: u64) -> CaptureSession {
    let mut rng = Rng::new(seed);
    let dt = 0.01;
    let (mut phase, mut heading, mut cadence) = (0.0f64, 0.0f64, 6.0f64);
    let mut pos = [0.0, 0.0, 1.0];
    let amp: Vec<[f64; 3]> = (0..7)
        .map(|_| {
            [
                0.2 + rng.uniform(),
                0.1 + 0.5 * rng.uniform(),
                0.1 * rng.uniform(),
            ]
        })
        .collect();
    let lag: Vec<f64> = (0..7)
        .map(|_| rng.uniform() * std::f64::consts::TAU)
        .collect();
    let mut out = Vec::with_capacity(frames);
    for i in 0..frames {
        cadence = (cadence + rng.gauss(0.05)).clamp(3.0, 12.0);
        heading += dt * rng.gauss(0.5);
        phase += dt * cadence;
        let orientations = (0..7)
            .map(|k| {
                let s = (phase + lag[k]).sin();
                Orientation::Euler([
                    heading + amp[k][2] * s + rng.gauss(0.01),
                    amp[k][0] * s + rng.gauss(0.01),
                    amp[k][1] * (phase + lag[k]).cos() + rng.gauss(0.01),
                ])
            })
            .collect();
        let speed = 0.2 * cadence;
        pos[0] += dt * speed * heading.cos();
        pos[1] += dt * speed * heading.sin();
        out.push(Frame {
            t: i as f64 * dt,
            position: Some(pos),
            orientations,
            heading: Some(posetrack::core::math::wrap_angle(heading)),
            acceleration: None,
        });
    }
    CaptureSession {
        format_version: SESSION_FORMAT_VERSION,
        name: format!("synthetic-{seed}"),
        devices: [
            "pelvis", "lfemur", "rfemur", "ltibia", "rtibia", "lfoot", "rfoot",
        ]
        .iter()
        .map(|n| Device::on_segment(n, EulerConvention::ZYX))
        .collect(),
        heading_device: "pelvis".into(),
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: None,
        initial_heading: None,
        frames: out,
    }
}

fn bench_training(c: &mut Criterion) {
    let session = synthetic_session(100_000, 1);
    let params = TrainParams::default(); // d = 3, k = floor(0.02 * 99,999) = 1,999
    let mut g = c.benchmark_group("train");
    g.sample_size(10);
    g.throughput(Throughput::Elements(session.frames.len() as u64));
    g.bench_function("100k_frames_7_devices_d3_k2pct", |b| {
        b.iter(|| train(&[black_box(&session)], &params).unwrap())
    });
    g.finish();
}

fn protocol_l_model(features: FeatureEncoding) -> TranslationModel {
    let split = &Protocol::L.splits(&data_dir())[0];
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let sessions: Vec<CaptureSession> = split
        .train
        .iter()
        .map(|p| protocols::load_session(p, &opts).expect("S16 trial"))
        .collect();
    let refs: Vec<&CaptureSession> = sessions.iter().collect();
    train(
        &refs,
        &TrainParams::default()
            .features(features)
            .latent_dim(features.default_latent_dim()),
    )
    .unwrap()
}

/// Runs the tracker over `frames` as one stream, restarting when they run out.
fn bench_steps(c: &mut Criterion, name: &str, model: &TranslationModel, frames: &[Frame]) {
    let mut g = c.benchmark_group("tracker_step");
    let n = frames.len() as u64;
    g.throughput(Throughput::Elements(n));
    g.bench_function(name, |b| {
        b.iter_batched_ref(
            || Tracker::new(model, TrackerConfig::at(model, [0.0; 3])).unwrap(),
            |tracker| {
                for f in frames {
                    let e = tracker
                        .step(&Sample {
                            t: f.t,
                            orientations: &f.orientations,
                            heading: f.heading,
                        })
                        .unwrap();
                    black_box(e);
                }
            },
            BatchSize::SmallInput,
        )
    });
    g.finish();
}

fn bench_tracker(c: &mut Criterion) {
    let walk = data_dir().join("snu_long_walks_30fps/walk_normal_right_180.bvh");
    for (features, form, name) in [
        (
            FeatureEncoding::Euler,
            OrientationForm::Euler,
            "protocol_L_euler_model_euler_samples",
        ),
        (
            FeatureEncoding::Kinematic,
            OrientationForm::Quat,
            "protocol_L_kinematic_model_quaternion_samples",
        ),
    ] {
        let model = protocol_l_model(features);
        let mut opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
        opts.sensors = VirtualSensorSpec {
            form,
            ..opts.sensors
        };
        let test = protocols::load_session(&walk, &opts).expect("long walk");
        bench_steps(c, name, &model, &test.frames);
    }
    let big = train(
        &[&synthetic_session(100_000, 1)],
        &TrainParams::default().clusters(ClusterCount::Fixed(2000)),
    )
    .unwrap();
    let test = synthetic_session(20_000, 2);
    bench_steps(c, "synthetic_k2000_euler_samples", &big, &test.frames);
}

criterion_group!(benches, bench_tracker, bench_training);
criterion_main!(benches);
