//! Protocol L of BENCHMARK.md under the `mems` preset, seed 0: train on the 48 locomotion trials of
//! S16, track the 8 long walks. The manifold must beat double integration on final and cumulative
//! error on every walk, and reach the accuracy targets of the engine issue.

mod common;

use posetrack::core::features::FeatureEncoding;
use posetrack::core::model::TrainParams;
use posetrack::core::sensors::NoisePreset;
use posetrack::protocols::{LoadOptions, Protocol, report, run_splits};

fn protocol_l(features: FeatureEncoding) -> posetrack::protocols::Report {
    let splits = Protocol::L.splits(&common::data_dir());
    for p in splits[0].train.iter().chain(&splits[0].test) {
        assert!(p.exists(), "missing data file {}", p.display());
    }
    let evals = run_splits(
        &splits,
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
        &TrainParams::default()
            .features(features)
            .latent_dim(features.default_latent_dim()),
    )
    .unwrap()
    .evaluations;
    let r = report(posetrack::core::model::Method::Manifold, &evals);
    for t in &r.trials {
        eprintln!(
            "{features}: {:<24} manifold PDE {:6.2} % C {:7.2} m | double integration PDE {:8.2} % C {:8.2} m",
            t.trial,
            t.manifold.pde_percent,
            t.manifold.cumulative_error_m,
            t.double_integration.pde_percent,
            t.double_integration.cumulative_error_m
        );
    }
    assert_eq!(r.trials.len(), 8);
    assert_eq!(
        r.summary.manifold_wins_final_error, 8,
        "{features}: final error"
    );
    assert_eq!(
        r.summary.manifold_wins_cumulative_error, 8,
        "{features}: cumulative error"
    );
    r
}

#[test]
fn with_euler_features_the_manifold_beats_double_integration_on_every_long_walk() {
    let r = protocol_l(FeatureEncoding::Euler);
    let m = &r.summary.manifold;
    assert!(
        m.median_pde_percent <= 5.5,
        "median PDE {:.2} %",
        m.median_pde_percent
    );
}

#[test]
fn with_kinematic_features_the_median_pde_is_at_most_3_percent() {
    let r = protocol_l(FeatureEncoding::Kinematic);
    let m = &r.summary.manifold;
    assert!(
        m.median_pde_percent <= 3.0,
        "median PDE {:.2} %",
        m.median_pde_percent
    );
}

/// The engine issue's target for the worst long walk (BENCHMARK.md's reference implementation
/// scores 12.9 %).
#[test]
fn with_kinematic_features_the_max_pde_is_at_most_10_percent() {
    let r = protocol_l(FeatureEncoding::Kinematic);
    let m = &r.summary.manifold;
    assert!(
        m.max_pde_percent <= 10.0,
        "max PDE {:.2} %",
        m.max_pde_percent
    );
}
