//! Capture sessions: a subject's synchronised recording of body-worn devices and, where known, the
//! optical position. This is the value every importer produces and every consumer (training,
//! tracking, evaluation, the service) reads.
//!
//! A session is plain data; [`CaptureSession::validate`] checks it and names the frame and field of
//! the first problem. Nothing here does I/O.

use super::math::{EulerConvention, heading_of, quat_from_wxyz};
use nalgebra::UnitQuaternion;
use serde::{Deserialize, Serialize};

/// The version of the session's JSON form written by this build.
pub const SESSION_FORMAT_VERSION: u32 = 1;

/// A quaternion whose norm is further than this from 1 is rejected, not silently normalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Largest magnitude of a frame time, seconds (about 31,700 years). Times are relative to the
/// recording (or Unix seconds); the bound keeps every difference and sum of times finite.
pub const MAX_ABS_TIME_S: f64 = 1e12;

/// Shortest interval between two frames, seconds (a 1 GHz sample rate; IMUs run at a few kHz at
/// most). Velocities and posture differences are divided by intervals: with this bound and the
/// others they stay below about 2e15 and their squares (PCA) finite, whereas times one unit in
/// the last place apart would overflow them.
pub const MIN_INTERVAL_S: f64 = 1e-9;

/// Largest magnitude of a position coordinate, metres (1000 km from the origin).
pub const MAX_ABS_POSITION_M: f64 = 1e6;

/// Largest magnitude of an acceleration component, m/s^2 (about 1000 g; body-worn IMUs saturate
/// at 16 to 200 g).
pub const MAX_ABS_ACCELERATION: f64 = 1e4;

/// Largest magnitude of an angle (heading, Euler angle, initial heading), radians: unwrapped
/// headings of long recordings are allowed (160,000 turns), while differences stay finite.
pub const MAX_ABS_ANGLE_RAD: f64 = 1e6;

/// Longest segment length, metres (no body segment is near it; it keeps the kinematic encoding's
/// sums finite).
pub const MAX_SEGMENT_LENGTH_M: f64 = 100.0;

/// The fewest frames a session must have to be trained on: with fewer there are too few posture
/// differences for PCA of a 21-dimensional posture vector to mean anything.
pub const MIN_TRAINING_FRAMES: usize = 10;

/// A body-worn orientation device.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Device {
    /// Unique name within the session, e.g. `"lfemur"`.
    pub name: String,
    /// The body segment it is strapped to, e.g. `"lfemur"` (thigh). The kinematic encoding finds
    /// the devices it needs by segment.
    pub segment: String,
    /// The convention of its Euler angles (for Euler orientations, and for the `euler` features).
    #[serde(default)]
    pub euler: EulerConvention,
}

impl Device {
    /// A device named after the segment it is strapped to.
    pub fn on_segment(segment: &str, euler: EulerConvention) -> Device {
        Device {
            name: segment.to_string(),
            segment: segment.to_string(),
            euler,
        }
    }
}

/// One device orientation: the rotation from the device frame to the world frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Orientation {
    /// Unit quaternion `[w, x, y, z]`.
    Quat([f64; 4]),
    /// Euler angles in radians, in the device's declared convention.
    Euler([f64; 3]),
}

impl Orientation {
    /// The rotation, normalised. `None` for a non-finite or zero quaternion.
    pub fn to_quaternion(&self, conv: &EulerConvention) -> Option<UnitQuaternion<f64>> {
        match self {
            Orientation::Quat(q) => quat_from_wxyz(*q),
            Orientation::Euler(e) => {
                if e.iter().all(|x| x.is_finite()) {
                    Some(conv.to_quaternion(*e))
                } else {
                    None
                }
            }
        }
    }

    /// The heading (yaw of the forward axis, see [`heading_of`]) of this orientation; `None` when
    /// it is not a valid rotation.
    pub fn yaw(&self, conv: &EulerConvention) -> Option<f64> {
        self.to_quaternion(conv).map(|q| heading_of(&q))
    }

    /// The Euler angles in `conv` (converted from a quaternion if need be).
    pub fn to_euler(&self, conv: &EulerConvention) -> [f64; 3] {
        match self {
            Orientation::Euler(e) => *e,
            Orientation::Quat(q) => match quat_from_wxyz(*q) {
                Some(u) => conv.from_quaternion(&u),
                None => [f64::NAN; 3],
            },
        }
    }
}

/// The frame the root acceleration of a session is expressed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AccelerationFrame {
    /// World frame, gravity already removed, m/s^2.
    #[default]
    World,
    /// A raw accelerometer of the heading device: specific force in its own frame, m/s^2 (reads
    /// about `+9.81` on its up axis at rest). The baseline rotates it by the device orientation and
    /// removes gravity.
    Sensor,
}

/// Segment lengths of the lower body in metres, for the `kinematic` feature encoding.
///
/// The rest geometry they describe: both hip joints at the pelvis origin, `hip_width` apart along
/// the lateral (`y`) axis; thigh and shank hanging straight down (`-z`); the foot from ankle to toe
/// joint pointing forward (`+x`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentLengths {
    /// Distance between the two hip joints.
    pub hip_width: f64,
    /// Hip to knee.
    pub thigh: f64,
    /// Knee to ankle.
    pub shank: f64,
    /// Ankle to toe joint (ball of the foot).
    pub foot: f64,
}

impl SegmentLengths {
    /// Checks that every length is finite, positive and at most [`MAX_SEGMENT_LENGTH_M`]; names
    /// the first bad field.
    pub fn validate(&self) -> Result<(), SessionError> {
        for (name, v) in [
            ("hip_width", self.hip_width),
            ("thigh", self.thigh),
            ("shank", self.shank),
            ("foot", self.foot),
        ] {
            if !v.is_finite() || v <= 0.0 || v > MAX_SEGMENT_LENGTH_M {
                return Err(SessionError::Field {
                    field: format!("segment_lengths.{name}"),
                    message: format!(
                        "must be a positive length in metres, at most {MAX_SEGMENT_LENGTH_M}, got {v}"
                    ),
                });
            }
        }
        Ok(())
    }
}

/// One synchronised sample.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Time in seconds; strictly increasing within a session.
    pub t: f64,
    /// Optical (ground-truth) position of the root in metres, world frame, where known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<[f64; 3]>,
    /// One orientation per device, in the order of [`CaptureSession::devices`].
    pub orientations: Vec<Orientation>,
    /// Heading in radians from the heading device (magnetometer), if given separately. Without it the
    /// heading is the yaw of the heading device's orientation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<f64>,
    /// Root linear acceleration (for the double-integration baseline), in
    /// [`CaptureSession::acceleration_frame`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acceleration: Option<[f64; 3]>,
}

/// A subject's synchronised recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CaptureSession {
    /// Version of this form; [`SESSION_FORMAT_VERSION`] when written by this build.
    pub format_version: u32,
    /// A label, e.g. the trial name.
    #[serde(default)]
    pub name: String,
    /// The devices, in the order of each frame's orientations.
    pub devices: Vec<Device>,
    /// Name of the device that gives the heading (the waist unit).
    pub heading_device: String,
    /// Frame of the root acceleration, when frames carry one.
    #[serde(default)]
    pub acceleration_frame: AccelerationFrame,
    /// The subject's segment lengths, if known (needed by the `kinematic` encoding).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment_lengths: Option<SegmentLengths>,
    /// The true heading at the first frame, radians, where the optical source knows it. Evaluation
    /// starts the tracker from it, as the paper assumes a known initial orientation (like the
    /// baseline's known initial velocity); without it the first sample's heading is used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_heading: Option<f64>,
    /// The samples, in time order.
    pub frames: Vec<Frame>,
}

/// What is wrong with a session. Every variant names the field, and frame errors the frame index.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SessionError {
    /// A session-level field is wrong.
    #[error("{field}: {message}")]
    Field { field: String, message: String },
    /// A frame's field is wrong.
    #[error("frame {index}: {field}: {message}")]
    Frame {
        index: usize,
        field: String,
        message: String,
    },
    /// The session has too few frames for the use asked of it.
    #[error("frames: {message}")]
    TooShort { message: String },
}

impl SessionError {
    /// The name of the offending field (`"frames[12].t"` style for frames).
    pub fn field(&self) -> String {
        match self {
            SessionError::Field { field, .. } => field.clone(),
            SessionError::Frame { index, field, .. } => format!("frames[{index}].{field}"),
            SessionError::TooShort { .. } => "frames".to_string(),
        }
    }

    /// The frame index, for frame errors.
    pub fn frame_index(&self) -> Option<usize> {
        match self {
            SessionError::Frame { index, .. } => Some(*index),
            _ => None,
        }
    }

    fn frame(index: usize, field: impl Into<String>, message: impl Into<String>) -> Self {
        SessionError::Frame {
            index,
            field: field.into(),
            message: message.into(),
        }
    }
}

fn check_finite(index: usize, field: &str, values: &[f64]) -> Result<(), SessionError> {
    for (k, v) in values.iter().enumerate() {
        if !v.is_finite() {
            let f = if values.len() > 1 {
                format!("{field}[{k}]")
            } else {
                field.to_string()
            };
            return Err(SessionError::frame(
                index,
                f,
                format!("must be a finite number, got {v}"),
            ));
        }
    }
    Ok(())
}

/// [`check_finite`], and every magnitude at most `bound` (in `unit`).
fn check_bounded(
    index: usize,
    field: &str,
    values: &[f64],
    bound: f64,
    unit: &str,
) -> Result<(), SessionError> {
    check_finite(index, field, values)?;
    for (k, v) in values.iter().enumerate() {
        if v.abs() > bound {
            let f = if values.len() > 1 {
                format!("{field}[{k}]")
            } else {
                field.to_string()
            };
            return Err(SessionError::frame(
                index,
                f,
                format!("magnitude must be at most {bound:e} {unit}, got {v}"),
            ));
        }
    }
    Ok(())
}

impl CaptureSession {
    /// Index of the heading device, if the name is one of the devices.
    pub fn heading_device_index(&self) -> Option<usize> {
        self.devices
            .iter()
            .position(|d| d.name == self.heading_device)
    }

    /// Index of the device on `segment`, if any.
    pub fn device_on_segment(&self, segment: &str) -> Option<usize> {
        self.devices.iter().position(|d| d.segment == segment)
    }

    /// Duration from the first to the last frame in seconds (0 for fewer than two frames).
    pub fn duration(&self) -> f64 {
        match (self.frames.first(), self.frames.last()) {
            (Some(a), Some(b)) => b.t - a.t,
            _ => 0.0,
        }
    }

    /// True when every frame has an optical position.
    pub fn has_ground_truth(&self) -> bool {
        !self.frames.is_empty() && self.frames.iter().all(|f| f.position.is_some())
    }

    /// True when every frame has a root acceleration.
    pub fn has_acceleration(&self) -> bool {
        !self.frames.is_empty() && self.frames.iter().all(|f| f.acceleration.is_some())
    }

    /// Horizontal distance travelled by the ground truth, in metres (0 without ground truth).
    pub fn distance_travelled(&self) -> f64 {
        self.frames
            .windows(2)
            .filter_map(|w| match (w[0].position, w[1].position) {
                (Some(a), Some(b)) => Some(((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt()),
                _ => None,
            })
            .sum()
    }

    /// The heading of frame `i`: its explicit heading, else the yaw of the heading device.
    /// Assumes a validated session.
    pub fn heading(&self, i: usize) -> f64 {
        let f = &self.frames[i];
        let d = self.heading_device_index().unwrap_or(0);
        f.heading
            .or_else(|| f.orientations[d].yaw(&self.devices[d].euler))
            .unwrap_or(f64::NAN)
    }

    /// Checks the whole session and reports the first problem, naming the field and, for frames,
    /// the index: device names unique and non-empty, the heading device one of them, at least two
    /// frames, times finite and strictly increasing, one orientation per device, every number
    /// finite, quaternions within [`QUATERNION_NORM_TOLERANCE`] of unit length, and headings and
    /// positions either on every frame or on none.
    ///
    /// Numbers must also be physically sane, so that no arithmetic on them overflows: times at
    /// most [`MAX_ABS_TIME_S`] in magnitude and at least [`MIN_INTERVAL_S`] apart, positions at
    /// most [`MAX_ABS_POSITION_M`], accelerations [`MAX_ABS_ACCELERATION`], headings, Euler
    /// angles and the initial heading [`MAX_ABS_ANGLE_RAD`], segment lengths
    /// [`MAX_SEGMENT_LENGTH_M`]; and the duration and distance travelled must come out finite.
    pub fn validate(&self) -> Result<(), SessionError> {
        if self.format_version != SESSION_FORMAT_VERSION {
            return Err(SessionError::Field {
                field: "format_version".into(),
                message: format!(
                    "unsupported version {}, this build reads {SESSION_FORMAT_VERSION}",
                    self.format_version
                ),
            });
        }
        if self.devices.is_empty() {
            return Err(SessionError::Field {
                field: "devices".into(),
                message: "at least one device is needed".into(),
            });
        }
        // A set, not a scan of the earlier names: thousands of devices must not take quadratic time.
        let mut names = std::collections::HashSet::with_capacity(self.devices.len());
        for (i, d) in self.devices.iter().enumerate() {
            if d.name.trim().is_empty() {
                return Err(SessionError::Field {
                    field: format!("devices[{i}].name"),
                    message: "must not be empty".into(),
                });
            }
            if !names.insert(d.name.as_str()) {
                return Err(SessionError::Field {
                    field: format!("devices[{i}].name"),
                    message: format!("duplicate device name {:?}", d.name),
                });
            }
        }
        if self.heading_device_index().is_none() {
            return Err(SessionError::Field {
                field: "heading_device".into(),
                message: format!("{:?} is not one of the devices", self.heading_device),
            });
        }
        if let Some(s) = &self.segment_lengths {
            s.validate()?;
        }
        if let Some(h) = self.initial_heading
            && !(h.is_finite() && h.abs() <= MAX_ABS_ANGLE_RAD)
        {
            return Err(SessionError::Field {
                field: "initial_heading".into(),
                message: format!(
                    "must be a finite number of radians, magnitude at most {MAX_ABS_ANGLE_RAD:e}, got {h}"
                ),
            });
        }
        if self.frames.len() < 2 {
            return Err(SessionError::TooShort {
                message: format!(
                    "a session needs at least 2 frames, got {}",
                    self.frames.len()
                ),
            });
        }
        let n_dev = self.devices.len();
        let first = &self.frames[0];
        for (index, f) in self.frames.iter().enumerate() {
            check_bounded(index, "t", &[f.t], MAX_ABS_TIME_S, "s")?;
            if index > 0 && f.t <= self.frames[index - 1].t {
                return Err(SessionError::frame(
                    index,
                    "t",
                    format!(
                        "times must increase: {} follows {}",
                        f.t,
                        self.frames[index - 1].t
                    ),
                ));
            }
            if index > 0 && f.t - self.frames[index - 1].t < MIN_INTERVAL_S {
                return Err(SessionError::frame(
                    index,
                    "t",
                    format!(
                        "frames must be at least {MIN_INTERVAL_S:e} s apart: {} follows {}",
                        f.t,
                        self.frames[index - 1].t
                    ),
                ));
            }
            if f.orientations.len() != n_dev {
                return Err(SessionError::frame(
                    index,
                    "orientations",
                    format!(
                        "expected one orientation per device ({n_dev}), got {}",
                        f.orientations.len()
                    ),
                ));
            }
            for (k, o) in f.orientations.iter().enumerate() {
                let field = format!("orientations[{k}]");
                match o {
                    Orientation::Quat(q) => {
                        check_finite(index, &field, q)?;
                        let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                        if (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                            return Err(SessionError::frame(
                                index,
                                field,
                                format!(
                                    "quaternion of device {:?} has norm {n}, not 1 (tolerance {QUATERNION_NORM_TOLERANCE})",
                                    self.devices[k].name
                                ),
                            ));
                        }
                    }
                    Orientation::Euler(e) => {
                        check_bounded(index, &field, e, MAX_ABS_ANGLE_RAD, "rad")?
                    }
                }
            }
            if let Some(p) = &f.position {
                check_bounded(index, "position", p, MAX_ABS_POSITION_M, "m")?;
            }
            if let Some(h) = f.heading {
                check_bounded(index, "heading", &[h], MAX_ABS_ANGLE_RAD, "rad")?;
            }
            if let Some(a) = &f.acceleration {
                check_bounded(index, "acceleration", a, MAX_ABS_ACCELERATION, "m/s^2")?;
            }
            for (field, here, there) in [
                ("position", f.position.is_some(), first.position.is_some()),
                ("heading", f.heading.is_some(), first.heading.is_some()),
                (
                    "acceleration",
                    f.acceleration.is_some(),
                    first.acceleration.is_some(),
                ),
            ] {
                if here != there {
                    return Err(SessionError::frame(
                        index,
                        field,
                        if there {
                            "missing here but present on frame 0: give it on every frame or none"
                        } else {
                            "present here but missing on frame 0: give it on every frame or none"
                        },
                    ));
                }
            }
        }
        // Finite by the bounds above; checked so that no stored summary can be null.
        for (what, v) in [
            ("duration", self.duration()),
            ("distance travelled", self.distance_travelled()),
        ] {
            if !v.is_finite() {
                return Err(SessionError::Field {
                    field: "frames".into(),
                    message: format!("the {what} is not finite ({v})"),
                });
            }
        }
        Ok(())
    }

    /// [`CaptureSession::validate`], then the extra demands of training: ground truth on every frame
    /// and at least [`MIN_TRAINING_FRAMES`] frames.
    pub fn validate_for_training(&self) -> Result<(), SessionError> {
        self.validate()?;
        if self.frames.len() < MIN_TRAINING_FRAMES {
            return Err(SessionError::TooShort {
                message: format!(
                    "too short to train on: {} frames, at least {MIN_TRAINING_FRAMES} are needed",
                    self.frames.len()
                ),
            });
        }
        if !self.has_ground_truth() {
            return Err(SessionError::frame(
                0,
                "position",
                "training needs the optical position on every frame",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small valid session: two devices, five frames at 10 Hz walking along x.
    pub(crate) fn tiny_session(frames: usize) -> CaptureSession {
        CaptureSession {
            format_version: SESSION_FORMAT_VERSION,
            name: "tiny".into(),
            devices: vec![
                Device {
                    name: "pelvis".into(),
                    segment: "pelvis".into(),
                    euler: EulerConvention::ZYX,
                },
                Device {
                    name: "lfemur".into(),
                    segment: "lfemur".into(),
                    euler: EulerConvention::ZYX,
                },
            ],
            heading_device: "pelvis".into(),
            acceleration_frame: AccelerationFrame::World,
            segment_lengths: None,
            initial_heading: None,
            frames: (0..frames)
                .map(|i| Frame {
                    t: i as f64 * 0.1,
                    position: Some([i as f64 * 0.1, 0.0, 1.0]),
                    orientations: vec![
                        Orientation::Quat([1.0, 0.0, 0.0, 0.0]),
                        Orientation::Euler([0.0, 0.1 * i as f64, 0.0]),
                    ],
                    heading: None,
                    acceleration: None,
                })
                .collect(),
        }
    }

    #[test]
    fn a_good_session_validates() {
        let s = tiny_session(12);
        s.validate_for_training().unwrap();
        assert!((s.duration() - 1.1).abs() < 1e-12);
        assert!((s.distance_travelled() - 1.1).abs() < 1e-12);
        assert!(s.heading(3).abs() < 1e-15);
    }

    #[test]
    fn times_that_do_not_increase_name_the_frame() {
        let mut s = tiny_session(5);
        s.frames[3].t = s.frames[2].t;
        let e = s.validate().unwrap_err();
        assert_eq!(e.frame_index(), Some(3));
        assert_eq!(e.field(), "frames[3].t");
    }

    #[test]
    fn nan_and_infinity_name_frame_and_field() {
        let mut s = tiny_session(5);
        s.frames[2].position = Some([0.0, f64::NAN, 0.0]);
        let e = s.validate().unwrap_err();
        assert_eq!(e.field(), "frames[2].position[1]");
        let mut s = tiny_session(5);
        s.frames[4].orientations[1] = Orientation::Euler([0.0, f64::INFINITY, 0.0]);
        assert_eq!(
            s.validate().unwrap_err().field(),
            "frames[4].orientations[1][1]"
        );
    }

    #[test]
    fn wrong_device_count_and_bad_quaternions_are_rejected() {
        let mut s = tiny_session(5);
        s.frames[1].orientations.pop();
        let e = s.validate().unwrap_err();
        assert_eq!(e.field(), "frames[1].orientations");
        assert!(
            e.to_string()
                .contains("expected one orientation per device (2), got 1")
        );
        let mut s = tiny_session(5);
        s.frames[2].orientations[0] = Orientation::Quat([0.9, 0.0, 0.0, 0.0]);
        let e = s.validate().unwrap_err();
        assert_eq!(e.field(), "frames[2].orientations[0]");
        assert!(e.to_string().contains("norm 0.9"));
        // Slightly off unit length is fine.
        s.frames[2].orientations[0] = Orientation::Quat([1.0005, 0.0, 0.0, 0.0]);
        s.validate().unwrap();
    }

    #[test]
    fn short_sessions_cannot_be_trained_on() {
        let s = tiny_session(4);
        s.validate().unwrap();
        assert!(matches!(
            s.validate_for_training(),
            Err(SessionError::TooShort { .. })
        ));
        assert!(tiny_session(1).validate().is_err());
    }

    #[test]
    fn session_level_fields_are_checked() {
        let mut s = tiny_session(5);
        s.heading_device = "nope".into();
        assert_eq!(s.validate().unwrap_err().field(), "heading_device");
        let mut s = tiny_session(5);
        s.devices[1].name = "pelvis".into();
        assert_eq!(s.validate().unwrap_err().field(), "devices[1].name");
        let mut s = tiny_session(5);
        s.frames[3].position = None;
        assert_eq!(s.validate().unwrap_err().field(), "frames[3].position");
    }
}
