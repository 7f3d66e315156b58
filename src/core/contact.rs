//! Contact odometry: while a foot is planted, the pelvis moves by minus the change of that foot's
//! position relative to the pelvis, which forward kinematics computes from the segment
//! orientations and the segment lengths alone.
//!
//! The leg model is the one of the `kinematic` encoding ([`SegmentLengths`]): both hip joints
//! `hip_width` apart on the pelvis's lateral axis, thigh and shank along their segments' `-z`, the
//! foot from the ankle to the toe joint along the foot segment's `+x`. Four points can carry the
//! body: each foot's ankle and toe joint. The *supporting* point is the lowest of them, with
//! hysteresis: the support moves to another point only when that point is lower by
//! [`DEFAULT_SWITCH_MARGIN_M`] or more, so two planted feet at the same height (standing) do not
//! hand the support back and forth on sensor noise, and each stance telescopes:
//! the sum of the displacements over a stance is minus the point's change from its first to its
//! last sample, whatever the noise in between.
//!
//! Everything here is world-oriented (the devices' own world frame) and pelvis-relative; the
//! tracker turns the displacement into the heading frame. The segment lengths are the subject's
//! when given; [`fit_segment_lengths`] estimates them from a calibration session's optical
//! positions and orientations (the displacement is linear in the four lengths).

use super::features::KINEMATIC_SEGMENTS;
use super::math::{quat_from_wxyz, sin_cos_many};
use super::session::{CaptureSession, Device, Orientation, SegmentLengths};
use nalgebra::{Matrix4, UnitQuaternion, Vector3, Vector4};
use serde::{Deserialize, Serialize};

/// The height by which another foot point must be lower than the supporting one to take the
/// support over, metres: 0, the lowest point carries. A margin against noise looked right (0.5
/// degrees of noise on a 0.9 m leg moves a point by about 8 mm) but measured wrong: a late switch
/// lets the old support lift and slide forward under the body while it still carries. Protocol L,
/// contact odometry, true lengths, seed 0, median / max PDE: margin 0: 0.14 / 0.66 % (ideal),
/// 0.36 / 1.70 % (mems); 5 mm: 0.41 / 1.60 % and 0.42 / 1.78 %; 1 cm: 1.36 / 2.35 % and
/// 0.91 / 2.54 %; 4 cm: 2.89 / 5.17 % and 3.32 / 5.62 %.
pub const DEFAULT_SWITCH_MARGIN_M: f64 = 0.0;

/// The four foot points, in this order.
pub const FOOT_POINTS: [&str; 4] = ["left ankle", "left toe", "right ankle", "right toe"];

/// Which devices carry the legs, and the lengths: what contact odometry needs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContactSpec {
    /// Indices (in the model's device order) of the devices on pelvis, lfemur, ltibia, lfoot,
    /// rfemur, rtibia, rfoot.
    pub devices: [usize; 7],
    /// The segment lengths used.
    pub lengths: SegmentLengths,
    /// See [`DEFAULT_SWITCH_MARGIN_M`].
    pub switch_margin_m: f64,
}

/// Why contact odometry cannot be set up.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ContactError {
    #[error("contact odometry needs a device on segment {0:?}")]
    MissingSegment(String),
    #[error(
        "contact odometry needs the subject's segment lengths: give them, or train on sessions with \
         optical positions to fit them"
    )]
    MissingSegmentLengths,
    #[error("segment lengths: {0}")]
    BadLengths(String),
}

/// The indices of the devices on the seven lower-body segments (see [`KINEMATIC_SEGMENTS`]).
pub fn leg_devices(devices: &[Device]) -> Result<[usize; 7], ContactError> {
    let mut idx = [0usize; 7];
    for (slot, (role, names)) in idx.iter_mut().zip(KINEMATIC_SEGMENTS) {
        *slot = names
            .iter()
            .find_map(|n| devices.iter().position(|d| d.segment == *n))
            .ok_or_else(|| ContactError::MissingSegment(role.to_string()))?;
    }
    Ok(idx)
}

/// The unit vectors whose length-weighted sums are the foot points: per point, the vectors that
/// multiply `hip_width`, `thigh`, `shank` and `foot` ([`SegmentLengths`] order).
pub type PointBasis = [[Vector3<f64>; 4]; 4];

impl ContactSpec {
    /// The spec for `devices` with `lengths` and the default margin.
    pub fn new(devices: &[Device], lengths: SegmentLengths) -> Result<ContactSpec, ContactError> {
        lengths
            .validate()
            .map_err(|e| ContactError::BadLengths(e.to_string()))?;
        Ok(ContactSpec {
            devices: leg_devices(devices)?,
            lengths,
            switch_margin_m: DEFAULT_SWITCH_MARGIN_M,
        })
    }

    /// The seven segment rotations of a sample (identity for an invalid orientation, which the
    /// tracker has refused before it gets here).
    #[inline]
    pub fn rotations(
        &self,
        orientations: &[Orientation],
        devices: &[Device],
    ) -> [UnitQuaternion<f64>; 7] {
        // The half-angles of every Euler-angle device first, their sines and cosines in one
        // batch (the step's largest cost was 21 separate `sin_cos` calls), then the products.
        let mut half = [0.0f64; 24];
        for (k, &d) in self.devices.iter().enumerate() {
            if let Orientation::Euler(e) = &orientations[d] {
                for a in 0..3 {
                    half[3 * k + a] = 0.5 * e[a];
                }
            }
        }
        let (mut s, mut c) = ([0.0f64; 24], [0.0f64; 24]);
        sin_cos_many(&half, &mut s, &mut c);
        let mut out = [UnitQuaternion::identity(); 7];
        for (k, &d) in self.devices.iter().enumerate() {
            out[k] = match &orientations[d] {
                Orientation::Euler(e) if e.iter().all(|v| v.is_finite()) => {
                    let i = 3 * k;
                    devices[d]
                        .euler
                        .compose_halves([s[i], s[i + 1], s[i + 2]], [c[i], c[i + 1], c[i + 2]])
                }
                Orientation::Euler(_) => UnitQuaternion::identity(),
                Orientation::Quat(q) => quat_from_wxyz(*q).unwrap_or_else(UnitQuaternion::identity),
            };
        }
        out
    }

    /// The unit vectors of the four foot points (see [`PointBasis`]).
    #[inline]
    pub fn basis(q: &[UnitQuaternion<f64>; 7]) -> PointBasis {
        let down = Vector3::new(0.0, 0.0, -1.0);
        let fwd = Vector3::new(1.0, 0.0, 0.0);
        let zero = Vector3::zeros();
        let mut out = [[zero; 4]; 4];
        for (side, (sign, base)) in [(1.0, 1usize), (-1.0, 4usize)].into_iter().enumerate() {
            let hip = q[0] * Vector3::new(0.0, 0.5 * sign, 0.0);
            let thigh = q[base] * down;
            let shank = q[base + 1] * down;
            let foot = q[base + 2] * fwd;
            out[2 * side] = [hip, thigh, shank, zero];
            out[2 * side + 1] = [hip, thigh, shank, foot];
        }
        out
    }

    /// The four foot points relative to the pelvis, world-oriented, metres.
    #[inline]
    pub fn points(&self, q: &[UnitQuaternion<f64>; 7]) -> [Vector3<f64>; 4] {
        self.points_of(&Self::basis(q))
    }

    /// The four foot points of a [`PointBasis`] with this spec's lengths.
    #[inline]
    pub fn points_of(&self, basis: &PointBasis) -> [Vector3<f64>; 4] {
        basis.map(|b| cols_times(&b, &self.lengths))
    }
}

/// The weight of a new sample in the exponential smoothing of the foot points' heights, which
/// choose the support (1: none). The displacement itself is taken from the raw points: smoothing
/// them (tried with 0.3) lags every stance by `(1 - a) / a` samples and shortened S16's walks by 8
/// to 15 % (forward kinematics of the captures: the stride ratio of contact odometry to the
/// optical path on 16_21, 0.93 raw, 0.79 smoothed). The heights need it: standing, the four points
/// lie within the `mems` noise of each other (0.5 degrees on a 0.9 m leg: about 8 mm), the raw
/// lowest changes nearly every sample, and each change adds two samples' noise that does not
/// telescope away; smoothed with weight `a` the noise is `sqrt(a / (2 - a))` of it (0.42 for 0.3).
pub const SUPPORT_SMOOTHING: f64 = 0.3;

/// The heights of `points` smoothed with the previous smoothed heights (none: the raw heights).
#[inline]
pub fn support_heights(prev: Option<&[f64; 4]>, points: &[Vector3<f64>; 4]) -> [f64; 4] {
    let a = SUPPORT_SMOOTHING;
    match prev {
        Some(p) => [0, 1, 2, 3].map(|i| p[i] + (points[i].z - p[i]) * a),
        None => heights(points),
    }
}

/// The raw heights of `points`.
#[inline]
pub fn heights(points: &[Vector3<f64>; 4]) -> [f64; 4] {
    points.map(|p| p.z)
}

/// The supporting point's hysteresis: the next support after seeing points of `heights`, from
/// `current`.
#[inline]
pub fn next_support(current: Option<usize>, heights: &[f64; 4], margin: f64) -> usize {
    let mut low = 0;
    for i in 1..4 {
        if heights[i] < heights[low] {
            low = i;
        }
    }
    match current {
        Some(s) if heights[low] > heights[s] - margin => s,
        _ => low,
    }
}

/// The pelvis displacement (world-oriented) over an interval carried by `support`: minus the
/// change of that point relative to the pelvis.
#[inline]
pub fn displacement(
    prev: &[Vector3<f64>; 4],
    cur: &[Vector3<f64>; 4],
    support: usize,
) -> Vector3<f64> {
    prev[support] - cur[support]
}

/// Segment lengths fitted to a calibration session's optical positions.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LengthFit {
    /// The fitted lengths.
    pub lengths: SegmentLengths,
    /// Standard errors of `hip_width`, `thigh`, `shank`, `foot`, metres.
    pub standard_errors_m: [f64; 4],
    /// RMS of the 3-D residual per interval (optical minus contact displacement) over the
    /// intervals kept, metres.
    pub residual_rms_m: f64,
    /// Intervals used (after the trimming of those a planted foot does not explain: flight,
    /// sliding).
    pub intervals: usize,
    /// Intervals seen.
    pub intervals_total: usize,
}

/// Lengths to start the fit from when none are given: adult proportions (the thigh and shank
/// about a quarter of the stature each, for a stature of 1.7 m; the hips 0.2 m apart; the foot from
/// ankle to ball 0.12 m). The fit moves away from them in one iteration; they only pick the
/// support of the first pass.
pub const NOMINAL_LENGTHS: SegmentLengths = SegmentLengths {
    hip_width: 0.2,
    thigh: 0.42,
    shank: 0.41,
    foot: 0.12,
};

/// Fits the four segment lengths to `sessions` (each with optical positions on every frame and
/// the seven leg devices): the optical pelvis displacement of every interval of at most
/// `max_gap_s` is, while the supporting point stays planted, minus the change of that point,
/// which is linear in the lengths. Least squares over all intervals, then again over those whose
/// residual is within three times the median (a foot that is not planted: flight, sliding), from
/// the supports the first fit gives. `None` when fewer than 8 intervals remain or the design is
/// singular (the legs never moved).
pub fn fit_segment_lengths(
    sessions: &[&CaptureSession],
    start: SegmentLengths,
    max_gap_s: f64,
) -> Option<LengthFit> {
    let mut lengths = start;
    let mut fit = None;
    let mut keep_below = f64::INFINITY;
    for _pass in 0..3 {
        let mut ata = Matrix4::<f64>::zeros();
        let mut atb = Vector4::<f64>::zeros();
        let mut rows: Vec<([Vector3<f64>; 4], Vector3<f64>)> = Vec::new();
        let mut total = 0;
        for s in sessions {
            let spec = ContactSpec {
                devices: leg_devices(&s.devices).ok()?,
                lengths,
                switch_margin_m: DEFAULT_SWITCH_MARGIN_M,
            };
            let mut support = None;
            // The previous frame's basis, points, optical position and time.
            type Prev = (PointBasis, [Vector3<f64>; 4], [f64; 3], f64);
            let mut prev: Option<Prev> = None;
            for f in &s.frames {
                let q = spec.rotations(&f.orientations, &s.devices);
                let b = ContactSpec::basis(&q);
                let pts = spec.points_of(&b);
                let p = f.position?;
                if let Some((pb, ppts, pp, pt)) = &prev
                    && f.t - pt <= max_gap_s
                {
                    total += 1;
                    let sup = support.unwrap_or_else(|| next_support(None, &heights(ppts), 0.0));
                    // Optical displacement = sum_l L_l (u_l(prev) - u_l(cur)).
                    let cols = [0, 1, 2, 3].map(|l| pb[sup][l] - b[sup][l]);
                    let y = Vector3::new(p[0] - pp[0], p[1] - pp[1], p[2] - pp[2]);
                    rows.push((cols, y));
                }
                support = Some(next_support(support, &heights(&pts), spec.switch_margin_m));
                prev = Some((b, pts, p, f.t));
            }
        }
        let mut used = 0usize;
        let mut resid = Vec::with_capacity(rows.len());
        for (cols, y) in &rows {
            let r = y - cols_times(cols, &lengths);
            resid.push(r.norm());
        }
        for ((cols, y), r) in rows.iter().zip(&resid) {
            if *r > keep_below {
                continue;
            }
            used += 1;
            for i in 0..4 {
                atb[i] += cols[i].dot(y);
                for j in 0..4 {
                    ata[(i, j)] += cols[i].dot(&cols[j]);
                }
            }
        }
        if used < 8 {
            return fit;
        }
        let inv = ata.try_inverse()?;
        let x = inv * atb;
        if x.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return fit;
        }
        let new = SegmentLengths {
            hip_width: x[0],
            thigh: x[1],
            shank: x[2],
            foot: x[3],
        };
        let mut ss = 0.0;
        let mut all = Vec::with_capacity(rows.len());
        for ((cols, y), r0) in rows.iter().zip(&resid) {
            let r = (y - cols_times(cols, &new)).norm();
            all.push(r);
            if *r0 <= keep_below {
                ss += r * r;
            }
        }
        let sigma2 = ss / (3 * used).saturating_sub(4).max(1) as f64;
        fit = Some(LengthFit {
            lengths: new,
            standard_errors_m: [0, 1, 2, 3].map(|i| (sigma2 * inv[(i, i)]).sqrt()),
            residual_rms_m: (ss / used as f64).sqrt(),
            intervals: used,
            intervals_total: total,
        });
        lengths = new;
        all.sort_by(f64::total_cmp);
        keep_below = 3.0 * all[all.len() / 2];
    }
    fit
}

fn cols_times(cols: &[Vector3<f64>; 4], l: &SegmentLengths) -> Vector3<f64> {
    cols[0] * l.hip_width + cols[1] * l.thigh + cols[2] * l.shank + cols[3] * l.foot
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::Axis;

    fn legs() -> SegmentLengths {
        SegmentLengths {
            hip_width: 0.2,
            thigh: 0.45,
            shank: 0.40,
            foot: 0.1,
        }
    }

    fn spec() -> ContactSpec {
        ContactSpec {
            devices: [0, 1, 2, 3, 4, 5, 6],
            lengths: legs(),
            switch_margin_m: DEFAULT_SWITCH_MARGIN_M,
        }
    }

    /// A two-segment leg (thigh and shank, the foot held level) swinging under a level pelvis
    /// like an inverted pendulum: both segments pitched by `a` about the lateral axis. A pitch `a`
    /// about `y` turns `-z` into `(-sin a, 0, -cos a)`, so the ankle is at
    /// `x = -(L1 + L2) sin a`, `z = -(L1 + L2) cos a` relative to the hip. Going from `-a` (the
    /// foot ahead) to `a` (behind) with that ankle planted, the ankle moves back relative to the
    /// pelvis by `2 (L1 + L2) sin a`, so the pelvis moves forward by as much, and not at all
    /// vertically (the two heights are equal); the other leg, folded back (knee bent 90
    /// degrees), is higher and never takes the support.
    #[test]
    fn a_planted_two_segment_leg_carries_the_pelvis_by_hand_derived_amounts() {
        let s = spec();
        let pose = |a: f64| {
            let pitch = Axis::Y.rotation(a);
            let mut q = [UnitQuaternion::identity(); 7];
            q[1] = pitch;
            q[2] = pitch;
            q[4] = Axis::Y.rotation(0.3);
            q[5] = Axis::Y.rotation(0.3 + std::f64::consts::FRAC_PI_2);
            q
        };
        let a = 0.35f64;
        let (p0, p1) = (s.points(&pose(-a)), s.points(&pose(a)));
        let leg = 0.45 + 0.40;
        assert!((p0[0].x - leg * a.sin()).abs() < 1e-12);
        assert!((p0[0].z + leg * a.cos()).abs() < 1e-12);
        assert!((p0[0].y - 0.1).abs() < 1e-12);
        // The toe is the ankle plus the level foot, 0.1 m forward.
        assert!((p0[1] - p0[0] - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
        let sup = next_support(None, &heights(&p0), DEFAULT_SWITCH_MARGIN_M);
        assert!(sup == 0 || sup == 1, "a left point carries: {sup}");
        let d = displacement(&p0, &p1, sup);
        assert!((d.x - 2.0 * leg * a.sin()).abs() < 1e-12, "{d}");
        assert!(d.y.abs() < 1e-12 && d.z.abs() < 1e-12, "{d}");
        // In steps of 0.01 rad the displacements add up to the same (a stance telescopes).
        let mut total = Vector3::zeros();
        let mut prev = p0;
        let mut support = Some(sup);
        let n = 70;
        for k in 1..=n {
            let cur = s.points(&pose(-a + 2.0 * a * k as f64 / n as f64));
            total += displacement(&prev, &cur, support.unwrap());
            support = Some(next_support(
                support,
                &heights(&cur),
                DEFAULT_SWITCH_MARGIN_M,
            ));
            prev = cur;
        }
        assert!((total.x - 2.0 * leg * a.sin()).abs() < 1e-12, "{total}");
    }

    /// Standing on both feet (all points at one height), noise below the margin never moves the
    /// support; a point lower by more than the margin takes it.
    #[test]
    fn the_support_switches_only_past_the_margin() {
        let at = |z: [f64; 4]| z.map(|z| Vector3::new(0.0, 0.0, z));
        let s = next_support(None, &heights(&at([-0.9, -0.9, -0.9, -0.9])), 0.02);
        assert_eq!(s, 0);
        assert_eq!(
            next_support(Some(0), &heights(&at([-0.9, -0.9, -0.915, -0.9])), 0.02),
            0
        );
        assert_eq!(
            next_support(Some(0), &heights(&at([-0.9, -0.9, -0.925, -0.9])), 0.02),
            2
        );
    }

    /// Lengths are recovered from the optical displacement of a simulated walk whose pelvis
    /// moves exactly as the planted point says, starting from lengths 20 % off.
    #[test]
    fn segment_lengths_are_fitted_from_optical_displacements() {
        use crate::core::math::quat_to_wxyz;
        use crate::core::session::tests::tiny_session;
        let truth = legs();
        let s = ContactSpec {
            lengths: truth,
            ..spec()
        };
        let mut session = tiny_session(3);
        let segs = [
            "pelvis", "lfemur", "ltibia", "lfoot", "rfemur", "rtibia", "rfoot",
        ];
        session.devices = segs
            .iter()
            .map(|n| Device::on_segment(n, Default::default()))
            .collect();
        session.heading_device = "pelvis".into();
        session.frames.clear();
        let mut pos = Vector3::new(0.0, 0.0, 0.9);
        let mut support = None;
        let mut prev: Option<[Vector3<f64>; 4]> = None;
        for f in 0..300 {
            let t = f as f64 / 30.0;
            let ph = 2.0 * std::f64::consts::PI * t;
            let mut q = [UnitQuaternion::identity(); 7];
            q[0] = Axis::Z.rotation(0.2 * (0.5 * ph).sin());
            q[1] = q[0] * Axis::Y.rotation(0.4 * ph.sin());
            q[2] = q[0] * Axis::Y.rotation(0.4 * ph.sin() - 0.3 * (1.0 - ph.cos()));
            q[3] = q[0] * Axis::Y.rotation(0.2 * ph.cos());
            q[4] = q[0] * Axis::Y.rotation(-0.4 * ph.sin());
            q[5] = q[0] * Axis::Y.rotation(-0.4 * ph.sin() - 0.3 * (1.0 + ph.cos()));
            q[6] = q[0] * Axis::Y.rotation(-0.2 * ph.cos());
            let pts = s.points(&q);
            if let Some(p) = prev {
                let sup = support.unwrap();
                pos += displacement(&p, &pts, sup);
            }
            support = Some(next_support(support, &heights(&pts), s.switch_margin_m));
            prev = Some(pts);
            session.frames.push(crate::core::session::Frame {
                t,
                position: Some([pos.x, pos.y, pos.z]),
                orientations: q
                    .iter()
                    .map(|q| Orientation::Quat(quat_to_wxyz(q)))
                    .collect(),
                heading: None,
                acceleration: None,
            });
        }
        let start = SegmentLengths {
            hip_width: 0.24,
            thigh: 0.36,
            shank: 0.48,
            foot: 0.08,
        };
        let fit = fit_segment_lengths(&[&session], start, 1.0).expect("a fit");
        let l = fit.lengths;
        for (got, want) in [
            (l.hip_width, truth.hip_width),
            (l.thigh, truth.thigh),
            (l.shank, truth.shank),
            (l.foot, truth.foot),
        ] {
            assert!((got - want).abs() < 1e-6, "{l:?}");
        }
        assert!(fit.residual_rms_m < 1e-9, "{fit:?}");
        assert_eq!(fit.intervals_total, 299);
    }
}
