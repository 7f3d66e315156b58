//! Criterion benchmarks of the engine (figures recorded in BENCHMARKS.md):
//! - training on 100,000 synthetic frames of 7 devices, d = 3, k = 2 % (2,000 clusters);
//! - the tracker's step with the protocol-L models (48 S16 trials, `mems`, seed 0): the `euler`
//!   model fed Euler-angle samples and fed quaternion samples (what gateways send), the
//!   `kinematic` model fed quaternions; the `contact` and `hybrid` methods' models (`euler`
//!   features, the same training) fed Euler-angle samples, the hybrid's also quaternions; and the
//!   k = 2,000 model.
//!
//! The real data is read from `$POSETRACK_DATA` (default `../shared/data`).
//!
//! Instruction counts per step (load-independent, for BENCHMARKS.md): the binary also has a plain
//! mode that runs N steps of one case and nothing else, for callgrind to count inside
//! `Tracker::step` only:
//!
//! ```sh
//! valgrind --tool=callgrind --callgrind-out-file=/tmp/cg.out \
//!     --toggle-collect='posetrack::core::tracker::Tracker::step' \
//!     target/release/deps/engine-<hash> --steps euler_quat 23230
//! ```
//!
//! (cases `euler_euler`, `euler_quat`, `kinematic_quat`, `contact_euler`, `hybrid_euler`,
//! `hybrid_quat`; the reported `Collected` instructions over
//! N are the instructions per step). The trained models are cached as JSON (bit-exact round trip)
//! in `target/step-models/` so that the count does not train under valgrind; delete them to retrain.

use criterion::{BatchSize, Criterion, Throughput, criterion_group};
use posetrack::core::features::FeatureEncoding;
use posetrack::core::math::EulerConvention;
use posetrack::core::model::{ClusterCount, Method, TrainParams, TranslationModel, train};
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

/// The protocol-L model of `method` and `features`: trained on the 48 S16 trials with `mems`
/// noise, seed 0, the paper's defaults otherwise.
fn protocol_l_model(method: Method, features: FeatureEncoding) -> TranslationModel {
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
        &TrainParams {
            method,
            ..TrainParams::default()
                .features(features)
                .latent_dim(features.default_latent_dim())
        },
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

/// A protocol-L case: (short name for `--steps`, benchmark name, method, model encoding, sample
/// form).
type Case = (
    &'static str,
    &'static str,
    Method,
    FeatureEncoding,
    OrientationForm,
);

/// The protocol-L cases (the manifold's names are those from before the methods existed).
const CASES: [Case; 6] = [
    (
        "euler_euler",
        "protocol_L_euler_model_euler_samples",
        Method::Manifold,
        FeatureEncoding::Euler,
        OrientationForm::Euler,
    ),
    (
        "euler_quat",
        "protocol_L_euler_model_quaternion_samples",
        Method::Manifold,
        FeatureEncoding::Euler,
        OrientationForm::Quat,
    ),
    (
        "kinematic_quat",
        "protocol_L_kinematic_model_quaternion_samples",
        Method::Manifold,
        FeatureEncoding::Kinematic,
        OrientationForm::Quat,
    ),
    (
        "contact_euler",
        "protocol_L_contact_euler_model_euler_samples",
        Method::Contact,
        FeatureEncoding::Euler,
        OrientationForm::Euler,
    ),
    (
        "hybrid_euler",
        "protocol_L_hybrid_euler_model_euler_samples",
        Method::Hybrid,
        FeatureEncoding::Euler,
        OrientationForm::Euler,
    ),
    (
        "hybrid_quat",
        "protocol_L_hybrid_euler_model_quaternion_samples",
        Method::Hybrid,
        FeatureEncoding::Euler,
        OrientationForm::Quat,
    ),
];

/// The long walk every protocol-L case tracks, with samples in `form`.
fn walk_frames(form: OrientationForm) -> Vec<Frame> {
    let walk = data_dir().join("snu_long_walks_30fps/walk_normal_right_180.bvh");
    let mut opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    opts.sensors = VirtualSensorSpec {
        form,
        ..opts.sensors
    };
    protocols::load_session(&walk, &opts)
        .expect("long walk")
        .frames
}

fn bench_tracker(c: &mut Criterion) {
    let mut models: Vec<(Method, FeatureEncoding, TranslationModel)> = Vec::new();
    for (_, name, method, features, form) in CASES {
        if !models
            .iter()
            .any(|(m, f, _)| (*m, *f) == (method, features))
        {
            models.push((method, features, protocol_l_model(method, features)));
        }
        let model = &models
            .iter()
            .find(|(m, f, _)| (*m, *f) == (method, features))
            .unwrap()
            .2;
        bench_steps(c, name, model, &walk_frames(form));
    }
    let big = train(
        &[&synthetic_session(100_000, 1)],
        &TrainParams::default().clusters(ClusterCount::Fixed(2000)),
    )
    .unwrap();
    let test = synthetic_session(20_000, 2);
    bench_steps(c, "synthetic_k2000_euler_samples", &big, &test.frames);
}

/// `--steps CASE N`: N steps of one protocol-L case (the walk over and over, a fresh tracker per
/// pass as in the benchmark), for callgrind. Prints the steps run, a checksum of the answers and
/// the wall-clock rate.
fn count_steps(case: &str, n: usize) {
    let (_, _, method, features, form) = CASES
        .iter()
        .copied()
        .find(|c| c.0 == case)
        .unwrap_or_else(|| panic!("unknown case {case:?}"));
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/step-models");
    let path = match method {
        Method::Manifold => dir.join(format!("protocol_L_{features}.json")),
        _ => dir.join(format!("protocol_L_{method}_{features}.json")),
    };
    let model = match std::fs::read_to_string(&path) {
        Ok(text) => TranslationModel::from_json(&text).expect("cached model"),
        Err(_) => {
            let m = protocol_l_model(method, features);
            std::fs::create_dir_all(&dir).expect("model cache directory");
            std::fs::write(&path, m.to_json()).expect("model cache");
            m
        }
    };
    let frames = walk_frames(form);
    let (mut done, mut sum) = (0usize, 0.0f64);
    let started = std::time::Instant::now();
    while done < n {
        let mut tracker = Tracker::new(&model, TrackerConfig::at(&model, [0.0; 3])).unwrap();
        for f in frames.iter().take(n - done) {
            let e = tracker
                .step(&Sample {
                    t: f.t,
                    orientations: &f.orientations,
                    heading: f.heading,
                })
                .unwrap();
            sum += e.position[0] + e.distance;
            done += 1;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{case}: {done} steps, checksum {sum:e}, {:.2} M steps/s (wall clock, a quick check; \
         criterion's figure is the reference)",
        done as f64 / secs / 1e6
    );
}

criterion_group!(benches, bench_tracker, bench_training);

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--steps") {
        let case = args.get(i + 1).expect("--steps CASE N");
        let n = args
            .get(i + 2)
            .and_then(|v| v.parse().ok())
            .expect("--steps CASE N");
        count_steps(case, n);
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
