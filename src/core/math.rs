//! Rotations and angles: angle wrapping, Tait–Bryan Euler conventions, heading (yaw) extraction.
//!
//! The world frame of posetrack is right-handed and **Z-up**: `x` and `y` span the horizontal plane,
//! `z` points up. A device frame is aligned with the world frame when the subject stands in the rest
//! pose facing `+x` (so `x` is forward, `y` is left and `z` is up). The heading of a device is the yaw
//! of its forward (`x`) axis projected on the horizontal plane, counter-clockwise from `+x`.
//!
//! Nothing here allocates or does I/O.

use nalgebra::{Matrix3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

/// Wraps an angle in radians to `[-pi, pi]`.
///
/// Values already inside the interval are returned unchanged (bit for bit), so wrapping is idempotent.
/// Non-finite input is returned as is.
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    if (-PI..=PI).contains(&a) || !a.is_finite() {
        return a;
    }
    // rem_euclid can land on exactly -pi for +pi + 2k pi; both ends are allowed.
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// A rotation axis of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    /// Index of the axis (x = 0, y = 1, z = 2).
    #[inline]
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }

    /// The unit vector of the axis.
    pub fn unit(self) -> Unit<Vector3<f64>> {
        match self {
            Axis::X => Vector3::x_axis(),
            Axis::Y => Vector3::y_axis(),
            Axis::Z => Vector3::z_axis(),
        }
    }

    /// Rotation by `angle` radians about this axis.
    #[inline]
    pub fn rotation(self, angle: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&self.unit(), angle)
    }

    /// Parses `x`, `X`, `y`, ... into an axis.
    pub fn from_char(c: char) -> Option<Axis> {
        match c.to_ascii_lowercase() {
            'x' => Some(Axis::X),
            'y' => Some(Axis::Y),
            'z' => Some(Axis::Z),
            _ => None,
        }
    }
}

/// An intrinsic Tait–Bryan Euler convention: three distinct axes, applied as
/// `R = R_a(first) * R_b(second) * R_c(third)` (rotate about `a`, then about the new `b`, then about
/// the newest `c`). Angles are stored in that order.
///
/// The default, `ZYX`, is the one of BENCHMARK.md: yaw about the vertical axis first, then pitch,
/// then roll. Written and parsed as three letters, e.g. `"ZYX"`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct EulerConvention {
    axes: [Axis; 3],
}

impl Default for EulerConvention {
    fn default() -> Self {
        EulerConvention::ZYX
    }
}

/// Error for an Euler convention string that is not three distinct axes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid Euler convention {0:?}: expected three distinct axes such as \"ZYX\"")]
pub struct EulerConventionError(pub String);

impl EulerConvention {
    /// Yaw (Z), pitch (Y), roll (X): the default.
    pub const ZYX: EulerConvention = EulerConvention {
        axes: [Axis::Z, Axis::Y, Axis::X],
    };

    /// Yaw (Z), roll (X), pitch (Y): yaw first like [`EulerConvention::ZYX`], but with the
    /// sagittal flexion about the lateral `y` axis last. The middle angle of a Tait–Bryan sequence is
    /// the one confined to `[-pi/2, pi/2]`, near whose ends the other two are ill-conditioned (gimbal
    /// lock); for leg segments the middle angle should be the one of smallest range, ab/adduction
    /// about `x` (under 60 degrees in the S16 and long-walk captures), not flexion (shins and feet
    /// pitch by up to 89 degrees, where ZYX's yaw and roll jump by tens of degrees per frame).
    pub const ZXY: EulerConvention = EulerConvention {
        axes: [Axis::Z, Axis::X, Axis::Y],
    };

    /// Builds a convention from three distinct axes.
    pub fn new(axes: [Axis; 3]) -> Result<Self, EulerConventionError> {
        if axes[0] == axes[1] || axes[1] == axes[2] || axes[0] == axes[2] {
            return Err(EulerConventionError(format!("{:?}", axes)));
        }
        Ok(EulerConvention { axes })
    }

    /// The three axes in order of application.
    pub fn axes(&self) -> [Axis; 3] {
        self.axes
    }

    /// True when the sequence is a cyclic permutation of XYZ.
    fn cyclic(&self) -> bool {
        let [i, j, _] = self.axes.map(Axis::index);
        (j + 3 - i) % 3 == 1
    }

    /// The rotation for angles `[first, second, third]` in radians.
    pub fn to_quaternion(&self, angles: [f64; 3]) -> UnitQuaternion<f64> {
        // `0.5 * a` is `a / 2` exactly, as nalgebra's `from_axis_angle` halves it.
        let sc = angles.map(|a| (0.5 * a).sin_cos());
        self.compose_halves(sc.map(|v| v.0), sc.map(|v| v.1))
    }

    /// The angles `[first, second, third]` of a rotation, the first and third in `[-pi, pi]`, the
    /// second in `[-pi/2, pi/2]`. At gimbal lock (second angle at +-pi/2) the third angle is set to
    /// zero and the first carries the whole rotation about the locked axis.
    pub fn from_quaternion(&self, q: &UnitQuaternion<f64>) -> [f64; 3] {
        self.from_matrix(q.to_rotation_matrix().matrix())
    }

    /// As [`EulerConvention::from_quaternion`], from a rotation matrix.
    pub fn from_matrix(&self, m: &Matrix3<f64>) -> [f64; 3] {
        let [i, j, k] = self.axes.map(Axis::index);
        let s = if self.cyclic() { 1.0 } else { -1.0 };
        let sb = (s * m[(i, k)]).clamp(-1.0, 1.0);
        let b = sb.asin();
        if sb.abs() < 1.0 - 1e-12 {
            let a = (-s * m[(j, k)]).atan2(m[(k, k)]);
            let c = (-s * m[(i, j)]).atan2(m[(i, i)]);
            [a, b, c]
        } else {
            // Gimbal lock: R = R_i(a) R_j(+-pi/2) R_k(c) depends only on a +- c; put it all in a.
            let a = (s * m[(k, j)]).atan2(m[(j, j)]);
            [a, b, 0.0]
        }
    }
}

impl EulerConvention {
    /// The rotation for angles whose halves have the sines `s` and cosines `c`: the product of
    /// the three axis rotations `(cos h, sin h u)` (nalgebra's `from_axis_angle`, to the bit).
    /// [`EulerConvention::to_quaternion`] calls it with the standard library's sines; contact
    /// odometry with a batch's ([`sin_cos_many`]).
    #[inline]
    pub fn compose_halves(&self, s: [f64; 3], c: [f64; 3]) -> UnitQuaternion<f64> {
        let q = |i: usize| {
            let u = self.axes[i].unit().into_inner() * s[i];
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(c[i], u.x, u.y, u.z))
        };
        q(0) * q(1) * q(2)
    }

    /// The convention with its axis indices and sign worked out once, for converting many
    /// quaternions (see [`EulerPlan::from_wxyz`]).
    pub fn plan(&self) -> EulerPlan {
        let [i, j, k] = self.axes.map(Axis::index);
        EulerPlan { i, j, k }
    }
}

/// An [`EulerConvention`] prepared for the tracker's per-sample conversion of quaternions to
/// angles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EulerPlan {
    i: usize,
    j: usize,
    k: usize,
}

impl EulerPlan {
    /// The angles of the quaternion `[w, x, y, z]` in the planned convention: bit for bit what
    /// `quat_from_wxyz` followed by [`EulerConvention::from_quaternion`] gives (the same
    /// normalisation, nalgebra's rotation-matrix formulas and [`EulerConvention::from_matrix`],
    /// operation for operation), and `[NaN; 3]` where `quat_from_wxyz` refuses the quaternion
    /// (as `Orientation::to_euler` does), without building the intermediate values.
    #[inline]
    pub fn from_wxyz(&self, q: [f64; 4]) -> [f64; 3] {
        self.from_wxyz_norm2(q, q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    }

    /// As [`EulerPlan::from_wxyz`], given `n2 = w w + x x + y y + z z` (summed in that order).
    /// The convention is dispatched to a copy with constant axes, which computes only the five
    /// matrix entries it reads.
    #[inline]
    pub fn from_wxyz_norm2(&self, q: [f64; 4], n2: f64) -> [f64; 3] {
        match (self.i, self.j, self.k) {
            (2, 0, 1) => from_wxyz_fixed::<2, 0, 1>(q, n2),
            (2, 1, 0) => from_wxyz_fixed::<2, 1, 0>(q, n2),
            (0, 1, 2) => from_wxyz_fixed::<0, 1, 2>(q, n2),
            (0, 2, 1) => from_wxyz_fixed::<0, 2, 1>(q, n2),
            (1, 0, 2) => from_wxyz_fixed::<1, 0, 2>(q, n2),
            _ => from_wxyz_fixed::<1, 2, 0>(q, n2),
        }
    }
}

/// [`EulerPlan::from_wxyz_norm2`] for the axes `I, J, K`.
#[inline(always)]
fn from_wxyz_fixed<const I: usize, const J: usize, const K: usize>(
    q: [f64; 4],
    n2: f64,
) -> [f64; 3] {
    let n = n2.sqrt();
    if !n.is_finite() || n < 1e-12 {
        return [f64::NAN; 3];
    }
    let (w, i, j, k) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    // `UnitQuaternion::to_rotation_matrix` (nalgebra 0.35), row-major.
    let ww = w * w;
    let ii = i * i;
    let jj = j * j;
    let kk = k * k;
    let ij = i * j * 2.0;
    let wk = w * k * 2.0;
    let wj = w * j * 2.0;
    let ik = i * k * 2.0;
    let jk = j * k * 2.0;
    let wi = w * i * 2.0;
    let m = [
        [ww + ii - jj - kk, ij - wk, wj + ik],
        [wk + ij, ww - ii + jj - kk, jk - wi],
        [ik - wj, wi + jk, ww - ii - jj + kk],
    ];
    // `EulerConvention::from_matrix`.
    let s = if (J + 3 - I) % 3 == 1 { 1.0 } else { -1.0 };
    let sb = (s * m[I][K]).clamp(-1.0, 1.0);
    let pitch = sb.asin();
    if sb.abs() < 1.0 - 1e-12 {
        let first = (-s * m[J][K]).atan2(m[K][K]);
        let third = (-s * m[I][J]).atan2(m[I][I]);
        [first, pitch, third]
    } else {
        let first = (s * m[K][J]).atan2(m[J][J]);
        [first, pitch, 0.0]
    }
}

impl fmt::Display for EulerConvention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for a in self.axes {
            let c = match a {
                Axis::X => 'X',
                Axis::Y => 'Y',
                Axis::Z => 'Z',
            };
            write!(f, "{c}")?;
        }
        Ok(())
    }
}

impl FromStr for EulerConvention {
    type Err = EulerConventionError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let chars: Vec<char> = s.trim().chars().collect();
        if chars.len() != 3 {
            return Err(EulerConventionError(s.to_string()));
        }
        let mut axes = [Axis::X; 3];
        for (slot, c) in axes.iter_mut().zip(chars) {
            *slot = Axis::from_char(c).ok_or_else(|| EulerConventionError(s.to_string()))?;
        }
        EulerConvention::new(axes).map_err(|_| EulerConventionError(s.to_string()))
    }
}

impl Serialize for EulerConvention {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for EulerConvention {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Heading (yaw) of a rotation: the angle of its forward (`x`) axis projected on the horizontal
/// plane, counter-clockwise from world `+x`, in `[-pi, pi]`.
#[inline]
pub fn heading_of(q: &UnitQuaternion<f64>) -> f64 {
    let f = q * Vector3::x();
    f.y.atan2(f.x)
}

/// Rotates the horizontal components of `v` by `angle` about the vertical axis, leaving `z` alone.
#[inline]
pub fn rotate_z(v: [f64; 3], angle: f64) -> [f64; 3] {
    let (s, c) = angle.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}

/// Builds a unit quaternion from `[w, x, y, z]`, normalising it. Returns `None` for a zero or
/// non-finite quaternion.
pub fn quat_from_wxyz(q: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    Some(UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
        q[0] / n,
        q[1] / n,
        q[2] / n,
        q[3] / n,
    )))
}

/// The `[w, x, y, z]` components of a unit quaternion.
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Change of axes from a Y-up mocap frame (subject facing `+Z`, left `+X`) to the posetrack world
/// frame (Z-up, facing `+x`, left `+y`): `(x, y, z)_src -> (z, x, y)_world`. A cyclic permutation, so
/// handedness is kept.
#[inline]
pub fn y_up_to_world(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.z, v.x, v.y)
}

/// The rotation `P R P^T` that expresses a Y-up source-frame rotation in the world frame.
#[inline]
pub fn y_up_rotation_to_world(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    // The permutation (x,y,z) -> (z,x,y) is itself a rotation by 120 degrees about (1,1,1).
    let p = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(0.5, 0.5, 0.5, 0.5));
    p * q * p.inverse()
}

/// Above this magnitude [`sin_cos_many`] hands an entry to the standard library: the range
/// reduction there is exact only for `|j| <= 2` quarter turns (`j (pi/2)_hi` is then exact, a
/// multiplication by 1 or 2), which covers `|x| <= 5 pi / 4 = 3.93`; the half-angles of Euler
/// angles in `[-pi, pi]` are within `pi / 2`.
pub const SIN_COS_FAST_LIMIT: f64 = 3.9;

/// The sine and cosine of every entry of `x`, into `s` and `c`: a branch-free polynomial the
/// compiler vectorises (with AVX2 when the CPU has it, four lanes; without fused multiply-adds, so
/// both paths round identically), and the standard library for any entry beyond
/// [`SIN_COS_FAST_LIMIT`] or not finite. Within 2 ulp of `f64::sin_cos` (tested); the
/// tracker's contact odometry converts 21 angles a sample with it instead of 21 calls.
pub fn sin_cos_many<const N: usize>(x: &[f64; N], s: &mut [f64; N], c: &mut [f64; N]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { sin_cos_many_avx2(x, s, c) };
            return;
        }
    }
    sin_cos_body(x, s, c);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sin_cos_many_avx2<const N: usize>(x: &[f64; N], s: &mut [f64; N], c: &mut [f64; N]) {
    sin_cos_body(x, s, c);
}

/// The body of [`sin_cos_many`]. With `j` the nearest whole number of quarter turns in `x`
/// (rounded by adding and subtracting 1.5 2^52, which leaves the integer part in the last bits),
/// `r = x - j pi/2` in two parts (`r` within `pi/4`), and Taylor series to the 17th and 18th
/// powers: the first term left out is `r^19 / 19! < 1e-19` at `pi/4`, under half an ulp of the
/// smallest result there (0.707). Then the quarter turns: `j = 0: (s, c)`, `1: (c, -s)`, `-1:
/// (-c, s)`, `+-2: (-s, -c)`.
#[inline(always)]
fn sin_cos_body<const N: usize>(x: &[f64; N], s: &mut [f64; N], c: &mut [f64; N]) {
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52
    const PIO2_HI: f64 = std::f64::consts::FRAC_PI_2;
    // pi/2 - PIO2_HI: pi/2 = 1.57079632679489661923132169163975144..., PIO2_HI is
    // 1.5707963267948965579989817342720925807952880859375 exactly.
    const PIO2_LO: f64 = 6.123_233_995_736_766e-17;
    // The series' coefficients from the highest power down: sine `(-1)^k / (2k + 1)!` for k = 8
    // to 1 (17! down to 3!), cosine `(-1)^k / (2k)!` for k = 9 to 2 (18! down to 4!).
    const SIN: [f64; 8] = [
        1.0 / 355_687_428_096_000.0,
        -1.0 / 1_307_674_368_000.0,
        1.0 / 6_227_020_800.0,
        -1.0 / 39_916_800.0,
        1.0 / 362_880.0,
        -1.0 / 5_040.0,
        1.0 / 120.0,
        -1.0 / 6.0,
    ];
    const COS: [f64; 8] = [
        -1.0 / 6_402_373_705_728_000.0,
        1.0 / 20_922_789_888_000.0,
        -1.0 / 87_178_291_200.0,
        1.0 / 479_001_600.0,
        -1.0 / 3_628_800.0,
        1.0 / 40_320.0,
        -1.0 / 720.0,
        1.0 / 24.0,
    ];
    let mut all_fast = true;
    for i in 0..N {
        let v = x[i];
        all_fast &= v.abs() <= SIN_COS_FAST_LIMIT;
        let j = (v * std::f64::consts::FRAC_2_PI + ROUND) - ROUND;
        let r = (v - j * PIO2_HI) - j * PIO2_LO;
        let z = r * r;
        let mut ps = SIN[0];
        let mut pc = COS[0];
        for k in 1..8 {
            ps = ps * z + SIN[k];
            pc = pc * z + COS[k];
        }
        let sr = r + r * z * ps;
        let cr = (1.0 - 0.5 * z) + z * z * pc;
        let a = j.abs();
        let odd = a == 1.0;
        let even_sign = 1.0 - a; // 1 for j = 0, -1 for j = +-2
        s[i] = if odd { j * cr } else { even_sign * sr };
        c[i] = if odd { -j * sr } else { even_sign * cr };
    }
    if !all_fast {
        for i in 0..N {
            // NaN fails the test too and goes to the standard library (NaN out).
            if x[i].abs() <= SIN_COS_FAST_LIMIT {
                continue;
            }
            (s[i], c[i]) = x[i].sin_cos();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [&str; 6] = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"];

    /// Wrapping is identity inside [-pi, pi] and subtracts whole turns outside; the hand-derived
    /// cases straddle the +-pi seam, where a naive difference of two headings would be off by 2 pi.
    #[test]
    fn angle_wrapping_across_plus_minus_pi() {
        assert_eq!(wrap_angle(0.5), 0.5);
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), -PI);
        // 179 degrees to -179 degrees is a turn of +2 degrees, not -358.
        let a = 179f64.to_radians();
        let b = -179f64.to_radians();
        assert!((wrap_angle(b - a) - 2f64.to_radians()).abs() < 1e-12);
        assert!((wrap_angle(a - b) + 2f64.to_radians()).abs() < 1e-12);
        assert!((wrap_angle(3.0 * PI + 0.25) - (-PI + 0.25)).abs() < 1e-12);
        assert!((wrap_angle(-7.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(10.0 * 2.0 * PI + 0.1) - 0.1).abs() < 1e-9);
        for i in -1000..1000 {
            let x = i as f64 * 0.0371;
            let w = wrap_angle(x);
            assert!((-PI..=PI).contains(&w));
            let turns = (x - w) / (2.0 * PI);
            assert!((turns - turns.round()).abs() < 1e-9, "{x} -> {w}");
        }
    }

    #[test]
    fn euler_round_trip_for_every_convention() {
        let angles = [
            [0.3, -0.4, 1.2],
            [-2.9, 1.1, -0.2],
            [3.0, -1.5, 2.5],
            [0.0, 0.0, 0.0],
        ];
        for name in ALL {
            let conv: EulerConvention = name.parse().unwrap();
            assert_eq!(conv.to_string(), name);
            for a in angles {
                let q = conv.to_quaternion(a);
                let b = conv.from_quaternion(&q);
                for (x, y) in a.iter().zip(b.iter()) {
                    assert!((x - y).abs() < 1e-9, "{name}: {a:?} -> {b:?}");
                }
            }
        }
    }

    /// ZYX is yaw-pitch-roll: a pure yaw of 30 degrees is (30, 0, 0); a pure pitch about y (0, 20, 0).
    #[test]
    fn zyx_reads_yaw_first() {
        let c = EulerConvention::ZYX;
        let yaw = c.from_quaternion(&Axis::Z.rotation(0.5));
        assert!((yaw[0] - 0.5).abs() < 1e-12 && yaw[1].abs() < 1e-12 && yaw[2].abs() < 1e-12);
        let pitch = c.from_quaternion(&Axis::Y.rotation(0.35));
        assert!(pitch[0].abs() < 1e-12 && (pitch[1] - 0.35).abs() < 1e-12);
    }

    /// A segment flexed 85 degrees about its lateral axis (a shin or foot at toe-off) and then turned
    /// by a small 2-degree rotation: ZYX's outer angles swing by tens of degrees (near gimbal lock),
    /// ZXY's change by about the rotation itself.
    #[test]
    fn zxy_is_well_conditioned_for_large_flexion() {
        let q1 = Axis::Z.rotation(0.3) * Axis::Y.rotation(85f64.to_radians());
        let q2 = Axis::X.rotation(2f64.to_radians()) * q1;
        let change = |c: EulerConvention| {
            let (a, b) = (c.from_quaternion(&q1), c.from_quaternion(&q2));
            (0..3)
                .map(|i| wrap_angle(b[i] - a[i]).abs())
                .fold(0.0, f64::max)
                .to_degrees()
        };
        assert!(change(EulerConvention::ZYX) > 10.0);
        assert!(
            change(EulerConvention::ZXY) < 2.5,
            "{}",
            change(EulerConvention::ZXY)
        );
        assert_eq!(EulerConvention::ZXY.to_string(), "ZXY");
    }

    #[test]
    fn gimbal_lock_still_reproduces_the_rotation() {
        for name in ALL {
            let conv: EulerConvention = name.parse().unwrap();
            let q = conv.to_quaternion([0.7, PI / 2.0, 0.2]);
            let back = conv.to_quaternion(conv.from_quaternion(&q));
            assert!(q.angle_to(&back) < 1e-6, "{name}");
        }
    }

    /// The planned conversion is bit-identical to normalising and converting through nalgebra,
    /// for every convention, random (unnormalised) quaternions and the gimbal-lock cases.
    #[test]
    fn planned_conversion_is_bit_identical() {
        let mut rng = crate::core::rng::Rng::new(5);
        for name in ALL {
            let conv: EulerConvention = name.parse().unwrap();
            let plan = conv.plan();
            let mut qs: Vec<[f64; 4]> = (0..20_000)
                .map(|_| std::array::from_fn(|_| rng.gauss(1.0)))
                .collect();
            qs.push(quat_to_wxyz(&conv.to_quaternion([0.7, PI / 2.0, 0.2])));
            qs.push(quat_to_wxyz(&conv.to_quaternion([0.7, -PI / 2.0, 0.2])));
            qs.push([0.0; 4]);
            qs.push([f64::MAX, 1.0, 0.0, 0.0]);
            for q in qs {
                let want = match quat_from_wxyz(q) {
                    Some(u) => conv.from_quaternion(&u),
                    None => [f64::NAN; 3],
                };
                let got = plan.from_wxyz(q);
                assert_eq!(
                    got.map(f64::to_bits),
                    want.map(f64::to_bits),
                    "{name} {q:?}"
                );
            }
        }
    }

    #[test]
    fn bad_conventions_are_rejected() {
        assert!("ZZX".parse::<EulerConvention>().is_err());
        assert!("ZY".parse::<EulerConvention>().is_err());
        assert!("ZYW".parse::<EulerConvention>().is_err());
    }

    #[test]
    fn heading_is_yaw_of_forward_axis() {
        let q = Axis::Z.rotation(2.0) * Axis::Y.rotation(0.3);
        assert!((heading_of(&q) - 2.0).abs() < 1e-12);
        let v = rotate_z([1.0, 0.0, 5.0], PI / 2.0);
        assert!(v[0].abs() < 1e-15 && (v[1] - 1.0).abs() < 1e-15 && v[2] == 5.0);
    }

    #[test]
    fn y_up_conversion_is_a_rotation() {
        let v = Vector3::new(1.0, 2.0, 3.0);
        assert_eq!(y_up_to_world(&v), Vector3::new(3.0, 1.0, 2.0));
        let r = Axis::Y.rotation(0.4); // yaw about the source vertical
        let w = y_up_rotation_to_world(&r);
        let expect = Axis::Z.rotation(0.4);
        assert!(w.angle_to(&expect) < 1e-12);
        let src = r * v;
        assert!((y_up_to_world(&src) - w * y_up_to_world(&v)).norm() < 1e-12);
    }

    #[test]
    fn sin_cos_many_is_within_two_ulp_of_the_standard_library() {
        // Seeded inputs over the fast range and beyond it (the fallback), plus the quarter-turn
        // boundaries where the reduction changes branch.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut xs: Vec<f64> = (0..4000).map(|_| (next() - 0.5) * 8.0).collect();
        xs.extend((0..200).map(|_| (next() - 0.5) * 2e4));
        for k in -3..=3 {
            let b = k as f64 * std::f64::consts::FRAC_PI_4;
            xs.extend([b, b + 1e-12, b - 1e-12, f64::from_bits(b.to_bits() + 1)]);
        }
        xs.extend([
            0.0,
            -0.0,
            1e-300,
            -1e-300,
            SIN_COS_FAST_LIMIT,
            -SIN_COS_FAST_LIMIT,
        ]);
        for chunk in xs.chunks_exact(24) {
            let x: [f64; 24] = chunk.try_into().unwrap();
            let (mut s, mut c) = ([0.0; 24], [0.0; 24]);
            sin_cos_many(&x, &mut s, &mut c);
            let (mut s2, mut c2) = ([0.0; 24], [0.0; 24]);
            super::sin_cos_body(&x, &mut s2, &mut c2);
            for i in 0..24 {
                let (es, ec) = x[i].sin_cos();
                // 2 ulp of the larger of the result and 2^-30 (absolute near zero crossings).
                let tol = |v: f64| 2.0 * f64::EPSILON * v.abs().max(1.0 / (1u64 << 30) as f64);
                assert!(
                    (s[i] - es).abs() <= tol(es),
                    "sin {} : {} vs {}",
                    x[i],
                    s[i],
                    es
                );
                assert!(
                    (c[i] - ec).abs() <= tol(ec),
                    "cos {} : {} vs {}",
                    x[i],
                    c[i],
                    ec
                );
                // The vector path and the portable one round alike.
                assert_eq!(s[i].to_bits(), s2[i].to_bits(), "{}", x[i]);
                assert_eq!(c[i].to_bits(), c2[i].to_bits(), "{}", x[i]);
            }
        }
        let (mut s, mut c) = ([0.0; 2], [0.0; 2]);
        sin_cos_many(&[f64::NAN, f64::INFINITY], &mut s, &mut c);
        assert!(s.iter().chain(&c).all(|v| v.is_nan()));
    }
}
