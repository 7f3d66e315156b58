//! From a simulated field recording ([`FieldSession`]: per-device streams on their own clocks
//! and rates, a standing prefix, mounting misalignments) to a [`CaptureSession`] the engine
//! trains on and evaluates, in one of two ways:
//!
//! - [`FieldPipeline::On`], sync and calibration: every stream resampled (slerp) onto the mocap
//!   frame times, a time where some device is inside a packet-loss gap longer than
//!   [`FieldOptions::max_gap_s`] left out (as `formats::assemble` does); then
//!   [`crate::core::calibration`] on the standing prefix and the walk after it, applied, and the
//!   prefix dropped. The receiver knows nothing of the clocks beyond the timestamps: by default
//!   each device's offset is left as it is ([`ClockCorrection::Ignore`]); what that costs was
//!   measured against [`ClockCorrection::Known`] (README, protocol-L results).
//! - [`FieldPipeline::Off`], what a naive user gets: each stream cut where its own clock passes
//!   the end of the prefix, then frame `k` = the `k`-th remaining sample of every device, stamped
//!   with the first device's timestamps, orientations as the sensors read them (no mounting
//!   correction).
//!
//! In both, the truth (positions, the baseline's acceleration, the initial heading) is the
//! simulation's, at the frames' times. The calibration is given no optical positions (unless
//! [`FieldOptions::optical_heading`]), for training and test sessions alike: the heading comes
//! from the walk (the knees), as in the field. Its findings are not acted on: under the `mems`
//! orientation noise (0.5 deg per angle per sample) the standing devices seem to turn at 0.49
//! rad/s on average between 30 Hz frames (the largest of the seven 0.81 rad/s, measured on
//! walk_fast_stright, seed 0), above the calibration's still limit of 0.5 rad/s, so every
//! session is flagged `NotStill` although the prefix is exactly still. Pure: no I/O; the caller
//! loads the motion.

use crate::core::calibration::{CalibrationError, CalibrationOptions, Interval, calibrate};
use crate::core::math::wrap_angle;
use crate::core::sensors::FieldSession;
use crate::core::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
};
use crate::core::sync::resample_quat_at;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which way a field recording becomes a session (see the module comment).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FieldPipeline {
    /// Resample onto one grid, calibrate, drop the standing prefix.
    #[default]
    On,
    /// Samples paired by position, raw sensor orientations.
    Off,
}

impl fmt::Display for FieldPipeline {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FieldPipeline::On => "on",
            FieldPipeline::Off => "off",
        })
    }
}

impl FromStr for FieldPipeline {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "on" => Ok(FieldPipeline::On),
            "off" => Ok(FieldPipeline::Off),
            _ => Err(format!("unknown field pipeline {s:?}: expected on or off")),
        }
    }
}

/// What the receiver does about the devices' clock offsets before resampling.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockCorrection {
    /// Timestamps taken as they are (a receiver without a sync event).
    #[default]
    Ignore,
    /// The simulation's drawn offsets removed: not available to a receiver, only for measuring
    /// what the offsets cost.
    Known,
}

impl fmt::Display for ClockCorrection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ClockCorrection::Ignore => "ignore",
            ClockCorrection::Known => "known",
        })
    }
}

impl FromStr for ClockCorrection {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ignore" => Ok(ClockCorrection::Ignore),
            "known" => Ok(ClockCorrection::Known),
            _ => Err(format!(
                "unknown clock correction {s:?}: expected ignore or known"
            )),
        }
    }
}

/// How to turn a field recording into a session.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldOptions {
    pub pipeline: FieldPipeline,
    pub clock: ClockCorrection,
    /// A mocap time between two samples of a device further apart than this gets no value, and
    /// the frame is left out. 0.1 s, as `formats::assemble`: around a burst of `b` lost packets
    /// the samples are `(b + 1) / rate` apart, so at 60 Hz bursts of up to 4 (83 ms) are bridged
    /// and of 6 or more (117 ms) are gaps; at 100 Hz up to 8 and 10 or more.
    pub max_gap_s: f64,
    /// Margin around the end of the standing prefix, seconds: the standing interval given to the
    /// calibration ends this much before it, and the session starts this much after it. 0.1 s:
    /// a resampled frame mixes device samples up to 20 ms (clock offset) + 16.7 ms (a 60 Hz
    /// period) + 3 ms (jitter) = 40 ms from its time, and the pose jumps from the N-pose to the
    /// motion's first frame at the end of the prefix.
    pub settle_s: f64,
    /// Shortest walk the calibration takes its heading from, seconds. 0.8 s rather than the
    /// calibration's default 2 s: half of the S16 training trials are 1 - 2 s long.
    pub min_walk_s: f64,
    /// Let the calibration see the optical positions (it then takes the heading from the root's
    /// travel); default off, the field's case, where the heading comes from the knees.
    pub optical_heading: bool,
}

impl Default for FieldOptions {
    fn default() -> Self {
        FieldOptions {
            pipeline: FieldPipeline::On,
            clock: ClockCorrection::Ignore,
            max_gap_s: 0.1,
            settle_s: 0.1,
            min_walk_s: 0.8,
            optical_heading: false,
        }
    }
}

/// Why a field recording could not become a session.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FieldError {
    #[error("streams: a field session needs at least one device stream")]
    NoStreams,
    #[error(
        "standing: the recording has no standing prefix to calibrate on (field.standing_s is 0)"
    )]
    NoStanding,
    #[error(
        "frames: {kept} frames after the standing prefix have every device outside a gap; at \
         least 2 are needed"
    )]
    TooFewFrames { kept: usize },
    #[error("calibration: {0}")]
    Calibration(#[from] CalibrationError),
}

impl FieldError {
    /// The field at fault.
    pub fn field(&self) -> String {
        match self {
            FieldError::NoStreams => "streams".into(),
            FieldError::NoStanding => "standing".into(),
            FieldError::TooFewFrames { .. } => "frames".into(),
            FieldError::Calibration(CalibrationError::Field { field, .. }) => {
                format!("calibration.{field}")
            }
            FieldError::Calibration(_) => "calibration".into(),
        }
    }
}

/// The recording as a session by `opts.pipeline`.
pub fn to_session(fs: &FieldSession, opts: &FieldOptions) -> Result<CaptureSession, FieldError> {
    match opts.pipeline {
        FieldPipeline::On => Ok(calibrated_session(fs, opts)?.0),
        FieldPipeline::Off => naive_session(fs, opts),
    }
}

/// An empty session with the recording's devices and truth-derived fields.
fn session_shell(fs: &FieldSession, initial_heading: f64) -> CaptureSession {
    CaptureSession {
        format_version: SESSION_FORMAT_VERSION,
        name: fs.name.clone(),
        devices: fs
            .streams
            .iter()
            .map(|s| Device {
                name: s.name.clone(),
                segment: s.segment.clone(),
                euler: fs.euler,
            })
            .collect(),
        heading_device: fs.heading_device.clone(),
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: fs.truth.segment_lengths,
        initial_heading: Some(initial_heading),
        frames: Vec::new(),
    }
}

/// Every stream resampled onto the truth's frame times, frames where some device is in a gap
/// left out; positions and accelerations from the truth, the prefix included.
pub fn resampled_session(
    fs: &FieldSession,
    opts: &FieldOptions,
) -> Result<CaptureSession, FieldError> {
    if fs.streams.is_empty() {
        return Err(FieldError::NoStreams);
    }
    let truth = &fs.truth;
    let resampled: Vec<Vec<Option<[f64; 4]>>> = fs
        .streams
        .iter()
        .zip(&fs.errors)
        .map(|(s, e)| {
            let t: Vec<f64> = match opts.clock {
                ClockCorrection::Ignore => s.t.clone(),
                ClockCorrection::Known => s.t.iter().map(|t| t - e.clock_offset_s).collect(),
            };
            resample_quat_at(&t, &s.q, &truth.t, opts.max_gap_s)
        })
        .collect();
    let mut session = session_shell(fs, truth.heading[0]);
    for (i, &t) in truth.t.iter().enumerate() {
        let o: Option<Vec<Orientation>> = resampled
            .iter()
            .map(|r| r[i].map(Orientation::Quat))
            .collect();
        if let Some(orientations) = o {
            session.frames.push(Frame {
                t,
                position: Some(truth.position[i]),
                orientations,
                heading: None,
                acceleration: Some(truth.acceleration[i]),
            });
        }
    }
    Ok(session)
}

/// The "on" pipeline: [`resampled_session`], calibrated on the standing prefix and the walk
/// after it (without optical positions unless `opts.optical_heading`), the prefix and `settle_s` after it dropped. Returns the
/// calibration too (its findings, mountings and heading). A calibration with refusals is used
/// all the same: its findings are returned for the caller to judge.
pub fn calibrated_session(
    fs: &FieldSession,
    opts: &FieldOptions,
) -> Result<(CaptureSession, crate::core::calibration::Calibration), FieldError> {
    let (stand_start, stand_end) = fs.standing.ok_or(FieldError::NoStanding)?;
    let full = resampled_session(fs, opts)?;
    let start = fs.motion_start_s + opts.settle_s;
    let end = full.frames.last().map_or(start, |f| f.t);
    let mut seen = full.clone();
    if !opts.optical_heading {
        for f in &mut seen.frames {
            f.position = None;
        }
    }
    let copts = CalibrationOptions {
        standing: Some(Interval {
            start_s: stand_start,
            end_s: stand_end - opts.settle_s,
        }),
        walk: Some(Interval {
            start_s: start,
            end_s: end,
        }),
        min_walk_s: opts.min_walk_s,
        ..CalibrationOptions::default()
    };
    let cal = calibrate(&seen, &copts)?;
    let mut session = cal.apply(&full)?;
    session.frames.retain(|f| f.t >= start - 1e-9);
    if session.frames.len() < 2 {
        return Err(FieldError::TooFewFrames {
            kept: session.frames.len(),
        });
    }
    session.initial_heading = Some(truth_heading_at(fs, session.frames[0].t));
    Ok((session, cal))
}

/// Linear interpolation of the truth's `values` at time `t` (clamped to the truth's span).
fn truth_at(fs: &FieldSession, values: &[[f64; 3]], t: f64) -> [f64; 3] {
    let tt = &fs.truth.t;
    let n = tt.len();
    if n == 1 || t <= tt[0] {
        return values[0];
    }
    let dt = tt[1] - tt[0];
    let x = ((t - tt[0]) / dt).min((n - 1) as f64);
    let j = (x.floor() as usize).min(n - 2);
    let f = x - j as f64;
    let (a, b) = (values[j], values[j + 1]);
    [
        a[0] + f * (b[0] - a[0]),
        a[1] + f * (b[1] - a[1]),
        a[2] + f * (b[2] - a[2]),
    ]
}

/// The true heading at time `t`, interpolated along the shorter arc.
fn truth_heading_at(fs: &FieldSession, t: f64) -> f64 {
    let h = &fs.truth.heading;
    let tt = &fs.truth.t;
    if h.len() == 1 || t <= tt[0] {
        return h[0];
    }
    let x = ((t - tt[0]) / (tt[1] - tt[0])).min((h.len() - 1) as f64);
    let j = (x.floor() as usize).min(h.len() - 2);
    wrap_angle(h[j] + (x - j as f64) * wrap_angle(h[j + 1] - h[j]))
}

/// The "off" pipeline (see the module comment): each stream from its first sample stamped at
/// or after the end of the prefix plus `settle_s` (on its own clock), paired by position,
/// stamped with the first stream's times, raw orientations; the truth at those times.
pub fn naive_session(fs: &FieldSession, opts: &FieldOptions) -> Result<CaptureSession, FieldError> {
    if fs.streams.is_empty() {
        return Err(FieldError::NoStreams);
    }
    let start = fs.motion_start_s + opts.settle_s;
    let first: Vec<usize> = fs
        .streams
        .iter()
        .map(|s| s.t.partition_point(|&t| t < start))
        .collect();
    let n = fs
        .streams
        .iter()
        .zip(&first)
        .map(|(s, &a)| s.t.len() - a)
        .min()
        .unwrap_or(0);
    if n < 2 {
        return Err(FieldError::TooFewFrames { kept: n });
    }
    let times = &fs.streams[0].t[first[0]..first[0] + n];
    let mut session = session_shell(fs, truth_heading_at(fs, times[0]));
    session.frames = times
        .iter()
        .enumerate()
        .map(|(k, &t)| Frame {
            t,
            position: Some(truth_at(fs, &fs.truth.position, t)),
            orientations: fs
                .streams
                .iter()
                .zip(&first)
                .map(|(s, &a)| Orientation::Quat(s.q[a + k]))
                .collect(),
            heading: None,
            acceleration: Some(truth_at(fs, &fs.truth.acceleration, t)),
        })
        .collect();
    Ok(session)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::{Axis, quat_from_wxyz};
    use crate::core::sensors::{NoisePreset, VirtualSensorSpec, synthesize_field};
    use crate::core::skeleton::{Joint, Motion, Skeleton};
    use nalgebra::{UnitQuaternion, Vector3};

    /// A pelvis turning about the vertical at `rate` rad/s from heading 0.3 rad, with a thigh
    /// and shank hanging from it (rigidly), `seconds` at 30 fps: every segment turns at a
    /// constant rate about one axis, which slerp reproduces exactly.
    fn turning(seconds: f64, rate: f64) -> Motion {
        let joint = |name: &str, parent: Option<usize>, y: f64| Joint {
            name: name.into(),
            parent,
            offset: Vector3::new(0.0, y, 0.0),
            end_site: None,
        };
        let skeleton = Skeleton {
            joints: vec![
                joint("pelvis", None, 0.0),
                joint("lfemur", Some(0), 0.0),
                joint("ltibia", Some(1), -0.45),
            ],
        };
        let n = (seconds * 30.0).round() as usize + 1;
        Motion {
            skeleton,
            frame_time: 1.0 / 30.0,
            root_positions: (0..n)
                .map(|f| Vector3::new(0.0, 0.9, f as f64 / 30.0))
                .collect(),
            rotations: (0..n)
                .map(|f| {
                    let r = Axis::Y.rotation(0.3 + rate * f as f64 / 30.0);
                    vec![r, UnitQuaternion::identity(), UnitQuaternion::identity()]
                })
                .collect(),
        }
    }

    fn spec(noise: NoisePreset) -> VirtualSensorSpec {
        VirtualSensorSpec {
            devices: vec!["pelvis".into(), "lfemur".into(), "ltibia".into()],
            noise,
            ..Default::default()
        }
    }

    fn angle(a: &Orientation, b: [f64; 4]) -> f64 {
        let Orientation::Quat(a) = a else {
            panic!("quaternions")
        };
        quat_from_wxyz(*a)
            .unwrap()
            .angle_to(&quat_from_wxyz(b).unwrap())
    }

    /// The true orientation of every segment at time `t`: the standing `R_z(0.3)` before the
    /// motion, then `R_z(0.3 + rate (t - start))` (the source's vertical is the world's z).
    fn truth(t: f64, start: f64, rate: f64) -> [f64; 4] {
        let q = Axis::Z.rotation(0.3 + rate * (t - start).max(0.0));
        [q.w, q.i, q.j, q.k]
    }

    #[test]
    fn ideal_streams_resample_to_the_truth_at_the_frame_times() {
        let fs = synthesize_field(&turning(3.0, 1.0), &spec(NoisePreset::Ideal), "t").unwrap();
        let s = resampled_session(&fs, &FieldOptions::default()).unwrap();
        // All but perhaps the last frame (a stream's last sample may fall just before it).
        assert!(s.frames.len() + 1 >= fs.truth.t.len());
        s.validate().unwrap();
        let start = fs.motion_start_s;
        for f in &s.frames {
            // Away from the jump from the N-pose to the motion, slerp of a constant-rate turn
            // is exact.
            if (f.t - start).abs() < 0.05 {
                continue;
            }
            for o in &f.orientations {
                assert!(angle(o, truth(f.t, start, 1.0)) < 1e-9, "at {}", f.t);
            }
        }
    }

    /// At 3 rad/s a 20 ms clock error is 3.4 deg: removing the known offsets brings the mean
    /// error down to the orientation noise (0.5 deg per angle, about 1 deg of rotation).
    #[test]
    fn known_clock_offsets_are_removed_before_resampling() {
        let mut sp = spec(NoisePreset::Field);
        sp.field.mounting_sd_deg = 0.0;
        sp.field.loss_rate = 0.0;
        sp.field.clock_offset_max_s = 0.020;
        let fs = synthesize_field(&turning(10.0, 3.0), &sp, "clock").unwrap();
        let mean_error = |clock| {
            let opts = FieldOptions {
                clock,
                ..FieldOptions::default()
            };
            let s = resampled_session(&fs, &opts).unwrap();
            let (mut sum, mut n) = (0.0, 0);
            for f in s.frames.iter().filter(|f| f.t > fs.motion_start_s + 0.1) {
                for (d, o) in f.orientations.iter().enumerate() {
                    let off = fs.errors[d].clock_offset_s.abs();
                    if off > 0.01 {
                        sum += angle(o, truth(f.t, fs.motion_start_s, 3.0));
                        n += 1;
                    }
                }
            }
            (sum / n as f64).to_degrees()
        };
        let (ignored, known) = (
            mean_error(ClockCorrection::Ignore),
            mean_error(ClockCorrection::Known),
        );
        assert!(known < 1.5, "known offsets: {known} deg");
        assert!(
            ignored > known + 1.0,
            "ignored {ignored} deg, known {known} deg"
        );
    }

    #[test]
    fn the_naive_pipeline_pairs_samples_by_position() {
        let fs = synthesize_field(&turning(4.0, 1.0), &spec(NoisePreset::Field), "n").unwrap();
        let s = naive_session(&fs, &FieldOptions::default()).unwrap();
        s.validate().unwrap();
        let start = fs.motion_start_s + 0.1;
        let first: Vec<usize> = fs
            .streams
            .iter()
            .map(|st| st.t.iter().position(|&t| t >= start).unwrap())
            .collect();
        let n = fs
            .streams
            .iter()
            .zip(&first)
            .map(|(st, a)| st.t.len() - a)
            .min()
            .unwrap();
        assert_eq!(s.frames.len(), n);
        for (k, f) in s.frames.iter().enumerate() {
            assert_eq!(f.t, fs.streams[0].t[first[0] + k]);
            for (d, o) in f.orientations.iter().enumerate() {
                assert_eq!(*o, Orientation::Quat(fs.streams[d].q[first[d] + k]));
            }
        }
        // 60 Hz pelvis, 100 Hz thigh: the thigh's k-th sample is at about 0.6 times the pelvis's
        // time since the cut, so the pairing drifts apart.
        assert_eq!(fs.streams[1].rate_hz, 100.0);
    }

    /// The calibration recovers each mounting up to one rotation about the segment's vertical
    /// common to all devices (the subject heading's error): `q_mis^-1 q_m` is a turn about z,
    /// the same for every device within the noise. The session starts `settle_s` after the
    /// prefix, from the true heading there.
    #[test]
    fn calibration_undoes_the_mountings_up_to_a_common_heading() {
        let fs = synthesize_field(&turning(4.0, 0.5), &spec(NoisePreset::Field), "c").unwrap();
        let opts = FieldOptions::default();
        let (s, cal) = calibrated_session(&fs, &opts).unwrap();
        assert!(s.frames[0].t >= fs.motion_start_s + opts.settle_s - 1e-9);
        let h = truth_heading_at(&fs, s.frames[0].t);
        assert_eq!(s.initial_heading, Some(h));
        let mut yaws = Vec::new();
        for (m, e) in cal.devices.iter().zip(&fs.errors) {
            let rel =
                quat_from_wxyz(e.mounting).unwrap().inverse() * quat_from_wxyz(m.mount).unwrap();
            let axis = rel.scaled_axis();
            // No tilt left: the rotation is about z within 0.5 deg.
            assert!(
                axis.xy().norm() < 0.5f64.to_radians(),
                "{}: {axis}",
                m.device
            );
            yaws.push(axis.z);
        }
        for y in &yaws {
            assert!((y - yaws[0]).abs() < 1f64.to_radians(), "{yaws:?}");
        }
    }
}
