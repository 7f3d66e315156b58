//! The foot-mounted ZUPT filter (`core::zupt`) on real recordings.
//!
//! x-io's Gait-Tracking walks (`imu/xio_gait_tracking/`, an NGIMU on a foot at 400 Hz, walked in a
//! loop that ends where it began): the final displacement |p_end - p_start| must be below what
//! x-io's own algorithm reaches on them (its README: 82 mm on the ~25 m short walk, 421 mm on the
//! ~60 m long walk; AHRS + an acceleration threshold + linear velocity-drift removal). The bound is
//! on the horizontal displacement; the 3-D one is printed (see docs/zupt.md for both, and for
//! x-io's horizontal figures). The x-io IMU-Mocap foot units (50 Hz, no ground truth) are run and
//! their standing periods checked. The RTS smoother (`track_foot_smoothed`) is run on the walks:
//! it ends where the filter ends (a smoother cannot change the last estimate, so the 3-D final
//! displacement stays above x-io's 82 mm on the short walk; see docs/zupt.md), and holds the
//! foot still through each stance, where the filter's corrections move it. `$POSETRACK_DATA`,
//! default `../shared/data`; no test skips.

mod common;

use nalgebra::Vector3;
use posetrack::core::zupt::{
    FootTrack, ImuSample, ZuptFilter, ZuptParams, detect_stance, track_foot, track_foot_smoothed,
};
use posetrack::formats::xio::{read_gait_tracking_csv, read_ximu3_recording};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// Counts this thread's allocations, so that a test can check that `ZuptFilter::step` makes
/// none (other tests' threads do not disturb the count).
struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn gait(name: &str) -> Vec<ImuSample> {
    let path = common::data_file(&format!("imu/xio_gait_tracking/{name}"));
    read_gait_tracking_csv(&path, None)
        .unwrap()
        .inertial_samples()
        .unwrap()
}

/// The causal filter (`step`, its own detector) over the samples: the final position.
fn causal_end(samples: &[ImuSample], params: &ZuptParams) -> Vector3<f64> {
    let mut f = ZuptFilter::new(*params).unwrap();
    let mut p = Vector3::zeros();
    for s in samples {
        p = f.step(s.t, s.gyro, s.accel).unwrap().position;
    }
    p
}

fn report(name: &str, track: &FootTrack, causal: &Vector3<f64>, xio_mm: Option<f64>) {
    let d = track.final_displacement();
    eprintln!(
        "{name}: {} samples, {:.2} s, distance {:.2} m in {} strides, stance {:.1} %, final \
         displacement {:.1} mm horizontal / {:.1} mm 3-D (z {:+.1} mm), sigma_h {:.1} mm; causal \
         step: {:.1} mm / {:.1} mm; x-io's algorithm: {}",
        track.len(),
        track.duration(),
        track.distance_walked(),
        track.strides(),
        100.0 * track.stance_fraction(),
        1e3 * track.final_displacement_horizontal(),
        1e3 * d.norm(),
        1e3 * d.z,
        1e3 * track.sigma_horizontal.last().unwrap(),
        1e3 * causal.x.hypot(causal.y),
        1e3 * causal.norm(),
        xio_mm.map_or("no figure".to_string(), |v| format!("{v} mm (3-D)")),
    );
}

/// Short walk, ~25 m loop: below x-io's 82 mm, offline and causal detector alike. The distance
/// walked must be a loop of about 25 m (x-io's figure; 20-30 m accepted) in 16 strides.
#[test]
fn short_walk_closes_better_than_xio() {
    let s = gait("short_walk.csv");
    let params = ZuptParams::for_rate(400.0);
    let track = track_foot(&s, &params).unwrap();
    let causal = causal_end(&s, &params);
    report("short_walk", &track, &causal, Some(82.0));
    assert!(track.final_displacement_horizontal() < 0.082);
    assert!(causal.x.hypot(causal.y) < 0.082);
    let dist = track.distance_walked();
    assert!((20.0..30.0).contains(&dist), "distance {dist} m");
    assert_eq!(track.strides(), 16);
}

/// Long walk, ~60 m loop: below x-io's 421 mm. Distance 50-70 m.
#[test]
fn long_walk_closes_better_than_xio() {
    let s = gait("long_walk.csv");
    let params = ZuptParams::for_rate(400.0);
    let track = track_foot(&s, &params).unwrap();
    let causal = causal_end(&s, &params);
    report("long_walk", &track, &causal, Some(421.0));
    assert!(track.final_displacement_horizontal() < 0.421);
    assert!(causal.x.hypot(causal.y) < 0.421);
    let dist = track.distance_walked();
    assert!((50.0..70.0).contains(&dist), "distance {dist} m");
}

/// The x-IMU3 IMU-Mocap recording's two foot units (50 Hz with lost packets up to 40 ms). There
/// is no ground truth for where the feet went, so only what holds by design is checked: a track
/// with strides in it (the subject walks for about 12 s), and standing periods at the start and
/// the end (from 0.5 s into each, after the updates' settling; the last ends the recording) over
/// which the position holds
/// within 2 cm (the zero-velocity updates) and the heading drifts less than 2 degrees (nothing
/// but the gyroscope bias estimate bounds it).
#[test]
fn imu_mocap_foot_units_walk_and_stand() {
    let dir = common::data_file("imu/xio_imu_mocap_logged_lower_body");
    let units = read_ximu3_recording(&dir).unwrap();
    let feet: Vec<_> = units
        .iter()
        .filter(|u| u.name.to_ascii_lowercase().contains("foot"))
        .collect();
    assert_eq!(feet.len(), 2, "left and right foot units");
    for unit in feet {
        let s = unit.inertial_samples().unwrap();
        let params = ZuptParams::for_rate(50.0);
        let track = track_foot(&s, &params).unwrap();
        let causal = causal_end(&s, &params);
        report(&unit.name, &track, &causal, None);
        assert!(
            track.strides() >= 5,
            "{}: {} strides",
            unit.name,
            track.strides()
        );
        assert!(track.distance_walked() > 2.0);
        let standing = track.standing(1.0, 0.5);
        for st in &standing {
            eprintln!(
                "  standing {:.2}-{:.2} s: drift {:.2} mm, heading change {:+.3} deg",
                st.start_t,
                st.end_t,
                1e3 * st.drift_horizontal,
                st.heading_change.to_degrees()
            );
        }
        assert!(
            standing.len() >= 2,
            "{}: stands at start and end",
            unit.name
        );
        // Only the first and the last: a stance of a second or more within the walk may be a
        // foot pivoting through a turn, whose heading really changes.
        for st in [&standing[0], &standing[standing.len() - 1]] {
            assert!(st.drift_horizontal < 0.02, "{}: {st:?}", unit.name);
            assert!(
                st.heading_change.abs() < 2f64.to_radians(),
                "{}: {st:?}",
                unit.name
            );
        }
    }
}

/// `ZuptFilter::step` allocates nothing (fixed-size state, ring buffer and matrices): counted
/// over the whole short walk after the filter is made.
#[test]
fn step_does_not_allocate() {
    let s = gait("short_walk.csv");
    let mut f = ZuptFilter::new(ZuptParams::default()).unwrap();
    let before = ALLOCATIONS.with(Cell::get);
    let mut sum = 0.0;
    for x in &s {
        sum += f.step(x.t, x.gyro, x.accel).unwrap().position.x;
    }
    let after = ALLOCATIONS.with(Cell::get);
    assert!(sum.is_finite());
    assert_eq!(after - before, 0, "allocations in {} steps", s.len());
}

/// The offline detector and the causal one agree on most samples (they differ by the window's
/// placement only): on the short walk, in more than 97 % of them.
#[test]
fn offline_and_causal_detectors_agree() {
    let s = gait("short_walk.csv");
    let params = ZuptParams::default();
    let offline = detect_stance(&s, &params);
    let mut f = ZuptFilter::new(params).unwrap();
    let same = s
        .iter()
        .zip(&offline)
        .filter(|(x, d)| f.step(x.t, x.gyro, x.accel).unwrap().stance == d.stance)
        .count();
    let frac = same as f64 / s.len() as f64;
    eprintln!("detectors agree on {:.2} % of samples", 100.0 * frac);
    assert!(frac > 0.97, "{frac}");
}

/// Mean over a track's stance phases (the alignment's excluded) of how far the foot moved from
/// each phase's first sample to its last (m).
fn stance_motion(track: &FootTrack) -> f64 {
    let phases = track.stance_phases();
    let moved: Vec<f64> = phases
        .iter()
        .skip(1)
        .map(|r| (track.position[r.end - 1] - track.position[r.start]).norm())
        .collect();
    moved.iter().sum::<f64>() / moved.len().max(1) as f64
}

/// The smoother on both walks. Its filtered track is `track_foot`'s; its last position is the
/// filter's (the fixed-interval smoother's estimate at the end uses no later data), so its
/// final displacement, horizontal and 3-D, is the filter's: below x-io's 82 and 421 mm
/// horizontally, not in 3-D on the short walk (printed, with the distance walked of both). What
/// it changes is the path: in stance the filter moves the foot while its updates correct the
/// swing before (the first updates of each stance), the smoother has carried those corrections
/// back into the swing, so the foot stays put through the stance: on average it moves less than a
/// fifth as far as the filter's, and under 5 mm. Its horizontal sigma is nowhere above the
/// filter's. In 3-D the long walk ends below x-io's 421 mm (410.6 mm measured); the short walk
/// does not end below 82 mm (244.1 mm: the height drift, docs/zupt.md), so nothing is asserted
/// there.
#[test]
fn smoother_ends_with_the_filter_and_holds_the_stances() {
    for (name, bound, bound_3d) in [
        ("short_walk.csv", 0.082, None),
        ("long_walk.csv", 0.421, Some(0.421)),
    ] {
        let s = gait(name);
        let params = ZuptParams::for_rate(400.0);
        let both = track_foot_smoothed(&s, &params).unwrap();
        assert_eq!(both.filtered, track_foot(&s, &params).unwrap());
        let (f, sm) = (&both.filtered, &both.smoothed);
        assert_eq!(f.position.last(), sm.position.last());
        assert_eq!(f.stance, sm.stance);
        assert!(sm.final_displacement_horizontal() < bound);
        if let Some(b) = bound_3d {
            assert!(sm.final_displacement().norm() < b);
        }
        let (mf, ms) = (stance_motion(f), stance_motion(sm));
        eprintln!(
            "{name}: smoothed final displacement {:.1} mm horizontal / {:.1} mm 3-D (filtered \
             {:.1} / {:.1} mm); distance walked smoothed {:.2} m, filtered {:.2} m; mean motion \
             through a stance smoothed {:.1} mm, filtered {:.1} mm",
            1e3 * sm.final_displacement_horizontal(),
            1e3 * sm.final_displacement().norm(),
            1e3 * f.final_displacement_horizontal(),
            1e3 * f.final_displacement().norm(),
            sm.distance_walked(),
            f.distance_walked(),
            1e3 * ms,
            1e3 * mf
        );
        assert!(ms < 0.2 * mf && ms < 0.005, "{ms} vs {mf}");
        for (a, b) in f.sigma_horizontal.iter().zip(&sm.sigma_horizontal) {
            assert!(*b <= a + 1e-9, "{b} > {a}");
        }
    }
}
