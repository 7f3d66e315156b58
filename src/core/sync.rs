//! Device clocks: putting streams recorded on separate clocks onto one time grid, marking the
//! packet-loss gaps instead of interpolating across them, checking the unit of timestamps, and
//! estimating the offset between two clocks from a signal both streams see.
//!
//! Real units (x-IMU3 over UDP, Xsens MTw) each sample on their own clock: the seven units of the
//! x-io IMU-Mocap recording start up to 17 ms apart and lose packets in bursts (40 - 60 ms gaps).
//! The session builder resamples every device onto one grid with [`resample_quat`] (spherical
//! interpolation) and [`resample_vec3`] (linear), and a grid time whose two neighbouring samples
//! are more than `max_gap_s` apart gets no value: a lost packet stays visible as a gap.

/// A uniform time grid: `t0 + i dt` for `i` in `0..n`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub t0: f64,
    pub dt: f64,
    pub n: usize,
}

impl Grid {
    /// Time of grid point `i`.
    pub fn time(&self, i: usize) -> f64 {
        self.t0 + i as f64 * self.dt
    }

    /// The grid at `rate_hz` over the time all streams cover (from the latest first sample to
    /// the earliest last sample). `None` when they do not overlap, a stream is empty or the rate
    /// is not positive and finite.
    pub fn over_overlap(streams: &[&[f64]], rate_hz: f64) -> Option<Grid> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) || streams.is_empty() {
            return None;
        }
        let mut start = f64::NEG_INFINITY;
        let mut end = f64::INFINITY;
        for t in streams {
            let (first, last) = (*t.first()?, *t.last()?);
            start = start.max(first);
            end = end.min(last);
        }
        if end.partial_cmp(&start).is_none_or(|o| o.is_lt()) {
            return None;
        }
        let dt = 1.0 / rate_hz;
        // Every grid time as `time` computes it lies within [start, end]: the quotient's floor,
        // then corrected by a step either way for its rounding.
        let mut g = Grid {
            t0: start,
            dt,
            n: ((end - start) / dt).floor() as usize + 1,
        };
        while g.time(g.n) <= end {
            g.n += 1;
        }
        while g.n > 1 && g.time(g.n - 1) > end {
            g.n -= 1;
        }
        let n = g.n;
        Some(Grid { t0: start, dt, n })
    }
}

/// Where grid time `g` falls in the sorted sample times `t`: the index `i` with
/// `t[i] <= g <= t[i + 1]` and the fraction `(g - t[i]) / (t[i + 1] - t[i])`, or `None` outside
/// `[t[0], t[last]]` or across a gap longer than `max_gap_s`. A grid time exactly on a sample
/// takes that sample (fraction 0 or 1), whatever the gaps around it.
fn bracket(t: &[f64], start: usize, g: f64, max_gap_s: f64) -> (usize, Option<(usize, f64)>) {
    let mut i = start;
    while i + 1 < t.len() && t[i + 1] <= g {
        i += 1;
    }
    if t.is_empty() || g < t[0] {
        return (i, None);
    }
    if t[i] == g {
        return (i, Some((i, 0.0)));
    }
    if i + 1 >= t.len() {
        return (i, None);
    }
    let span = t[i + 1] - t[i];
    if span > max_gap_s {
        return (i, None);
    }
    (i, Some((i, (g - t[i]) / span)))
}

/// Unit-quaternion orientations `q` (`[w, x, y, z]`) at sorted times `t`, spherically
/// interpolated onto `grid`; `None` where the grid time lies outside the samples or between two
/// samples more than `max_gap_s` apart. Interpolation takes the shorter arc (`q` and `-q` are the
/// same rotation) and falls back to normalised linear interpolation where the two are within
/// 1e-6 rad, where slerp's `sin` division loses precision.
pub fn resample_quat(
    t: &[f64],
    q: &[[f64; 4]],
    grid: &Grid,
    max_gap_s: f64,
) -> Vec<Option<[f64; 4]>> {
    quat_at(t, q, (0..grid.n).map(|k| grid.time(k)), max_gap_s)
}

/// [`resample_quat`] at the sorted times `at` instead of a grid (another stream's timestamps).
pub fn resample_quat_at(
    t: &[f64],
    q: &[[f64; 4]],
    at: &[f64],
    max_gap_s: f64,
) -> Vec<Option<[f64; 4]>> {
    quat_at(t, q, at.iter().copied(), max_gap_s)
}

fn quat_at(
    t: &[f64],
    q: &[[f64; 4]],
    times: impl ExactSizeIterator<Item = f64>,
    max_gap_s: f64,
) -> Vec<Option<[f64; 4]>> {
    assert_eq!(t.len(), q.len(), "one quaternion per time");
    values_at(t, q, times, max_gap_s, slerp)
}

/// Vectors `v` at sorted times `t`, linearly interpolated onto `grid`, with the gaps of
/// [`resample_quat`].
pub fn resample_vec3(
    t: &[f64],
    v: &[[f64; 3]],
    grid: &Grid,
    max_gap_s: f64,
) -> Vec<Option<[f64; 3]>> {
    vec3_at(t, v, (0..grid.n).map(|k| grid.time(k)), max_gap_s)
}

/// [`resample_vec3`] at the sorted times `at` instead of a grid (another stream's timestamps).
pub fn resample_vec3_at(
    t: &[f64],
    v: &[[f64; 3]],
    at: &[f64],
    max_gap_s: f64,
) -> Vec<Option<[f64; 3]>> {
    vec3_at(t, v, at.iter().copied(), max_gap_s)
}

fn vec3_at(
    t: &[f64],
    v: &[[f64; 3]],
    times: impl ExactSizeIterator<Item = f64>,
    max_gap_s: f64,
) -> Vec<Option<[f64; 3]>> {
    assert_eq!(t.len(), v.len(), "one vector per time");
    values_at(t, v, times, max_gap_s, |a, b, f| {
        [
            a[0] + f * (b[0] - a[0]),
            a[1] + f * (b[1] - a[1]),
            a[2] + f * (b[2] - a[2]),
        ]
    })
}

/// The walk both resamplings share: for each of the sorted `times`, the sample it falls on, the
/// interpolation `lerp(v[j], v[j + 1], f)` between the two around it, or `None` (outside, or
/// across a gap; see [`bracket`]).
fn values_at<T: Copy>(
    t: &[f64],
    v: &[T],
    times: impl ExactSizeIterator<Item = f64>,
    max_gap_s: f64,
    lerp: impl Fn(T, T, f64) -> T,
) -> Vec<Option<T>> {
    let mut out = Vec::with_capacity(times.len());
    let mut i = 0;
    for g in times {
        let (at, hit) = bracket(t, i, g, max_gap_s);
        i = at;
        out.push(hit.map(|(j, f)| {
            if f == 0.0 {
                v[j]
            } else {
                lerp(v[j], v[j + 1], f)
            }
        }));
    }
    out
}

/// Spherical linear interpolation from `a` to `b` (unit quaternions `[w, x, y, z]`) at fraction
/// `f`, along the shorter arc; the result is normalised.
pub fn slerp(a: [f64; 4], b: [f64; 4], f: f64) -> [f64; 4] {
    let mut dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
    let b = if dot < 0.0 {
        dot = -dot;
        [-b[0], -b[1], -b[2], -b[3]]
    } else {
        b
    };
    let dot = dot.min(1.0);
    let theta = dot.acos();
    let (wa, wb) = if theta < 1e-6 {
        (1.0 - f, f)
    } else {
        let s = theta.sin();
        (((1.0 - f) * theta).sin() / s, (f * theta).sin() / s)
    };
    let r = [
        wa * a[0] + wb * b[0],
        wa * a[1] + wb * b[1],
        wa * a[2] + wb * b[2],
        wa * a[3] + wb * b[3],
    ];
    let n = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3]).sqrt();
    [r[0] / n, r[1] / n, r[2] / n, r[3] / n]
}

/// The unit timestamps seem to be in, judged from the median interval against the rates body-worn
/// units run at (1 - 2,000 Hz).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimeUnit {
    Seconds,
    Milliseconds,
    Microseconds,
    Nanoseconds,
}

impl TimeUnit {
    /// Seconds per unit.
    pub fn seconds(self) -> f64 {
        match self {
            TimeUnit::Seconds => 1.0,
            TimeUnit::Milliseconds => 1e-3,
            TimeUnit::Microseconds => 1e-6,
            TimeUnit::Nanoseconds => 1e-9,
        }
    }

    /// The name used in messages and the protocol (`s`, `ms`, `us`, `ns`).
    pub fn name(self) -> &'static str {
        match self {
            TimeUnit::Seconds => "s",
            TimeUnit::Milliseconds => "ms",
            TimeUnit::Microseconds => "us",
            TimeUnit::Nanoseconds => "ns",
        }
    }
}

/// The median of the positive intervals of `t` (sorted), `None` with fewer than two samples or no
/// positive interval.
pub fn median_interval(t: &[f64]) -> Option<f64> {
    let mut d: Vec<f64> = t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

/// Checks that times declared in seconds look like seconds: `Err` with the message when their
/// median interval fits another unit (microsecond timestamps at 100 Hz step by 10,000 "seconds",
/// which every consumer would take for gaps, the subject standing still).
pub fn check_seconds(t: &[f64]) -> Result<(), String> {
    match guess_time_unit(t) {
        Some(u) if u != TimeUnit::Seconds => Err(format!(
            "times must be in seconds, but their median interval {} looks like {}: convert them \
             (divide by {:e})",
            median_interval(t).unwrap_or(f64::NAN),
            match u {
                TimeUnit::Milliseconds => "milliseconds",
                TimeUnit::Microseconds => "microseconds",
                _ => "nanoseconds",
            },
            1.0 / u.seconds()
        )),
        _ => Ok(()),
    }
}

/// The unit that makes the median interval of `t` that of a rate between 1 and 2,000 Hz (an
/// interval of 0.5 ms to 1 s), trying seconds, then milliseconds, microseconds, nanoseconds. The
/// ranges of neighbouring units overlap only for a median of 0.5 - 1 (fitting as seconds at 1 - 2
/// Hz and as milliseconds at 1 - 2 kHz); seconds wins there. `None` when no unit fits.
pub fn guess_time_unit(t: &[f64]) -> Option<TimeUnit> {
    let m = median_interval(t)?;
    [
        TimeUnit::Seconds,
        TimeUnit::Milliseconds,
        TimeUnit::Microseconds,
        TimeUnit::Nanoseconds,
    ]
    .into_iter()
    .find(|u| {
        let s = m * u.seconds();
        (5e-4..=1.0).contains(&s)
    })
}

/// The offset `d` (seconds) that best aligns signal `b` with signal `a`, both sampled on the same
/// uniform step `dt`: `b[i]` was recorded at the same moment as `a[i + d / dt]`, i.e. `b`'s clock
/// reads `d` less than `a`'s. Searched over `|d| <= max_lag_s` by the normalised cross-correlation
/// of the two (each less its mean over the overlap), refined between steps by a parabola through
/// the peak and its neighbours. Returns the offset and the peak correlation (1 = identical shape);
/// `None` when the signals are too short for the lag range or carry no variation.
pub fn estimate_offset(a: &[f64], b: &[f64], dt: f64, max_lag_s: f64) -> Option<(f64, f64)> {
    if !(dt > 0.0 && max_lag_s >= 0.0) {
        return None;
    }
    let max_lag = (max_lag_s / dt).round() as i64;
    let corr = |lag: i64| -> Option<f64> {
        // Pairs (a[i + lag], b[i]) over the overlap.
        let (lo, hi) = (0i64.max(-lag), (b.len() as i64).min(a.len() as i64 - lag));
        let n = hi - lo;
        if n < 8 {
            return None;
        }
        let (mut sa, mut sb) = (0.0, 0.0);
        for i in lo..hi {
            sa += a[(i + lag) as usize];
            sb += b[i as usize];
        }
        let (ma, mb) = (sa / n as f64, sb / n as f64);
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for i in lo..hi {
            let (x, y) = (a[(i + lag) as usize] - ma, b[i as usize] - mb);
            sab += x * y;
            saa += x * x;
            sbb += y * y;
        }
        if saa <= 0.0 || sbb <= 0.0 {
            return None;
        }
        Some(sab / (saa * sbb).sqrt())
    };
    let scores: Vec<(i64, f64)> = (-max_lag..=max_lag)
        .filter_map(|l| corr(l).map(|c| (l, c)))
        .collect();
    let &(best, peak) = scores.iter().max_by(|x, y| x.1.total_cmp(&y.1))?;
    let at = |l: i64| scores.iter().find(|s| s.0 == l).map(|s| s.1);
    // Parabolic refinement: through (-1, c-), (0, c0), (1, c+) the vertex is at
    // (c- - c+) / (2 (c- - 2 c0 + c+)), within half a step of the peak when c0 is the maximum.
    let frac = match (at(best - 1), at(best + 1)) {
        (Some(cm), Some(cp)) => {
            let den = cm - 2.0 * peak + cp;
            if den < 0.0 {
                (0.5 * (cm - cp) / den).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        }
        _ => 0.0,
    };
    Some(((best as f64 + frac) * dt, peak))
}

#[cfg(test)]
mod tests {

    /// 100 Hz in seconds passes; the same in microseconds and milliseconds is refused naming
    /// the unit and the factor.
    #[test]
    fn check_seconds_names_the_unit() {
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.01).collect();
        assert_eq!(check_seconds(&t), Ok(()));
        let us: Vec<f64> = t.iter().map(|x| x * 1e6).collect();
        let e = check_seconds(&us).unwrap_err();
        assert!(
            e.contains("looks like microseconds") && e.contains("1e6"),
            "{e}"
        );
        let ms: Vec<f64> = t.iter().map(|x| x * 1e3).collect();
        assert!(check_seconds(&ms).unwrap_err().contains("milliseconds"));
    }
    use super::*;
    use crate::core::rng::Rng;
    use std::f64::consts::{FRAC_PI_4, PI};

    fn about_z(angle: f64) -> [f64; 4] {
        [(angle / 2.0).cos(), 0.0, 0.0, (angle / 2.0).sin()]
    }

    fn close4(a: [f64; 4], b: [f64; 4], tol: f64) -> bool {
        // q and -q are the same rotation.
        let d: f64 = (0..4).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max);
        let e: f64 = (0..4).map(|i| (a[i] + b[i]).abs()).fold(0.0, f64::max);
        d.min(e) <= tol
    }

    /// Halfway between 0 and 90 degrees about z is 45 degrees about z (hand-derived: the rotation
    /// angle interpolates linearly along the arc); a quarter of the way, 22.5 degrees.
    #[test]
    fn slerp_follows_the_arc() {
        let (a, b) = (about_z(0.0), about_z(PI / 2.0));
        assert!(close4(slerp(a, b, 0.5), about_z(FRAC_PI_4), 1e-12));
        assert!(close4(slerp(a, b, 0.25), about_z(PI / 8.0), 1e-12));
        assert!(close4(slerp(a, b, 0.0), a, 1e-15));
        assert!(close4(slerp(a, b, 1.0), b, 1e-12));
    }

    /// Given `-b` (the same rotation as `b`), slerp still takes the short way: from 0 to 90
    /// degrees, not the long way round through 180.
    #[test]
    fn slerp_takes_the_shorter_arc() {
        let (a, b) = (about_z(0.0), about_z(PI / 2.0));
        let nb = [-b[0], -b[1], -b[2], -b[3]];
        assert!(close4(slerp(a, nb, 0.5), about_z(FRAC_PI_4), 1e-12));
        // Nearly equal quaternions: no NaN from the sin division.
        let c = about_z(1e-9);
        let m = slerp(a, c, 0.5);
        assert!(m.iter().all(|v| v.is_finite()));
        assert!(close4(m, about_z(5e-10), 1e-15));
    }

    #[test]
    fn the_grid_covers_the_overlap() {
        let a = [0.000, 0.010, 0.020, 0.030, 0.040];
        let b = [0.017, 0.027, 0.037, 0.047];
        let g = Grid::over_overlap(&[&a, &b], 100.0).unwrap();
        assert_eq!(g.t0, 0.017);
        // 0.017 .. 0.040: 0.017, 0.027, 0.037 (0.047 is past a's end).
        assert_eq!(g.n, 3);
        assert!(Grid::over_overlap(&[&a, &[0.05, 0.06]], 100.0).is_none());
        assert!(Grid::over_overlap(&[&a, &[]], 100.0).is_none());
        assert!(Grid::over_overlap(&[&a], 0.0).is_none());
        // An end a whole number of steps away (with rounding) is included: 0, 0.1, ..., 0.3.
        let c = [0.0, 0.1, 0.2, 0.30000000000000004];
        assert_eq!(Grid::over_overlap(&[&c], 10.0).unwrap().n, 4);
    }

    /// Linear resampling at hand-computable points, and a lost packet left as a gap.
    #[test]
    fn resampling_marks_gaps_and_interpolates_elsewhere() {
        // Samples every 10 ms, x = 100 t, with the packets at 40 and 50 ms lost (a 30 ms gap).
        let t = [0.00, 0.01, 0.02, 0.03, 0.06, 0.07];
        let v: Vec<[f64; 3]> = t.iter().map(|&t| [100.0 * t, 1.0, -t]).collect();
        let g = Grid {
            t0: 0.005,
            dt: 0.01,
            n: 7,
        };
        let r = resample_vec3(&t, &v, &g, 0.025);
        // 0.005 -> 0.5, 0.015 -> 1.5, 0.025 -> 2.5; 0.035, 0.045, 0.055 inside the gap; 0.065 -> 6.5.
        let x: Vec<Option<f64>> = r.iter().map(|o| o.map(|v| v[0])).collect();
        let want = [Some(0.5), Some(1.5), Some(2.5), None, None, None, Some(6.5)];
        for (k, (got, want)) in x.iter().zip(want).enumerate() {
            match (got, want) {
                (Some(a), Some(b)) => assert!((a - b).abs() < 1e-12, "point {k}: {a} vs {b}"),
                (None, None) => {}
                _ => panic!("point {k}: {got:?} vs {want:?}"),
            }
        }
        // With a generous max gap the gap is interpolated: 0.045 -> 4.5.
        let r = resample_vec3(&t, &v, &g, 0.05);
        assert!((r[4].unwrap()[0] - 4.5).abs() < 1e-12);
        // At another stream's (sorted, irregular) times: the same values.
        let r = resample_vec3_at(&t, &v, &[0.005, 0.0125, 0.065], 0.025);
        assert!((r[1].unwrap()[0] - 1.25).abs() < 1e-12);
        assert!((r[2].unwrap()[0] - 6.5).abs() < 1e-12);
        // Outside the samples: nothing.
        let before = Grid {
            t0: -0.01,
            dt: 0.01,
            n: 1,
        };
        assert_eq!(resample_vec3(&t, &v, &before, 1.0), vec![None]);
    }

    /// A unit turning at a constant 90 deg/s, sampled at 50 Hz with one packet lost, resampled
    /// onto a 100 Hz grid offset by 3 ms: every grid orientation is the rotation at its time
    /// (slerp is exact for a constant-rate rotation about a fixed axis), and the lost packet's
    /// interval is a gap.
    #[test]
    fn quaternions_resample_exactly_for_a_constant_turn() {
        let rate = PI / 2.0;
        let t: Vec<f64> = (0..50)
            .filter(|&i| i != 20)
            .map(|i| i as f64 * 0.02)
            .collect();
        let q: Vec<[f64; 4]> = t.iter().map(|&t| about_z(rate * t)).collect();
        let g = Grid {
            t0: 0.003,
            dt: 0.01,
            n: 95,
        };
        let r = resample_quat(&t, &q, &g, 0.03);
        let mut gaps = 0;
        for (k, o) in r.iter().enumerate() {
            let tk = g.time(k);
            match o {
                Some(v) => assert!(close4(*v, about_z(rate * tk), 1e-12), "t = {tk}"),
                None => {
                    // Only between 0.38 and 0.42 s (the lost packet at 0.40).
                    assert!(tk > 0.38 && tk < 0.42, "unexpected gap at {tk}");
                    gaps += 1;
                }
            }
        }
        assert_eq!(gaps, 4, "0.383, 0.393, 0.403, 0.413");
    }

    #[test]
    fn time_units_are_told_apart() {
        let at = |dt: f64| -> Vec<f64> { (0..100).map(|i| 1_000.0 + i as f64 * dt).collect() };
        assert_eq!(guess_time_unit(&at(0.01)), Some(TimeUnit::Seconds));
        assert_eq!(guess_time_unit(&at(10.0)), Some(TimeUnit::Milliseconds));
        // x-IMU3's microsecond timestamps at 50 Hz.
        assert_eq!(guess_time_unit(&at(20_000.0)), Some(TimeUnit::Microseconds));
        assert_eq!(guess_time_unit(&at(1e7)), Some(TimeUnit::Nanoseconds));
        // 5,000 fits only as microseconds (5 ms, 200 Hz); 5e12 fits nothing.
        assert_eq!(guess_time_unit(&at(5_000.0)), Some(TimeUnit::Microseconds));
        assert_eq!(guess_time_unit(&at(5e12)), None);
        assert_eq!(guess_time_unit(&[1.0]), None);
        // The median ignores a few long gaps and duplicates.
        let mut t = at(0.01);
        t.insert(50, t[49]);
        t[80..].iter_mut().for_each(|v| *v += 3.0);
        assert!((median_interval(&t).unwrap() - 0.01).abs() < 1e-9);
    }

    /// A band-limited random signal and a copy delayed by 37 ms plus noise, both on a 100 Hz
    /// grid: the estimate recovers the delay to well within a step (the parabola interpolates
    /// between the 30 and 40 ms lags).
    #[test]
    fn the_offset_of_a_delayed_copy_is_recovered() {
        let mut rng = Rng::new(7);
        let dt = 0.01;
        // Smooth signal: a sum of sines at 0.5 - 3 Hz with random phases (gait-like band).
        let comps: Vec<(f64, f64, f64)> = (0..6)
            .map(|_| {
                (
                    0.5 + 2.5 * rng.uniform(),
                    rng.uniform() * 2.0 * PI,
                    0.5 + rng.uniform(),
                )
            })
            .collect();
        let sig = |t: f64| -> f64 {
            comps
                .iter()
                .map(|(f, p, a)| a * (2.0 * PI * f * t + p).sin())
                .sum()
        };
        let delay = 0.037;
        let a: Vec<f64> = (0..1500).map(|i| sig(i as f64 * dt)).collect();
        // b's clock reads `delay` less: b[i] is the signal at a's time i dt + delay.
        let b: Vec<f64> = (0..1500)
            .map(|i| sig(i as f64 * dt + delay) + rng.gauss(0.05))
            .collect();
        let (d, peak) = estimate_offset(&a, &b, dt, 0.5).unwrap();
        assert!((d - delay).abs() < 0.002, "estimated {d}, true {delay}");
        assert!(peak > 0.99, "peak correlation {peak}");
        // The other way round: the opposite offset.
        let (d2, _) = estimate_offset(&b, &a, dt, 0.5).unwrap();
        assert!((d2 + delay).abs() < 0.002, "estimated {d2}");
        // No variation: no estimate.
        assert!(estimate_offset(&[1.0; 100], &b[..100], dt, 0.1).is_none());
    }
}
