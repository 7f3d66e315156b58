//! The double-integration baseline: integrate the root acceleration twice from a known start.
//!
//! The scheme is the interval-velocity (leapfrog) one. With `h_i = t_i+1 - t_i` and the velocity
//! of an interval `v_i+1/2 = (p_i+1 - p_i) / h_i`, the acceleration of an interior frame is the
//! second divided difference
//!
//! ```text
//! a_i = (v_i+1/2 - v_i-1/2) / ((t_i+1 - t_i-1) / 2),
//! ```
//!
//! and [`double_integrate`] runs it backwards: `v_1/2 = v0`, `q_0 = p0`,
//! `v_i+1/2 = v_i-1/2 + a_i (t_i+1 - t_i-1) / 2`, `q_i+1 = q_i + v_i+1/2 h_i`. Integrating
//! [`true_root_acceleration`] from [`initial_velocity`] therefore gives back the true positions up to
//! rounding, on any time grid: every error of the baseline comes from the sensor, not the scheme.
//!
//! `v0` is the velocity of the *first interval* (`(p_1 - p_0) / h_0`), not the instantaneous
//! velocity at `t_0`. Frames `0` and `T` have no acceleration in the scheme; their values are
//! never read.
//!
//! Pure computation, no I/O.

use super::session::{AccelerationFrame, CaptureSession};
use nalgebra::{UnitQuaternion, Vector3};

/// Standard gravity in m/s^2, as removed from a raw accelerometer.
pub const GRAVITY: f64 = 9.81;

#[inline]
fn axpy(y: [f64; 3], a: f64, x: [f64; 3]) -> [f64; 3] {
    [y[0] + a * x[0], y[1] + a * x[1], y[2] + a * x[2]]
}

#[inline]
fn interval_velocity(times: &[f64], positions: &[[f64; 3]], i: usize) -> [f64; 3] {
    let h = times[i + 1] - times[i];
    let (a, b) = (positions[i], positions[i + 1]);
    [(b[0] - a[0]) / h, (b[1] - a[1]) / h, (b[2] - a[2]) / h]
}

/// The root acceleration implied by the positions: the second divided difference above for each
/// interior frame; frames `0` and `T` copy their neighbour `1` and `T - 1`. All zeros for fewer than
/// three frames. `times` must increase strictly.
///
/// # Panics
/// When `times` and `positions` differ in length.
pub fn true_root_acceleration(times: &[f64], positions: &[[f64; 3]]) -> Vec<[f64; 3]> {
    assert_eq!(
        times.len(),
        positions.len(),
        "times and positions must have the same number of frames"
    );
    let n = times.len();
    if n < 3 {
        return vec![[0.0; 3]; n];
    }
    let mut acc = vec![[0.0; 3]; n];
    let mut v_before = interval_velocity(times, positions, 0);
    for i in 1..n - 1 {
        let v_after = interval_velocity(times, positions, i);
        let half = 0.5 * (times[i + 1] - times[i - 1]);
        acc[i] = [
            (v_after[0] - v_before[0]) / half,
            (v_after[1] - v_before[1]) / half,
            (v_after[2] - v_before[2]) / half,
        ];
        v_before = v_after;
    }
    acc[0] = acc[1];
    acc[n - 1] = acc[n - 2];
    acc
}

/// The velocity of the first interval, `(p_1 - p_0) / (t_1 - t_0)`: the start the baseline is
/// given (BENCHMARK.md: "the true velocity, first two frames"). Zero for fewer than two frames.
///
/// # Panics
/// When `times` and `positions` differ in length.
pub fn initial_velocity(times: &[f64], positions: &[[f64; 3]]) -> [f64; 3] {
    assert_eq!(
        times.len(),
        positions.len(),
        "times and positions must have the same number of frames"
    );
    if times.len() < 2 {
        return [0.0; 3];
    }
    interval_velocity(times, positions, 0)
}

/// Integrates the accelerations twice with the leapfrog scheme of the module documentation, from
/// position `p0` and first-interval velocity `v0`. One position per time (empty for no times,
/// `[p0]` for one); `accel[0]` and `accel[T]` are not used.
///
/// # Panics
/// When `times` and `accel` differ in length.
pub fn double_integrate(
    times: &[f64],
    accel: &[[f64; 3]],
    p0: [f64; 3],
    v0: [f64; 3],
) -> Vec<[f64; 3]> {
    assert_eq!(
        times.len(),
        accel.len(),
        "times and accelerations must have the same number of frames"
    );
    let n = times.len();
    let mut q = Vec::with_capacity(n);
    if n == 0 {
        return q;
    }
    q.push(p0);
    if n == 1 {
        return q;
    }
    let mut v = v0;
    let mut p = axpy(p0, times[1] - times[0], v);
    q.push(p);
    for i in 1..n - 1 {
        v = axpy(v, 0.5 * (times[i + 1] - times[i - 1]), accel[i]);
        p = axpy(p, times[i + 1] - times[i], v);
        q.push(p);
    }
    q
}

/// The world-frame linear acceleration from a raw accelerometer: `q f - (0, 0, GRAVITY)`, where `q`
/// rotates the device frame to the world frame and `f` is the specific force in the device frame
/// (at rest and level it reads `(0, 0, +9.81)`, so the result is zero).
pub fn world_acceleration_from_sensor(
    q: &UnitQuaternion<f64>,
    specific_force: [f64; 3],
) -> [f64; 3] {
    let w = q * Vector3::from(specific_force);
    [w.x, w.y, w.z - GRAVITY]
}

/// Why [`baseline_for_session`] cannot run. Frame errors name the frame index.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BaselineError {
    /// Fewer than two frames: nothing to integrate.
    #[error("frames: the baseline needs at least 2 frames, got {frames}")]
    TooFewFrames { frames: usize },
    /// A frame has no root acceleration.
    #[error("frame {index}: acceleration: missing; the baseline needs it on every frame")]
    MissingAcceleration { index: usize },
    /// A frame's acceleration is NaN or infinite.
    #[error("frame {index}: acceleration: must be finite, got {value:?}")]
    NonFiniteAcceleration { index: usize, value: [f64; 3] },
    /// A frame's time is not finite or does not follow the previous one.
    #[error("frame {index}: t: {message}")]
    Time { index: usize, message: String },
    /// The start position or velocity is not finite.
    #[error("{what}: must be finite, got {value:?}")]
    NonFiniteStart { what: &'static str, value: [f64; 3] },
    /// Sensor-frame acceleration, but the heading device is not one of the devices.
    #[error("heading_device: {name:?} is not one of the devices")]
    NoHeadingDevice { name: String },
    /// Sensor-frame acceleration, but the heading device's orientation on a frame is missing or not
    /// a rotation.
    #[error("frame {index}: orientation of heading device {device:?} is missing or not a rotation")]
    BadOrientation { index: usize, device: String },
}

/// The double-integration baseline of a session, from position `p0` and first-interval velocity
/// `v0`: every frame's `acceleration`, rotated to the world frame by the heading device's
/// orientation and freed of gravity first when the session's acceleration is in the
/// [`AccelerationFrame::Sensor`] frame, then [`double_integrate`]d over the frame times.
///
/// Checks only what it uses: at least two frames, finite strictly increasing times, a finite
/// acceleration on every frame, finite `p0` and `v0`, and (sensor frame) a valid heading-device
/// orientation on every frame.
pub fn baseline_for_session(
    s: &CaptureSession,
    p0: [f64; 3],
    v0: [f64; 3],
) -> Result<Vec<[f64; 3]>, BaselineError> {
    let n = s.frames.len();
    if n < 2 {
        return Err(BaselineError::TooFewFrames { frames: n });
    }
    for (what, value) in [("p0", p0), ("v0", v0)] {
        if !value.iter().all(|x| x.is_finite()) {
            return Err(BaselineError::NonFiniteStart { what, value });
        }
    }
    let sensor = s.acceleration_frame == AccelerationFrame::Sensor;
    let heading = if sensor {
        match s.heading_device_index() {
            Some(d) => Some(d),
            None => {
                return Err(BaselineError::NoHeadingDevice {
                    name: s.heading_device.clone(),
                });
            }
        }
    } else {
        None
    };

    let mut times = Vec::with_capacity(n);
    let mut accel = Vec::with_capacity(n);
    for (index, f) in s.frames.iter().enumerate() {
        if !f.t.is_finite() {
            return Err(BaselineError::Time {
                index,
                message: format!("must be finite, got {}", f.t),
            });
        }
        if let Some(&prev) = times.last()
            && f.t <= prev
        {
            return Err(BaselineError::Time {
                index,
                message: format!("times must increase: {} follows {prev}", f.t),
            });
        }
        times.push(f.t);
        let a = f
            .acceleration
            .ok_or(BaselineError::MissingAcceleration { index })?;
        if !a.iter().all(|x| x.is_finite()) {
            return Err(BaselineError::NonFiniteAcceleration { index, value: a });
        }
        let a = match heading {
            Some(d) => {
                let device = &s.devices[d];
                let q = f
                    .orientations
                    .get(d)
                    .and_then(|o| o.to_quaternion(&device.euler))
                    .ok_or_else(|| BaselineError::BadOrientation {
                        index,
                        device: device.name.clone(),
                    })?;
                world_acceleration_from_sensor(&q, a)
            }
            None => a,
        };
        accel.push(a);
    }
    Ok(double_integrate(&times, &accel, p0, v0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::Axis;
    use crate::core::rng::Rng;
    use crate::core::session::Orientation;
    use crate::core::session::tests::tiny_session;
    use std::f64::consts::PI;

    fn max_distance(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| {
                ((x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2) + (x[2] - y[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max)
    }

    /// A smooth random path (sums of sinusoids plus a drift) sampled at irregular times around
    /// 30 fps (steps between 1/60 and 1/20 s).
    fn smooth_trial(rng: &mut Rng, n: usize) -> (Vec<f64>, Vec<[f64; 3]>) {
        let mut times = Vec::with_capacity(n);
        let mut t = rng.uniform();
        for _ in 0..n {
            times.push(t);
            t += (0.5 + rng.uniform()) / 30.0;
        }
        let mut terms = Vec::new();
        for axis in 0..3 {
            for _ in 0..3 {
                terms.push((
                    axis,
                    rng.gauss(0.5),
                    0.5 + 6.0 * rng.uniform(),
                    rng.uniform() * 6.0,
                ));
            }
        }
        let drift = [rng.gauss(1.0), rng.gauss(1.0), 0.0];
        let positions = times
            .iter()
            .map(|&t| {
                let mut p = [drift[0] * t, drift[1] * t, 1.0 + drift[2] * t];
                for &(axis, amp, omega, phase) in &terms {
                    p[axis] += amp * (omega * t + phase).sin();
                }
                p
            })
            .collect();
        (times, positions)
    }

    /// The scheme inverts the second difference exactly, so on 300 irregular frames the only error
    /// is rounding (about 1e-13 here), far below the 1e-9 tolerance.
    #[test]
    fn integrating_the_true_acceleration_reproduces_the_path() {
        let mut rng = Rng::new(7);
        for _ in 0..5 {
            let (times, truth) = smooth_trial(&mut rng, 300);
            let acc = true_root_acceleration(&times, &truth);
            assert_eq!(acc.len(), truth.len());
            assert_eq!(acc[0], acc[1]);
            assert_eq!(acc[299], acc[298]);
            let v0 = initial_velocity(&times, &truth);
            let q = double_integrate(&times, &acc, truth[0], v0);
            assert!(
                max_distance(&q, &truth) < 1e-9,
                "{}",
                max_distance(&q, &truth)
            );
        }
    }

    /// For `p(t) = p0 + u t + a t^2 / 2` the interval velocity is `a (t_i + t_i+1) / 2 + u`, so the
    /// second divided difference is exactly `a` on any grid, whatever the spacing.
    #[test]
    fn the_acceleration_of_a_parabola_is_its_constant_on_an_irregular_grid() {
        let times = [0.0, 0.1, 0.35, 0.4, 1.0, 1.7];
        let a = [1.0, -2.0, 0.5];
        let u = [0.3, 0.0, -1.0];
        let p: Vec<[f64; 3]> = times
            .iter()
            .map(|&t| std::array::from_fn(|k| u[k] * t + 0.5 * a[k] * t * t))
            .collect();
        for acc in true_root_acceleration(&times, &p) {
            for k in 0..3 {
                assert!((acc[k] - a[k]).abs() < 1e-12, "{acc:?}");
            }
        }
        assert_eq!(
            true_root_acceleration(&times[..2], &p[..2]),
            vec![[0.0; 3]; 2]
        );
        assert_eq!(initial_velocity(&times[..1], &p[..1]), [0.0; 3]);
    }

    /// Constant `a` on a uniform grid `h`, `T` steps: `v_i+1/2 = v0 + i a h`, so
    /// `q_T = p0 + h sum_{i<T} (v0 + i a h) = p0 + v0 T h + a h^2 T (T - 1) / 2`, which is the
    /// continuous `p0 + v0 tau + a tau^2 / 2` (`tau = T h`) minus `a tau h / 2`: the scheme treats
    /// `v0` as the velocity of the first interval, i.e. at `t = h / 2`. With `h = 0.5`, `T = 4`:
    /// `q_T = p0 + 2 v0 + 1.5 a`. Started instead from the first-interval velocity of the true
    /// parabola, `v0 + a h / 2`, it lands on the continuous `p0 + 2 v0 + 2 a` exactly.
    #[test]
    fn constant_acceleration_gives_the_hand_derived_leapfrog_position() {
        let times = [0.0, 0.5, 1.0, 1.5, 2.0];
        let a = [1.0, -2.0, 0.5];
        let p0 = [1.0, 2.0, 3.0];
        let v0 = [0.3, 0.0, -1.0];
        let q = double_integrate(&times, &[a; 5], p0, v0);
        assert_eq!(q.len(), 5);
        assert_eq!(q[0], p0);
        let q_t = q[4];
        for k in 0..3 {
            assert!(
                (q_t[k] - (p0[k] + 2.0 * v0[k] + 1.5 * a[k])).abs() < 1e-12,
                "{q_t:?}"
            );
        }
        let v_half: [f64; 3] = std::array::from_fn(|k| v0[k] + a[k] * 0.25);
        let q = double_integrate(&times, &[a; 5], p0, v_half);
        for k in 0..3 {
            assert!((q[4][k] - (p0[k] + 2.0 * v0[k] + 2.0 * a[k])).abs() < 1e-12);
        }
        assert!(double_integrate(&[], &[], p0, v0).is_empty());
        assert_eq!(double_integrate(&[3.0], &[a], p0, v0), vec![p0]);
    }

    /// Level and at rest the accelerometer reads `(0, 0, 9.81)`, which is all gravity: zero. Yawed
    /// 90 degrees the device's `x` points along world `y` (and its `z` stays up), so a reading of
    /// `(1, 0, 9.81)` is `(0, 1, 9.81)` in the world, `(0, 1, 0)` without gravity.
    #[test]
    fn a_sensor_frame_reading_is_rotated_to_the_world_and_freed_of_gravity() {
        let level = UnitQuaternion::identity();
        let a = world_acceleration_from_sensor(&level, [0.0, 0.0, GRAVITY]);
        assert!(a.iter().all(|x| x.abs() < 1e-15), "{a:?}");
        let yawed = Axis::Z.rotation(PI / 2.0);
        let a = world_acceleration_from_sensor(&yawed, [1.0, 0.0, GRAVITY]);
        let expect = [0.0, 1.0, 0.0];
        for k in 0..3 {
            assert!((a[k] - expect[k]).abs() < 1e-12, "{a:?}");
        }
    }

    /// A world-frame session carrying its true acceleration integrates back to its positions.
    #[test]
    fn a_world_frame_session_integrates_back_to_its_path() {
        let mut s = tiny_session(12);
        let times: Vec<f64> = s.frames.iter().map(|f| f.t).collect();
        let truth: Vec<[f64; 3]> = s.frames.iter().map(|f| f.position.unwrap()).collect();
        for (f, a) in s
            .frames
            .iter_mut()
            .zip(true_root_acceleration(&times, &truth))
        {
            f.acceleration = Some(a);
        }
        let q = baseline_for_session(&s, truth[0], initial_velocity(&times, &truth)).unwrap();
        assert!(max_distance(&q, &truth) < 1e-12);
    }

    /// Sensor frame, pelvis yawed 90 degrees (ZYX Euler `(pi/2, 0, 0)`), reading `(1, 0, 9.81)` on
    /// every frame: the world acceleration is `(0, 1, 0)` throughout. With `h = 0.1`, `T = 4`,
    /// `p0 = (0, 0, 1)` and `v0 = (0.5, 0, 0)` the hand formula above gives
    /// `q_4 = p0 + v0 (0.4) + a (0.01)(6) = (0.2, 0.06, 1)`.
    #[test]
    fn a_sensor_frame_session_is_rotated_by_the_heading_device() {
        let mut s = tiny_session(5);
        s.acceleration_frame = AccelerationFrame::Sensor;
        for f in &mut s.frames {
            f.orientations[0] = Orientation::Euler([PI / 2.0, 0.0, 0.0]);
            f.acceleration = Some([1.0, 0.0, GRAVITY]);
        }
        s.validate().unwrap();
        let q = baseline_for_session(&s, [0.0, 0.0, 1.0], [0.5, 0.0, 0.0]).unwrap();
        assert_eq!(q.len(), 5);
        let expect = [0.2, 0.06, 1.0];
        for k in 0..3 {
            assert!((q[4][k] - expect[k]).abs() < 1e-12, "{:?}", q[4]);
        }
    }

    #[test]
    fn sessions_the_baseline_cannot_use_name_the_problem() {
        let mut s = tiny_session(5);
        for f in &mut s.frames {
            f.acceleration = Some([0.0; 3]);
        }
        s.frames[2].acceleration = None;
        let e = baseline_for_session(&s, [0.0; 3], [0.0; 3]).unwrap_err();
        assert_eq!(e, BaselineError::MissingAcceleration { index: 2 });
        assert!(e.to_string().starts_with("frame 2: acceleration"), "{e}");

        s.frames[2].acceleration = Some([0.0, f64::NAN, 0.0]);
        assert!(matches!(
            baseline_for_session(&s, [0.0; 3], [0.0; 3]),
            Err(BaselineError::NonFiniteAcceleration { index: 2, .. })
        ));
        s.frames[2].acceleration = Some([0.0; 3]);

        assert!(matches!(
            baseline_for_session(&s, [0.0; 3], [f64::NAN, 0.0, 0.0]),
            Err(BaselineError::NonFiniteStart { what: "v0", .. })
        ));

        let mut t = s.clone();
        t.frames[3].t = t.frames[2].t;
        assert!(matches!(
            baseline_for_session(&t, [0.0; 3], [0.0; 3]),
            Err(BaselineError::Time { index: 3, .. })
        ));

        let mut t = s.clone();
        t.frames.truncate(1);
        assert_eq!(
            baseline_for_session(&t, [0.0; 3], [0.0; 3]),
            Err(BaselineError::TooFewFrames { frames: 1 })
        );

        let mut t = s.clone();
        t.acceleration_frame = AccelerationFrame::Sensor;
        t.frames[4].orientations[0] = Orientation::Quat([0.0; 4]);
        assert_eq!(
            baseline_for_session(&t, [0.0; 3], [0.0; 3]),
            Err(BaselineError::BadOrientation {
                index: 4,
                device: "pelvis".into()
            })
        );
        t.heading_device = "nobody".into();
        assert!(matches!(
            baseline_for_session(&t, [0.0; 3], [0.0; 3]),
            Err(BaselineError::NoHeadingDevice { .. })
        ));
        // A world-frame session ignores orientations and the heading device altogether.
        t.acceleration_frame = AccelerationFrame::World;
        assert_eq!(
            baseline_for_session(&t, [0.0; 3], [0.0; 3]).unwrap().len(),
            5
        );
    }
}
