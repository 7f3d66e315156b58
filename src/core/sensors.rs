//! Virtual sensors from motion capture (BENCHMARK.md, "Virtual sensors" and "Sensor error
//! presets"): the paper's physical set-up simulated from a mocap [`Motion`].
//!
//! Each device reads the global orientation of its segment (forward kinematics); the heading is the
//! pelvis yaw; the optical ground truth is the root position; the baseline's input is the root
//! acceleration as the second difference of the true position. The `mems` preset adds the errors of
//! a consumer MEMS unit, drawn from a generator seeded by the seed and the session name, so a seed
//! reproduces the same session exactly.
//!
//! The `field` preset ([`synthesize_field`]) is `mems` plus what real body-worn units add, and so
//! is not one synchronised [`CaptureSession`] but one [`DeviceStream`] per device on the device's
//! own clock and rate, with the ground truth beside them ([`FieldSession`]). What it adds, with
//! the defaults of [`FieldParams`]:
//! - a mounting misalignment per device: the sensor frame is the segment frame turned by a fixed
//!   rotation `q_mis = exp(r)`, `r` drawn N(0, 5 deg) on each axis. Convention: `q_mis` takes
//!   segment coordinates to sensor coordinates (segment -> sensor mounting), so the device reads
//!   `q_segment * q_mis^-1` and a calibration's mounting `q_m` (calibrated = reading * `q_m`)
//!   recovers `q_mis` itself. Decision: drawn once per session (a session is one donning of the
//!   units, so a unit strapped on again sits differently), from `Rng::for_stream(seed, name)` as
//!   the `mems` constants are;
//! - a clock per device: a constant offset uniform in [-20, 20] ms, and white jitter of sd 1 ms
//!   on every timestamp, truncated at 3 sd so timestamps stay in order (the rate check asks for a
//!   period longer than 6 sd). A device samples at `phase + k / rate` true seconds (phase uniform
//!   in one period) and stamps `true time + offset + jitter`;
//! - packet loss in bursts, a two-state Gilbert model: a lost packet is followed by another with
//!   probability `1 - 1/b` (mean burst `b` = 3 samples), a received one by a lost one with
//!   probability `p` chosen so the long-run loss is `L` = 2 %: `L = p / (p + 1/b)`, so
//!   `p = L / ((1 - L) b)` = 0.0068. Every packet carries its sequence number, as real units'
//!   packets do;
//! - a slow heading drift per device, about world vertical: `R_z(a + w t + W(t))` on the left of
//!   the reading, with `a` the `mems` heading offset N(0, 1 deg) per session (the units' earth frame
//!   off the optical one, common to all devices), `w` N(0, 0.5 deg/min) per device and `W` a random
//!   walk of 0.2 deg/sqrt(min) per device (0.23 deg sd after the 80 s of the longest session);
//! - the `mems` orientation noise (0.5 deg on each Euler angle, every sample);
//! - output at the device's own rate (default alternately 60 and 100 Hz in device order), the true
//!   segment orientation at each sample time slerped between mocap frames;
//! - a standing N-pose prefix of 2 s: every segment's true orientation is `R_z(h0)` (the model's
//!   calibrated standing pose; `h0` the first mocap frame's heading), the root at the first
//!   frame's position; then the motion. The truth (positions, headings, root acceleration with the
//!   `mems` accelerometer errors) is on the mocap frame times of this extended timeline.

use super::baseline::{GRAVITY, true_root_acceleration};
use super::math::{EulerConvention, heading_of, quat_from_wxyz, quat_to_wxyz};
use super::rng::Rng;
use super::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
    SegmentLengths,
};
use super::skeleton::{Motion, Skeleton};
use super::sync::slerp;
use nalgebra::{UnitQuaternion, Vector3};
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
    /// `mems` plus what real units add (mounting misalignment, own clocks and rates, bursty packet
    /// loss, heading drift, a standing prefix): per-device streams from [`synthesize_field`], not
    /// a synchronised session (see the module comment and [`FieldParams`]).
    Field,
}

impl fmt::Display for NoisePreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            NoisePreset::Ideal => "ideal",
            NoisePreset::Mems => "mems",
            NoisePreset::Field => "field",
        })
    }
}

impl FromStr for NoisePreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ideal" => Ok(NoisePreset::Ideal),
            "mems" => Ok(NoisePreset::Mems),
            "field" => Ok(NoisePreset::Field),
            _ => Err(format!(
                "unknown noise preset {s:?}: expected ideal, mems or field"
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
    /// Timing and error magnitudes of [`synthesize_field`] (the `field` preset).
    pub field: FieldParams,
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
            field: FieldParams::default(),
        }
    }
}

/// What [`synthesize_field`] simulates beyond `mems`; the defaults are the module comment's.
/// Every magnitude may be set to 0 to leave that error out (the rates and the standing prefix
/// apply to every preset; the errors only to `field`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FieldParams {
    /// Output rate of each device in device order, cycled (default 60, 100: the pelvis at 60 Hz,
    /// the left thigh at 100 Hz, ...). Each in (0, 1000] Hz.
    pub rates_hz: Vec<f64>,
    /// Length of the standing N-pose prefix, seconds (rounded to whole mocap frames).
    pub standing_s: f64,
    /// Standard deviation of the mounting misalignment about each axis, degrees.
    pub mounting_sd_deg: f64,
    /// Largest clock offset; each device's is uniform in [-max, max], seconds.
    pub clock_offset_max_s: f64,
    /// Standard deviation of the timestamp jitter, seconds (truncated at 3 sd).
    pub clock_jitter_sd_s: f64,
    /// Long-run fraction of packets lost, in [0, 0.5).
    pub loss_rate: f64,
    /// Mean length of a burst of lost packets, samples (at least 1).
    pub loss_mean_burst: f64,
    /// Standard deviation of each device's heading drift rate, degrees per minute.
    pub drift_rate_sd_deg_per_min: f64,
    /// Random-walk intensity of each device's heading, degrees per square root of a minute.
    pub drift_walk_deg_per_sqrt_min: f64,
}

impl Default for FieldParams {
    fn default() -> Self {
        FieldParams {
            rates_hz: vec![60.0, 100.0],
            standing_s: 2.0,
            mounting_sd_deg: 5.0,
            clock_offset_max_s: 0.020,
            clock_jitter_sd_s: 0.001,
            loss_rate: 0.02,
            loss_mean_burst: 3.0,
            drift_rate_sd_deg_per_min: 0.5,
            drift_walk_deg_per_sqrt_min: 0.2,
        }
    }
}

impl FieldParams {
    /// Checks every parameter, naming the first bad one.
    pub fn check(&self) -> Result<(), SensorError> {
        let bad =
            |name: &'static str, message: String| Err(SensorError::FieldParam { name, message });
        if self.rates_hz.is_empty() {
            return bad("field.rates_hz", "at least one rate is needed".into());
        }
        for &r in &self.rates_hz {
            if !(r.is_finite() && r > 0.0 && r <= 1000.0) {
                return bad(
                    "field.rates_hz",
                    format!("each rate must be in (0, 1000] Hz, got {r}"),
                );
            }
        }
        let ranges: [(&'static str, f64, f64); 8] = [
            ("field.standing_s", self.standing_s, 600.0),
            ("field.mounting_sd_deg", self.mounting_sd_deg, 90.0),
            ("field.clock_offset_max_s", self.clock_offset_max_s, 10.0),
            ("field.clock_jitter_sd_s", self.clock_jitter_sd_s, 1.0),
            ("field.loss_rate", self.loss_rate, 0.5),
            ("field.loss_mean_burst", self.loss_mean_burst, 1e6),
            (
                "field.drift_rate_sd_deg_per_min",
                self.drift_rate_sd_deg_per_min,
                360.0,
            ),
            (
                "field.drift_walk_deg_per_sqrt_min",
                self.drift_walk_deg_per_sqrt_min,
                360.0,
            ),
        ];
        for (name, v, max) in ranges {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return bad(name, format!("must be a number in [0, {max}], got {v}"));
            }
        }
        if self.loss_rate >= 0.5 {
            return bad(
                "field.loss_rate",
                format!("must be below 0.5, got {}", self.loss_rate),
            );
        }
        if self.loss_mean_burst < 1.0 {
            return bad(
                "field.loss_mean_burst",
                format!("a burst is at least 1 sample, got {}", self.loss_mean_burst),
            );
        }
        // Jitter truncated at 3 sd moves two neighbouring stamps by at most 6 sd towards each
        // other: below one period they stay in order.
        let fastest = self.rates_hz.iter().copied().fold(0.0, f64::max);
        if 6.0 * self.clock_jitter_sd_s >= 1.0 / fastest {
            return bad(
                "field.clock_jitter_sd_s",
                format!(
                    "6 sd ({} s) must be shorter than the fastest device's period ({} s)",
                    6.0 * self.clock_jitter_sd_s,
                    1.0 / fastest
                ),
            );
        }
        Ok(())
    }

    /// The Gilbert model's probabilities `(received -> lost, lost -> received)` per sample (see
    /// the module comment).
    fn gilbert(&self) -> (f64, f64) {
        let leave = 1.0 / self.loss_mean_burst;
        (self.loss_rate / (1.0 - self.loss_rate) * leave, leave)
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
    #[error(
        "noise: the field preset simulates devices on their own clocks and rates, which one \
         synchronised session cannot hold; simulate streams (synthesize_field) and sync and \
         calibrate them"
    )]
    StreamsOnly,
    #[error("{name}: {message}")]
    FieldParam { name: &'static str, message: String },
}

impl SensorError {
    /// The sensor option at fault (`devices`, `heading_device`, `noise`, `field.<parameter>`);
    /// `None` when the motion itself is (too short, a bad frame time).
    pub fn field(&self) -> Option<&'static str> {
        match self {
            SensorError::UnknownSegment(_) | SensorError::NoDevices | SensorError::Duplicate(_) => {
                Some("devices")
            }
            SensorError::HeadingDevice(_) => Some("heading_device"),
            SensorError::StreamsOnly => Some("noise"),
            SensorError::FieldParam { name, .. } => Some(*name),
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

/// The joints of `spec`'s devices on `motion` and the index of the heading device, after
/// checking the spec and the motion.
fn resolve_devices(
    motion: &Motion,
    spec: &VirtualSensorSpec,
) -> Result<(Vec<usize>, usize), SensorError> {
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
    Ok((joints, heading_idx))
}

/// Simulates the devices of `spec` on `motion`. The session is named `name`, which also selects
/// the noise stream (with the seed), so two trials with one seed get independent errors. The
/// `field` preset is refused ([`SensorError::StreamsOnly`]): see [`synthesize_field`].
pub fn synthesize(
    motion: &Motion,
    spec: &VirtualSensorSpec,
    name: &str,
) -> Result<CaptureSession, SensorError> {
    if spec.noise == NoisePreset::Field {
        return Err(SensorError::StreamsOnly);
    }
    let (joints, heading_idx) = resolve_devices(motion, spec)?;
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

/// One device's output on its own clock: what a receiver gets from it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeviceStream {
    /// Device name (the segment's, as in [`VirtualSensorSpec::devices`]).
    pub name: String,
    /// The segment it is strapped to.
    pub segment: String,
    /// Its nominal output rate, Hz.
    pub rate_hz: f64,
    /// Timestamps on the device's clock, seconds, increasing.
    pub t: Vec<f64>,
    /// Packet sequence numbers (sample index since the device started): a lost packet is a
    /// missing number.
    pub seq: Vec<u64>,
    /// Orientations (sensor frame to earth), unit quaternions `[w, x, y, z]`.
    pub q: Vec<[f64; 4]>,
}

/// The ground truth of a field session, on the mocap frame times of its extended timeline
/// (standing prefix, then the motion), on the true (optical) clock.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FieldTruth {
    /// Frame times, seconds from the start of the standing prefix.
    pub t: Vec<f64>,
    /// Root positions, metres, world frame.
    pub position: Vec<[f64; 3]>,
    /// True heading of the heading device's segment per frame, radians.
    pub heading: Vec<f64>,
    /// The baseline's root acceleration (world frame, gravity removed; the true one is zero while
    /// standing) with the `mems` accelerometer errors (none under `ideal`).
    pub acceleration: Vec<[f64; 3]>,
    /// Segment lengths of the skeleton, where it has the joints.
    pub segment_lengths: Option<SegmentLengths>,
}

/// What the simulation drew for one device: for tests and for measuring what an error costs.
/// A receiver has none of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeviceErrors {
    /// Mounting misalignment `q_mis` (segment -> sensor), `[w, x, y, z]`.
    pub mounting: [f64; 4],
    /// Its rotation vector, radians (each component drawn N(0, mounting sd)).
    pub mounting_rotvec: [f64; 3],
    /// Clock offset: stamp minus true time, before jitter, seconds.
    pub clock_offset_s: f64,
    /// True time of sample 0, seconds.
    pub phase_s: f64,
    /// Heading drift rate, radians per second.
    pub drift_rate_rad_s: f64,
    /// Packets lost.
    pub lost: usize,
}

/// A simulated field recording: per-device streams, the truth beside them, and where the
/// standing prefix is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FieldSession {
    /// The session's name (it selects the noise stream with the seed).
    pub name: String,
    /// One stream per device, in the spec's device order.
    pub streams: Vec<DeviceStream>,
    /// The device that gives the heading.
    pub heading_device: String,
    /// The devices' Euler convention (of the `mems` noise, and for the session built from them).
    pub euler: EulerConvention,
    pub truth: FieldTruth,
    /// The standing N-pose on the true clock, `(start_s, end_s)`: the first and last truth frame
    /// of it; `None` without a prefix.
    pub standing: Option<(f64, f64)>,
    /// True time of the motion's first frame (the end of the prefix), seconds.
    pub motion_start_s: f64,
    /// What was drawn per device, in device order.
    pub errors: Vec<DeviceErrors>,
}

/// The per-session constants of `mems` (drawn first, in the order [`synthesize`] draws them) and
/// the per-device ones of `field`.
struct FieldDraws {
    heading_offset: f64,
    bias: [f64; 3],
    tilt: [f64; 2],
    devices: Vec<DeviceErrors>,
}

fn draw_constants(rng: &mut Rng, noise: NoisePreset, p: &FieldParams, n: usize) -> FieldDraws {
    let deg = std::f64::consts::PI / 180.0;
    let mems = noise != NoisePreset::Ideal;
    let (heading_offset, bias, tilt) = if mems {
        (
            rng.gauss(1.0 * deg),
            [rng.gauss(0.05), rng.gauss(0.05), rng.gauss(0.05)],
            [rng.gauss(0.5 * deg), rng.gauss(0.5 * deg)],
        )
    } else {
        (0.0, [0.0; 3], [0.0; 2])
    };
    let devices = (0..n)
        .map(|d| {
            let rate = p.rates_hz[d % p.rates_hz.len()];
            if noise != NoisePreset::Field {
                return DeviceErrors {
                    mounting: [1.0, 0.0, 0.0, 0.0],
                    mounting_rotvec: [0.0; 3],
                    clock_offset_s: 0.0,
                    phase_s: 0.0,
                    drift_rate_rad_s: 0.0,
                    lost: 0,
                };
            }
            let sd = p.mounting_sd_deg * deg;
            let r = [rng.gauss(sd), rng.gauss(sd), rng.gauss(sd)];
            let q = UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2]));
            DeviceErrors {
                mounting: quat_to_wxyz(&q),
                mounting_rotvec: r,
                clock_offset_s: (2.0 * rng.uniform() - 1.0) * p.clock_offset_max_s,
                phase_s: rng.uniform() / rate,
                // deg/min -> rad/s: x deg/min = x pi / 180 / 60 rad/s.
                drift_rate_rad_s: rng.gauss(p.drift_rate_sd_deg_per_min * deg / 60.0),
                lost: 0,
            }
        })
        .collect();
    FieldDraws {
        heading_offset,
        bias,
        tilt,
        devices,
    }
}

/// The truth timeline: `prefix` standing frames (every segment `R_z(h0)`, the root at the first
/// frame's position), then the motion. Returns the truth without acceleration errors and, per
/// device, its segment's true orientation per frame.
fn truth_timeline(
    motion: &Motion,
    joints: &[usize],
    heading_joint: usize,
    prefix: usize,
) -> (FieldTruth, Vec<Vec<[f64; 4]>>) {
    let n = motion.len();
    let ft = motion.frame_time;
    let poses: Vec<_> = (0..n).map(|f| motion.forward_kinematics(f)).collect();
    let h0 = heading_of(&poses[0].rotations[heading_joint]);
    let stand = quat_to_wxyz(&UnitQuaternion::from_axis_angle(&Vector3::z_axis(), h0));
    let root = |f: usize| {
        let r = poses[f].positions[0];
        [r.x, r.y, r.z]
    };
    let motion_t: Vec<f64> = (0..n).map(|i| i as f64 * ft).collect();
    let motion_p: Vec<[f64; 3]> = (0..n).map(root).collect();
    let accel = true_root_acceleration(&motion_t, &motion_p);
    let total = prefix + n;
    let mut truth = FieldTruth {
        t: (0..total).map(|j| j as f64 * ft).collect(),
        position: Vec::with_capacity(total),
        heading: Vec::with_capacity(total),
        acceleration: Vec::with_capacity(total),
        segment_lengths: segment_lengths_of(&motion.skeleton),
    };
    let mut tracks = vec![Vec::with_capacity(total); joints.len()];
    for j in 0..total {
        let f = j.saturating_sub(prefix);
        let standing = j < prefix;
        truth.position.push(motion_p[f]);
        truth
            .acceleration
            .push(if standing { [0.0; 3] } else { accel[f] });
        truth.heading.push(if standing {
            h0
        } else {
            heading_of(&poses[f].rotations[heading_joint])
        });
        for (track, &joint) in tracks.iter_mut().zip(joints) {
            track.push(if standing {
                stand
            } else {
                quat_to_wxyz(&poses[f].rotations[joint])
            });
        }
    }
    (truth, tracks)
}

/// What one device's sampling needs besides its own draws.
struct StreamContext<'a> {
    params: &'a FieldParams,
    noise: NoisePreset,
    euler: EulerConvention,
    frame_time: f64,
    /// Common earth-frame yaw offset of all devices (the `mems` heading offset), radians.
    yaw_offset: f64,
}

/// Samples one device's true orientation `track` (on the truth frames) at its own rate, with the
/// errors of the preset, on its own clock.
fn sample_device(
    ctx: &StreamContext,
    track: &[[f64; 4]],
    rate: f64,
    err: &mut DeviceErrors,
    rng: &mut Rng,
) -> (Vec<f64>, Vec<u64>, Vec<[f64; 4]>) {
    let deg = std::f64::consts::PI / 180.0;
    let field = ctx.noise == NoisePreset::Field;
    let mems = ctx.noise != NoisePreset::Ideal;
    let p = ctx.params;
    let period = 1.0 / rate;
    let end = (track.len() - 1) as f64 * ctx.frame_time;
    let (to_lost, to_received) = p.gilbert();
    // Start in the stationary state: lost with probability loss_rate.
    let mut lost = field && rng.uniform() < p.loss_rate;
    // Random-walk step per sample: intensity x deg/sqrt(min) over `period` seconds is
    // x sqrt(period / 60) deg.
    let walk_step = p.drift_walk_deg_per_sqrt_min * deg * (period / 60.0).sqrt();
    let mis_inv = quat_from_wxyz(err.mounting)
        .expect("a unit quaternion")
        .inverse();
    let (mut t, mut seq, mut q) = (Vec::new(), Vec::new(), Vec::new());
    let mut walk = 0.0;
    for k in 0u64.. {
        let tau = err.phase_s + k as f64 * period;
        if tau > end {
            break;
        }
        let x = tau / ctx.frame_time;
        let j = (x.floor() as usize).min(track.len() - 2);
        let truth = slerp(track[j], track[j + 1], x - j as f64);
        let yaw = if field {
            ctx.yaw_offset + err.drift_rate_rad_s * tau + walk
        } else {
            ctx.yaw_offset
        };
        let mut read = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
            * quat_from_wxyz(truth).expect("a unit quaternion")
            * mis_inv;
        if mems {
            let mut e = ctx.euler.from_quaternion(&read);
            for a in &mut e {
                *a += rng.gauss(0.5 * deg);
            }
            read = ctx.euler.to_quaternion(e);
        }
        let stamp = if field {
            let sd = p.clock_jitter_sd_s;
            tau + err.clock_offset_s + rng.gauss(sd).clamp(-3.0 * sd, 3.0 * sd)
        } else {
            tau
        };
        if field {
            walk += rng.gauss(walk_step);
        }
        if lost {
            err.lost += 1;
        } else {
            t.push(stamp);
            seq.push(k);
            q.push(quat_to_wxyz(&read));
        }
        if field {
            let u = rng.uniform();
            lost = if lost { u >= to_received } else { u < to_lost };
        }
    }
    (t, seq, q)
}

/// Simulates the devices of `spec` on `motion` as a field recording (see the module comment):
/// a standing prefix of `spec.field.standing_s`, then the motion; one stream per device at its
/// own rate, with the errors of `spec.noise` (`field`: all of them; `mems`: its orientation,
/// heading offset and accelerometer errors only; `ideal`: none). The errors are drawn from
/// `Rng::for_stream(spec.seed, name)`: the `mems` constants first, then each device's constants
/// (mounting, clock, drift), then the samples device by device.
pub fn synthesize_field(
    motion: &Motion,
    spec: &VirtualSensorSpec,
    name: &str,
) -> Result<FieldSession, SensorError> {
    let (joints, heading_idx) = resolve_devices(motion, spec)?;
    let p = &spec.field;
    p.check()?;
    let ft = motion.frame_time;
    let prefix = (p.standing_s / ft).round() as usize;
    let (mut truth, tracks) = truth_timeline(motion, &joints, joints[heading_idx], prefix);
    let mut rng = Rng::for_stream(spec.seed, name);
    let mut draws = draw_constants(&mut rng, spec.noise, p, joints.len());
    // A tilt about y carries gravity into x; a tilt about x carries it into -y (as `synthesize`).
    let leak = [
        GRAVITY * draws.tilt[1].sin(),
        -GRAVITY * draws.tilt[0].sin(),
        0.0,
    ];
    let ctx = StreamContext {
        params: p,
        noise: spec.noise,
        euler: spec.euler,
        frame_time: ft,
        yaw_offset: draws.heading_offset,
    };
    let mut streams = Vec::with_capacity(joints.len());
    for (d, track) in tracks.iter().enumerate() {
        let rate = p.rates_hz[d % p.rates_hz.len()];
        let (t, seq, q) = sample_device(&ctx, track, rate, &mut draws.devices[d], &mut rng);
        streams.push(DeviceStream {
            name: spec.devices[d].clone(),
            segment: spec.devices[d].clone(),
            rate_hz: rate,
            t,
            seq,
            q,
        });
    }
    if spec.noise != NoisePreset::Ideal {
        for a in truth.acceleration.iter_mut() {
            for k in 0..3 {
                a[k] += draws.bias[k] + leak[k] + rng.gauss(0.02);
            }
        }
    }
    Ok(FieldSession {
        name: name.to_string(),
        streams,
        heading_device: spec.heading_device.clone(),
        euler: spec.euler,
        standing: (prefix > 0).then(|| (0.0, (prefix - 1) as f64 * ft)),
        motion_start_s: prefix as f64 * ft,
        truth,
        errors: draws.devices,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::Axis;
    use crate::core::skeleton::Joint;
    use std::f64::consts::PI;

    /// A lower body with the seven device joints and toes: the pelvis at the root, each leg a
    /// chain femur -> tibia -> foot -> toes (source axes, Y up, facing +Z).
    fn legs() -> Skeleton {
        let mut joints = vec![Joint {
            name: "pelvis".into(),
            parent: None,
            offset: Vector3::zeros(),
            end_site: None,
        }];
        for (side, x) in [("l", 0.1), ("r", -0.1)] {
            let base = joints.len();
            for (k, (part, off)) in [
                ("femur", Vector3::new(x, 0.0, 0.0)),
                ("tibia", Vector3::new(0.0, -0.45, 0.0)),
                ("foot", Vector3::new(0.0, -0.42, 0.0)),
                ("toes", Vector3::new(0.0, 0.0, 0.15)),
            ]
            .into_iter()
            .enumerate()
            {
                joints.push(Joint {
                    name: format!("{side}{part}"),
                    parent: Some(if k == 0 { 0 } else { base + k - 1 }),
                    offset: off,
                    end_site: None,
                });
            }
        }
        Skeleton { joints }
    }

    /// `seconds` of a stylised walk at 30 fps: the pelvis turning about the vertical at 0.2 rad/s
    /// from a heading of 0.3 rad and moving at 1 m/s, the hips swinging +-25 degrees at 1 Hz in
    /// antiphase.
    fn walk(seconds: f64) -> Motion {
        let skeleton = legs();
        let n = (seconds * 30.0).round() as usize + 1;
        let (mut root_positions, mut rotations) = (Vec::new(), Vec::new());
        for f in 0..n {
            let t = f as f64 / 30.0;
            root_positions.push(Vector3::new(0.0, 0.9, t));
            let swing = 25f64.to_radians() * (2.0 * PI * t).sin();
            let mut r = vec![UnitQuaternion::identity(); skeleton.joints.len()];
            r[0] = Axis::Y.rotation(0.3 + 0.2 * t);
            r[1] = Axis::X.rotation(swing);
            r[5] = Axis::X.rotation(-swing);
            rotations.push(r);
        }
        Motion {
            skeleton,
            frame_time: 1.0 / 30.0,
            root_positions,
            rotations,
        }
    }

    fn spec(noise: NoisePreset, seed: u64) -> VirtualSensorSpec {
        VirtualSensorSpec {
            noise,
            seed,
            ..Default::default()
        }
    }

    fn angle(a: [f64; 4], b: [f64; 4]) -> f64 {
        quat_from_wxyz(a)
            .unwrap()
            .angle_to(&quat_from_wxyz(b).unwrap())
    }

    #[test]
    fn a_seed_and_a_name_reproduce_a_field_session_exactly() {
        let m = walk(3.0);
        let a = synthesize_field(&m, &spec(NoisePreset::Field, 7), "trial").unwrap();
        let b = synthesize_field(&m, &spec(NoisePreset::Field, 7), "trial").unwrap();
        assert_eq!(a, b);
        let other_name = synthesize_field(&m, &spec(NoisePreset::Field, 7), "other").unwrap();
        let other_seed = synthesize_field(&m, &spec(NoisePreset::Field, 8), "trial").unwrap();
        assert_ne!(a.errors, other_name.errors);
        assert_ne!(a.errors, other_seed.errors);
    }

    /// 300 sessions of 7 devices: 2,100 draws per axis. The sample sd of n normal draws has a
    /// relative standard error of 1 / sqrt(2 n) = 1.5 %, so 5 deg +- 0.4 deg is over 5 standard
    /// errors; the mean's standard error is 5 / sqrt(2100) = 0.11 deg.
    #[test]
    fn mounting_misalignments_are_n_0_5_degrees_about_each_axis() {
        let m = walk(0.5);
        let mut s = spec(NoisePreset::Field, 0);
        s.field.standing_s = 0.2;
        let mut by_axis = [Vec::new(), Vec::new(), Vec::new()];
        for i in 0..300 {
            let fs = synthesize_field(&m, &s, &format!("session {i}")).unwrap();
            for e in &fs.errors {
                // The quaternion is the rotation vector's.
                let q = quat_from_wxyz(e.mounting).unwrap();
                let r = q.scaled_axis();
                for k in 0..3 {
                    assert!((r[k] - e.mounting_rotvec[k]).abs() < 1e-12);
                    by_axis[k].push(e.mounting_rotvec[k].to_degrees());
                }
            }
        }
        for v in &by_axis {
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            assert!(mean.abs() < 0.5, "mean {mean} deg");
            assert!((sd - 5.0).abs() < 0.4, "sd {sd} deg");
        }
    }

    /// While standing every segment is `R_z(h0)`, so a device reads `R_z(a) R_z(h0) q_mis^-1`:
    /// with the mounting undone (`reading * q_mis`) it is within the orientation noise (0.5 deg
    /// per angle), the heading offset (N(0, 1 deg)) and 2 s of drift of `R_z(h0)`.
    #[test]
    fn a_standing_device_reads_its_segment_turned_by_the_mounting() {
        let m = walk(2.0);
        let fs = synthesize_field(&m, &spec(NoisePreset::Field, 3), "stand").unwrap();
        let h0 = 0.3;
        assert!((fs.truth.heading[0] - h0).abs() < 1e-12);
        let stand = quat_to_wxyz(&Axis::Z.rotation(h0));
        let (_, end) = fs.standing.unwrap();
        for (s, e) in fs.streams.iter().zip(&fs.errors) {
            let mis = quat_from_wxyz(e.mounting).unwrap();
            for (t, q) in s.t.iter().zip(&s.q) {
                if *t > end - 0.05 {
                    break;
                }
                let undone = quat_to_wxyz(&(quat_from_wxyz(*q).unwrap() * mis));
                assert!(
                    angle(undone, stand) < 5f64.to_radians(),
                    "{} at {t}",
                    s.name
                );
            }
        }
    }

    /// The prefix is the zero pose at the first frame's heading, exactly, under `ideal`; the
    /// motion follows it, the root held at its first position meanwhile.
    #[test]
    fn the_standing_prefix_is_the_zero_pose_at_the_first_heading() {
        let m = walk(1.0);
        let fs = synthesize_field(&m, &spec(NoisePreset::Ideal, 0), "ideal").unwrap();
        assert_eq!(fs.standing, Some((0.0, 59.0 / 30.0)));
        assert!((fs.motion_start_s - 2.0).abs() < 1e-12);
        assert_eq!(fs.truth.t.len(), 60 + 31);
        let stand = quat_to_wxyz(&Axis::Z.rotation(0.3));
        for s in &fs.streams {
            for (t, q) in s.t.iter().zip(&s.q) {
                if *t <= 59.0 / 30.0 {
                    assert!(angle(*q, stand) < 1e-9, "{} at {t}", s.name);
                }
            }
        }
        for j in 0..60 {
            assert_eq!(fs.truth.position[j], fs.truth.position[60]);
            assert_eq!(fs.truth.acceleration[j], [0.0; 3]);
        }
        // After the prefix the pelvis device reads the motion: 0.3 + 0.2 t of heading.
        let pelvis = &fs.streams[0];
        let k = pelvis.t.iter().position(|&t| t >= 2.5).unwrap();
        let want = 0.3 + 0.2 * (pelvis.t[k] - 2.0);
        let got = heading_of(&quat_from_wxyz(pelvis.q[k]).unwrap());
        assert!((got - want).abs() < 1e-9, "{got} {want}");
    }

    /// 300 s of 7 devices (about 162,000 packets). With the Gilbert chain's correlation
    /// rho = 1 - 0.0068 - 1/3 = 0.66 the loss fraction's standard error is
    /// sqrt(0.02 0.98 (1 + rho) / (1 - rho) / 162000) = 0.08 %, so 2 +- 0.3 % is about 4 of
    /// them; bursts are geometric with mean 3 (sd 2.45), about 1,080 of them, so 3 +- 0.4 is
    /// over 5 standard errors; a third of the bursts are single packets.
    #[test]
    fn packets_are_lost_at_2_percent_in_bursts_of_3() {
        let m = walk(300.0);
        let mut s = spec(NoisePreset::Field, 11);
        s.field.standing_s = 0.0;
        let fs = synthesize_field(&m, &s, "long").unwrap();
        let (mut sent, mut lost, mut bursts, mut singles) = (0u64, 0u64, 0u64, 0u64);
        for (st, e) in fs.streams.iter().zip(&fs.errors) {
            // Packets sent: every sample time up to the end, received or not.
            let last = ((300.0 - e.phase_s) * st.rate_hz).floor() as u64;
            sent += last + 1;
            let mut prev: Option<u64> = None;
            let mut lost_here = st.seq[0];
            for &k in &st.seq {
                if let Some(p) = prev
                    && k > p + 1
                {
                    let run = k - p - 1;
                    lost_here += run;
                    bursts += 1;
                    singles += u64::from(run == 1);
                }
                prev = Some(k);
            }
            lost_here += last - prev.unwrap();
            assert_eq!(lost_here as usize, e.lost, "{}", st.name);
            lost += lost_here;
        }
        let rate = lost as f64 / sent as f64;
        let mean_burst = lost as f64 / bursts as f64;
        eprintln!("lost {lost} of {sent} ({rate:.4}) in {bursts} bursts, {singles} single");
        assert!((rate - 0.02).abs() < 0.003, "loss {rate}");
        assert!((mean_burst - 3.0).abs() < 0.4, "mean burst {mean_burst}");
        let single = singles as f64 / bursts as f64;
        assert!(
            (single - 1.0 / 3.0).abs() < 0.06,
            "single-packet bursts {single}"
        );
    }

    /// Offsets are uniform in [-20, 20] ms: over 100 sessions of 7 devices they stay inside and
    /// reach beyond +-15 ms; every stamp is its sample's true time plus the offset plus at most
    /// 3 ms (3 sd) of jitter.
    #[test]
    fn clock_offsets_stay_within_20_ms_and_jitter_within_3_sd() {
        let m = walk(1.0);
        let mut s = spec(NoisePreset::Field, 5);
        s.field.standing_s = 0.5;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in 0..100 {
            let fs = synthesize_field(&m, &s, &format!("clock {i}")).unwrap();
            for (st, e) in fs.streams.iter().zip(&fs.errors) {
                assert!(e.clock_offset_s.abs() <= 0.020);
                lo = lo.min(e.clock_offset_s);
                hi = hi.max(e.clock_offset_s);
                for (&t, &k) in st.t.iter().zip(&st.seq) {
                    let tau = e.phase_s + k as f64 / st.rate_hz;
                    assert!((t - tau - e.clock_offset_s).abs() <= 0.003 + 1e-12);
                }
                assert!(st.t.windows(2).all(|w| w[1] > w[0]));
            }
        }
        assert!(lo < -0.015 && hi > 0.015, "offsets {lo} .. {hi}");
    }

    /// Default rates alternate 60 and 100 Hz in device order; a configured list is cycled.
    #[test]
    fn devices_sample_at_their_configured_rates() {
        let m = walk(10.0);
        let fs = synthesize_field(&m, &spec(NoisePreset::Field, 2), "rates").unwrap();
        for (d, st) in fs.streams.iter().enumerate() {
            let want = if d % 2 == 0 { 60.0 } else { 100.0 };
            assert_eq!(st.rate_hz, want, "{}", st.name);
            let dt = super::super::sync::median_interval(&st.t).unwrap();
            assert!((dt * want - 1.0).abs() < 0.05, "{}: {dt}", st.name);
            // 12 s of samples, 2 % lost.
            let n = st.t.len() as f64;
            assert!((n / (12.0 * want) - 0.98).abs() < 0.03, "{}: {n}", st.name);
        }
        let mut s = spec(NoisePreset::Ideal, 0);
        s.field.rates_hz = vec![50.0];
        let fs = synthesize_field(&m, &s, "rates").unwrap();
        for st in &fs.streams {
            assert_eq!(st.rate_hz, 50.0);
            // Ideal: no loss, no jitter, exactly every 20 ms from 0 to 12 s.
            assert_eq!(st.t.len(), 601);
            assert!((st.t[600] - 12.0).abs() < 1e-9);
        }
    }

    /// Drift rates are N(0, 0.5 deg/min) per device: over 200 sessions of 7 devices the sample
    /// sd is within 10 % (over 5 standard errors of 1 / sqrt(2 * 1400) = 1.9 %).
    #[test]
    fn heading_drift_rates_are_half_a_degree_per_minute() {
        let m = walk(0.5);
        let mut s = spec(NoisePreset::Field, 9);
        s.field.standing_s = 0.1;
        let mut v = Vec::new();
        for i in 0..200 {
            let fs = synthesize_field(&m, &s, &format!("drift {i}")).unwrap();
            v.extend(
                fs.errors
                    .iter()
                    .map(|e| e.drift_rate_rad_s.to_degrees() * 60.0),
            );
        }
        let sd = (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        assert!((sd - 0.5).abs() < 0.05, "sd {sd} deg/min");
    }

    #[test]
    fn the_field_preset_is_refused_where_one_session_is_asked_for() {
        let m = walk(1.0);
        let e = synthesize(&m, &spec(NoisePreset::Field, 0), "x").unwrap_err();
        assert_eq!(e, SensorError::StreamsOnly);
        assert_eq!(e.field(), Some("noise"));
        assert_eq!("field".parse::<NoisePreset>(), Ok(NoisePreset::Field));
        assert_eq!(NoisePreset::Field.to_string(), "field");
    }

    #[test]
    fn bad_field_parameters_are_named() {
        let m = walk(1.0);
        for (edit, field) in [
            (
                (|p: &mut FieldParams| p.rates_hz = vec![]) as fn(&mut FieldParams),
                "field.rates_hz",
            ),
            (|p| p.rates_hz = vec![60.0, f64::NAN], "field.rates_hz"),
            (|p| p.loss_rate = 0.5, "field.loss_rate"),
            (|p| p.loss_mean_burst = 0.5, "field.loss_mean_burst"),
            (|p| p.standing_s = -1.0, "field.standing_s"),
            (|p| p.clock_jitter_sd_s = 0.002, "field.clock_jitter_sd_s"),
        ] {
            let mut s = spec(NoisePreset::Field, 0);
            edit(&mut s.field);
            let e = synthesize_field(&m, &s, "x").unwrap_err();
            assert_eq!(e.field(), Some(field), "{e}");
        }
    }
}
