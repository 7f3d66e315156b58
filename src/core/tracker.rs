//! Live tracking (paper, section 3.2.2): chain the translations a model predicts from posture
//! changes into positions.
//!
//! Per sample: the posture difference to the previous sample over `dt`, projected on the manifold
//! (`phi = dpi M`), the nearest cluster centre (equation 17), its map's body-frame velocity (18),
//! rotated by the heading at the start of the interval, scaled by `dt` and added to the position
//! (19). A [`Tracker`] owns flat copies of the model's arrays and its buffers, so [`Tracker::step`]
//! allocates nothing. A malformed sample is an error that leaves the state untouched, so a stream
//! can go on.

use super::features::{FeatureEncoding, FeatureSpec};
use super::math::{EulerPlan, wrap_angle};
use super::model::TranslationModel;
use super::nn::NearestIndex;
use super::session::Orientation;
use serde::{Deserialize, Serialize};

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
    weights: Vec<f64>,
    index: NearestIndex,
    max_gap_s: f64,
    initial_heading: Option<f64>,
    // State.
    position: [f64; 3],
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
            basis: model.pca.basis.clone(),
            weights,
            index: NearestIndex::new(&centres, d),
            max_gap_s: config.max_gap_s,
            initial_heading: config.initial_heading,
            position: config.initial_position,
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

    /// The state to checkpoint (see [`TrackerState`]).
    pub fn state(&self) -> TrackerState {
        TrackerState {
            position: self.position,
            heading_offset: self.heading_offset,
            prev_t: self.started.then_some(self.prev_t),
            prev_heading: self.prev_heading,
            prev: self.prev.clone(),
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
        let finite = s.position.iter().chain(&s.prev).all(|v| v.is_finite())
            && s.heading_offset.is_finite()
            && s.prev_heading.is_finite()
            && s.prev_t.is_none_or(f64::is_finite);
        if !finite {
            return Err(TrackError::Config("checkpoint: non-finite value".into()));
        }
        self.position = s.position;
        self.heading_offset = s.heading_offset;
        self.started = s.prev_t.is_some();
        self.prev_t = s.prev_t.unwrap_or(f64::NAN);
        self.prev_heading = s.prev_heading;
        self.prev.copy_from_slice(&s.prev);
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
        let mut est = Estimate {
            t: s.t,
            position: self.position,
            heading,
            cluster: None,
            distance: 0.0,
            gap: false,
        };
        if self.started {
            let dt = s.t - self.prev_t;
            if dt > self.max_gap_s {
                est.gap = true;
            } else {
                if !self.euler {
                    self.spec
                        .diff_into(&self.prev, &self.cur, dt, &mut self.diff);
                }
                self.project(1.0 / dt);
                let (c, d2) = self.index.nearest(&self.phi).expect("a model has clusters");
                let v = self.predict(c);
                let (sn, cs) = self.prev_heading.sin_cos();
                self.position[0] += dt * (cs * v[0] - sn * v[1]);
                self.position[1] += dt * (sn * v[0] + cs * v[1]);
                self.position[2] += dt * v[2];
                est.position = self.position;
                est.cluster = Some(c as u32);
                est.distance = d2.sqrt();
            }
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
    /// the Euler encoding `x` is formed here, row by row, as [`FeatureSpec::diff_into`] would
    /// (`wrap(cur - prev) * (1 / dt)`, `inv` being `1 / dt`); otherwise it is in `diff`.
    /// Latent sizes up to 8 accumulate in registers: a loop over `phi` in memory would chain
    /// every multiply-add through a store and a reload, which measured as the step's hot spot.
    #[inline]
    fn project(&mut self, inv: f64) {
        match self.d {
            1 => self.project_fixed::<1>(inv),
            2 => self.project_fixed::<2>(inv),
            3 => self.project_fixed::<3>(inv),
            4 => self.project_fixed::<4>(inv),
            5 => self.project_fixed::<5>(inv),
            6 => self.project_fixed::<6>(inv),
            7 => self.project_fixed::<7>(inv),
            8 => self.project_fixed::<8>(inv),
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

    #[inline]
    fn project_fixed<const D: usize>(&mut self, inv: f64) {
        let (b, m) = (&self.basis, &self.mean);
        let (cur, prev, diff) = (&self.cur, &self.prev, &self.diff);
        let wrapped = |(c, p): (&f64, &f64)| wrap_angle(c - p) * inv;
        let acc: [f64; D] = match (self.euler, self.centre_input) {
            (true, false) => accumulate(b, cur.iter().zip(prev).map(wrapped)),
            (true, true) => accumulate(
                b,
                cur.iter().zip(prev).map(wrapped).zip(m).map(|(x, m)| x - m),
            ),
            (false, false) => accumulate(b, diff.iter().copied()),
            (false, true) => accumulate(b, diff.iter().zip(m).map(|(x, m)| x - m)),
        };
        self.phi.copy_from_slice(&acc);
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

/// `sum_r x_r B_r` over the rows `B_r` of the D-column `basis`, accumulated in registers in row
/// order (`0 + x_0 b_0 + x_1 b_1 + ...` per column, as the plain loop).
#[inline(always)]
fn accumulate<const D: usize>(basis: &[f64], x: impl Iterator<Item = f64>) -> [f64; D] {
    let mut acc = [0.0f64; D];
    for (row, x) in basis.chunks_exact(D).zip(x) {
        for (o, b) in acc.iter_mut().zip(row) {
            *o += x * b;
        }
    }
    acc
}
