//! The engine end to end on synthetic data with known answers: training recovers an exactly
//! piecewise-linear translation map and the tracker then reproduces the trajectory; rigid motions
//! of a test trial in the horizontal plane change no metric; virtual sensors are deterministic.

mod common;

use posetrack::core::eval::evaluate_session;
use posetrack::core::math::{Axis, EulerConvention, quat_from_wxyz, quat_to_wxyz, rotate_z};
use posetrack::core::model::{ClusterCount, TrainParams, train};
use posetrack::core::rng::Rng;
use posetrack::core::sensors::{NoisePreset, VirtualSensorSpec, synthesize};
use posetrack::core::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
};
use posetrack::core::tracker::{Sample, Tracker, TrackerConfig};
use posetrack::formats::bvh::{BvhOptions, read_bvh};

/// Four blobs in a 3-D latent space, far apart compared with their spread, and one linear map per
/// blob from latent coordinates to body-frame velocity.
struct PiecewiseLinear {
    centres: [[f64; 3]; 4],
    maps: [[[f64; 3]; 3]; 4],
    /// Orthonormal 6 x 3 embedding of the latent space into the posture-difference space.
    basis: [[f64; 3]; 6],
}

impl PiecewiseLinear {
    fn new() -> Self {
        // Columns of `basis` are orthonormal: (1,1,0,0,0,0)/sqrt2, (0,0,1,0,0,1)/sqrt2,
        // (1,-1,0,1,1,0)/2.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        PiecewiseLinear {
            centres: [
                [6.0, 0.0, 0.0],
                [0.0, 6.0, 0.0],
                [0.0, 0.0, 6.0],
                [-5.0, -5.0, 1.0],
            ],
            maps: [
                [[0.2, 0.0, 0.05], [0.0, 0.1, 0.0], [0.01, 0.0, -0.02]],
                [[0.0, 0.25, 0.0], [-0.05, 0.0, 0.1], [0.0, 0.02, 0.0]],
                [[0.1, 0.1, 0.1], [0.0, -0.1, 0.05], [0.0, 0.0, 0.01]],
                [[-0.1, -0.15, 0.0], [0.05, 0.0, -0.1], [0.0, 0.01, 0.0]],
            ],
            basis: [
                [h, 0.0, 0.5],
                [h, 0.0, -0.5],
                [0.0, h, 0.0],
                [0.0, 0.0, 0.5],
                [0.0, 0.0, 0.5],
                [0.0, h, 0.0],
            ],
        }
    }

    /// A session of `n` frames with irregular dt in [20, 40] ms and a slowly turning explicit
    /// heading. Postures are Euler angles integrated from `basis z`; positions from the blob's map.
    fn session(&self, n: usize, seed: u64) -> CaptureSession {
        let mut rng = Rng::new(seed);
        let mut t = 0.0;
        let mut pose = [0.1, -0.2, 0.3, 0.0, 0.5, -0.4];
        let mut pos = [1.0, 2.0, 0.9];
        let mut heading: f64 = 0.3;
        let mut frames = Vec::with_capacity(n);
        for _ in 0..n {
            frames.push(Frame {
                t,
                position: Some(pos),
                orientations: vec![
                    Orientation::Euler([pose[0], pose[1], pose[2]]),
                    Orientation::Euler([pose[3], pose[4], pose[5]]),
                ],
                heading: Some(posetrack::core::math::wrap_angle(heading)),
                acceleration: Some([0.0; 3]),
            });
            let dt = 0.02 + 0.02 * rng.uniform();
            let b = rng.below(4);
            let z: [f64; 3] = std::array::from_fn(|i| self.centres[b][i] + rng.gauss(0.3));
            for (r, p) in pose.iter_mut().enumerate() {
                let v: f64 = (0..3).map(|c| self.basis[r][c] * z[c]).sum();
                *p = posetrack::core::math::wrap_angle(*p + dt * v);
            }
            let body: [f64; 3] =
                std::array::from_fn(|a| (0..3).map(|c| self.maps[b][a][c] * z[c]).sum());
            let w = rotate_z(body, heading);
            for k in 0..3 {
                pos[k] += dt * w[k];
            }
            heading += dt * 0.4 * (rng.uniform() - 0.3);
            t += dt;
        }
        CaptureSession {
            format_version: SESSION_FORMAT_VERSION,
            name: format!("synthetic-{seed}"),
            devices: ["a", "b"]
                .iter()
                .map(|n| Device::on_segment(n, EulerConvention::ZYX))
                .collect(),
            heading_device: "a".into(),
            acceleration_frame: AccelerationFrame::World,
            segment_lengths: None,
            initial_heading: None,
            frames,
        }
    }
}

/// With translations exactly linear in the latent coordinates within each of four well separated
/// blobs, PCA to d = 3 finds the posture subspace exactly (rank 3), k-means with k = 4 finds the
/// blobs, and least squares the maps; tracking a new session from the same process then reproduces
/// every true position within 1e-9 m, although the headings turn and dt varies.
#[test]
fn a_piecewise_linear_session_is_tracked_to_within_a_nanometre() {
    let process = PiecewiseLinear::new();
    let training = process.session(2000, 1);
    let params = TrainParams::default()
        .clusters(ClusterCount::Fixed(4))
        .seed(3);
    let model = train(&[&training], &params).unwrap();
    assert_eq!(model.clusters.len(), 4);
    assert!((model.summary.explained_variance - 1.0).abs() < 1e-12);
    assert!(model.summary.rank_deficient_clusters.is_empty());
    assert!(
        model
            .summary
            .training_rmse_m_per_s
            .iter()
            .all(|e| *e < 1e-9)
    );

    let test = process.session(1500, 2);
    let truth: Vec<[f64; 3]> = test.frames.iter().map(|f| f.position.unwrap()).collect();
    let mut tracker = Tracker::new(
        &model,
        TrackerConfig {
            initial_position: truth[0],
            initial_heading: None,
            max_gap_s: 1.0,
        },
    )
    .unwrap();
    let mut worst: f64 = 0.0;
    for (f, p) in test.frames.iter().zip(&truth) {
        let e = tracker
            .step(&Sample {
                t: f.t,
                orientations: &f.orientations,
                heading: f.heading,
            })
            .unwrap();
        let d = ((e.position[0] - p[0]).powi(2)
            + (e.position[1] - p[1]).powi(2)
            + (e.position[2] - p[2]).powi(2))
        .sqrt();
        worst = worst.max(d);
    }
    assert!(worst < 1e-9, "worst position error {worst:e} m");
}

/// Rotates and shifts a whole session in the horizontal plane: positions, device orientations,
/// headings, the initial heading and the world-frame acceleration.
fn rigidly_moved(s: &CaptureSession, angle: f64, shift: [f64; 2]) -> CaptureSession {
    let turn = Axis::Z.rotation(angle);
    let mut out = s.clone();
    for f in &mut out.frames {
        if let Some(p) = f.position {
            let r = rotate_z(p, angle);
            f.position = Some([r[0] + shift[0], r[1] + shift[1], r[2]]);
        }
        for (o, dev) in f.orientations.iter_mut().zip(&s.devices) {
            let q = turn * o.to_quaternion(&dev.euler).unwrap();
            *o = match o {
                Orientation::Quat(_) => Orientation::Quat(quat_to_wxyz(&q)),
                Orientation::Euler(_) => Orientation::Euler(dev.euler.from_quaternion(&q)),
            };
        }
        f.heading = f
            .heading
            .map(|h| posetrack::core::math::wrap_angle(h + angle));
        f.acceleration = f.acceleration.map(|a| rotate_z(a, angle));
    }
    out.initial_heading = s
        .initial_heading
        .map(|h| posetrack::core::math::wrap_angle(h + angle));
    out
}

/// Every metric of both methods is a function of the trajectories' shape only, and the features
/// (Euler yaw differences, heading-frame joint positions) and body-frame translations do not see a
/// rotation about the vertical: so moving a whole test trial (here 16_12 with `mems` noise)
/// changes no metric by more than 1e-9.
#[test]
fn rotating_and_shifting_a_test_trial_changes_no_metric() {
    let spec = VirtualSensorSpec {
        noise: NoisePreset::Mems,
        ..Default::default()
    };
    let load = |n: &str| {
        let m = read_bvh(
            &common::data_file(&format!("cmu/subject16_snu_retargeted_30fps/{n}.bvh")),
            &BvhOptions::default(),
        )
        .unwrap();
        synthesize(&m, &spec, n).unwrap()
    };
    let train_sessions: Vec<CaptureSession> =
        ["16_11", "16_13", "16_15", "16_17", "16_19", "16_21"]
            .iter()
            .map(|n| load(n))
            .collect();
    let refs: Vec<&CaptureSession> = train_sessions.iter().collect();
    let test = load("16_12");
    for features in [
        posetrack::core::features::FeatureEncoding::Euler,
        posetrack::core::features::FeatureEncoding::Kinematic,
    ] {
        let model = train(&refs, &TrainParams::default().features(features)).unwrap();
        let base = evaluate_session(&model, &test).unwrap();
        for (angle, shift) in [
            (0.7, [3.0, -4.0]),
            (-2.5, [100.0, 250.0]),
            (3.1, [0.0, 0.0]),
        ] {
            let moved = evaluate_session(&model, &rigidly_moved(&test, angle, shift)).unwrap();
            for (a, b) in [
                (&base.manifold_metrics, &moved.manifold_metrics),
                (&base.baseline_metrics, &moved.baseline_metrics),
            ] {
                let pairs = [
                    (a.cumulative_error_m, b.cumulative_error_m),
                    (a.final_error_m, b.final_error_m),
                    (a.distance_m, b.distance_m),
                    (a.pde_percent, b.pde_percent),
                    (a.ate_m, b.ate_m),
                    (a.rte_1s_m, b.rte_1s_m),
                    (a.rte_10s_m, b.rte_10s_m),
                    (a.loop_closure_m, b.loop_closure_m),
                ];
                for (x, y) in pairs {
                    assert!(
                        (x - y).abs() <= 1e-9,
                        "{features:?} angle {angle}: {x} vs {y}"
                    );
                }
            }
        }
    }
}

/// Virtual sensors: the same seed gives the same session bit for bit, another seed other noise;
/// `ideal` devices read the exact segment orientations, and the heading is the pelvis yaw.
#[test]
fn virtual_sensors_are_deterministic_for_a_seed() {
    let m = read_bvh(
        &common::data_file("cmu/subject16_snu_retargeted_30fps/16_15.bvh"),
        &BvhOptions::default(),
    )
    .unwrap();
    let mems = |seed| {
        synthesize(
            &m,
            &VirtualSensorSpec {
                noise: NoisePreset::Mems,
                seed,
                ..Default::default()
            },
            "16_15",
        )
        .unwrap()
    };
    assert_eq!(mems(4), mems(4));
    assert_ne!(mems(4).frames[10], mems(5).frames[10]);
    let ideal = synthesize(&m, &VirtualSensorSpec::default(), "16_15").unwrap();
    ideal.validate_for_training().unwrap();
    assert_eq!(ideal.devices.len(), 7);
    assert_eq!(ideal.frames.len(), 117);
    for (f, frame) in ideal.frames.iter().enumerate() {
        let pose = m.forward_kinematics(f);
        let q = quat_from_wxyz(match frame.orientations[0] {
            Orientation::Quat(q) => q,
            _ => unreachable!(),
        })
        .unwrap();
        assert!(q.angle_to(&pose.rotations[0]) < 1e-12);
        let h = posetrack::core::math::heading_of(&pose.rotations[0]);
        assert!((frame.heading.unwrap() - h).abs() < 1e-12);
    }
    // The mems orientation error: independent N(0, sigma) errors on the three Euler angles give a
    // small rotation vector sum_i n_i a_i over three unit axes a_i, so E|w|^2 = 3 sigma^2 whatever
    // the angle between the axes: the RMS rotation is sqrt(3) * 0.5 deg = 0.866 deg. Over 819
    // samples the RMS estimate has a relative standard error of about 1/sqrt(2 * 819 * 3) = 1.4 %;
    // 15 % is far outside chance.
    let noisy = mems(0);
    let mut sum2 = 0.0;
    let mut count = 0.0;
    for (a, b) in ideal.frames.iter().zip(&noisy.frames) {
        for (oa, ob) in a.orientations.iter().zip(&b.orientations) {
            let qa = oa.to_quaternion(&EulerConvention::ZYX).unwrap();
            let qb = ob.to_quaternion(&EulerConvention::ZYX).unwrap();
            sum2 += qa.angle_to(&qb).powi(2);
            count += 1.0;
        }
    }
    let rms_deg = (sum2 / count).sqrt().to_degrees();
    assert!((rms_deg - 0.866).abs() < 0.13, "rms {rms_deg} deg");
}
