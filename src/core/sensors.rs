//! Virtual sensors from motion capture (BENCHMARK.md, "Virtual sensors" and "Sensor error
//! presets"): the paper's physical set-up simulated from a mocap [`Motion`].
//!
//! Each device reads the global orientation of its segment (forward kinematics); the heading is the
//! pelvis yaw; the optical ground truth is the root position; the baseline's input is the root
//! acceleration as the second difference of the true position. The `mems` preset adds the errors of
//! a consumer MEMS unit, drawn from a generator seeded by the seed and the session name, so a seed
//! reproduces the same session exactly.

use super::baseline::{GRAVITY, true_root_acceleration};
use super::math::{EulerConvention, heading_of, quat_to_wxyz};
use super::rng::Rng;
use super::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
    SegmentLengths,
};
use super::skeleton::{Motion, Skeleton};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The seven devices of BENCHMARK.md, one per segment, the pelvis first (it gives the heading).
pub const DEFAULT_DEVICES: [&str; 7] = [
    "pelvis", "lfemur", "rfemur", "ltibia", "rtibia", "lfoot", "rfoot",
];

/// Sensor error presets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoisePreset {
    /// No error at all.
    #[default]
    Ideal,
    /// A consumer-grade MEMS unit: orientation white noise 0.5 deg per angle; heading offset
    /// N(0, 1 deg) per trial plus white noise 0.5 deg; accelerometer white noise 0.02 m/s^2, bias
    /// N(0, 0.05 m/s^2) per axis per trial, tilt N(0, 0.5 deg) per horizontal axis per trial leaking
    /// 9.81 sin(tilt) m/s^2 of gravity.
    Mems,
}

impl fmt::Display for NoisePreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            NoisePreset::Ideal => "ideal",
            NoisePreset::Mems => "mems",
        })
    }
}

impl FromStr for NoisePreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ideal" => Ok(NoisePreset::Ideal),
            "mems" => Ok(NoisePreset::Mems),
            _ => Err(format!(
                "unknown noise preset {s:?}: expected ideal or mems"
            )),
        }
    }
}

/// How the virtual devices write their orientations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OrientationForm {
    /// Unit quaternions.
    #[default]
    Quat,
    /// Euler angles in the devices' convention (what the paper's Orient devices output).
    Euler,
}

/// What to simulate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VirtualSensorSpec {
    /// Segments to put a device on (the device takes the segment's name). `"pelvis"` falls back to
    /// the root joint when the skeleton has no joint of that name (ASF calls it `root`).
    pub devices: Vec<String>,
    /// The device that gives the heading; it must be one of `devices`.
    pub heading_device: String,
    /// Error preset.
    pub noise: NoisePreset,
    /// Seed of the errors.
    pub seed: u64,
    /// Euler convention of every device. Default [`EulerConvention::ZXY`] (yaw, roll, pitch): yaw
    /// first as BENCHMARK.md asks, and away from gimbal lock for the large flexion of shins and feet.
    pub euler: EulerConvention,
    /// Orientation form written to the session.
    pub form: OrientationForm,
}

impl Default for VirtualSensorSpec {
    fn default() -> Self {
        VirtualSensorSpec {
            devices: DEFAULT_DEVICES.iter().map(|s| s.to_string()).collect(),
            heading_device: "pelvis".into(),
            noise: NoisePreset::Ideal,
            seed: 0,
            euler: EulerConvention::ZXY,
            form: OrientationForm::Quat,
        }
    }
}

/// Why a motion could not be turned into a session.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SensorError {
    #[error("devices: the skeleton has no segment {0:?}")]
    UnknownSegment(String),
    #[error("heading_device: {0:?} is not one of the devices")]
    HeadingDevice(String),
    #[error("devices: at least one device is needed")]
    NoDevices,
    #[error("devices: {0:?} is listed twice")]
    Duplicate(String),
    #[error("the motion has {0} frames; at least 2 are needed")]
    TooShort(usize),
    #[error("frame_time must be positive, got {0}")]
    FrameTime(f64),
}

impl SensorError {
    /// The sensor option at fault (`devices`, `heading_device`); `None` when the motion itself is
    /// (too short, a bad frame time).
    pub fn field(&self) -> Option<&'static str> {
        match self {
            SensorError::UnknownSegment(_) | SensorError::NoDevices | SensorError::Duplicate(_) => {
                Some("devices")
            }
            SensorError::HeadingDevice(_) => Some("heading_device"),
            SensorError::TooShort(_) | SensorError::FrameTime(_) => None,
        }
    }
}

fn resolve_segment(skeleton: &Skeleton, name: &str) -> Option<usize> {
    skeleton
        .index_of(name)
        .or_else(|| if name == "pelvis" { Some(0) } else { None })
}

/// Segment lengths of the lower body measured on the skeleton's rest pose: hip width between the
/// `lfemur` and `rfemur` joints, thigh `|offset(ltibia)|`, shank `|offset(lfoot)|`, foot
/// `|offset(ltoes)|`. `None` when a joint is missing.
pub fn segment_lengths_of(skeleton: &Skeleton) -> Option<SegmentLengths> {
    let rest = skeleton.rest_positions();
    let j = |n: &str| skeleton.index_of(n);
    let (lf, rf) = (j("lfemur")?, j("rfemur")?);
    let off = |n: &str| j(n).map(|i| skeleton.joints[i].offset.norm());
    Some(SegmentLengths {
        hip_width: (rest[lf] - rest[rf]).norm(),
        thigh: off("ltibia")?,
        shank: off("lfoot")?,
        foot: off("ltoes")?,
    })
}

/// Simulates the devices of `spec` on `motion`. The session is named `name`, which also selects
/// the noise stream (with the seed), so two trials with one seed get independent errors.
pub fn synthesize(
    motion: &Motion,
    spec: &VirtualSensorSpec,
    name: &str,
) -> Result<CaptureSession, SensorError> {
    if spec.devices.is_empty() {
        return Err(SensorError::NoDevices);
    }
    if motion.len() < 2 {
        return Err(SensorError::TooShort(motion.len()));
    }
    if motion.frame_time.is_nan() || motion.frame_time <= 0.0 {
        return Err(SensorError::FrameTime(motion.frame_time));
    }
    let mut joints = Vec::with_capacity(spec.devices.len());
    for (i, d) in spec.devices.iter().enumerate() {
        if spec.devices[..i].contains(d) {
            return Err(SensorError::Duplicate(d.clone()));
        }
        joints.push(
            resolve_segment(&motion.skeleton, d)
                .ok_or_else(|| SensorError::UnknownSegment(d.clone()))?,
        );
    }
    let heading_idx = spec
        .devices
        .iter()
        .position(|d| *d == spec.heading_device)
        .ok_or_else(|| SensorError::HeadingDevice(spec.heading_device.clone()))?;
    let heading_joint = joints[heading_idx];

    let n = motion.len();
    let times: Vec<f64> = (0..n).map(|i| i as f64 * motion.frame_time).collect();
    let poses: Vec<_> = (0..n).map(|f| motion.forward_kinematics(f)).collect();
    let positions: Vec<[f64; 3]> = poses
        .iter()
        .map(|p| {
            let r = p.positions[0];
            [r.x, r.y, r.z]
        })
        .collect();
    let accel = true_root_acceleration(&times, &positions);

    let mut rng = Rng::for_stream(spec.seed, name);
    let mems = spec.noise == NoisePreset::Mems;
    let deg = std::f64::consts::PI / 180.0;
    // Per-trial constants, drawn first so they do not depend on the trial's length.
    let (heading_offset, bias, tilt) = if mems {
        (
            rng.gauss(1.0 * deg),
            [rng.gauss(0.05), rng.gauss(0.05), rng.gauss(0.05)],
            [rng.gauss(0.5 * deg), rng.gauss(0.5 * deg)],
        )
    } else {
        (0.0, [0.0; 3], [0.0; 2])
    };
    // A tilt about y carries gravity into x; a tilt about x carries it into -y.
    let leak = [GRAVITY * tilt[1].sin(), -GRAVITY * tilt[0].sin(), 0.0];

    let mut frames = Vec::with_capacity(n);
    for (f, pose) in poses.iter().enumerate() {
        let mut orientations = Vec::with_capacity(joints.len());
        for &j in &joints {
            let q = pose.rotations[j];
            let o = if mems {
                let mut e = spec.euler.from_quaternion(&q);
                for a in &mut e {
                    *a += rng.gauss(0.5 * deg);
                }
                match spec.form {
                    OrientationForm::Quat => {
                        Orientation::Quat(quat_to_wxyz(&spec.euler.to_quaternion(e)))
                    }
                    OrientationForm::Euler => Orientation::Euler(e),
                }
            } else {
                match spec.form {
                    OrientationForm::Quat => Orientation::Quat(quat_to_wxyz(&q)),
                    OrientationForm::Euler => Orientation::Euler(spec.euler.from_quaternion(&q)),
                }
            };
            orientations.push(o);
        }
        let true_heading = heading_of(&pose.rotations[heading_joint]);
        let heading = if mems {
            super::math::wrap_angle(true_heading + heading_offset + rng.gauss(0.5 * deg))
        } else {
            true_heading
        };
        let mut a = accel[f];
        if mems {
            for k in 0..3 {
                a[k] += bias[k] + leak[k] + rng.gauss(0.02);
            }
        }
        frames.push(Frame {
            t: times[f],
            position: Some(positions[f]),
            orientations,
            heading: Some(heading),
            acceleration: Some(a),
        });
    }
    let initial_heading = heading_of(&poses[0].rotations[heading_joint]);
    Ok(CaptureSession {
        format_version: SESSION_FORMAT_VERSION,
        name: name.to_string(),
        devices: spec
            .devices
            .iter()
            .map(|d| Device::on_segment(d, spec.euler))
            .collect(),
        heading_device: spec.heading_device.clone(),
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: segment_lengths_of(&motion.skeleton),
        initial_heading: Some(initial_heading),
        frames,
    })
}
