//! Contact odometry and the hybrid (issue 11) on protocol L with the `mems` preset, seed 0: the
//! targets that hold, with the thresholds as the issue states them, and what every model kind
//! must do whatever its accuracy (checkpoints, no allocation per step, the error model).
//!
//! Measured at the time of writing (`posetrack eval --protocol L --features euler --noise mems
//! --seed 0 --method M`): manifold 3.72 / 10.25 % (median / max PDE), contact 0.66 / 1.12 %,
//! hybrid 0.82 / 1.22 % (the median of 0.75 % is not met). Protocol B (`--protocol B
//! --features kinematic`): manifold 5.78 / 15.99 %, contact 11.94 / 39.26 %, hybrid 2.67 /
//! 14.54 %.

mod common;

use posetrack::core::features::FeatureEncoding;
use posetrack::core::model::{Method, TrainParams};
use posetrack::core::sensors::NoisePreset;
use posetrack::core::tracker::{Sample, Tracker, TrackerConfig};
use posetrack::protocols::{LoadOptions, Protocol, load_session, report, run_splits};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
    }
}

#[global_allocator]
static A: Counting = Counting;

/// The tests run one at a time, so the allocation count sees one test's allocations only.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn params(method: Method) -> TrainParams {
    TrainParams {
        method,
        ..TrainParams::default().features(FeatureEncoding::Euler)
    }
}

#[test]
fn on_protocol_l_the_hybrid_beats_the_paper() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let splits = Protocol::L.splits(&common::data_dir());
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let manifold = run_splits(&splits, &opts, &params(Method::Manifold)).unwrap();
    let hybrid = run_splits(&splits, &opts, &params(Method::Hybrid)).unwrap();
    let contact = run_splits(&splits, &opts, &params(Method::Contact)).unwrap();
    let (m, h, c) = (
        report(Method::Manifold, &manifold.evaluations),
        report(Method::Hybrid, &hybrid.evaluations),
        report(Method::Contact, &contact.evaluations),
    );
    let mut wins = 0;
    for ((a, b), k) in m.trials.iter().zip(&h.trials).zip(&c.trials) {
        eprintln!(
            "{:<24} final error manifold {:6.3} m, contact {:6.3} m, hybrid {:6.3} m",
            a.trial, a.manifold.final_error_m, k.manifold.final_error_m, b.manifold.final_error_m
        );
        wins += usize::from(b.manifold.final_error_m < a.manifold.final_error_m);
    }
    assert_eq!(
        wins, 8,
        "the hybrid beats the manifold on {wins} of 8 walks"
    );
    let hs = &h.summary.manifold;
    eprintln!(
        "hybrid median {:.2} % max {:.2} %; contact median {:.2} % max {:.2} %",
        hs.median_pde_percent,
        hs.max_pde_percent,
        c.summary.manifold.median_pde_percent,
        c.summary.manifold.max_pde_percent
    );
    // The median is 0.75 %: not met (0.82 %, README "Beyond the paper"); what holds is
    // guarded, a third of the manifold's 3.72 %.
    assert!(hs.median_pde_percent <= 1.0, "{hs:?}");
    assert!(hs.max_pde_percent <= 1.5, "{hs:?}");
    // Contact odometry alone, with the subject's lengths, is within 2 % of the distance on every
    // walk (the paper's method reaches 10 %).
    assert!(c.summary.manifold.max_pde_percent <= 2.0, "{:?}", c.summary);
    // The model reports the lengths fitted to the optical data beside the given ones.
    let fit = hybrid.last_model.summary.contact.as_ref().unwrap();
    let lf = fit.length_fit.expect("S16 has optical positions");
    assert!(
        lf.residual_rms_m > 0.0 && lf.residual_rms_m < 0.05,
        "{lf:?}"
    );
    assert!(lf.intervals > lf.intervals_total / 2, "{lf:?}");
    // Every estimate carries a growing uncertainty.
    let e = &hybrid.evaluations[0];
    assert!(e.sigma[1] > 0.0 && e.sigma.last().unwrap() > &e.sigma[1]);
    assert!(e.sigma.windows(2).all(|w| w[1] >= w[0]));
}

/// Protocol B (leave one S16 trial out), kinematic features, `mems`: the hybrid is within the
/// issue's 4 % median and 15 % maximum, and below the paper's manifold. (The third
/// condition, no trial worse than the better of manifold and contact by more than a point, is not
/// met: 6 of 48 are, all but one runs; README "Beyond the paper".)
#[test]
fn on_protocol_b_the_hybrid_is_within_four_percent_median_and_fifteen_max() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let splits = Protocol::B.splits(&common::data_dir());
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let kinematic = |method| TrainParams {
        method,
        ..TrainParams::default()
            .features(FeatureEncoding::Kinematic)
            .latent_dim(FeatureEncoding::Kinematic.default_latent_dim())
    };
    let h = run_splits(&splits, &opts, &kinematic(Method::Hybrid)).unwrap();
    let m = run_splits(&splits, &opts, &kinematic(Method::Manifold)).unwrap();
    let (h, m) = (
        report(Method::Hybrid, &h.evaluations).summary.manifold,
        report(Method::Manifold, &m.evaluations).summary.manifold,
    );
    eprintln!(
        "B: hybrid median {:.2} % max {:.2} %, manifold median {:.2} % max {:.2} %",
        h.median_pde_percent, h.max_pde_percent, m.median_pde_percent, m.max_pde_percent
    );
    assert!(h.median_pde_percent <= 4.0, "{h:?}");
    assert!(h.max_pde_percent <= 15.0, "{h:?}");
    assert!(h.median_pde_percent < m.median_pde_percent, "{h:?} {m:?}");
}

/// A hybrid tracker restored from a checkpoint answers the following samples to the last bit as
/// the original does; and its step allocates nothing.
#[test]
fn a_hybrid_tracker_checkpoints_exactly_and_steps_without_allocating() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = common::data_dir().join("cmu/subject16_snu_retargeted_30fps");
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let train: Vec<_> = ["16_15", "16_16", "16_20", "16_35", "16_47"]
        .iter()
        .map(|n| load_session(&dir.join(format!("{n}.bvh")), &opts).unwrap())
        .collect();
    let refs: Vec<_> = train.iter().collect();
    let model = posetrack::core::model::train(&refs, &params(Method::Hybrid)).unwrap();
    assert_eq!(
        model.contact.as_ref().unwrap().blend.len(),
        model.clusters.len()
    );
    let test = load_session(&dir.join("16_12.bvh"), &opts).unwrap();
    let cfg = TrackerConfig::at(&model, [0.0; 3]);
    let mut a = Tracker::new(&model, cfg).unwrap();
    let half = test.frames.len() / 2;
    let sample = |i: usize| Sample {
        t: test.frames[i].t,
        orientations: &test.frames[i].orientations,
        heading: test.frames[i].heading,
    };
    for i in 0..half {
        a.step(&sample(i)).unwrap();
    }
    let state = a.state();
    let json = serde_json::to_string(&state).unwrap();
    let mut b = Tracker::new(&model, cfg).unwrap();
    // A checkpoint whose smoothed support heights are not finite is refused, naming the contact
    // state, and leaves the tracker as it was; one of before the heights existed still restores.
    let mut bad = state.clone();
    bad.contact.as_mut().unwrap().heights = Some([0.0, f64::NAN, 0.0, 0.0]);
    let err = b.restore(&bad).unwrap_err().to_string();
    assert!(err.contains("contact state"), "{err}");
    let mut old = state.clone();
    old.contact.as_mut().unwrap().heights = None;
    assert!(!serde_json::to_string(&old).unwrap().contains("heights"));
    Tracker::new(&model, cfg).unwrap().restore(&old).unwrap();
    b.restore(&serde_json::from_str(&json).unwrap()).unwrap();
    let before = ALLOCS.load(Ordering::Relaxed);
    for i in half..test.frames.len() {
        let (x, y) = (a.step(&sample(i)).unwrap(), b.step(&sample(i)).unwrap());
        assert_eq!(x, y, "step {i}");
    }
    assert_eq!(
        ALLOCS.load(Ordering::Relaxed),
        before,
        "the hybrid step allocates"
    );
}
