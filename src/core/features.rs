//! Posture vectors and their differences: the feature encodings of BENCHMARK.md.
//!
//! - `euler` (the paper, equation 5): the devices' Euler angles, each in its declared convention,
//!   concatenated; differences are wrapped to `[-pi, pi]` (footnote 1).
//! - `kinematic` (beyond the paper): the positions of the hips, knees, ankles and toe joints relative
//!   to the pelvis, by forward kinematics from the orientations of the devices on the seven
//!   lower-body segments and the subject's [`SegmentLengths`], each posture in its own heading frame
//!   (the yaw of the heading device's own orientation, so the articulation of the legs is separated
//!   from the turning of the whole body), plus one turn-rate entry: the heading device's yaw change
//!   per second times the leg length (thigh + shank), the speed at which turning alone swings a foot,
//!   in the same m/s as the joint velocities. Without that entry, turning in place (legs stepping
//!   round a still pelvis) looks like walking; with world-axis positions instead, the body's turning
//!   and the legs' stride are mixed in every joint's displacement.
//!
//! A [`FeatureSpec`] is fixed at training time and stored in the model, so tracking computes exactly
//! the features that training did. Its per-sample functions write into caller buffers and allocate
//! nothing.

use super::math::wrap_angle;
use super::session::{CaptureSession, Device, Orientation, SegmentLengths};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which posture vector to learn from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FeatureEncoding {
    /// The devices' Euler angles (the paper).
    #[default]
    Euler,
    /// Lower-body joint positions in the heading frame.
    Kinematic,
}

impl FeatureEncoding {
    /// The latent dimension d to use when none is given: the paper's 3 for `euler`; 6 for
    /// `kinematic`, whose 25 entries (two legs' joints in three axes and the turn rate) carry more
    /// independent motion than 3 components hold (on protocol L, mems, seeds 0-4, d = 5 to 7 all
    /// beat d = 3).
    pub fn default_latent_dim(self) -> usize {
        match self {
            FeatureEncoding::Euler => 3,
            FeatureEncoding::Kinematic => 6,
        }
    }
}

impl fmt::Display for FeatureEncoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FeatureEncoding::Euler => "euler",
            FeatureEncoding::Kinematic => "kinematic",
        })
    }
}

impl FromStr for FeatureEncoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "euler" => Ok(FeatureEncoding::Euler),
            "kinematic" => Ok(FeatureEncoding::Kinematic),
            _ => Err(format!(
                "unknown feature encoding {s:?}: expected euler or kinematic"
            )),
        }
    }
}

/// The segments the kinematic encoding needs, in the order of [`FeatureSpec::kinematic_devices`],
/// with the names accepted for each (BVH/CMU names first).
pub const KINEMATIC_SEGMENTS: [(&str, &[&str]); 7] = [
    ("pelvis", &["pelvis", "root", "hips"]),
    ("lfemur", &["lfemur"]),
    ("ltibia", &["ltibia"]),
    ("lfoot", &["lfoot"]),
    ("rfemur", &["rfemur"]),
    ("rtibia", &["rtibia"]),
    ("rfoot", &["rfoot"]),
];

/// Number of joints in the kinematic posture vector (two hips, knees, ankles, toes).
pub const KINEMATIC_JOINTS: usize = 8;

/// Length of the kinematic posture vector: the joints' positions and the heading.
pub const KINEMATIC_DIM: usize = 3 * KINEMATIC_JOINTS + 1;

/// Why features cannot be computed for a session.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FeatureError {
    #[error("the kinematic encoding needs a device on segment {0:?}")]
    MissingSegment(String),
    #[error("the kinematic encoding needs the subject's segment lengths")]
    MissingSegmentLengths,
    #[error("devices differ from the model's: {0}")]
    DeviceMismatch(String),
    #[error(
        "the model needs device{} {} that the session lacks (the session has {}; the model was \
         trained on {})",
        if .missing.len() == 1 { "" } else { "s" },
        .missing.join(", "),
        .has.join(", "),
        .model.join(", ")
    )]
    MissingDevices {
        missing: Vec<String>,
        has: Vec<String>,
        model: Vec<String>,
    },
}

/// The feature computation fixed at training time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    /// The encoding.
    pub encoding: FeatureEncoding,
    /// The devices, as in the training sessions (names, segments and Euler conventions).
    pub devices: Vec<Device>,
    /// Index of the heading device.
    pub heading_device: usize,
    /// For `kinematic`: indices of the devices on pelvis, lfemur, ltibia, lfoot, rfemur, rtibia,
    /// rfoot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kinematic_devices: Option<[usize; 7]>,
    /// For `kinematic`: the segment lengths used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment_lengths: Option<SegmentLengths>,
}

impl FeatureSpec {
    /// The spec for `encoding` on the device layout of `session`.
    pub fn for_session(
        encoding: FeatureEncoding,
        session: &CaptureSession,
    ) -> Result<FeatureSpec, FeatureError> {
        let heading_device = session
            .heading_device_index()
            .ok_or_else(|| FeatureError::DeviceMismatch("no heading device".into()))?;
        let (kinematic_devices, segment_lengths) = match encoding {
            FeatureEncoding::Euler => (None, None),
            FeatureEncoding::Kinematic => {
                let idx = super::contact::leg_devices(&session.devices).map_err(|e| match e {
                    super::contact::ContactError::MissingSegment(role) => {
                        FeatureError::MissingSegment(role)
                    }
                    other => FeatureError::DeviceMismatch(other.to_string()),
                })?;
                let lengths = session
                    .segment_lengths
                    .ok_or(FeatureError::MissingSegmentLengths)?;
                (Some(idx), Some(lengths))
            }
        };
        Ok(FeatureSpec {
            encoding,
            devices: session.devices.clone(),
            heading_device,
            kinematic_devices,
            segment_lengths,
        })
    }

    /// Checks that `session` has the same devices (names, in order) and the segment lengths the
    /// encoding needs. The lengths used are always the model's.
    pub fn check_session(&self, session: &CaptureSession) -> Result<(), FeatureError> {
        let names = |ds: &[Device]| ds.iter().map(|d| d.name.clone()).collect::<Vec<_>>();
        if names(&self.devices) != names(&session.devices) {
            return Err(FeatureError::DeviceMismatch(format!(
                "model has {:?}, session has {:?}",
                names(&self.devices),
                names(&session.devices)
            )));
        }
        if session.heading_device_index() != Some(self.heading_device) {
            return Err(FeatureError::DeviceMismatch(format!(
                "model's heading device is {:?}, session's is {:?}",
                self.devices[self.heading_device].name, session.heading_device
            )));
        }
        Ok(())
    }

    /// `session` with the model's devices only, in the model's order, matched by name: a
    /// session may carry more devices than the model (a model trained for a subset) and in any
    /// order. Borrowed when it already matches. Missing devices are listed in the error; a
    /// device on another segment than the model's is a mismatch.
    pub fn select<'a>(
        &self,
        session: &'a CaptureSession,
    ) -> Result<std::borrow::Cow<'a, CaptureSession>, FeatureError> {
        use std::borrow::Cow;
        let names = |ds: &[Device]| ds.iter().map(|d| d.name.clone()).collect::<Vec<_>>();
        let mut idx = Vec::with_capacity(self.devices.len());
        let mut missing = Vec::new();
        for d in &self.devices {
            match session.devices.iter().position(|s| s.name == d.name) {
                Some(i) if session.devices[i].segment != d.segment => {
                    return Err(FeatureError::DeviceMismatch(format!(
                        "device {:?} is on {:?} in the model and on {:?} in the session",
                        d.name, d.segment, session.devices[i].segment
                    )));
                }
                Some(i) => idx.push(i),
                None => missing.push(d.name.clone()),
            }
        }
        if !missing.is_empty() {
            return Err(FeatureError::MissingDevices {
                missing,
                has: names(&session.devices),
                model: names(&self.devices),
            });
        }
        let heading = &self.devices[self.heading_device].name;
        if idx.iter().enumerate().all(|(k, &i)| k == i)
            && idx.len() == session.devices.len()
            && session.heading_device == *heading
        {
            return Ok(Cow::Borrowed(session));
        }
        let mut out = session.clone();
        out.devices = idx.iter().map(|&i| session.devices[i].clone()).collect();
        out.heading_device = heading.clone();
        for f in &mut out.frames {
            f.orientations = idx.iter().map(|&i| f.orientations[i]).collect();
        }
        Ok(Cow::Owned(out))
    }

    /// Length D of the posture vector.
    pub fn dim(&self) -> usize {
        match self.encoding {
            FeatureEncoding::Euler => 3 * self.devices.len(),
            FeatureEncoding::Kinematic => KINEMATIC_DIM,
        }
    }

    /// The heading of a sample: the explicit one if given, else the yaw of the heading device.
    #[inline]
    pub fn heading(&self, orientations: &[Orientation], heading: Option<f64>) -> f64 {
        heading
            .or_else(|| self.device_yaw(orientations))
            .unwrap_or(f64::NAN)
    }

    /// The yaw of the heading device's orientation.
    #[inline]
    fn device_yaw(&self, orientations: &[Orientation]) -> Option<f64> {
        let d = self.heading_device;
        orientations[d].yaw(&self.devices[d].euler)
    }

    /// Writes the posture vector of one sample into `out` (length [`FeatureSpec::dim`]): Euler
    /// angles, or pelvis-relative joint positions in the heading device's own heading frame followed
    /// by that heading (radians). No allocation.
    pub fn posture_into(&self, orientations: &[Orientation], out: &mut [f64]) {
        match self.encoding {
            FeatureEncoding::Euler => {
                for (k, (o, dev)) in orientations.iter().zip(&self.devices).enumerate() {
                    let e = o.to_euler(&dev.euler);
                    out[3 * k..3 * k + 3].copy_from_slice(&e);
                }
            }
            FeatureEncoding::Kinematic => {
                let idx = self.kinematic_devices.expect("kinematic spec has devices");
                let len = self.segment_lengths.expect("kinematic spec has lengths");
                let q = |i: usize| -> UnitQuaternion<f64> {
                    let d = idx[i];
                    orientations[d]
                        .to_quaternion(&self.devices[d].euler)
                        .unwrap_or_else(UnitQuaternion::identity)
                };
                let pelvis = q(0);
                let thigh = Vector3::new(0.0, 0.0, -len.thigh);
                let shank = Vector3::new(0.0, 0.0, -len.shank);
                let foot = Vector3::new(len.foot, 0.0, 0.0);
                let yaw = if self.heading_device == idx[0] {
                    super::math::heading_of(&pelvis)
                } else {
                    self.device_yaw(orientations).unwrap_or(0.0)
                };
                // Into the heading frame: a rotation by -yaw about the vertical.
                let to_heading = super::math::Axis::Z.rotation(-yaw);
                let mut k = 0;
                for (side, base) in [(1.0, 1usize), (-1.0, 4usize)] {
                    let hip = pelvis * Vector3::new(0.0, side * 0.5 * len.hip_width, 0.0);
                    let knee = hip + q(base) * thigh;
                    let ankle = knee + q(base + 1) * shank;
                    let toe = ankle + q(base + 2) * foot;
                    for j in [hip, knee, ankle, toe] {
                        let j = to_heading * j;
                        out[k..k + 3].copy_from_slice(&[j.x, j.y, j.z]);
                        k += 3;
                    }
                }
                out[k] = yaw;
            }
        }
    }

    /// Writes the posture difference `(cur - prev) / dt` into `out`: angle differences wrapped to
    /// `[-pi, pi]` for the Euler encoding; for the kinematic one, the joint displacements (each
    /// posture already in its own heading frame) and the wrapped heading change times the leg length.
    /// Both are invariant to the heading by construction.
    #[inline]
    pub fn diff_into(&self, prev: &[f64], cur: &[f64], dt: f64, out: &mut [f64]) {
        let inv = 1.0 / dt;
        match self.encoding {
            FeatureEncoding::Euler => {
                for ((o, p), c) in out.iter_mut().zip(prev).zip(cur) {
                    *o = wrap_angle(c - p) * inv;
                }
            }
            FeatureEncoding::Kinematic => {
                let n = 3 * KINEMATIC_JOINTS;
                for ((o, p), c) in out[..n].iter_mut().zip(&prev[..n]).zip(&cur[..n]) {
                    *o = (c - p) * inv;
                }
                let len = self.segment_lengths.expect("kinematic spec has lengths");
                out[n] = wrap_angle(cur[n] - prev[n]) * inv * (len.thigh + len.shank);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::{Axis, EulerConvention};
    use crate::core::session::tests::tiny_session;

    fn seven_device_session() -> CaptureSession {
        let mut s = tiny_session(3);
        let segs = [
            "pelvis", "lfemur", "ltibia", "lfoot", "rfemur", "rtibia", "rfoot",
        ];
        s.devices = segs
            .iter()
            .map(|n| Device::on_segment(n, EulerConvention::ZYX))
            .collect();
        for f in &mut s.frames {
            f.orientations = vec![Orientation::Quat([1.0, 0.0, 0.0, 0.0]); 7];
        }
        s.segment_lengths = Some(SegmentLengths {
            hip_width: 0.2,
            thigh: 0.4,
            shank: 0.4,
            foot: 0.1,
        });
        s
    }

    /// Standing in the rest pose with heading 0: left hip (0, 0.1, 0), knee (0, 0.1, -0.4),
    /// ankle (0, 0.1, -0.8), toe (0.1, 0.1, -0.8); the right side mirrored in y.
    #[test]
    fn kinematic_posture_of_the_rest_pose() {
        let s = seven_device_session();
        let spec = FeatureSpec::for_session(FeatureEncoding::Kinematic, &s).unwrap();
        assert_eq!(spec.dim(), 25);
        let mut out = vec![0.0; 25];
        spec.posture_into(&s.frames[0].orientations, &mut out);
        let expect = [
            0.0, 0.1, 0.0, 0.0, 0.1, -0.4, 0.0, 0.1, -0.8, 0.1, 0.1, -0.8, 0.0, -0.1, 0.0, 0.0,
            -0.1, -0.4, 0.0, -0.1, -0.8, 0.1, -0.1, -0.8, 0.0,
        ];
        for (a, b) in out.iter().zip(expect) {
            assert!((a - b).abs() < 1e-12, "{out:?}");
        }
    }

    /// Turning the whole body by a yaw h leaves the kinematic posture difference unchanged: each
    /// posture is in its own heading frame and the turn rate is a difference of headings.
    #[test]
    fn kinematic_differences_are_in_the_heading_frame() {
        let s = seven_device_session();
        let spec = FeatureSpec::for_session(FeatureEncoding::Kinematic, &s).unwrap();
        let posture = |turn: UnitQuaternion<f64>, bend: f64| {
            let o: Vec<Orientation> = (0..7)
                .map(|i| {
                    let q = if i == 1 {
                        turn * Axis::Y.rotation(-bend)
                    } else {
                        turn
                    };
                    Orientation::Quat(crate::core::math::quat_to_wxyz(&q))
                })
                .collect();
            let mut out = vec![0.0; 25];
            spec.posture_into(&o, &mut out);
            out
        };
        let (a0, a1) = (
            posture(UnitQuaternion::identity(), 0.0),
            posture(UnitQuaternion::identity(), 0.6),
        );
        let h = 2.3;
        let (b0, b1) = (
            posture(Axis::Z.rotation(h), 0.0),
            posture(Axis::Z.rotation(h), 0.6),
        );
        let (mut da, mut db) = (vec![0.0; 25], vec![0.0; 25]);
        spec.diff_into(&a0, &a1, 0.5, &mut da);
        spec.diff_into(&b0, &b1, 0.5, &mut db);
        for (x, y) in da.iter().zip(&db) {
            assert!((x - y).abs() < 1e-12);
        }
        assert!(da[24].abs() < 1e-12);
        // Turning by 0.2 rad over 0.5 s gives a turn-rate entry of 0.4 rad/s times the leg length
        // (0.8 m), and across the +-pi seam the heading change is still the short way round.
        let (c0, c1) = (
            posture(Axis::Z.rotation(3.0), 0.0),
            posture(Axis::Z.rotation(3.2), 0.0),
        );
        let mut dc = vec![0.0; 25];
        spec.diff_into(&c0, &c1, 0.5, &mut dc);
        assert!((dc[24] - 0.4 * 0.8).abs() < 1e-9, "{}", dc[24]);
        assert!(dc[..24].iter().all(|v| v.abs() < 1e-9));
        // Bending the hip 0.6 rad swings the left knee forward by 0.4 sin(0.6) and up by
        // 0.4 (1 - cos 0.6), over 0.5 s.
        assert!((da[3] - 0.4 * 0.6f64.sin() / 0.5).abs() < 1e-12);
        assert!((da[5] - 0.4 * (1.0 - 0.6f64.cos()) / 0.5).abs() < 1e-12);
    }

    #[test]
    fn euler_differences_wrap_across_pi() {
        let s = tiny_session(3);
        let spec = FeatureSpec::for_session(FeatureEncoding::Euler, &s).unwrap();
        let prev = [3.1, 0.0, 0.0, -3.1, 0.0, 0.0];
        let cur = [-3.1, 0.0, 0.0, 3.1, 0.0, 0.0];
        let mut out = [0.0; 6];
        spec.diff_into(&prev, &cur, 0.5, &mut out);
        let step = 2.0 * std::f64::consts::PI - 6.2;
        assert!((out[0] - step / 0.5).abs() < 1e-12);
        assert!((out[3] + step / 0.5).abs() < 1e-12);
    }

    #[test]
    fn kinematic_needs_segments_and_lengths() {
        let s = tiny_session(3);
        assert!(matches!(
            FeatureSpec::for_session(FeatureEncoding::Kinematic, &s),
            Err(FeatureError::MissingSegment(_))
        ));
        let mut s = seven_device_session();
        s.segment_lengths = None;
        assert_eq!(
            FeatureSpec::for_session(FeatureEncoding::Kinematic, &s),
            Err(FeatureError::MissingSegmentLengths)
        );
    }
}
