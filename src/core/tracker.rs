//! Live tracking (paper, section 3.2.2): chain the translations a model predicts from posture
//! changes into positions.
//!
//! Per sample: the posture difference to the previous sample over `dt`, projected on the manifold
//! (`phi = dpi M`), the nearest cluster centre (equation 17), its map's body-frame velocity (18),
//! rotated by the heading at the start of the interval, scaled by `dt` and added to the position
//! (19). A [`Tracker`] owns flat copies of the model's arrays and its buffers, so [`Tracker::step`]
//! allocates nothing. A malformed sample is an error that leaves the state untouched, so a stream
//! can go on.

use super::contact::{ContactSpec, displacement, heights, next_support, support_heights};
use super::features::{FeatureEncoding, FeatureSpec};
use super::hybrid::{Blend, body_velocity};
use super::math::{EulerPlan, wrap_angle};
use super::model::{Method, TranslationModel};
use super::nn::{NearestIndex, has_avx2};
use super::session::Orientation;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Where and how a tracker starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackerConfig {
    /// Initial position in metres.
    pub initial_position: [f64; 3],
    /// Initial heading in the map frame. When given, every sample's heading is offset so that the
    /// first sample's heading becomes this one (aligning the heading device with the map); when
    /// `None` sample headings are used as they are.
    pub initial_heading: Option<f64>,
    /// Intervals longer than this (seconds) are gaps: the position is held, the estimate flagged,
    /// and the posture reference restarts at the new sample.
    pub max_gap_s: f64,
}

impl TrackerConfig {
    /// Starts at `position`, with the sample headings as they are and the model's gap limit.
    pub fn at(model: &TranslationModel, position: [f64; 3]) -> TrackerConfig {
        TrackerConfig {
            initial_position: position,
            initial_heading: None,
            max_gap_s: model.params.max_gap_s,
        }
    }
}

/// One posture sample as the tracker reads it.
#[derive(Clone, Copy, Debug)]
pub struct Sample<'a> {
    /// Time in seconds.
    pub t: f64,
    /// One orientation per model device, in the model's device order.
    pub orientations: &'a [Orientation],
    /// Heading from the heading device, if given separately.
    pub heading: Option<f64>,
}

/// The tracker's answer to one sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// Time of the sample.
    pub t: f64,
    /// Estimated position, metres.
    pub position: [f64; 3],
    /// Heading in the map frame, radians in `[-pi, pi]`.
    pub heading: f64,
    /// The cluster chosen for the interval ending here (`None` on the first sample and on gaps).
    pub cluster: Option<u32>,
    /// Euclidean distance of the projected posture change to that cluster's centre.
    pub distance: f64,
    /// True when the interval ending here was longer than the gap limit and was not integrated.
    pub gap: bool,
    /// The horizontal position covariance the model's error model gives, `[xx, xy, yy]` in m^2
    /// (map frame); zeros for a model without an error model. It grows with every integrated
    /// interval and is held over gaps.
    pub cov: [f64; 3],
    /// `sqrt(xx + yy)`: the radial RMS horizontal error the model expects, metres. For a
    /// Gaussian error the true position is within 1 sigma of the estimate 63 % of the time and
    /// within 2 sigma 98 % (`1 - exp(-k^2)` in two dimensions with this radial sigma).
    pub sigma_m: f64,
    /// How unlike training the posture change is: its distance to the nearest centre over that
    /// cluster's RMS member distance (0 on the first sample and on gaps).
    pub novelty: f64,
    /// `novelty` above the model's threshold (the 99th percentile of training).
    pub novel: bool,
}

/// A sample the tracker refuses. The tracker's state is unchanged.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TrackError {
    #[error("t: must be finite, got {0}")]
    NonFiniteTime(f64),
    #[error("t: times must increase: {t} follows {prev}")]
    TimeNotIncreasing { t: f64, prev: f64 },
    #[error("orientations: expected {expected} (one per model device), got {got}")]
    DeviceCount { expected: usize, got: usize },
    #[error("orientations[{0}]: not a finite, non-zero rotation")]
    BadOrientation(usize),
    #[error("heading: must be finite, got {0}")]
    BadHeading(f64),
    #[error("config: {0}")]
    Config(String),
}

impl TrackError {
    /// The offending field of the sample (`t`, `orientations`, `orientations[3]`, `heading`), or
    /// `config` for the tracker's own configuration.
    pub fn field(&self) -> String {
        match self {
            TrackError::NonFiniteTime(_) | TrackError::TimeNotIncreasing { .. } => "t".into(),
            TrackError::DeviceCount { .. } => "orientations".into(),
            TrackError::BadOrientation(i) => format!("orientations[{i}]"),
            TrackError::BadHeading(_) => "heading".into(),
            TrackError::Config(_) => "config".into(),
        }
    }
}

/// Everything a tracker carries from one sample to the next, for a checkpoint: a tracker
/// restored from it (on the same model and configuration) answers the following samples exactly
/// as the original would have, to the last bit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackerState {
    pub position: [f64; 3],
    pub heading_offset: f64,
    /// Time of the previous sample; `None` before the first.
    pub prev_t: Option<f64>,
    pub prev_heading: f64,
    /// Posture vector of the previous sample (the model's input dimension).
    pub prev: Vec<f64>,
    /// The horizontal position covariance `[xx, xy, yy]` (see [`Estimate::cov`]); zeros in a
    /// checkpoint written before the error model existed.
    #[serde(default)]
    pub cov: [f64; 3],
    /// Contact odometry's state (contact and hybrid models).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contact: Option<Box<ContactState>>,
}

/// What contact odometry carries from one sample to the next.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContactState {
    /// The previous sample's foot points (pelvis-relative, world-oriented), metres.
    pub points: [[f64; 3]; 4],
    /// The previous sample's heading-device yaw in the devices' own frame.
    pub yaw: f64,
    /// The supporting point after the previous sample (an index into the four points).
    pub support: Option<usize>,
    /// The previous sample's smoothed heights of the four points, which choose the support
    /// (`contact::SUPPORT_SMOOTHING`); absent in checkpoints of before, then the raw heights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heights: Option<[f64; 4]>,
}

/// Contact odometry inside a tracker.
#[derive(Clone, Debug)]
struct ContactRt {
    spec: ContactSpec,
    /// Per cluster (hybrid).
    blend: Vec<Blend>,
    prev: [Vector3<f64>; 4],
    cur: [Vector3<f64>; 4],
    prev_h: [f64; 4],
    cur_h: [f64; 4],
    prev_yaw: f64,
    cur_yaw: f64,
    support: Option<usize>,
}

/// The error model inside a tracker.
#[derive(Clone, Debug)]
struct ErrRt {
    moments: Vec<[f64; 3]>,
    spread: Vec<f64>,
    gain: f64,
    threshold: f64,
}

/// A live tracker for one subject.
#[derive(Clone, Debug)]
pub struct Tracker {
    spec: FeatureSpec,
    /// The Euler encoding: the posture is the devices' angles, converted from quaternions with
    /// `plans` (one per device), and the posture difference is fused into the projection.
    euler: bool,
    plans: Vec<EulerPlan>,
    dim: usize,
    d: usize,
    p: usize,
    centre_input: bool,
    mean: Vec<f64>,
    basis: Vec<f64>,
    /// The basis with its rows padded with zeros to [`width`] columns (4 for d <= 4, 8
    /// for d <= 8; empty above), so that a row is one fixed-size multiply-add in vector registers.
    padded: Vec<f64>,
    /// The CPU has AVX2: the projection runs in 256-bit registers (the same operations in the
    /// same order, so the same answers). Detected at construction.
    avx2: bool,
    weights: Vec<f64>,
    index: NearestIndex,
    method: Method,
    contact: Option<ContactRt>,
    err: Option<ErrRt>,
    max_gap_s: f64,
    initial_heading: Option<f64>,
    // State.
    position: [f64; 3],
    cov: [f64; 3],
    heading_offset: f64,
    started: bool,
    prev_t: f64,
    prev_heading: f64,
    prev: Vec<f64>,
    cur: Vec<f64>,
    diff: Vec<f64>,
    phi: Vec<f64>,
}

impl Tracker {
    /// A tracker for `model` starting as `config` says.
    pub fn new(model: &TranslationModel, config: TrackerConfig) -> Result<Tracker, TrackError> {
        model
            .validate()
            .map_err(|e| TrackError::Config(e.to_string()))?;
        if config.max_gap_s.is_nan()
            || config.max_gap_s <= 0.0
            || config.initial_position.iter().any(|v| !v.is_finite())
        {
            return Err(TrackError::Config(
                "initial_position must be finite and max_gap_s positive".into(),
            ));
        }
        if let Some(h) = config.initial_heading
            && !h.is_finite()
        {
            return Err(TrackError::BadHeading(h));
        }
        let d = model.pca.dim_out;
        let dim = model.pca.dim_in;
        let p = model.map_width();
        let mut centres = Vec::with_capacity(model.clusters.len() * d);
        let mut weights = Vec::with_capacity(model.clusters.len() * 3 * p);
        for c in &model.clusters {
            centres.extend_from_slice(&c.centre);
            weights.extend_from_slice(&c.weights);
        }
        Ok(Tracker {
            spec: model.features.clone(),
            euler: model.features.encoding == FeatureEncoding::Euler,
            plans: model
                .features
                .devices
                .iter()
                .map(|d| d.euler.plan())
                .collect(),
            dim,
            d,
            p,
            centre_input: model.params.centre,
            mean: model.pca.mean.clone(),
            padded: padded_rows(&model.pca.basis, d),
            avx2: has_avx2(),
            basis: model.pca.basis.clone(),
            weights,
            index: NearestIndex::new(&centres, d),
            method: model.params.method,
            contact: model.contact.as_ref().map(|c| ContactRt {
                spec: c.spec,
                blend: c.blend.clone(),
                prev: [Vector3::zeros(); 4],
                cur: [Vector3::zeros(); 4],
                prev_h: [0.0; 4],
                cur_h: [0.0; 4],
                prev_yaw: 0.0,
                cur_yaw: 0.0,
                support: None,
            }),
            err: model.error_model.as_ref().map(|e| ErrRt {
                moments: e
                    .clusters
                    .iter()
                    .map(|c| c.velocity_moments.map(|m| m * c.gain))
                    .collect(),
                spread: e.clusters.iter().map(|c| c.spread).collect(),
                gain: 1.0,
                threshold: e.novelty_threshold,
            }),
            max_gap_s: config.max_gap_s,
            initial_heading: config.initial_heading,
            position: config.initial_position,
            cov: [0.0; 3],
            heading_offset: 0.0,
            started: false,
            prev_t: f64::NAN,
            prev_heading: 0.0,
            prev: vec![0.0; dim],
            cur: vec![0.0; dim],
            diff: vec![0.0; dim],
            phi: vec![0.0; d],
        })
    }

    /// The same tracker on the portable code paths (no AVX2 in the projection or the
    /// nearest-centre scan), for the tests that check both paths answer alike.
    #[doc(hidden)]
    pub fn portable(mut self) -> Tracker {
        self.avx2 = false;
        self.index.set_portable();
        self
    }

    /// The state to checkpoint (see [`TrackerState`]).
    pub fn state(&self) -> TrackerState {
        TrackerState {
            position: self.position,
            heading_offset: self.heading_offset,
            prev_t: self.started.then_some(self.prev_t),
            prev_heading: self.prev_heading,
            prev: self.prev.clone(),
            cov: self.cov,
            contact: self.contact.as_ref().map(|c| {
                Box::new(ContactState {
                    points: c.prev.map(|p| [p.x, p.y, p.z]),
                    yaw: c.prev_yaw,
                    support: c.support,
                    heights: Some(c.prev_h),
                })
            }),
        }
    }

    /// Continues from a checkpoint taken of a tracker on the same model. Refuses a state of
    /// another dimension or with non-finite numbers (the tracker is then unchanged).
    pub fn restore(&mut self, s: &TrackerState) -> Result<(), TrackError> {
        if s.prev.len() != self.dim {
            return Err(TrackError::Config(format!(
                "checkpoint: posture of {} values, the model takes {}",
                s.prev.len(),
                self.dim
            )));
        }
        let finite = s
            .position
            .iter()
            .chain(&s.prev)
            .chain(&s.cov)
            .all(|v| v.is_finite())
            && s.heading_offset.is_finite()
            && s.prev_heading.is_finite()
            && s.prev_t.is_none_or(f64::is_finite);
        if !finite {
            return Err(TrackError::Config("checkpoint: non-finite value".into()));
        }
        match (&self.contact, &s.contact) {
            (Some(_), None) if s.prev_t.is_some() => {
                return Err(TrackError::Config(
                    "checkpoint: no contact state for a contact-odometry model".into(),
                ));
            }
            (_, Some(c))
                if !(c.yaw.is_finite()
                    && c.points.iter().flatten().all(|v| v.is_finite())
                    && c.heights.is_none_or(|h| h.iter().all(|v| v.is_finite()))
                    && c.support.is_none_or(|i| i < 4)) =>
            {
                return Err(TrackError::Config("checkpoint: bad contact state".into()));
            }
            _ => {}
        }
        if let (Some(rt), Some(c)) = (&mut self.contact, &s.contact) {
            rt.prev = c.points.map(|p| Vector3::new(p[0], p[1], p[2]));
            rt.prev_h = c.heights.unwrap_or(heights(&rt.prev));
            rt.prev_yaw = c.yaw;
            rt.support = c.support;
        }
        self.position = s.position;
        self.heading_offset = s.heading_offset;
        self.started = s.prev_t.is_some();
        self.prev_t = s.prev_t.unwrap_or(f64::NAN);
        self.prev_heading = s.prev_heading;
        self.prev.copy_from_slice(&s.prev);
        self.cov = s.cov;
        Ok(())
    }

    /// The current position estimate.
    pub fn position(&self) -> [f64; 3] {
        self.position
    }

    /// The number of devices a sample must carry.
    pub fn devices(&self) -> usize {
        self.spec.devices.len()
    }

    /// The checks of a sample's time and device count. The orientations are checked (in device
    /// order) as the posture is formed, by [`Tracker::posture`]; then the heading.
    #[inline]
    fn check_stream(&self, s: &Sample) -> Result<(), TrackError> {
        if !s.t.is_finite() {
            return Err(TrackError::NonFiniteTime(s.t));
        }
        if self.started && s.t <= self.prev_t {
            return Err(TrackError::TimeNotIncreasing {
                t: s.t,
                prev: self.prev_t,
            });
        }
        if s.orientations.len() != self.spec.devices.len() {
            return Err(TrackError::DeviceCount {
                expected: self.spec.devices.len(),
                got: s.orientations.len(),
            });
        }
        Ok(())
    }

    /// A finite quaternion of squared norm `n2 > 1e-12`, or finite Euler angles.
    #[inline(always)]
    fn valid_quat(q: &[f64; 4], n2: f64) -> bool {
        q.iter().all(|v| v.is_finite()) && n2 > 1e-12
    }

    #[inline(always)]
    fn valid(o: &Orientation) -> bool {
        match o {
            Orientation::Quat(q) => {
                Tracker::valid_quat(q, q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            }
            Orientation::Euler(e) => e.iter().all(|v| v.is_finite()),
        }
    }

    /// Takes the next sample and returns the new estimate. The first sample only sets the
    /// reference posture and heading. Errors leave the tracker as it was.
    pub fn step(&mut self, s: &Sample) -> Result<Estimate, TrackError> {
        self.check_stream(s)?;
        self.posture(s.orientations)?;
        if let Some(h) = s.heading
            && !h.is_finite()
        {
            return Err(TrackError::BadHeading(h));
        }
        let raw_heading = self.spec.heading(s.orientations, s.heading);
        if !raw_heading.is_finite() {
            return Err(TrackError::BadHeading(raw_heading));
        }
        if !self.started {
            self.heading_offset = match self.initial_heading {
                Some(h) => h - raw_heading,
                None => 0.0,
            };
        }
        let heading = wrap_angle(raw_heading + self.heading_offset);
        if let Some(c) = &mut self.contact {
            let q = c.spec.rotations(s.orientations, &self.spec.devices);
            c.cur = c.spec.points(&q);
            // Smoothed after the first sample of a run (not across a gap).
            let keep = self.started && s.t - self.prev_t <= self.max_gap_s;
            c.cur_h = support_heights(keep.then_some(&c.prev_h), &c.cur);
            c.cur_yaw = super::hybrid::device_yaw(
                &q,
                &c.spec,
                s.orientations,
                self.spec.heading_device,
                &self.spec.devices,
            );
        }
        let mut est = Estimate {
            t: s.t,
            position: self.position,
            heading,
            cluster: None,
            distance: 0.0,
            gap: false,
            cov: self.cov,
            sigma_m: (self.cov[0] + self.cov[2]).max(0.0).sqrt(),
            novelty: 0.0,
            novel: false,
        };
        if self.started {
            let dt = s.t - self.prev_t;
            if dt > self.max_gap_s {
                est.gap = true;
                if let Some(c) = &mut self.contact {
                    c.support = None;
                }
            } else {
                // The previous heading's sine and cosine first: they do not depend on this
                // sample, so the CPU computes them while the projection and the search run.
                let (sn, cs) = self.prev_heading.sin_cos();
                if !self.euler {
                    self.spec
                        .diff_into(&self.prev, &self.cur, dt, &mut self.diff);
                }
                self.project(1.0 / dt);
                let (c, d2) = self.index.nearest(&self.phi).expect("a model has clusters");
                let v = self.velocity(c, dt);
                self.position[0] += dt * (cs * v[0] - sn * v[1]);
                self.position[1] += dt * (sn * v[0] + cs * v[1]);
                self.position[2] += dt * v[2];
                est.position = self.position;
                est.cluster = Some(c as u32);
                est.distance = d2.sqrt();
                if let Some(e) = &self.err {
                    // cov += g dt^2 R S R^T, R the rotation by the interval's heading.
                    let [xx, xy, yy] = e.moments[c];
                    let k = e.gain * dt * dt;
                    let (c2, s2, cssn) = (cs * cs, sn * sn, cs * sn);
                    self.cov[0] += k * (c2 * xx - 2.0 * cssn * xy + s2 * yy);
                    self.cov[1] += k * (cssn * (xx - yy) + (c2 - s2) * xy);
                    self.cov[2] += k * (s2 * xx + 2.0 * cssn * xy + c2 * yy);
                    est.cov = self.cov;
                    est.sigma_m = (self.cov[0] + self.cov[2]).max(0.0).sqrt();
                    est.novelty = est.distance / e.spread[c];
                    est.novel = est.novelty > e.threshold;
                }
            }
        }
        if let Some(c) = &mut self.contact {
            c.support = Some(next_support(c.support, &c.cur_h, c.spec.switch_margin_m));
            std::mem::swap(&mut c.prev, &mut c.cur);
            std::mem::swap(&mut c.prev_h, &mut c.cur_h);
            c.prev_yaw = c.cur_yaw;
        }
        std::mem::swap(&mut self.prev, &mut self.cur);
        self.prev_t = s.t;
        self.prev_heading = heading;
        self.started = true;
        Ok(est)
    }

    /// Checks the orientations (the first bad one is the error) and writes the posture vector of
    /// the sample into `cur`, which is scratch until the step succeeds. For the Euler encoding,
    /// quaternions go straight to angles through the devices' prepared conventions, with the squared
    /// norm of the check reused (bit-identical to [`FeatureSpec::posture_into`], which training
    /// uses: the check's sum `-0 + w w + ...` equals `w w + ...` exactly).
    #[inline]
    fn posture(&mut self, orientations: &[Orientation]) -> Result<(), TrackError> {
        if !self.euler {
            if let Some(i) = orientations.iter().position(|o| !Tracker::valid(o)) {
                return Err(TrackError::BadOrientation(i));
            }
            self.spec.posture_into(orientations, &mut self.cur);
            return Ok(());
        }
        for (i, ((o, plan), out)) in orientations
            .iter()
            .zip(&self.plans)
            .zip(self.cur.chunks_exact_mut(3))
            .enumerate()
        {
            let e = match *o {
                Orientation::Euler(e) => {
                    if !e.iter().all(|v| v.is_finite()) {
                        return Err(TrackError::BadOrientation(i));
                    }
                    e
                }
                Orientation::Quat(q) => {
                    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
                    if !Tracker::valid_quat(&q, n2) {
                        return Err(TrackError::BadOrientation(i));
                    }
                    plan.from_wxyz_norm2(q, n2)
                }
            };
            out.copy_from_slice(&e);
        }
        Ok(())
    }

    /// `phi = x B` (equation 11), with `x` the posture change (less the mean when centring). For
    /// the Euler encoding `x` is formed here as [`FeatureSpec::diff_into`] would
    /// (`wrap(cur - prev) * (1 / dt)`, `inv` being `1 / dt`) into `diff`; otherwise it is there
    /// already. Latent sizes up to 8 accumulate the padded rows in registers, in row order.
    #[inline]
    fn project(&mut self, inv: f64) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 && self.d <= 8 {
            // SAFETY: `avx2` is true only when the CPU reported AVX2.
            unsafe {
                if self.d <= 4 {
                    self.project_avx2::<1>(inv)
                } else {
                    self.project_avx2::<2>(inv)
                }
            }
            return;
        }
        match self.d {
            1..=4 => self.project_fixed::<4>(inv),
            5..=8 => self.project_fixed::<8>(inv),
            _ => self.project_any(inv),
        }
    }

    /// Entry `r` of the (centred) posture change.
    #[inline(always)]
    fn change(&self, r: usize, inv: f64) -> f64 {
        let x = if self.euler {
            wrap_angle(self.cur[r] - self.prev[r]) * inv
        } else {
            self.diff[r]
        };
        if self.centre_input {
            x - self.mean[r]
        } else {
            x
        }
    }

    /// The projection for latent sizes up to `W` (4 or 8): the posture change is formed in
    /// `diff` in whole-slice passes that vectorise (wrapping only when some angle difference
    /// leaves `[-pi, pi]`, which at 100 Hz is the rare step across the seam), then each padded
    /// row `r` adds `x_r B_r` to `W` sums held in registers. Per column this is the same sum
    /// `0 + x_0 b_0 + x_1 b_1 + ...` as the plain loop; the padding columns are dropped.
    #[inline]
    fn project_fixed<const W: usize>(&mut self, inv: f64) {
        if self.euler {
            euler_change(&self.cur, &self.prev, inv, &mut self.diff);
        }
        if self.centre_input {
            for (x, m) in self.diff.iter_mut().zip(&self.mean) {
                *x -= m;
            }
        }
        let mut acc = [0.0f64; W];
        for (row, &x) in self.padded.chunks_exact(W).zip(&self.diff) {
            let row: &[f64; W] = row.try_into().expect("a padded row");
            for (o, b) in acc.iter_mut().zip(row) {
                *o += x * b;
            }
        }
        let d = self.d;
        self.phi.copy_from_slice(&acc[..d]);
    }

    /// [`Tracker::project_fixed`] in AVX2 registers, `V` vectors of four per padded row (`width`
    /// = 4 V). The Euler change is formed four entries at a time: `(cur - prev) * inv` and the
    /// test `|cur - prev| <= pi`; if any entry fails the test (the rare step across the seam) the
    /// whole change is formed again entry by entry with the wrap. Then row `r` adds
    /// `x_r * B_r` to the sums (a broadcast, a product, a sum: no FMA, the same roundings).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn project_avx2<const V: usize>(&mut self, inv: f64) {
        use std::arch::x86_64::*;
        let dim = self.dim;
        let x = &mut self.diff[..dim];
        if self.euler {
            let (cur, prev) = (&self.cur[..dim], &self.prev[..dim]);
            let abs = _mm256_castsi256_pd(_mm256_set1_epi64x(i64::MAX));
            let (pi, invv) = (_mm256_set1_pd(PI), _mm256_set1_pd(inv));
            let mut inside = _mm256_cmp_pd::<_CMP_EQ_OQ>(pi, pi);
            let n4 = dim / 4 * 4;
            for i in (0..n4).step_by(4) {
                // SAFETY: i + 4 <= n4 <= dim, the length of all three slices.
                unsafe {
                    let a = _mm256_sub_pd(
                        _mm256_loadu_pd(cur.as_ptr().add(i)),
                        _mm256_loadu_pd(prev.as_ptr().add(i)),
                    );
                    let ok = _mm256_cmp_pd::<_CMP_LE_OQ>(_mm256_and_pd(a, abs), pi);
                    inside = _mm256_and_pd(inside, ok);
                    _mm256_storeu_pd(x.as_mut_ptr().add(i), _mm256_mul_pd(a, invv));
                }
            }
            let mut ok = _mm256_movemask_pd(inside) == 0b1111;
            for i in n4..dim {
                let a = cur[i] - prev[i];
                ok &= a.abs() <= PI;
                x[i] = a * inv;
            }
            if !ok {
                for ((x, c), p) in x.iter_mut().zip(cur).zip(prev) {
                    *x = wrap_angle(c - p) * inv;
                }
            }
        }
        if self.centre_input {
            for (x, m) in x.iter_mut().zip(&self.mean) {
                *x -= m;
            }
        }
        let rows = &self.padded[..dim * 4 * V];
        let mut acc = [_mm256_setzero_pd(); V];
        for (row, &xr) in rows.chunks_exact(4 * V).zip(x.iter()) {
            let xv = _mm256_set1_pd(xr);
            for (v, a) in acc.iter_mut().enumerate() {
                // SAFETY: `row` holds 4 V values (chunks_exact).
                let b = unsafe { _mm256_loadu_pd(row.as_ptr().add(4 * v)) };
                *a = _mm256_add_pd(*a, _mm256_mul_pd(xv, b));
            }
        }
        let mut out = [0.0f64; 8];
        for (v, a) in acc.iter().enumerate() {
            // SAFETY: 4 (v + 1) <= 4 V <= 8.
            unsafe { _mm256_storeu_pd(out.as_mut_ptr().add(4 * v), *a) };
        }
        // Entry by entry: `copy_from_slice` of a length known only at run time is a `memcpy`
        // call, measured at 5 % of the step.
        for (p, o) in self.phi.iter_mut().zip(out) {
            *p = o;
        }
    }

    fn project_any(&mut self, inv: f64) {
        let d = self.d;
        let mut phi = std::mem::take(&mut self.phi);
        phi.iter_mut().for_each(|v| *v = 0.0);
        for r in 0..self.dim {
            let x = self.change(r, inv);
            let row = &self.basis[r * d..(r + 1) * d];
            for (o, b) in phi.iter_mut().zip(row) {
                *o += x * b;
            }
        }
        self.phi = phi;
    }

    /// The body-frame velocity of the interval ending at this sample, by the model's method, in
    /// cluster `c` over `dt`.
    #[inline]
    fn velocity(&self, c: usize, dt: f64) -> [f64; 3] {
        let Some(rt) = &self.contact else {
            return self.predict(c);
        };
        let sup = rt
            .support
            .unwrap_or_else(|| next_support(None, &rt.prev_h, rt.spec.switch_margin_m));
        let vc = body_velocity(displacement(&rt.prev, &rt.cur, sup), rt.prev_yaw, dt);
        match self.method {
            Method::Manifold => self.predict(c),
            Method::Contact => vc,
            Method::Hybrid => {
                let vm = self.predict(c);
                let b = &rt.blend[c];
                [0, 1, 2].map(|a| b.contact[a] * vc[a] + b.manifold[a] * vm[a])
            }
        }
    }

    #[inline]
    fn predict(&self, c: usize) -> [f64; 3] {
        let p = self.p;
        let w = &self.weights[c * 3 * p..(c + 1) * 3 * p];
        let mut v = [0.0; 3];
        for (a, out) in v.iter_mut().enumerate() {
            let row = &w[a * p..(a + 1) * p];
            let mut s: f64 = row[..self.d]
                .iter()
                .zip(&self.phi)
                .map(|(w, x)| w * x)
                .sum();
            if p > self.d {
                s += row[self.d];
            }
            *out = s;
        }
        v
    }
}

/// The columns the padded basis of a latent size `d` has: 4 up to 4, 8 up to 8; 0 (no padded
/// copy, the general loop) above.
fn width(d: usize) -> usize {
    match d {
        1..=4 => 4,
        5..=8 => 8,
        _ => 0,
    }
}

/// The rows of the `d`-column `basis` padded with zeros to [`width`] columns.
fn padded_rows(basis: &[f64], d: usize) -> Vec<f64> {
    let w = width(d);
    if w == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(basis.len() / d * w);
    for row in basis.chunks_exact(d) {
        out.extend_from_slice(row);
        out.extend(std::iter::repeat_n(0.0, w - d));
    }
    out
}

/// `out = wrap(cur - prev) * inv`, entry by entry, as [`FeatureSpec::diff_into`] forms the Euler
/// posture change: the differences first, the wrap only when one of them leaves `[-pi, pi]`
/// (`|a| <= pi` is `wrap_angle`'s own test; wrapping an entry inside is the identity), then the
/// scaling. Three passes over 21 values with no branch inside, instead of one with a branch each.
#[inline(always)]
fn euler_change(cur: &[f64], prev: &[f64], inv: f64, out: &mut [f64]) {
    let mut inside = true;
    for ((o, c), p) in out.iter_mut().zip(cur).zip(prev) {
        let a = c - p;
        inside &= a.abs() <= PI;
        *o = a;
    }
    if !inside {
        for o in out.iter_mut() {
            *o = wrap_angle(*o);
        }
    }
    for o in out.iter_mut() {
        *o *= inv;
    }
}
