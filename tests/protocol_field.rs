//! Protocol L of BENCHMARK.md under the `field` preset (issue 10, item 7), seed 0: the 48 S16
//! trials and the 8 long walks simulated as field recordings (own clocks and rates, bursty
//! packet loss, mounting misalignment, heading drift, a standing prefix), each turned into a
//! session by sync and calibration ("on") or naively ("off"), trained and tracked as protocol L
//! does with `mems`. The target: with sync and calibration on, the median PDE within
//! 1.3 times the `mems` figure of the same encoding, computed here; off, clearly worse.

mod common;

use posetrack::core::features::FeatureEncoding;
use posetrack::core::math::quat_from_wxyz;
use posetrack::core::model::TrainParams;
use posetrack::core::sensors::NoisePreset;
use posetrack::field::{FieldOptions, FieldPipeline, calibrated_session};
use posetrack::protocols::{
    LoadOptions, Protocol, Report, load_field_recording, report, run_splits,
};

fn protocol_l(features: FeatureEncoding, noise: NoisePreset, pipeline: FieldPipeline) -> Report {
    let splits = Protocol::L.splits(&common::data_dir());
    for p in splits[0].train.iter().chain(&splits[0].test) {
        assert!(p.exists(), "missing data file {}", p.display());
    }
    let mut opts = LoadOptions::with_noise(noise, 0);
    opts.field.pipeline = pipeline;
    let evals = run_splits(
        &splits,
        &opts,
        &TrainParams::default()
            .features(features)
            .latent_dim(features.default_latent_dim()),
    )
    .unwrap()
    .evaluations;
    let r = report(posetrack::core::model::Method::Manifold, &evals);
    let label = match noise {
        NoisePreset::Field => format!("field {pipeline}"),
        other => other.to_string(),
    };
    for t in &r.trials {
        eprintln!(
            "{features} {label}: {:<24} {:6.2} s manifold PDE {:6.2} % | double integration PDE {:8.2} %",
            t.trial, t.duration_s, t.manifold.pde_percent, t.double_integration.pde_percent
        );
    }
    let m = &r.summary.manifold;
    eprintln!(
        "{features} {label}: PDE median {:.2} % max {:.2} %",
        m.median_pde_percent, m.max_pde_percent
    );
    assert_eq!(r.trials.len(), 8);
    r
}

fn field_against_mems(features: FeatureEncoding) {
    let mems = protocol_l(features, NoisePreset::Mems, FieldPipeline::On);
    let on = protocol_l(features, NoisePreset::Field, FieldPipeline::On);
    let off = protocol_l(features, NoisePreset::Field, FieldPipeline::Off);
    let (m, a, b) = (
        &mems.summary.manifold,
        &on.summary.manifold,
        &off.summary.manifold,
    );
    assert!(
        a.median_pde_percent <= 1.3 * m.median_pde_percent,
        "{features}: field with sync and calibration, median PDE {:.2} %, against mems {:.2} %",
        a.median_pde_percent,
        m.median_pde_percent
    );
    // "Clearly worse": measured at seed 0, off is 2.3 (euler) and 4.1 (kinematic) times on.
    assert!(
        b.median_pde_percent >= 1.5 * a.median_pde_percent && b.max_pde_percent > a.max_pde_percent,
        "{features}: field without sync and calibration, PDE median {:.2} % max {:.2} %, \
         against {:.2} % and {:.2} % with them",
        b.median_pde_percent,
        b.max_pde_percent,
        a.median_pde_percent,
        a.max_pde_percent
    );
    assert_eq!(on.summary.manifold_wins_final_error, 8, "{features}: on");
}

#[test]
fn with_euler_features_sync_and_calibration_keep_the_field_within_1_3_times_mems() {
    field_against_mems(FeatureEncoding::Euler);
}

#[test]
fn with_kinematic_features_sync_and_calibration_keep_the_field_within_1_3_times_mems() {
    field_against_mems(FeatureEncoding::Kinematic);
}

/// On every long walk the calibration undoes each device's mounting up to one turn about the
/// vertical common to all devices (the error of the subject heading it took from the knees):
/// `q_mis^-1 q_m` is a rotation about z within 1 degree, the same for all seven within 1 degree.
#[test]
fn calibration_recovers_the_mountings_of_every_long_walk_up_to_the_heading() {
    let splits = Protocol::L.splits(&common::data_dir());
    let opts = LoadOptions::with_noise(NoisePreset::Field, 0);
    for p in &splits[0].test {
        let fs = load_field_recording(p, &opts).unwrap();
        let (s, cal) = calibrated_session(&fs, &FieldOptions::default()).unwrap();
        let mut yaws = Vec::new();
        for (m, e) in cal.devices.iter().zip(&fs.errors) {
            let rel =
                quat_from_wxyz(e.mounting).unwrap().inverse() * quat_from_wxyz(m.mount).unwrap();
            let r = rel.scaled_axis();
            assert!(
                r.xy().norm().to_degrees() < 1.0,
                "{}: {}: tilt left {:.2} deg",
                fs.name,
                m.device,
                r.xy().norm().to_degrees()
            );
            yaws.push(r.z.to_degrees());
        }
        let spread = yaws.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - yaws.iter().copied().fold(f64::INFINITY, f64::min);
        eprintln!(
            "{:<24} heading from {:?}, common yaw error {:+.2} deg (spread {:.2}), {} of {} frames \
             kept, findings {:?}",
            fs.name,
            cal.heading_from,
            yaws[0],
            spread,
            s.frames.len(),
            fs.truth.t.len(),
            cal.findings.iter().map(|f| f.kind).collect::<Vec<_>>()
        );
        assert!(spread < 1.0, "{}: per-device yaw errors {yaws:?}", fs.name);
    }
}
