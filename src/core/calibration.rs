//! Sensor-to-segment calibration: from a standing (N-pose) interval and a short walk, each
//! device's mounting rotation and the subject's heading, so that calibrated orientations are the
//! segments' orientations in the model's convention; and the checks that refuse or flag a
//! calibration that cannot be right.
//!
//! The convention (see [`super::skeleton`]): a segment's orientation is the rotation from the
//! skeleton's all-zero pose, which for the lower body is standing upright with the legs straight
//! down and the feet forward. So while the subject stands, every calibrated segment reads
//! `R_z(h)`, `h` the subject's heading in the earth frame. With `q_s` a device's reading (sensor
//! frame to earth) and `q̄_s` its mean over the standing interval, the mounting is
//!
//! ```text
//!     q_m = q̄_s⁻¹ · R_z(h),        calibrated  q_g(t) = q_s(t) · q_m
//! ```
//!
//! so that `q_g = R_z(h)` while standing and the device's motion after it is the segment's.
//!
//! The standing interval fixes tilt and the devices' yaw relative to one another; it cannot say
//! where the subject faced. That comes from the walk after it, in this order of preference:
//! - the optical root's horizontal displacement over the first seconds of walking (a calibration
//!   session with positions);
//! - the knees' flexion axis: the relative rotation `q_g,tibia · q_g,femur⁻¹` in the earth frame
//!   does not depend on `h` (the `R_z(h)` of the two mountings cancel), and knee flexion is a
//!   positive rotation about the subject's left axis (`R_y(θ)` carries the shank's `-z` to
//!   `(-sin θ, 0, -cos θ)`: the foot goes back), so the mean rotation vector over the walk
//!   points left, and forward is 90° clockwise of it;
//! - without a walk (or without a knee pair), the heading device's own forward axis, flagged.
//!
//! The checks (each a [`Finding`] naming the devices and the reason):
//! - the standing interval must be still (every device turning slower than
//!   [`CalibrationOptions::still_rad_s`]);
//! - a leg device that barely turns during the walk is not on a swinging segment (refused);
//! - a thigh or shank that never comes within [`CalibrationOptions::vertical_deg`] of its standing
//!   attitude while walking was not vertical while "standing" (flagged): a walking thigh swings
//!   through vertical (flexion about -10° to +25°), a shank likewise;
//! - left and right swapped (refused): a knee that bends backwards (the femur of one side paired
//!   with the tibia of the other), or the pelvis turning the wrong way with the legs: in walking
//!   the pelvis rotates forward on the side of the swinging leg (about ±4°), so its yaw falls as
//!   the left hip flexes ahead of the right; a negative correlation of the pelvis yaw with
//!   left-minus-right hip flexion is a normal gait, a clearly positive one a swap.

use super::math::{heading_of, quat_from_wxyz, quat_to_wxyz, wrap_angle};
use super::session::{CaptureSession, Orientation};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The version of a calibration's JSON form written by this build.
pub const CALIBRATION_FORMAT_VERSION: u32 = 1;

/// A time interval of a session, seconds on its frame times ([`super::session::Frame::t`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub start_s: f64,
    pub end_s: f64,
}

impl Interval {
    fn contains(&self, t: f64) -> bool {
        t >= self.start_s && t <= self.end_s
    }
    fn duration(&self) -> f64 {
        self.end_s - self.start_s
    }
}

/// How to calibrate. Intervals not given are found in the session.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationOptions {
    /// The standing interval; default the first still stretch of at least `min_standing_s`.
    pub standing: Option<Interval>,
    /// The walk; default from the first leg motion after the standing interval, up to
    /// `max_walk_s`, until the subject stands still again.
    pub walk: Option<Interval>,
    /// Shortest standing interval found automatically, seconds.
    pub min_standing_s: f64,
    /// Fastest rotation of any device counted as still, rad/s (over 0.2 s chords, see
    /// `still_frames`). 0.3 rad/s (17°/s): quiet standing sways by a few degrees per second and
    /// MEMS noise adds about 0.1 rad/s; the slowest walking thigh turns at over 1 rad/s.
    pub still_rad_s: f64,
    /// Longest walk used, seconds (the heading wants its straight start; turns come later).
    pub max_walk_s: f64,
    /// Shortest walk to judge by, seconds (two gait cycles of about 1.1 s).
    pub min_walk_s: f64,
    /// A leg device tilting less than this from vertical during the walk is not moving, degrees.
    /// A walking thigh swings to about 25° of flexion, a shank to 40°, a foot pitches 20-60°.
    pub moving_deg: f64,
    /// A thigh or shank not coming this close to its standing attitude while walking was not
    /// vertical while standing, degrees.
    pub vertical_deg: f64,
    /// The optical root's horizontal travel needed to take the heading from it, metres.
    pub min_optical_travel_m: f64,
}

impl Default for CalibrationOptions {
    fn default() -> CalibrationOptions {
        CalibrationOptions {
            standing: None,
            walk: None,
            min_standing_s: 1.0,
            still_rad_s: 0.3,
            max_walk_s: 10.0,
            min_walk_s: 2.0,
            moving_deg: 8.0,
            vertical_deg: 20.0,
            min_optical_travel_m: 0.5,
        }
    }
}

/// Where the subject's heading came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadingSource {
    /// The optical root's displacement over the start of the walk.
    Optical,
    /// The knees' flexion axis during the walk.
    Knees,
    /// The heading device's own forward axis (no walk, or no knee pair): an assumption.
    Assumed,
    /// Given by the caller.
    Given,
}

/// How bad a finding is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Worth a look; the calibration may be used.
    Warning,
    /// The calibration is wrong and must not be used.
    Error,
}

/// What a check found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FindingKind {
    /// The standing interval is not still.
    NotStill,
    /// No walk to take the heading from or to check by.
    NoWalk,
    /// The heading is an assumption.
    HeadingAssumed,
    /// A segment was far from vertical while standing.
    SegmentNotVertical,
    /// A device hardly moved while its segment should have.
    DeviceNotMoving,
    /// Left and right look swapped.
    LeftRightSwap,
}

/// One check's result, with the devices concerned and the reason in words.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Finding {
    pub kind: FindingKind,
    pub severity: Severity,
    pub devices: Vec<String>,
    pub message: String,
}

/// One device's mounting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeviceMount {
    /// The device's name in the session.
    pub device: String,
    /// Its segment.
    pub segment: String,
    /// The mounting `q_m`, `[w, x, y, z]`: calibrated orientation = reading · `q_m`.
    pub mount: [f64; 4],
    /// Largest angle of the device from its mean while standing, degrees.
    pub standing_spread_deg: f64,
    /// Largest tilt of the calibrated segment from vertical during the walk, degrees (none
    /// without a walk): turning does not count, swinging does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walk_tilt_deg: Option<f64>,
}

/// A subject's calibration: what [`calibrate`] found, stored and applied as it is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// [`CALIBRATION_FORMAT_VERSION`] when written by this build.
    pub format_version: u32,
    pub devices: Vec<DeviceMount>,
    /// The subject's heading while standing, radians in the earth frame.
    pub heading_rad: f64,
    pub heading_from: HeadingSource,
    pub standing: Interval,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walk: Option<Interval>,
    /// Correlation of the pelvis yaw with left-minus-right hip flexion during the walk (negative in
    /// a normal gait), where pelvis and both thighs are present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pelvis_hip_correlation: Option<f64>,
    pub findings: Vec<Finding>,
}

/// Why a session cannot be calibrated, or a calibration not applied.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CalibrationError {
    #[error("{field}: {message}")]
    Field { field: String, message: String },
    #[error(
        "no standing interval: no stretch of {min_s} s where every device turns slower than \
         {still_rad_s} rad/s; give one (standing start and end)"
    )]
    NoStanding { min_s: f64, still_rad_s: f64 },
    #[error("device {device:?}: not in the calibration (it has {known})")]
    MissingDevice { device: String, known: String },
    #[error(
        "device {device:?}: calibrated for segment {calibrated:?}, the session puts it on {session:?}"
    )]
    SegmentMismatch {
        device: String,
        calibrated: String,
        session: String,
    },
    #[error("frame {frame}: device {device:?}: not a valid orientation")]
    BadOrientation { frame: usize, device: String },
    #[error("the calibration is implausible: {}", .reasons.join("; "))]
    Implausible { reasons: Vec<String> },
}

fn field(field: &str, message: impl Into<String>) -> CalibrationError {
    CalibrationError::Field {
        field: field.to_string(),
        message: message.into(),
    }
}

/// Device orientations of a validated session as quaternions, per frame per device.
fn readings(session: &CaptureSession) -> Result<Vec<Vec<UnitQuaternion<f64>>>, CalibrationError> {
    session
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            f.orientations
                .iter()
                .zip(&session.devices)
                .map(|(o, d)| {
                    o.to_quaternion(&d.euler)
                        .ok_or_else(|| CalibrationError::BadOrientation {
                            frame: i,
                            device: d.name.clone(),
                        })
                })
                .collect()
        })
        .collect()
}

/// Mean of unit quaternions (sign-aligned with the first, summed, normalised): for the small
/// spreads of a standing interval it is the rotation minimising the summed squared chordal
/// distance.
fn mean_rotation(qs: impl Iterator<Item = UnitQuaternion<f64>>) -> Option<UnitQuaternion<f64>> {
    let mut acc = Quaternion::new(0.0, 0.0, 0.0, 0.0);
    let mut first: Option<Quaternion<f64>> = None;
    for q in qs {
        let q = *q.quaternion();
        let r = *first.get_or_insert(q);
        acc += if q.dot(&r) < 0.0 { -q } else { q };
    }
    first?;
    quat_from_wxyz([acc.w, acc.i, acc.j, acc.k])
}

/// Per frame: is every device still? A device's speed at a frame is its rotation between the
/// frames 0.1 s either side over the time between them: a chord over 0.2 s, so that orientation
/// noise (0.5° per angle of a MEMS unit makes frame-to-frame speeds of 0.5 rad/s at 30 Hz and
/// more at higher rates) adds only about 0.1 rad/s, while walking turns a thigh at over 1 rad/s.
fn still_frames(q: &[Vec<UnitQuaternion<f64>>], t: &[f64], limit: f64) -> Vec<bool> {
    let n = t.len();
    let (mut lo, mut hi) = (0usize, 0usize);
    (0..n)
        .map(|i| {
            while t[lo] < t[i] - 0.1 {
                lo += 1;
            }
            while hi + 1 < n && t[hi + 1] <= t[i] + 0.1 {
                hi += 1;
            }
            if hi <= lo {
                return true;
            }
            let dt = t[hi] - t[lo];
            q[lo]
                .iter()
                .zip(&q[hi])
                .all(|(a, b)| a.angle_to(b) / dt < limit)
        })
        .collect()
}

/// The first still stretch of at least `min_s`.
fn find_standing(t: &[f64], still: &[bool], min_s: f64) -> Option<Interval> {
    let mut start: Option<usize> = None;
    for i in 0..=t.len() {
        let s = i < t.len() && still[i];
        match (s, start) {
            (true, None) => start = Some(i),
            (false, Some(a)) => {
                if t[i - 1] - t[a] >= min_s {
                    return Some(Interval {
                        start_s: t[a],
                        end_s: t[i - 1],
                    });
                }
                start = None;
            }
            _ => {}
        }
    }
    None
}

/// From the first moving frame after `after`, up to `max_s`, until a still stretch of a second;
/// a burst of motion shorter than `min_s` (a shuffle, a weight shift) is passed over and the
/// search goes on after it.
fn find_walk(t: &[f64], still: &[bool], after: f64, max_s: f64, min_s: f64) -> Option<Interval> {
    let mut from = after;
    loop {
        let first = (0..t.len()).find(|&i| t[i] > from && !still[i])?;
        let mut end = first;
        let mut still_since: Option<usize> = None;
        for i in first..t.len() {
            if t[i] - t[first] > max_s {
                break;
            }
            if still[i] {
                let s = *still_since.get_or_insert(i);
                if t[i] - t[s] >= 1.0 {
                    end = s;
                    break;
                }
            } else {
                still_since = None;
            }
            end = i;
        }
        if t[end] - t[first] >= min_s || end + 1 >= t.len() {
            return Some(Interval {
                start_s: t[first],
                end_s: t[end],
            });
        }
        from = t[end];
    }
}

fn deg(x: f64) -> f64 {
    x.to_degrees()
}

/// Calibrates `session` (raw device orientations in one earth frame, on one grid). See the
/// module comment. Findings of [`Severity::Error`] are in the result: callers refuse the
/// calibration with [`Calibration::check`].
pub fn calibrate(
    session: &CaptureSession,
    opts: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    session
        .validate()
        .map_err(|e| field(&e.field(), e.to_string()))?;
    let q = readings(session)?;
    let t: Vec<f64> = session.frames.iter().map(|f| f.t).collect();
    let still = still_frames(&q, &t, opts.still_rad_s);
    let mut findings = Vec::new();
    let standing = match opts.standing {
        Some(s) => {
            check_interval("standing", &s, &t)?;
            s
        }
        None => {
            find_standing(&t, &still, opts.min_standing_s).ok_or(CalibrationError::NoStanding {
                min_s: opts.min_standing_s,
                still_rad_s: opts.still_rad_s,
            })?
        }
    };
    let in_standing: Vec<usize> = (0..t.len()).filter(|&i| standing.contains(t[i])).collect();
    let moving = in_standing.iter().filter(|&&i| !still[i]).count();
    if moving * 10 > in_standing.len() {
        findings.push(Finding {
            kind: FindingKind::NotStill,
            severity: Severity::Error,
            devices: Vec::new(),
            message: format!(
                "the standing interval {:.2}-{:.2} s is not still: {moving} of {} frames turn \
                 faster than {} rad/s",
                standing.start_s,
                standing.end_s,
                in_standing.len(),
                opts.still_rad_s
            ),
        });
    }
    let means: Vec<UnitQuaternion<f64>> = (0..session.devices.len())
        .map(|d| mean_rotation(in_standing.iter().map(|&i| q[i][d])).expect("frames"))
        .collect();
    let walk = match opts.walk {
        Some(w) => {
            check_interval("walk", &w, &t)?;
            Some(w)
        }
        None => find_walk(&t, &still, standing.end_s, opts.max_walk_s, opts.min_walk_s),
    }
    .filter(|w| w.duration() >= opts.min_walk_s);
    let in_walk: Vec<usize> = match walk {
        Some(w) => (0..t.len()).filter(|&i| w.contains(t[i])).collect(),
        None => Vec::new(),
    };
    let (heading, from) = heading(session, &q, &means, &in_walk, opts);
    let mounts: Vec<UnitQuaternion<f64>> = means
        .iter()
        .map(|m| m.inverse() * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading))
        .collect();
    let calibrated: Vec<Vec<UnitQuaternion<f64>>> = in_walk
        .iter()
        .map(|&i| q[i].iter().zip(&mounts).map(|(a, m)| a * m).collect())
        .collect();
    let devices = session
        .devices
        .iter()
        .enumerate()
        .map(|(d, dev)| DeviceMount {
            device: dev.name.clone(),
            segment: dev.segment.clone(),
            mount: quat_to_wxyz(&mounts[d]),
            standing_spread_deg: deg(in_standing
                .iter()
                .map(|&i| q[i][d].angle_to(&means[d]))
                .fold(0.0, f64::max)),
            walk_tilt_deg: walk_tilt(&calibrated, d).map(deg),
        })
        .collect::<Vec<_>>();
    match (walk, from) {
        (None, _) => findings.push(Finding {
            kind: FindingKind::NoWalk,
            severity: Severity::Warning,
            devices: Vec::new(),
            message: format!(
                "no walk of at least {} s after the standing interval: the heading is assumed \
                 and left/right, vertical and moving devices are not checked",
                opts.min_walk_s
            ),
        }),
        (Some(_), HeadingSource::Assumed) => findings.push(Finding {
            kind: FindingKind::HeadingAssumed,
            severity: Severity::Warning,
            devices: vec![session.heading_device.clone()],
            message: "no optical positions and no thigh and shank pair: the heading is the \
                      heading device's forward axis"
                .into(),
        }),
        _ => {}
    }
    let mut pelvis_hip_correlation = None;
    if walk.is_some() {
        let w = WalkView {
            session,
            calibrated: &calibrated,
            t: in_walk.iter().map(|&i| t[i]).collect(),
        };
        checks_moving_and_vertical(&w, &devices, opts, &mut findings);
        pelvis_hip_correlation = check_left_right(&w, &mut findings);
    }
    Ok(Calibration {
        format_version: CALIBRATION_FORMAT_VERSION,
        devices,
        heading_rad: heading,
        heading_from: from,
        standing,
        walk,
        pelvis_hip_correlation,
        findings,
    })
}

fn check_interval(name: &str, i: &Interval, t: &[f64]) -> Result<(), CalibrationError> {
    if !(i.start_s.is_finite() && i.end_s.is_finite() && i.start_s < i.end_s) {
        return Err(field(
            name,
            format!(
                "start {} s must be before end {} s, both finite",
                i.start_s, i.end_s
            ),
        ));
    }
    let n = t.iter().filter(|&&x| i.contains(x)).count();
    if n < 2 {
        return Err(field(
            name,
            format!(
                "{:.3}-{:.3} s holds {n} frames of the session ({:.3}-{:.3} s); at least 2 are needed",
                i.start_s,
                i.end_s,
                t[0],
                t[t.len() - 1]
            ),
        ));
    }
    Ok(())
}

/// Largest tilt of device `d`'s down axis from vertical over the walk.
fn walk_tilt(calibrated: &[Vec<UnitQuaternion<f64>>], d: usize) -> Option<f64> {
    let down = Vector3::new(0.0, 0.0, -1.0);
    calibrated
        .iter()
        .map(|f| (f[d] * down).angle(&down))
        .reduce(f64::max)
}

/// The subject's heading and where it came from (see the module comment).
fn heading(
    session: &CaptureSession,
    q: &[Vec<UnitQuaternion<f64>>],
    means: &[UnitQuaternion<f64>],
    in_walk: &[usize],
    opts: &CalibrationOptions,
) -> (f64, HeadingSource) {
    // The straight start of the walk: its first 4 s.
    let start: Vec<usize> = match in_walk.first() {
        Some(&a) => {
            let t0 = session.frames[a].t;
            in_walk
                .iter()
                .copied()
                .take_while(|&i| session.frames[i].t - t0 <= 4.0)
                .collect()
        }
        None => Vec::new(),
    };
    if let (Some(&a), Some(&b)) = (start.first(), start.last())
        && let (Some(p), Some(r)) = (session.frames[a].position, session.frames[b].position)
    {
        let (dx, dy) = (r[0] - p[0], r[1] - p[1]);
        if dx.hypot(dy) >= opts.min_optical_travel_m {
            return (dy.atan2(dx), HeadingSource::Optical);
        }
    }
    let mut left = Vector3::zeros();
    let mut pairs = 0;
    for (fem, tib) in [("lfemur", "ltibia"), ("rfemur", "rtibia")] {
        if let (Some(f), Some(k)) = (
            session.device_on_segment(fem),
            session.device_on_segment(tib),
        ) {
            // Relative rotation in the earth frame with mountings at h = 0 (h cancels).
            let (mf, mk) = (means[f].inverse(), means[k].inverse());
            for &i in &start {
                left += ((q[i][k] * mk) * (q[i][f] * mf).inverse()).scaled_axis();
            }
            pairs += 1;
        }
    }
    let n = (start.len() * pairs.max(1)) as f64;
    // A mean flexion of at least 5° (walking knees average 20-25°) makes the axis meaningful.
    if pairs > 0 && left.xy().norm() / n > 5f64.to_radians() {
        return (
            wrap_angle(left.y.atan2(left.x) - std::f64::consts::FRAC_PI_2),
            HeadingSource::Knees,
        );
    }
    let d = session.heading_device_index().unwrap_or(0);
    (heading_of(&means[d]), HeadingSource::Assumed)
}

/// The calibrated walk.
struct WalkView<'a> {
    session: &'a CaptureSession,
    calibrated: &'a [Vec<UnitQuaternion<f64>>],
    t: Vec<f64>,
}

impl WalkView<'_> {
    fn device(&self, segment: &str) -> Option<usize> {
        self.session.device_on_segment(segment)
    }
    /// The segment's pitch in the pelvis's heading frame: the angle of its down axis forward of
    /// vertical (hip flexion for a thigh), radians, per walk frame.
    fn pitch(&self, d: usize, pelvis: Option<usize>) -> Vec<f64> {
        self.calibrated
            .iter()
            .map(|f| {
                let h = match pelvis {
                    Some(p) => heading_of(&f[p]),
                    None => heading_of(&f[d]),
                };
                let down = f[d] * Vector3::new(0.0, 0.0, -1.0);
                let (s, c) = h.sin_cos();
                let fwd = c * down.x + s * down.y;
                fwd.atan2(-down.z)
            })
            .collect()
    }
}

fn checks_moving_and_vertical(
    w: &WalkView,
    devices: &[DeviceMount],
    opts: &CalibrationOptions,
    findings: &mut Vec<Finding>,
) {
    for (d, dm) in devices.iter().enumerate() {
        let leg = ["femur", "tibia", "foot"]
            .iter()
            .any(|p| dm.segment.ends_with(p));
        if !leg {
            continue;
        }
        if let Some(r) = dm.walk_tilt_deg
            && r < opts.moving_deg
        {
            findings.push(Finding {
                kind: FindingKind::DeviceNotMoving,
                severity: Severity::Error,
                devices: vec![dm.device.clone()],
                message: format!(
                    "device {:?} on {} tilted at most {r:.1}° from vertical during the walk, where \
                     a walking {} swings by tens of degrees: is it strapped to that segment?",
                    dm.device, dm.segment, dm.segment
                ),
            });
            continue;
        }
        if dm.segment.ends_with("foot") {
            continue;
        }
        let down = Vector3::new(0.0, 0.0, -1.0);
        let closest = w
            .calibrated
            .iter()
            .map(|f| (f[d] * down).angle(&down))
            .fold(f64::INFINITY, f64::min);
        if deg(closest) > opts.vertical_deg {
            findings.push(Finding {
                kind: FindingKind::SegmentNotVertical,
                severity: Severity::Warning,
                devices: vec![dm.device.clone()],
                message: format!(
                    "{} ({:?}) came no closer than {:.0}° to its standing attitude while walking: \
                     it was not vertical during the standing interval (knee bent, sitting?)",
                    dm.segment,
                    dm.device,
                    deg(closest)
                ),
            });
        }
    }
}

/// Pearson correlation of two equally long series.
fn correlation(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len() as f64;
    if a.len() < 3 {
        return None;
    }
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return None;
    }
    Some(sab / (saa * sbb).sqrt())
}

/// `x` minus its centred moving mean over `half` seconds either side: removes turns (slow) and
/// keeps the gait's oscillation (about 1 Hz).
fn detrend(x: &[f64], t: &[f64], half: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    let (mut lo, mut hi, mut sum) = (0usize, 0usize, 0.0);
    for i in 0..x.len() {
        while hi < x.len() && t[hi] <= t[i] + half {
            sum += x[hi];
            hi += 1;
        }
        while t[lo] < t[i] - half {
            sum -= x[lo];
            lo += 1;
        }
        out.push(x[i] - sum / (hi - lo) as f64);
    }
    out
}

/// The part of the walk the left/right correlation looks at, seconds (its straight start).
const SWAP_WINDOW_S: f64 = 10.0;
/// The shortest walk the correlation is judged on, seconds (about three strides).
const SWAP_MIN_S: f64 = 3.0;
/// The correlation above which left and right are flagged as swapped, and above which the
/// calibration is refused. Measured (first 10 s of walks of at least 3 s): S16 walks -0.9 to
/// +0.35 under the `field` preset, the SNU long walks -0.13 to +0.55 (`walk_normal_style_3`, a
/// style variant), the MTw walk -0.16, the x-io walk +0.20; the S16 legs swapped +0.80 to +0.90.
/// So the sign is a gait's tendency, not a law: above 0.5 it is flagged, above 0.75 refused.
const SWAP_CORRELATION: f64 = 0.5;
const SWAP_REFUSE: f64 = 0.75;

/// The left/right checks; returns the pelvis-hip correlation where it could be formed.
fn check_left_right(w: &WalkView, findings: &mut Vec<Finding>) -> Option<f64> {
    let pelvis = w.device("pelvis");
    // A knee bending backwards: thigh pitch minus shank pitch is knee flexion, 0-65° in a gait.
    for side in ['l', 'r'] {
        let (fem, tib) = (format!("{side}femur"), format!("{side}tibia"));
        if let (Some(f), Some(k)) = (w.device(&fem), w.device(&tib)) {
            let (pf, pk) = (w.pitch(f, pelvis), w.pitch(k, pelvis));
            let least = pf
                .iter()
                .zip(&pk)
                .map(|(a, b)| wrap_angle(a - b))
                .fold(f64::INFINITY, f64::min);
            if deg(least) < -20.0 {
                findings.push(Finding {
                    kind: FindingKind::LeftRightSwap,
                    severity: Severity::Error,
                    devices: vec![
                        w.session.devices[f].name.clone(),
                        w.session.devices[k].name.clone(),
                    ],
                    message: format!(
                        "the {} knee would bend backwards by {:.0}° while walking: its thigh and \
                         shank devices are not on the same leg (one of them swapped with the other \
                         side's?)",
                        if side == 'l' { "left" } else { "right" },
                        -deg(least)
                    ),
                });
            }
        }
    }
    let (p, l, r) = (pelvis?, w.device("lfemur")?, w.device("rfemur")?);
    let yaw: Vec<f64> = {
        let mut acc = 0.0;
        let mut prev = heading_of(&w.calibrated[0][p]);
        w.calibrated
            .iter()
            .map(|f| {
                let h = heading_of(&f[p]);
                acc += wrap_angle(h - prev);
                prev = h;
                acc
            })
            .collect()
    };
    let (pl, pr) = (w.pitch(l, Some(p)), w.pitch(r, Some(p)));
    let diff: Vec<f64> = pl.iter().zip(&pr).map(|(a, b)| a - b).collect();
    // The first SWAP_WINDOW_S of the walk, and at least SWAP_MIN_S of it: on shorter walks, and
    // runs, the correlation is noise (S16's 1 - 2 s runs give -0.4 to +0.74).
    let m =
        w.t.iter()
            .take_while(|&&x| x - w.t[0] <= SWAP_WINDOW_S)
            .count();
    if w.t[m - 1] - w.t[0] < SWAP_MIN_S {
        return None;
    }
    let c = correlation(
        &detrend(&yaw[..m], &w.t[..m], 0.6),
        &detrend(&diff[..m], &w.t[..m], 0.6),
    )?;
    if c > SWAP_CORRELATION {
        let refuse = c > SWAP_REFUSE;
        findings.push(Finding {
            kind: FindingKind::LeftRightSwap,
            severity: if refuse {
                Severity::Error
            } else {
                Severity::Warning
            },
            devices: vec![
                w.session.devices[l].name.clone(),
                w.session.devices[r].name.clone(),
            ],
            message: format!(
                "left and right look swapped: the pelvis turns with the hip flexing ahead \
                 (correlation of pelvis yaw with left-minus-right hip flexion {c:+.2}; a gait \
                 gives a negative one){}",
                if refuse {
                    ", so the left leg's devices are on the right leg: swap their names"
                } else {
                    "; some gaits do too: check the devices' names"
                }
            ),
        });
    }
    Some(c)
}

impl Calibration {
    /// The findings that make the calibration unusable.
    pub fn refusals(&self) -> Vec<&Finding> {
        self.findings
            .iter()
            .filter(|f| f.severity == Severity::Error)
            .collect()
    }

    /// `Ok` unless a finding refuses the calibration; the error lists the reasons.
    pub fn check(&self) -> Result<(), CalibrationError> {
        let reasons: Vec<String> = self.refusals().iter().map(|f| f.message.clone()).collect();
        if reasons.is_empty() {
            Ok(())
        } else {
            Err(CalibrationError::Implausible { reasons })
        }
    }

    /// The mounting of `device`: calibrated orientation = reading · mount.
    pub fn mount_for(&self, device: &str) -> Option<UnitQuaternion<f64>> {
        self.devices
            .iter()
            .find(|d| d.device == device)
            .and_then(|d| quat_from_wxyz(d.mount))
    }

    /// Checks the stored form: version, unique devices, unit mountings, a finite heading.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        if self.format_version != CALIBRATION_FORMAT_VERSION {
            return Err(field(
                "format_version",
                format!(
                    "unsupported version {}, this build reads {CALIBRATION_FORMAT_VERSION}",
                    self.format_version
                ),
            ));
        }
        if self.devices.is_empty() {
            return Err(field("devices", "at least one device is needed"));
        }
        for (i, d) in self.devices.iter().enumerate() {
            if d.device.trim().is_empty() {
                return Err(field(&format!("devices[{i}].device"), "must not be empty"));
            }
            if self.devices[..i].iter().any(|e| e.device == d.device) {
                return Err(field(
                    &format!("devices[{i}].device"),
                    format!("duplicate device {:?}", d.device),
                ));
            }
            let n = d.mount.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !n.is_finite() || (n - 1.0).abs() > super::session::QUATERNION_NORM_TOLERANCE {
                return Err(field(
                    &format!("devices[{i}].mount"),
                    format!("must be a unit quaternion [w, x, y, z], norm {n}"),
                ));
            }
        }
        if !self.heading_rad.is_finite() {
            return Err(field("heading_rad", "must be a finite number of radians"));
        }
        Ok(())
    }

    /// The JSON form.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a calibration serialises")
    }

    /// Parses and validates the JSON form.
    pub fn from_json(text: &str) -> Result<Calibration, CalibrationError> {
        let c: Calibration =
            serde_json::from_str(text).map_err(|e| field("calibration", e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// `session` with every device's orientation calibrated. Devices are matched by name; each
    /// must be in the calibration, on the same segment.
    pub fn apply(&self, session: &CaptureSession) -> Result<CaptureSession, CalibrationError> {
        let mounts = session
            .devices
            .iter()
            .map(|d| {
                let m = self
                    .devices
                    .iter()
                    .find(|m| m.device == d.name)
                    .ok_or_else(|| CalibrationError::MissingDevice {
                        device: d.name.clone(),
                        known: self
                            .devices
                            .iter()
                            .map(|m| m.device.as_str())
                            .collect::<Vec<_>>()
                            .join(", "),
                    })?;
                if m.segment != d.segment {
                    return Err(CalibrationError::SegmentMismatch {
                        device: d.name.clone(),
                        calibrated: m.segment.clone(),
                        session: d.segment.clone(),
                    });
                }
                quat_from_wxyz(m.mount)
                    .ok_or_else(|| field(&format!("devices.{}.mount", d.name), "not a rotation"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let q = readings(session)?;
        let mut out = session.clone();
        for (f, qs) in out.frames.iter_mut().zip(q) {
            for ((o, r), m) in f.orientations.iter_mut().zip(qs).zip(&mounts) {
                *o = Orientation::Quat(quat_to_wxyz(&(r * m)));
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::EulerConvention;
    use crate::core::session::{Device, Frame, SESSION_FORMAT_VERSION};

    fn still_session(q: [[f64; 4]; 2], n: usize) -> CaptureSession {
        CaptureSession {
            format_version: SESSION_FORMAT_VERSION,
            name: "s".into(),
            devices: ["pelvis", "lfemur"]
                .iter()
                .map(|d| Device::on_segment(d, EulerConvention::ZYX))
                .collect(),
            heading_device: "pelvis".into(),
            acceleration_frame: Default::default(),
            segment_lengths: None,
            initial_heading: None,
            frames: (0..n)
                .map(|i| Frame {
                    t: i as f64 * 0.01,
                    position: None,
                    orientations: q.iter().map(|q| Orientation::Quat(*q)).collect(),
                    heading: None,
                    acceleration: None,
                })
                .collect(),
        }
    }

    /// Hand derivation: a device reading R_x(90°) while standing, heading assumed from the
    /// pelvis reading identity (h = 0), gets the mounting R_x(-90°), and its reading maps to
    /// identity.
    #[test]
    fn a_still_device_is_mounted_to_the_identity() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let sess = still_session([[1.0, 0.0, 0.0, 0.0], [s, s, 0.0, 0.0]], 200);
        let c = calibrate(&sess, &CalibrationOptions::default()).unwrap();
        assert_eq!(c.heading_from, HeadingSource::Assumed);
        assert!(c.heading_rad.abs() < 1e-12);
        let m = c.mount_for("lfemur").unwrap();
        let want =
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);
        assert!(m.angle_to(&want) < 1e-12, "{m:?}");
        assert!(c.findings.iter().any(|f| f.kind == FindingKind::NoWalk));
        c.check().unwrap();
        let out = c.apply(&sess).unwrap();
        let q = out.frames[5].orientations[1]
            .to_quaternion(&EulerConvention::ZYX)
            .unwrap();
        assert!(q.angle() < 1e-12);
    }

    #[test]
    fn the_stored_form_round_trips_and_bad_fields_are_named() {
        let sess = still_session([[1.0, 0.0, 0.0, 0.0]; 2], 200);
        let c = calibrate(&sess, &CalibrationOptions::default()).unwrap();
        assert_eq!(Calibration::from_json(&c.to_json()).unwrap(), c);
        let mut bad = c.clone();
        bad.devices[1].mount = [2.0, 0.0, 0.0, 0.0];
        let e = Calibration::from_json(&bad.to_json())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("devices[1].mount"), "{e}");
        let mut bad = c.clone();
        bad.devices[1].device = "pelvis".into();
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("duplicate device"), "{e}");
        let e = Calibration::from_json("{").unwrap_err().to_string();
        assert!(e.starts_with("calibration:"), "{e}");
    }

    #[test]
    fn applying_to_a_session_with_another_device_names_it() {
        let sess = still_session([[1.0, 0.0, 0.0, 0.0]; 2], 200);
        let c = calibrate(&sess, &CalibrationOptions::default()).unwrap();
        let mut other = sess.clone();
        other.devices[1].name = "rfemur".into();
        other.devices[1].segment = "rfemur".into();
        let e = c.apply(&other).unwrap_err().to_string();
        assert!(e.contains("\"rfemur\": not in the calibration"), "{e}");
        let mut moved = sess.clone();
        moved.devices[1].segment = "ltibia".into();
        let e = c.apply(&moved).unwrap_err().to_string();
        assert!(e.contains("calibrated for segment \"lfemur\""), "{e}");
    }

    /// A session that never stands still has no standing interval; a given interval outside the
    /// session is refused naming it.
    #[test]
    fn no_standing_and_bad_intervals() {
        let mut sess = still_session([[1.0, 0.0, 0.0, 0.0]; 2], 200);
        for (i, f) in sess.frames.iter_mut().enumerate() {
            let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), i as f64 * 0.02);
            f.orientations[1] = Orientation::Quat(quat_to_wxyz(&q));
        }
        let e = calibrate(&sess, &CalibrationOptions::default()).unwrap_err();
        assert!(matches!(e, CalibrationError::NoStanding { .. }), "{e}");
        let o = CalibrationOptions {
            standing: Some(Interval {
                start_s: 5.0,
                end_s: 6.0,
            }),
            ..CalibrationOptions::default()
        };
        let e = calibrate(&sess, &o).unwrap_err().to_string();
        assert!(
            e.starts_with("standing: 5.000-6.000 s holds 0 frames"),
            "{e}"
        );
        // Given, the moving interval is used but flagged as not still.
        let o = CalibrationOptions {
            standing: Some(Interval {
                start_s: 0.0,
                end_s: 1.0,
            }),
            ..CalibrationOptions::default()
        };
        let c = calibrate(&sess, &o).unwrap();
        assert!(c.refusals().iter().any(|f| f.kind == FindingKind::NotStill));
    }

    /// Hand values: corr of (1, 2, 3) with (2, 4, 6) is 1, with (3, 2, 1) is -1; a constant
    /// detrends to zero and a ramp over a symmetric window to zero away from the ends.
    #[test]
    fn correlation_and_detrend() {
        assert!((correlation(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((correlation(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(correlation(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.1).collect();
        assert!(detrend(&[3.0; 50], &t, 0.6).iter().all(|x| x.abs() < 1e-12));
        let d = detrend(&t, &t, 0.65);
        assert!(d[10..40].iter().all(|x| x.abs() < 1e-9), "{d:?}");
    }
}
