//! Posture state from the lower-body units' orientations (issue 13, item 1): standing, walking,
//! running, crouching/kneeling, crawling or lying (prone, supine, on the side), with a confidence,
//! by rules on segment inclinations; the motion classes over a one-second window.
//!
//! **Frames.** A device's orientation rotates its segment frame into the world (Z up), as the
//! kinematic features read them ([`super::features`]): in the rest pose, standing upright and
//! facing +X, every frame is the world's; a thigh or shank points along its frame's -Z, the foot
//! along +X, the pelvis's spine along +Z and its front along +X.
//!
//! **The rules, and where their numbers come from.**
//! - *Trunk horizontal* (the pelvis's up axis more than [`TRUNK_LYING_DEG`] = 55 degrees from
//!   vertical): a standing person's pelvis tilts by at most about 20-30 degrees even running or
//!   bending to lift (it rotates with the hips); 55 lies between that and the 90 of lying, nearer
//!   the upright side because crawling on hands and knees tilts it 70-90.
//!   - Thighs hanging down (each within [`THIGH_DOWN_DEG`] = 45 degrees of vertical, the knees
//!     under the hips): on hands and knees, **crawling**. Lying, the thighs lie along the trunk
//!     (60-90 degrees from vertical); 45 is between.
//!   - Otherwise **lying**, and the pelvis's front axis says which way: pointing down by more
//!     than 30 degrees below horizontal ([`FACING_SIN`] = sin 30 = 0.5), prone; up, supine; else
//!     on the side.
//! - *Trunk upright*:
//!   - **Crouching/kneeling** when the thighs are near horizontal (their mean inclination over
//!     [`THIGH_CROUCH_DEG`] = 50 degrees: walking swings a thigh 20-30 degrees forward of vertical
//!     and running 40-50 at the peak, only briefly, while a squat holds both at 70-110), or a shin
//!     lies along the ground (over [`SHIN_KNEEL_DEG`] = 60 degrees from vertical; a running shin
//!     reaches 60-80 only behind the body in the swing, so the rule needs it for both shins
//!     averaged). Held for [`HOLD_S`] so a stride's swing never counts.
//!   - Else standing, walking or running. Moving or not from how fast the thighs swing in the
//!     sagittal plane: the RMS of their angular rate over the last [`WINDOW_S`] = 1 s, each rate
//!     a difference over [`RATE_LAG_S`] = 0.1 s (over consecutive samples a MEMS unit's
//!     0.5-degree noise would read as 0.5 x sqrt 2 x 30 = 21 deg/s at 30 Hz, as much as the
//!     threshold; over 0.1 s it is 7.1 deg/s at any rate). A walk at one stride a second with
//!     the thigh swinging +-20 degrees moves it at 89 deg/s RMS (2 pi x 1 x 20 / sqrt 2); a slow
//!     one (0.6 strides a second, +-12) at 32; standing still by noise and sway, a few deg/s:
//!     [`STILL_RATE_DEG_S`] = 25.
//!     Walking or running from the shins: walking has double support, both feet on the ground
//!     with both shins within about 25 degrees of vertical, twice a stride; running has none,
//!     and the swing knee folds, so at every instant one shin leans by 40 degrees or more. So
//!     the smallest, over the window, of the more-inclined shin's angle: above
//!     [`RUN_SHIN_DEG`] = 35, running.
//!
//! How they were chosen: the thresholds of the static classes and the standing rate from the
//! arithmetic above. The walking/running rule was first a thigh rate of 150 deg/s (a +-20
//! degree walk at one stride a second against a +-40 run at 1.4: 89 against 249 RMS), but S16's
//! fast walks (130 - 150) and jogs (130 - 280) overlapped there; the shin rule replaced it
//! after looking at the same recordings the README's matrix is measured on (S16's walks 5 - 28
//! degrees, its runs 41 - 55), so that matrix is not a held-out test of it. `posetrack
//! posture` prints it.

use super::session::{CaptureSession, Device, Orientation};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Trunk more than this from vertical: horizontal (lying or crawling).
pub const TRUNK_LYING_DEG: f64 = 55.0;
/// With the trunk horizontal, thighs within this of vertical: on hands and knees.
pub const THIGH_DOWN_DEG: f64 = 45.0;
/// Lying: the pelvis's front axis this far (as a sine) below or above horizontal.
pub const FACING_SIN: f64 = 0.5;
/// Upright, the thighs' mean inclination above this: crouching.
pub const THIGH_CROUCH_DEG: f64 = 50.0;
/// Upright, the shins' mean inclination above this: kneeling.
pub const SHIN_KNEEL_DEG: f64 = 60.0;
/// The window of the motion classes, seconds.
pub const WINDOW_S: f64 = 1.0;
/// The smallest over the window of the more-inclined shin's angle above this: running,
/// degrees.
pub const RUN_SHIN_DEG: f64 = 35.0;
/// The rates of the motion classes are differences over this, seconds.
pub const RATE_LAG_S: f64 = 0.1;
/// RMS sagittal thigh rate below this: standing still, deg/s.
pub const STILL_RATE_DEG_S: f64 = 25.0;
/// A static posture (crouching, crawling, lying) counts once held this long, seconds; a
/// change of class in general once it held this long (no flicker at a boundary).
pub const HOLD_S: f64 = 0.3;
/// State changes kept in the history.
pub const HISTORY: usize = 32;

/// The posture classes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Posture {
    Standing,
    Walking,
    Running,
    Crouching,
    Crawling,
    LyingProne,
    LyingSupine,
    LyingSide,
}

impl Posture {
    pub const ALL: [Posture; 8] = [
        Posture::Standing,
        Posture::Walking,
        Posture::Running,
        Posture::Crouching,
        Posture::Crawling,
        Posture::LyingProne,
        Posture::LyingSupine,
        Posture::LyingSide,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Posture::Standing => "standing",
            Posture::Walking => "walking",
            Posture::Running => "running",
            Posture::Crouching => "crouching",
            Posture::Crawling => "crawling",
            Posture::LyingProne => "lying_prone",
            Posture::LyingSupine => "lying_supine",
            Posture::LyingSide => "lying_side",
        }
    }

    pub fn is_lying(self) -> bool {
        matches!(
            self,
            Posture::LyingProne | Posture::LyingSupine | Posture::LyingSide
        )
    }
}

/// The segment angles one sample gives (degrees, except the sine).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Angles {
    /// The pelvis's up axis from vertical.
    pub trunk_tilt: f64,
    /// The vertical component of the pelvis's front axis (sine of its elevation).
    pub facing_z: f64,
    /// Each thigh's axis from vertical (left, right).
    pub thigh: [f64; 2],
    /// Each shin's axis from vertical.
    pub shin: [f64; 2],
    /// Each thigh's signed angle in the sagittal plane of the pelvis's heading (forward
    /// positive), for the swing rate.
    pub thigh_pitch: [f64; 2],
}

fn from_vertical(v: Vector3<f64>, down: bool) -> f64 {
    let z = if down { -v.z } else { v.z };
    z.clamp(-1.0, 1.0).acos().to_degrees()
}

/// The angles of one sample: orientations of the pelvis, left thigh, left shin, right thigh,
/// right shin.
pub fn angles(
    pelvis: &UnitQuaternion<f64>,
    thighs: [&UnitQuaternion<f64>; 2],
    shins: [&UnitQuaternion<f64>; 2],
) -> Angles {
    let up = pelvis * Vector3::z();
    let front = pelvis * Vector3::x();
    let fwd = forward(pelvis);
    let pitch = |q: &UnitQuaternion<f64>| {
        let d = q * -Vector3::z();
        // Forward swing positive: the thigh's forward component against its downward one.
        d.dot(&fwd).atan2(-d.z).to_degrees()
    };
    Angles {
        trunk_tilt: from_vertical(up, false),
        facing_z: front.z,
        thigh: [thighs[0], thighs[1]].map(|q| from_vertical(q * -Vector3::z(), true)),
        shin: [shins[0], shins[1]].map(|q| from_vertical(q * -Vector3::z(), true)),
        thigh_pitch: [pitch(thighs[0]), pitch(thighs[1])],
    }
}

/// The directions of the body's segments for a stick figure, unit vectors in the body's heading
/// frame: x forward (the pelvis's heading, as [`angles`] finds it), y to the left, z up. `trunk`
/// is the pelvis's up axis (hip to neck); `thighs` and `shins` point down the legs (left,
/// right). Drawn front-on (y, z) and from the side (x, z).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Figure {
    pub trunk: [f64; 3],
    pub thighs: [[f64; 3]; 2],
    pub shins: [[f64; 3]; 2],
}

/// The heading's forward direction on the horizontal plane: the pelvis's front, or (lying,
/// when that is near vertical) its up axis projected.
fn forward(pelvis: &UnitQuaternion<f64>) -> Vector3<f64> {
    let up = pelvis * Vector3::z();
    let front = pelvis * Vector3::x();
    let f = Vector3::new(front.x, front.y, 0.0);
    if f.norm() > 0.2 {
        f.normalize()
    } else {
        Vector3::new(up.x, up.y, 0.0)
            .try_normalize(1e-9)
            .unwrap_or(Vector3::x())
    }
}

/// The stick figure of one sample (orientations as for [`angles`]).
pub fn figure(
    pelvis: &UnitQuaternion<f64>,
    thighs: [&UnitQuaternion<f64>; 2],
    shins: [&UnitQuaternion<f64>; 2],
) -> Figure {
    let fwd = forward(pelvis);
    let left = Vector3::z().cross(&fwd);
    let local = |v: Vector3<f64>| [v.dot(&fwd), v.dot(&left), v.z];
    let down = |q: &UnitQuaternion<f64>| local(q * -Vector3::z());
    Figure {
        trunk: local(pelvis * Vector3::z()),
        thighs: [down(thighs[0]), down(thighs[1])],
        shins: [down(shins[0]), down(shins[1])],
    }
}

/// The pelvis's, thighs' and shins' orientations of one frame (`legs` as for
/// [`frame_angles`]), for [`angles`] and [`figure`]; `None` when one is missing.
pub struct Segments {
    pub pelvis: UnitQuaternion<f64>,
    pub thighs: [UnitQuaternion<f64>; 2],
    pub shins: [UnitQuaternion<f64>; 2],
}

impl Segments {
    pub fn of_frame(
        orientations: &[Orientation],
        devices: &[Device],
        legs: &[usize; 7],
    ) -> Option<Segments> {
        let q = |k: usize| {
            let d = legs[k];
            orientations.get(d)?.to_quaternion(&devices.get(d)?.euler)
        };
        Some(Segments {
            pelvis: q(0)?,
            thighs: [q(1)?, q(4)?],
            shins: [q(2)?, q(5)?],
        })
    }

    pub fn angles(&self) -> Angles {
        angles(
            &self.pelvis,
            [&self.thighs[0], &self.thighs[1]],
            [&self.shins[0], &self.shins[1]],
        )
    }

    pub fn figure(&self) -> Figure {
        figure(
            &self.pelvis,
            [&self.thighs[0], &self.thighs[1]],
            [&self.shins[0], &self.shins[1]],
        )
    }
}

/// How sure a rule is: 0.5 at its threshold, 1 once `x` is `scale` past it.
fn margin(x: f64, threshold: f64, scale: f64) -> f64 {
    0.5 + 0.5 * ((x - threshold).abs() / scale).min(1.0)
}

/// The class of one sample's static rules, or `None` when the trunk is upright and the legs
/// straight (then the motion decides), with the confidence.
pub fn static_class(a: &Angles) -> (Option<Posture>, f64) {
    let trunk = margin(a.trunk_tilt, TRUNK_LYING_DEG, 20.0);
    if a.trunk_tilt > TRUNK_LYING_DEG {
        let thigh_max = a.thigh[0].max(a.thigh[1]);
        if thigh_max < THIGH_DOWN_DEG {
            return (
                Some(Posture::Crawling),
                trunk.min(margin(thigh_max, THIGH_DOWN_DEG, 20.0)),
            );
        }
        let facing = margin(a.facing_z.abs(), FACING_SIN, 0.3);
        let p = if a.facing_z < -FACING_SIN {
            Posture::LyingProne
        } else if a.facing_z > FACING_SIN {
            Posture::LyingSupine
        } else {
            Posture::LyingSide
        };
        return (Some(p), trunk.min(facing));
    }
    let thigh = 0.5 * (a.thigh[0] + a.thigh[1]);
    let shin = 0.5 * (a.shin[0] + a.shin[1]);
    if thigh > THIGH_CROUCH_DEG || shin > SHIN_KNEEL_DEG {
        let c = margin(thigh, THIGH_CROUCH_DEG, 20.0).max(margin(shin, SHIN_KNEEL_DEG, 20.0));
        return (Some(Posture::Crouching), trunk.min(c));
    }
    let legs = margin(thigh, THIGH_CROUCH_DEG, 20.0).min(margin(shin, SHIN_KNEEL_DEG, 20.0));
    (None, trunk.min(legs))
}

/// The class of the upright, straight-legged motion from the RMS sagittal thigh rate (deg/s)
/// and the window's smallest more-inclined shin angle (degrees).
pub fn motion_class(rms_rate: f64, min_shin: f64) -> (Posture, f64) {
    let still = margin(rms_rate, STILL_RATE_DEG_S, 15.0);
    if rms_rate < STILL_RATE_DEG_S {
        (Posture::Standing, still)
    } else if min_shin < RUN_SHIN_DEG {
        (
            Posture::Walking,
            still.min(margin(min_shin, RUN_SHIN_DEG, 10.0)),
        )
    } else {
        (
            Posture::Running,
            still.min(margin(min_shin, RUN_SHIN_DEG, 10.0)),
        )
    }
}

/// A subject's posture now.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PostureState {
    pub posture: Posture,
    /// 0.5 (at a rule's threshold) to 1.
    pub confidence: f64,
    /// Since when (stream time, seconds) the posture holds.
    pub since: f64,
}

/// One stream's classifier: the window of thigh angles, the held state and its history.
#[derive(Clone, Debug, Default)]
pub struct PostureTracker {
    /// (t, thigh pitch left and right, the more-inclined shin's angle) over the last
    /// [`WINDOW_S`].
    window: VecDeque<(f64, [f64; 2], f64)>,
    state: Option<PostureState>,
    /// A different class seen since this time (the candidate), not yet held [`HOLD_S`].
    candidate: Option<(Posture, f64)>,
    history: VecDeque<PostureState>,
}

impl PostureTracker {
    pub fn new() -> PostureTracker {
        PostureTracker::default()
    }

    /// The RMS sagittal rate of both thighs over the window, deg/s: each sample against the
    /// newest one at least [`RATE_LAG_S`] older (0 while the window spans less).
    fn rms_rate(&self) -> f64 {
        let mut sum = 0.0;
        let mut n = 0usize;
        let mut j = 0usize;
        for (i, (t1, b, _)) in self.window.iter().enumerate() {
            // Advance j to the newest sample at least the lag older than i.
            while j + 1 < i && t1 - self.window[j + 1].0 >= RATE_LAG_S {
                j += 1;
            }
            let (t0, a, _) = self.window[j];
            let dt = t1 - t0;
            if j >= i || dt < RATE_LAG_S {
                continue;
            }
            for k in 0..2 {
                let r = (b[k] - a[k]) / dt;
                sum += r * r;
                n += 1;
            }
        }
        if n == 0 { 0.0 } else { (sum / n as f64).sqrt() }
    }

    /// Feeds one sample (stream time `t`, strictly increasing) and returns the state. The first
    /// sample's class holds at once; a change holds once it lasted [`HOLD_S`].
    pub fn push(&mut self, t: f64, a: &Angles) -> PostureState {
        self.window
            .push_back((t, a.thigh_pitch, a.shin[0].max(a.shin[1])));
        while self
            .window
            .front()
            .is_some_and(|(t0, ..)| t - t0 > WINDOW_S)
        {
            self.window.pop_front();
        }
        let (stat, c_static) = static_class(a);
        let (posture, confidence) = match stat {
            Some(p) => (p, c_static),
            None => {
                let min_shin = self
                    .window
                    .iter()
                    .map(|w| w.2)
                    .fold(f64::INFINITY, f64::min);
                let (p, c) = motion_class(self.rms_rate(), min_shin);
                (p, c.min(c_static))
            }
        };
        match &mut self.state {
            None => {
                self.state = Some(PostureState {
                    posture,
                    confidence,
                    since: t,
                });
            }
            Some(s) if s.posture == posture => {
                s.confidence = confidence;
                self.candidate = None;
            }
            Some(s) => {
                let since = match self.candidate {
                    Some((p, since)) if p == posture => since,
                    _ => {
                        self.candidate = Some((posture, t));
                        t
                    }
                };
                if t - since >= HOLD_S {
                    if self.history.len() == HISTORY {
                        self.history.pop_front();
                    }
                    self.history.push_back(*s);
                    *s = PostureState {
                        posture,
                        confidence,
                        since,
                    };
                    self.candidate = None;
                }
            }
        }
        self.state.expect("set above")
    }

    /// The current state, if any sample came.
    pub fn state(&self) -> Option<PostureState> {
        self.state
    }

    /// The states before the current one, oldest first (at most [`HISTORY`]).
    pub fn history(&self) -> impl Iterator<Item = &PostureState> {
        self.history.iter()
    }
}

// ---------------------------------------------------------------------------------------------
// Sessions: angles from a frame, labels for the evaluation, the confusion matrix

/// The angles of one frame; `legs` from [`super::contact::leg_devices`] (pelvis, left thigh,
/// shin, foot, right thigh, shin, foot). `None` when an orientation is missing or invalid.
pub fn frame_angles(
    orientations: &[Orientation],
    devices: &[Device],
    legs: &[usize; 7],
) -> Option<Angles> {
    Segments::of_frame(orientations, devices, legs).map(|s| s.angles())
}

/// Labelling by the optical truth: standing where the root's horizontal speed stays under
/// this (m/s) for [`LABEL_STILL_S`] around the frame (sway and breathing move a standing
/// pelvis by millimetres a second).
pub const LABEL_STILL_SPEED: f64 = 0.1;
/// The span around a frame over which a standing label needs the speed low, seconds.
pub const LABEL_STILL_S: f64 = 1.0;
/// A frame of a walking trial is labelled walking from this speed on (m/s): a slow walk is
/// 0.6 - 0.9, a normal one 1.2 - 1.5; below it a walker is starting or stopping.
pub const LABEL_WALK_SPEED: f64 = 0.4;
/// A frame of a running trial is labelled running from this speed on (m/s): jogging is 2 - 3,
/// running 3 - 5; below it the runner is speeding up or slowing down.
pub const LABEL_RUN_SPEED: f64 = 1.8;

/// The root's horizontal speed at every frame: the centred difference over +-0.25 s (one-sided
/// at the ends). `None` where a frame has no optical position.
pub fn root_speeds(s: &CaptureSession) -> Vec<Option<f64>> {
    let f = &s.frames;
    let mut out = Vec::with_capacity(f.len());
    let (mut lo, mut hi) = (0usize, 0usize);
    for i in 0..f.len() {
        let t = f[i].t;
        while f[lo].t < t - 0.25 {
            lo += 1;
        }
        while hi + 1 < f.len() && f[hi + 1].t <= t + 0.25 {
            hi += 1;
        }
        out.push(match (f[lo].position, f[hi].position) {
            (Some(a), Some(b)) if f[hi].t > f[lo].t => {
                Some((b[0] - a[0]).hypot(b[1] - a[1]) / (f[hi].t - f[lo].t))
            }
            _ => None,
        });
    }
    out
}

/// Labels of a trial described as `described` (walking or running): standing where the root
/// is still (any trial), the described class where it moves at that class's speed, `None` in
/// between (starts, stops), without optical positions, and in the first [`WINDOW_S`] of the
/// recording (the classifier's window is still filling).
pub fn label_frames(s: &CaptureSession, described: Posture) -> Vec<Option<Posture>> {
    let v = root_speeds(s);
    let f = &s.frames;
    let mut out = Vec::with_capacity(f.len());
    let (mut lo, mut hi) = (0usize, 0usize);
    for i in 0..f.len() {
        let t = f[i].t;
        while f[lo].t < t - 0.5 * LABEL_STILL_S {
            lo += 1;
        }
        while hi + 1 < f.len() && f[hi + 1].t <= t + 0.5 * LABEL_STILL_S {
            hi += 1;
        }
        let still = v[lo..=hi]
            .iter()
            .all(|x| x.is_some_and(|x| x < LABEL_STILL_SPEED));
        out.push(match v[i] {
            None => None,
            Some(_) if t - f[0].t < WINDOW_S => None,
            Some(_) if still => Some(Posture::Standing),
            Some(x) => match described {
                Posture::Walking if x >= LABEL_WALK_SPEED => Some(Posture::Walking),
                Posture::Running if x >= LABEL_RUN_SPEED => Some(Posture::Running),
                _ => None,
            },
        });
    }
    out
}

/// The states of every frame of a session, through one [`PostureTracker`]. `None` for a frame
/// without valid leg orientations.
pub fn classify_session(s: &CaptureSession, legs: &[usize; 7]) -> Vec<Option<PostureState>> {
    let mut tr = PostureTracker::new();
    s.frames
        .iter()
        .map(|f| frame_angles(&f.orientations, &s.devices, legs).map(|a| tr.push(f.t, &a)))
        .collect()
}

/// Counts by (label, predicted class), in [`Posture::ALL`] order.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Confusion {
    pub counts: [[u64; 8]; 8],
}

impl Confusion {
    fn index(p: Posture) -> usize {
        Posture::ALL
            .iter()
            .position(|&q| q == p)
            .expect("every posture is in ALL")
    }

    pub fn add(&mut self, label: Posture, predicted: Posture) {
        self.counts[Self::index(label)][Self::index(predicted)] += 1;
    }

    pub fn get(&self, label: Posture, predicted: Posture) -> u64 {
        self.counts[Self::index(label)][Self::index(predicted)]
    }

    /// Frames labelled `label`.
    pub fn labelled(&self, label: Posture) -> u64 {
        self.counts[Self::index(label)].iter().sum()
    }

    /// Share of labelled frames classified as labelled (`NaN` with none).
    pub fn accuracy(&self) -> f64 {
        let total: u64 = self.counts.iter().flatten().sum();
        let right: u64 = (0..8).map(|i| self.counts[i][i]).sum();
        right as f64 / total as f64
    }

    /// Adds every labelled frame of one session.
    pub fn add_session(&mut self, labels: &[Option<Posture>], states: &[Option<PostureState>]) {
        for (l, s) in labels.iter().zip(states) {
            if let (Some(l), Some(s)) = (l, s) {
                self.add(*l, s.posture);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot(axis: Vector3<f64>, deg: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), deg.to_radians())
    }

    fn id() -> UnitQuaternion<f64> {
        UnitQuaternion::identity()
    }

    /// A whole body rotated by `body` with the thighs and shins bent (pitch about the
    /// pelvis's lateral axis +Y; a positive thigh pitch swings the thigh forward).
    fn pose(body: UnitQuaternion<f64>, thigh_deg: [f64; 2], shin_deg: [f64; 2]) -> Angles {
        // Rotating -Z towards +X is a negative rotation about +Y.
        let th = thigh_deg.map(|d| body * rot(Vector3::y(), -d));
        let sh = shin_deg.map(|d| body * rot(Vector3::y(), -d));
        angles(&body, [&th[0], &th[1]], [&sh[0], &sh[1]])
    }

    #[test]
    fn the_rest_pose_is_upright_with_straight_legs() {
        let a = pose(id(), [0.0, 0.0], [0.0, 0.0]);
        assert!(a.trunk_tilt.abs() < 1e-9 && a.thigh == [0.0, 0.0] && a.shin == [0.0, 0.0]);
        assert!(a.facing_z.abs() < 1e-12);
        assert_eq!(static_class(&a), (None, 1.0));
        // A thigh swung 30 degrees forward has pitch +30 and inclination 30.
        let a = pose(id(), [30.0, -20.0], [0.0, 0.0]);
        assert!((a.thigh_pitch[0] - 30.0).abs() < 1e-9, "{a:?}");
        assert!((a.thigh_pitch[1] + 20.0).abs() < 1e-9, "{a:?}");
        assert!((a.thigh[0] - 30.0).abs() < 1e-9 && (a.thigh[1] - 20.0).abs() < 1e-9);
    }

    fn close3(a: [f64; 3], b: [f64; 3]) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < 1e-9)
    }

    /// The figure's directions, derived by hand: upright with the left thigh swung 30 degrees
    /// forward, its foot end goes forward by sin 30 = 0.5 and down by cos 30. Lying supine the
    /// pelvis's front is vertical, so the heading is its up axis projected (towards the head):
    /// the trunk is then +x and the legs -x.
    #[test]
    fn the_stick_figure_points_the_segments_in_the_heading_frame() {
        let th = [rot(Vector3::y(), -30.0), id()];
        let f = figure(&id(), [&th[0], &th[1]], [&id(), &id()]);
        assert!(close3(f.trunk, [0.0, 0.0, 1.0]), "{f:?}");
        assert!(close3(f.thighs[0], [0.5, 0.0, -(0.75f64).sqrt()]), "{f:?}");
        assert!(close3(f.thighs[1], [0.0, 0.0, -1.0]) && close3(f.shins[0], [0.0, 0.0, -1.0]));
        // A heading of 90 degrees (facing +Y) changes nothing in the body's frame.
        let yaw = rot(Vector3::z(), 90.0);
        let th = [yaw * th[0], yaw];
        let g = figure(&yaw, [&th[0], &th[1]], [&yaw, &yaw]);
        assert!(close3(g.thighs[0], f.thighs[0]), "{g:?}");
        let supine = rot(Vector3::y(), -90.0);
        let f = figure(&supine, [&supine, &supine], [&supine, &supine]);
        assert!(close3(f.trunk, [1.0, 0.0, 0.0]), "{f:?}");
        assert!(close3(f.thighs[0], [-1.0, 0.0, 0.0]) && close3(f.shins[1], [-1.0, 0.0, 0.0]));
    }

    #[test]
    fn lying_on_the_back_front_and_side() {
        // Falling backwards: pitch the whole body 90 degrees about +Y (the spine +Z goes to -X,
        // the front +X goes to +Z: facing up).
        let supine = rot(Vector3::y(), -90.0);
        let a = pose(supine, [0.0, 0.0], [0.0, 0.0]);
        assert!((a.trunk_tilt - 90.0).abs() < 1e-9 && (a.facing_z - 1.0).abs() < 1e-9);
        assert_eq!(static_class(&a).0, Some(Posture::LyingSupine));
        let prone = rot(Vector3::y(), 90.0);
        assert_eq!(
            static_class(&pose(prone, [0.0, 0.0], [0.0, 0.0])).0,
            Some(Posture::LyingProne)
        );
        // On the side: roll 90 degrees about the front axis.
        let side = rot(Vector3::x(), 90.0);
        assert_eq!(
            static_class(&pose(side, [0.0, 0.0], [0.0, 0.0])).0,
            Some(Posture::LyingSide)
        );
        // Confidence: well past every threshold.
        assert_eq!(static_class(&pose(supine, [0.0, 0.0], [0.0, 0.0])).1, 1.0);
    }

    #[test]
    fn on_hands_and_knees_is_crawling() {
        // Trunk pitched forward 80 degrees, thighs hanging straight down (in the world: their
        // pitch relative to the trunk is -80), shins along the ground behind.
        let body = rot(Vector3::y(), 80.0);
        let th = rot(Vector3::y(), 0.0);
        let sh = rot(Vector3::y(), 90.0);
        let a = angles(&body, [&th, &th], [&sh, &sh]);
        assert!(a.thigh[0] < 1e-9 && (a.shin[0] - 90.0).abs() < 1e-9);
        assert_eq!(static_class(&a).0, Some(Posture::Crawling));
    }

    #[test]
    fn squatting_and_kneeling_are_crouching() {
        let squat = pose(id(), [90.0, 90.0], [-10.0, -10.0]);
        assert_eq!(static_class(&squat).0, Some(Posture::Crouching));
        // Kneeling upright: thighs vertical, shins on the ground behind (90 from vertical).
        let kneel = pose(id(), [0.0, 0.0], [-90.0, -90.0]);
        assert_eq!(static_class(&kneel).0, Some(Posture::Crouching));
        // A running stride's moment: one thigh forward 45, the other shin kicked back 80: the
        // means stay under both thresholds.
        let stride = pose(id(), [45.0, -15.0], [10.0, -80.0]);
        assert_eq!(static_class(&stride).0, None);
    }

    /// Thighs swinging sinusoidally in antiphase at `hz` strides a second with amplitude
    /// `amp` degrees, sampled at 100 Hz for 3 s: the tracker's class at the end.
    /// ... and the shins kicked back around 45 degrees by `shin_amp` in antiphase (0: straight).
    fn swing(hz: f64, amp: f64, shin_amp: f64) -> PostureState {
        let mut tr = PostureTracker::new();
        let mut s = None;
        for i in 0..300 {
            let t = i as f64 / 100.0;
            let w = (2.0 * std::f64::consts::PI * hz * t).sin();
            let a = amp * w;
            let sh = if shin_amp == 0.0 {
                [0.0, 0.0]
            } else {
                [-45.0 - shin_amp * w, -45.0 + shin_amp * w]
            };
            s = Some(tr.push(t, &pose(id(), [a, -a], sh)));
        }
        s.unwrap()
    }

    #[test]
    fn the_swing_rate_and_the_shins_tell_standing_walking_and_running() {
        // RMS of d/dt (A sin wt) is A w / sqrt 2: 1 Hz x 20 deg = 88.9 deg/s (less a few % for
        // the 0.1 s differences and the partial window); 0.2 Hz x 2 deg = 1.8.
        assert_eq!(swing(1.0, 20.0, 0.0).posture, Posture::Walking);
        assert_eq!(swing(0.2, 2.0, 0.0).posture, Posture::Standing);
        // Shins folding in antiphase around 45 +- 30 degrees: the more-inclined one never
        // leans less than 45, over RUN_SHIN_DEG: running (at a walk's thigh swing too).
        assert_eq!(swing(1.4, 40.0, 30.0).posture, Posture::Running);
        assert_eq!(swing(1.0, 20.0, 30.0).posture, Posture::Running);
        // Folding around 20 +- 15: both shins pass 20 at once (double support): walking.
        let mut tr = PostureTracker::new();
        let mut last = None;
        for i in 0..300 {
            let t = i as f64 / 100.0;
            let w = (2.0 * std::f64::consts::PI * t).sin();
            last = Some(tr.push(
                t,
                &pose(
                    id(),
                    [20.0 * w, -20.0 * w],
                    [-20.0 - 15.0 * w, -20.0 + 15.0 * w],
                ),
            ));
        }
        assert_eq!(last.unwrap().posture, Posture::Walking);
        // A constant rate: every lagged difference is that rate, so the RMS is exactly it
        // (both thighs, one forward and one back; noise-free; 0.5 deg a sample at 100 Hz).
        let mut tr = PostureTracker::new();
        for i in 0..150 {
            let t = i as f64 / 100.0;
            let a = 50.0 * t;
            tr.push(t, &pose(id(), [a - 30.0, 30.0 - a], [0.0, 0.0]));
        }
        assert!((tr.rms_rate() - 50.0).abs() < 1e-6, "{}", tr.rms_rate());
    }

    #[test]
    fn a_fall_holds_after_the_hold_time_and_goes_to_the_history() {
        let mut tr = PostureTracker::new();
        let up = pose(id(), [0.0, 0.0], [0.0, 0.0]);
        let down = pose(rot(Vector3::y(), -90.0), [0.0, 0.0], [0.0, 0.0]);
        for i in 0..100 {
            tr.push(i as f64 / 100.0, &up);
        }
        assert_eq!(tr.state().unwrap().posture, Posture::Standing);
        // Lying from t = 1.00; held from 1.30 on.
        let mut changed_at = None;
        for i in 100..200 {
            let t = i as f64 / 100.0;
            let s = tr.push(t, &down);
            if changed_at.is_none() && s.posture == Posture::LyingSupine {
                changed_at = Some(t);
                assert_eq!(s.since, 1.0);
            }
        }
        assert!((changed_at.unwrap() - 1.3).abs() < 1e-9, "{changed_at:?}");
        let h: Vec<_> = tr.history().map(|s| s.posture).collect();
        assert_eq!(h, vec![Posture::Standing]);
    }
}
