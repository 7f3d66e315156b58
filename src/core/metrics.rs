//! The accuracy metrics of `BENCHMARK.md`, per trial and summarised over a protocol.
//!
//! Notation: `q` is the estimate and `p` the truth, both with `T + 1` frames (`0..=T`), positions in
//! metres in the Z-up world frame (horizontal = `x`, `y`), times in seconds, strictly increasing.
//!
//! - step error `e_t = |(q_t - q_t-1) - (p_t - p_t-1)|`, `t = 1..=T`, 3-D;
//! - cumulative translation error `C = sum of e_t` (the paper's metric), 3-D;
//! - final error `F = |q_T - p_T|`, horizontal;
//! - distance travelled `L = sum of |p_t - p_t-1|`, horizontal;
//! - PDE `= 100 F / L`, percent; **NaN when `L = 0`** (undefined, whatever `F` is);
//! - ATE `= sqrt(mean over all T + 1 frames of |q_t - p_t|^2)`, horizontal;
//! - RTE(w) = RMSE over window pairs `(i, j)` of `|(q_j - q_i) - (p_j - p_i)|`, horizontal;
//! - loop-closure error `|q_T - q_0|`, horizontal.
//!
//! RTE pairs: for each `i`, `j` is the first index after `i` with `t_j - t_i >= w - 1e-9` (the slack
//! absorbs rounding of sampled times, so 30 frames at 30 fps make a 1 s window); an `i` without such
//! a `j` is dropped. When no pair exists at all (the trial is shorter than `w`), the whole trial is
//! the one window, `(0, T)`, as RoNIN does. RTE is horizontal, like ATE, since BENCHMARK.md measures
//! drift on the ground plane; the vertical is only in the step (and cumulative) error.
//!
//! Everything here is pure and allocation-light; nothing prints or does I/O.

use serde::{Deserialize, Deserializer, Serialize};

/// Slack on the RTE window, in seconds: `t_j - t_i >= w - RTE_WINDOW_SLACK_S` closes a window.
pub const RTE_WINDOW_SLACK_S: f64 = 1e-9;

/// Reads a number that may have been written as JSON `null`: serde_json writes every non-finite
/// `f64` as `null`, so `null` reads back as NaN (an infinity therefore comes back as NaN too).
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn norm3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[inline]
fn norm_h(v: [f64; 3]) -> f64 {
    v[0].hypot(v[1])
}

/// `(q_j - q_i) - (p_j - p_i)`.
#[inline]
fn relative_error(est: &[[f64; 3]], truth: &[[f64; 3]], i: usize, j: usize) -> [f64; 3] {
    sub(sub(est[j], est[i]), sub(truth[j], truth[i]))
}

fn assert_same_len(est: &[[f64; 3]], truth: &[[f64; 3]]) {
    assert_eq!(
        est.len(),
        truth.len(),
        "estimate and truth must have the same number of frames"
    );
}

/// The step errors `e_t = |(q_t - q_t-1) - (p_t - p_t-1)|` (3-D) for `t = 1..=T`: `T` values
/// (none for fewer than two frames).
///
/// # Panics
/// When `est` and `truth` differ in length ([`trial_metrics`] checks this and reports an error).
pub fn step_errors(est: &[[f64; 3]], truth: &[[f64; 3]]) -> Vec<f64> {
    assert_same_len(est, truth);
    (1..est.len())
        .map(|t| norm3(relative_error(est, truth, t - 1, t)))
        .collect()
}

/// The running cumulative translation error, `C_0 = 0`, `C_t = C_t-1 + e_t`: one value per frame
/// (`T + 1`, empty for no frames), ending at the cumulative error `C`. For plotting (paper fig. 6, 8).
///
/// # Panics
/// When `est` and `truth` differ in length.
pub fn cumulative_error_curve(est: &[[f64; 3]], truth: &[[f64; 3]]) -> Vec<f64> {
    if est.is_empty() {
        assert_same_len(est, truth);
        return Vec::new();
    }
    let mut curve = Vec::with_capacity(est.len());
    let mut c = 0.0;
    curve.push(c);
    for e in step_errors(est, truth) {
        c += e;
        curve.push(c);
    }
    curve
}

/// The cumulative translation error `C = sum of e_t` (0 for fewer than two frames).
///
/// # Panics
/// When `est` and `truth` differ in length.
pub fn cumulative_error(est: &[[f64; 3]], truth: &[[f64; 3]]) -> f64 {
    step_errors(est, truth).iter().sum()
}

/// The final error `F = |q_T - p_T|`, horizontal. NaN for no frames.
///
/// # Panics
/// When `est` and `truth` differ in length.
pub fn final_error(est: &[[f64; 3]], truth: &[[f64; 3]]) -> f64 {
    assert_same_len(est, truth);
    match (est.last(), truth.last()) {
        (Some(q), Some(p)) => norm_h(sub(*q, *p)),
        _ => f64::NAN,
    }
}

/// The horizontal distance travelled, `L = sum of |p_t - p_t-1|` (0 for fewer than two frames).
pub fn distance_travelled(path: &[[f64; 3]]) -> f64 {
    path.windows(2).map(|w| norm_h(sub(w[1], w[0]))).sum()
}

/// The percentage of distance error, `100 F / L`. When `L` is zero (or not a positive number) the
/// PDE is undefined and this returns NaN, whatever `F` is; it never panics. (JSON writes NaN as
/// `null`; [`summarize`] leaves NaN out of its medians and maxima.)
pub fn pde_percent(final_error_m: f64, distance_m: f64) -> f64 {
    if distance_m > 0.0 {
        100.0 * final_error_m / distance_m
    } else {
        f64::NAN
    }
}

/// The absolute trajectory error, `sqrt(mean over all T + 1 frames of |q_t - p_t|^2)`, horizontal
/// (not divided by `sqrt 2` as RoNIN's code does). NaN for no frames.
///
/// # Panics
/// When `est` and `truth` differ in length.
pub fn ate(est: &[[f64; 3]], truth: &[[f64; 3]]) -> f64 {
    assert_same_len(est, truth);
    if est.is_empty() {
        return f64::NAN;
    }
    let sum_sq: f64 = est
        .iter()
        .zip(truth)
        .map(|(q, p)| {
            let d = sub(*q, *p);
            d[0] * d[0] + d[1] * d[1]
        })
        .sum();
    (sum_sq / est.len() as f64).sqrt()
}

/// The RTE windows `(i, j)` for a window of `window_s` seconds: for each `i`, `j` is the first index
/// after `i` with `t_j - t_i >= window_s - RTE_WINDOW_SLACK_S`; an `i` without one is dropped. When
/// no pair exists (the trial is shorter than the window) the whole trial `(0, T)` is the one pair;
/// no pair at all for no frames.
///
/// `times` must increase strictly. Since `j > i` always, a window no longer than one frame step
/// compares consecutive frames; a NaN window closes no pair, so it gives the whole trial.
pub fn rte_pairs(times: &[f64], window_s: f64) -> Vec<(usize, usize)> {
    let n = times.len();
    if n == 0 {
        return Vec::new();
    }
    let need = window_s - RTE_WINDOW_SLACK_S;
    let mut pairs = Vec::new();
    let mut j = 0;
    for i in 0..n {
        // j(i) never decreases with i, because the times increase.
        j = j.max(i + 1);
        // Written so that a NaN window closes nothing.
        while j < n && (times[j] - times[i] < need || need.is_nan()) {
            j += 1;
        }
        if j >= n {
            // No later i can close a window either: t_T - t_i only shrinks as i grows.
            break;
        }
        pairs.push((i, j));
    }
    if pairs.is_empty() {
        pairs.push((0, n - 1));
    }
    pairs
}

/// The relative trajectory error over windows of `window_s` seconds: the RMSE over the pairs of
/// [`rte_pairs`] of `|(q_j - q_i) - (p_j - p_i)|`, horizontal. NaN for no frames; 0 for one frame.
///
/// # Panics
/// When `times`, `est` and `truth` differ in length.
pub fn rte(times: &[f64], est: &[[f64; 3]], truth: &[[f64; 3]], window_s: f64) -> f64 {
    assert_same_len(est, truth);
    assert_eq!(
        times.len(),
        est.len(),
        "times and positions must have the same number of frames"
    );
    let pairs = rte_pairs(times, window_s);
    if pairs.is_empty() {
        return f64::NAN;
    }
    let sum_sq: f64 = pairs
        .iter()
        .map(|&(i, j)| {
            let d = relative_error(est, truth, i, j);
            d[0] * d[0] + d[1] * d[1]
        })
        .sum();
    (sum_sq / pairs.len() as f64).sqrt()
}

/// The loop-closure error `|q_T - q_0|`, horizontal: for a path known to end where it started, it
/// needs no truth. NaN for no frames.
pub fn loop_closure_error(est: &[[f64; 3]]) -> f64 {
    match (est.first(), est.last()) {
        (Some(a), Some(b)) => norm_h(sub(*b, *a)),
        _ => f64::NAN,
    }
}

/// Why [`trial_metrics`] refused its inputs. Every variant names the input (`"times"`,
/// `"estimate"` or `"truth"`) and, where there is one, the frame index.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MetricsError {
    /// An input has a different number of frames than `times`.
    #[error("{input}: expected {expected} frames (one per time), got {got}")]
    LengthMismatch {
        input: &'static str,
        expected: usize,
        got: usize,
    },
    /// Fewer than two frames: no step, no distance.
    #[error("times: a trial needs at least 2 frames, got {frames}")]
    TooFewFrames { frames: usize },
    /// A time or a position coordinate is NaN or infinite.
    #[error("{input}[{index}]: must be finite, got {value}")]
    NonFinite {
        input: &'static str,
        index: usize,
        value: f64,
    },
    /// A time does not follow the previous one.
    #[error("times[{index}]: times must increase strictly: {time} follows {previous}")]
    NonIncreasingTime {
        index: usize,
        time: f64,
        previous: f64,
    },
}

/// All the per-trial metrics of `BENCHMARK.md` (see the module documentation for definitions).
///
/// `pde_percent` is NaN when the truth travels no distance, and a NaN field makes `==` false.
/// Non-finite numbers are written to JSON as `null` and read back as NaN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialMetrics {
    /// `t_T - t_0`, seconds.
    #[serde(deserialize_with = "nan_if_null")]
    pub duration_s: f64,
    /// Horizontal distance travelled by the truth, `L`, metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub distance_m: f64,
    /// Cumulative translation error `C` (3-D), metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub cumulative_error_m: f64,
    /// Final error `F` (horizontal), metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub final_error_m: f64,
    /// `100 F / L`, percent; NaN when `L = 0`.
    #[serde(deserialize_with = "nan_if_null")]
    pub pde_percent: f64,
    /// Absolute trajectory error (horizontal), metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub ate_m: f64,
    /// Relative trajectory error over 1 s windows (horizontal), metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub rte_1s_m: f64,
    /// Relative trajectory error over 10 s windows (horizontal), metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub rte_10s_m: f64,
    /// Loop-closure error of the estimate, `|q_T - q_0|` (horizontal), metres.
    #[serde(deserialize_with = "nan_if_null")]
    pub loop_closure_m: f64,
}

fn check_positions(
    input: &'static str,
    positions: &[[f64; 3]],
    expected: usize,
) -> Result<(), MetricsError> {
    if positions.len() != expected {
        return Err(MetricsError::LengthMismatch {
            input,
            expected,
            got: positions.len(),
        });
    }
    for (index, p) in positions.iter().enumerate() {
        if let Some(&value) = p.iter().find(|v| !v.is_finite()) {
            return Err(MetricsError::NonFinite {
                input,
                index,
                value,
            });
        }
    }
    Ok(())
}

/// Computes every metric of one trial, after checking the inputs: `est` and `truth` must have one
/// position per time, at least two frames, every number finite and the times strictly increasing.
/// The first problem found is reported (lengths, then frame count, then times, estimate, truth).
pub fn trial_metrics(
    times: &[f64],
    est: &[[f64; 3]],
    truth: &[[f64; 3]],
) -> Result<TrialMetrics, MetricsError> {
    let n = times.len();
    for (input, len) in [("estimate", est.len()), ("truth", truth.len())] {
        if len != n {
            return Err(MetricsError::LengthMismatch {
                input,
                expected: n,
                got: len,
            });
        }
    }
    if n < 2 {
        return Err(MetricsError::TooFewFrames { frames: n });
    }
    for (index, &t) in times.iter().enumerate() {
        if !t.is_finite() {
            return Err(MetricsError::NonFinite {
                input: "times",
                index,
                value: t,
            });
        }
        if index > 0 && t <= times[index - 1] {
            return Err(MetricsError::NonIncreasingTime {
                index,
                time: t,
                previous: times[index - 1],
            });
        }
    }
    check_positions("estimate", est, n)?;
    check_positions("truth", truth, n)?;

    let distance_m = distance_travelled(truth);
    let final_error_m = final_error(est, truth);
    Ok(TrialMetrics {
        duration_s: times[n - 1] - times[0],
        distance_m,
        cumulative_error_m: cumulative_error(est, truth),
        final_error_m,
        pde_percent: pde_percent(final_error_m, distance_m),
        ate_m: ate(est, truth),
        rte_1s_m: rte(times, est, truth, 1.0),
        rte_10s_m: rte(times, est, truth, 10.0),
        loop_closure_m: loop_closure_error(est),
    })
}

/// Median and maximum over trials of one method's metrics.
///
/// NaN values (a PDE with no distance travelled) are left out of that metric's median and maximum;
/// a metric with no value left (or no trials) gives NaN, written to JSON as `null`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodSummary {
    #[serde(deserialize_with = "nan_if_null")]
    pub median_cumulative_error_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_cumulative_error_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub median_final_error_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_final_error_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub median_pde_percent: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_pde_percent: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub median_ate_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_ate_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub median_rte_1s_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_rte_1s_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub median_rte_10s_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_rte_10s_m: f64,
}

/// A protocol's summary: both methods over the same trials, and how often the manifold method
/// strictly beats double integration (ties and NaN comparisons are not wins).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProtocolSummary {
    /// Number of trials summarised.
    pub trials: usize,
    /// The translation-manifold tracker.
    pub manifold: MethodSummary,
    /// The double-integration baseline.
    pub double_integration: MethodSummary,
    /// Trials where the manifold's final error is strictly below the baseline's.
    pub manifold_wins_final_error: usize,
    /// Trials where the manifold's cumulative error is strictly below the baseline's.
    pub manifold_wins_cumulative_error: usize,
}

/// How well an estimate's uncertainty matches its error on one trial (or pooled over trials).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyMetrics {
    /// Frames counted: every frame after the first with a positive sigma.
    pub frames: usize,
    /// Fraction of those whose horizontal error is within 1 sigma (the radial RMS sigma of
    /// [`crate::core::tracker::Estimate::sigma_m`]: 63 % for a calibrated Gaussian).
    pub within_1_sigma: f64,
    /// Within 2 sigma (98 % for a calibrated Gaussian).
    pub within_2_sigma: f64,
    /// Pearson correlation of the novelty score with the step error over the integrated
    /// intervals (0 when either is constant).
    pub novelty_step_error_correlation: f64,
    /// Fraction of the integrated intervals flagged novel.
    pub novel_fraction: f64,
    /// Integrated intervals (for pooling the correlation).
    pub steps: usize,
    /// Sums for pooling the correlation: n, sum x, sum y, sum xx, sum yy, sum xy, novel count.
    #[serde(skip)]
    pub sums: [f64; 7],
}

/// The [`UncertaintyMetrics`] of a trial: `sigma` per frame, `novelty` and `integrated` (not the
/// first frame, not a gap) per frame.
pub fn uncertainty_metrics(
    est: &[[f64; 3]],
    truth: &[[f64; 3]],
    sigma: &[f64],
    novelty: &[f64],
    novel: &[bool],
    integrated: &[bool],
) -> UncertaintyMetrics {
    let mut m = UncertaintyMetrics::default();
    let (mut in1, mut in2) = (0usize, 0usize);
    for i in 1..est.len() {
        if sigma[i] > 0.0 {
            let e = ((est[i][0] - truth[i][0]).powi(2) + (est[i][1] - truth[i][1]).powi(2)).sqrt();
            m.frames += 1;
            in1 += usize::from(e <= sigma[i]);
            in2 += usize::from(e <= 2.0 * sigma[i]);
        }
    }
    let steps = step_errors(est, truth);
    for i in 1..est.len() {
        if integrated[i] {
            let (x, y) = (novelty[i], steps[i - 1]);
            let s = &mut m.sums;
            s[0] += 1.0;
            s[1] += x;
            s[2] += y;
            s[3] += x * x;
            s[4] += y * y;
            s[5] += x * y;
            s[6] += f64::from(u8::from(novel[i]));
        }
    }
    m.within_1_sigma = in1 as f64 / m.frames.max(1) as f64;
    m.within_2_sigma = in2 as f64 / m.frames.max(1) as f64;
    m.finish_correlation();
    m
}

impl UncertaintyMetrics {
    fn finish_correlation(&mut self) {
        let [n, sx, sy, sxx, syy, sxy, nov] = self.sums;
        self.steps = n as usize;
        let vx = n * sxx - sx * sx;
        let vy = n * syy - sy * sy;
        self.novelty_step_error_correlation = if vx > 0.0 && vy > 0.0 {
            (n * sxy - sx * sy) / (vx.sqrt() * vy.sqrt())
        } else {
            0.0
        };
        self.novel_fraction = if n > 0.0 { nov / n } else { 0.0 };
    }

    /// The metrics of all frames and steps of `trials` together.
    pub fn pooled(trials: &[UncertaintyMetrics]) -> UncertaintyMetrics {
        let mut m = UncertaintyMetrics::default();
        let (mut in1, mut in2) = (0.0, 0.0);
        for t in trials {
            m.frames += t.frames;
            in1 += t.within_1_sigma * t.frames as f64;
            in2 += t.within_2_sigma * t.frames as f64;
            for (a, b) in m.sums.iter_mut().zip(t.sums) {
                *a += b;
            }
        }
        m.within_1_sigma = in1 / m.frames.max(1) as f64;
        m.within_2_sigma = in2 / m.frames.max(1) as f64;
        m.finish_correlation();
        m
    }
}

/// Median and maximum of the non-NaN values (NaN, NaN when there are none). The median of an even
/// count is the mean of the two middle values. Sorting uses `total_cmp`, so nothing can panic.
pub fn median_and_max(values: &[f64]) -> (f64, f64) {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (median, v[n - 1])
}

fn method_summary<'a>(trials: impl Iterator<Item = &'a TrialMetrics> + Clone) -> MethodSummary {
    let stat = |f: fn(&TrialMetrics) -> f64| {
        let values: Vec<f64> = trials.clone().map(f).collect();
        median_and_max(&values)
    };
    let (median_cumulative_error_m, max_cumulative_error_m) = stat(|m| m.cumulative_error_m);
    let (median_final_error_m, max_final_error_m) = stat(|m| m.final_error_m);
    let (median_pde_percent, max_pde_percent) = stat(|m| m.pde_percent);
    let (median_ate_m, max_ate_m) = stat(|m| m.ate_m);
    let (median_rte_1s_m, max_rte_1s_m) = stat(|m| m.rte_1s_m);
    let (median_rte_10s_m, max_rte_10s_m) = stat(|m| m.rte_10s_m);
    MethodSummary {
        median_cumulative_error_m,
        max_cumulative_error_m,
        median_final_error_m,
        max_final_error_m,
        median_pde_percent,
        max_pde_percent,
        median_ate_m,
        max_ate_m,
        median_rte_1s_m,
        max_rte_1s_m,
        median_rte_10s_m,
        max_rte_10s_m,
    }
}

/// Summarises a protocol from `(manifold, double_integration)` metrics, one pair per trial.
/// With no trials every median and maximum is NaN and the win counts are 0.
pub fn summarize(pairs: &[(TrialMetrics, TrialMetrics)]) -> ProtocolSummary {
    ProtocolSummary {
        trials: pairs.len(),
        manifold: method_summary(pairs.iter().map(|(m, _)| m)),
        double_integration: method_summary(pairs.iter().map(|(_, b)| b)),
        manifold_wins_final_error: pairs
            .iter()
            .filter(|(m, b)| m.final_error_m < b.final_error_m)
            .count(),
        manifold_wins_cumulative_error: pairs
            .iter()
            .filter(|(m, b)| m.cumulative_error_m < b.cumulative_error_m)
            .count(),
    }
}

/// Indices for storing a long curve or trajectory of `n` samples in at most `max_points`: exactly
/// `min(n, max_points)` indices, strictly increasing, evenly spaced (index `k` is
/// `round(k (n - 1) / (m - 1))` with `m` the count, halves rounded up), always keeping `0` and
/// `n - 1`. When `n <= max_points` every index is kept. `max_points = 0` gives none; `max_points = 1`
/// cannot keep both ends and gives `[0]` (for `n >= 1`).
pub fn downsample_indices(n: usize, max_points: usize) -> Vec<usize> {
    let m = n.min(max_points);
    match m {
        0 => Vec::new(),
        1 => vec![0],
        _ if m == n => (0..n).collect(),
        _ => {
            // n > m >= 2: the spacing (n - 1) / (m - 1) exceeds 1, so rounded indices stay distinct.
            let span = (n - 1) as u128;
            let steps = (m - 1) as u128;
            (0..m as u128)
                .map(|k| ((k * span + steps / 2) / steps) as usize)
                .collect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::math::rotate_z;
    use crate::core::rng::Rng;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// The hand case: truth `p_t = (t, 0, 0)` at 1 Hz for 3 s; the estimate is the truth plus the
    /// offsets `d_0 = (0, 0, 0)`, `d_1 = (0.3, 0.4, 0)`, `d_2 = (0.3, 0.4, 1.2)`, `d_3 = (0.6, 0.8, 0)`.
    fn hand_case() -> (Vec<f64>, Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let times = vec![0.0, 1.0, 2.0, 3.0];
        let truth: Vec<[f64; 3]> = (0..4).map(|t| [t as f64, 0.0, 0.0]).collect();
        let d = [
            [0.0, 0.0, 0.0],
            [0.3, 0.4, 0.0],
            [0.3, 0.4, 1.2],
            [0.6, 0.8, 0.0],
        ];
        let est = truth
            .iter()
            .zip(d)
            .map(|(p, d)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
            .collect();
        (times, est, truth)
    }

    /// On the hand case, the step errors are `|d_t - d_t-1|`: `|(0.3, 0.4, 0)| = 0.5`,
    /// `|(0, 0, 1.2)| = 1.2`, `|(0.3, 0.4, -1.2)| = sqrt(1.69) = 1.3`, so `C = 3.0` and the curve is
    /// `[0, 0.5, 1.7, 3.0]`. `F = |(0.6, 0.8)| = 1`, `L = 3`, `PDE = 100/3 %`.
    /// `ATE = sqrt((0 + 0.25 + 0.25 + 1) / 4) = sqrt(0.375)` (the z of `d_2` is ignored).
    /// RTE(1 s): pairs (0,1), (1,2), (2,3) with horizontal errors 0.5, 0, 0.5, so `sqrt(0.5 / 3)`.
    /// RTE(2 s): pairs (0,2), (1,3), both 0.5, so 0.5. RTE(10 s): the 3 s trial is one window,
    /// `|d_3 - d_0| = 1`. Loop closure: `|q_3 - q_0| = |(3.6, 0.8)| = sqrt(13.6)`.
    #[test]
    fn metrics_match_the_hand_computed_values() {
        let (times, est, truth) = hand_case();
        let steps = step_errors(&est, &truth);
        let expect_steps = [0.5, 1.2, 1.3];
        assert_eq!(steps.len(), 3);
        for (a, b) in steps.iter().zip(expect_steps) {
            assert!(close(*a, b, 1e-12), "{steps:?}");
        }
        let curve = cumulative_error_curve(&est, &truth);
        let expect_curve = [0.0, 0.5, 1.7, 3.0];
        assert_eq!(curve.len(), 4);
        for (a, b) in curve.iter().zip(expect_curve) {
            assert!(close(*a, b, 1e-12), "{curve:?}");
        }
        assert!(close(rte(&times, &est, &truth, 2.0), 0.5, 1e-12));

        let m = trial_metrics(&times, &est, &truth).unwrap();
        assert!(close(m.duration_s, 3.0, 1e-12));
        assert!(close(m.distance_m, 3.0, 1e-12));
        assert!(close(m.cumulative_error_m, 3.0, 1e-12));
        assert!(close(m.final_error_m, 1.0, 1e-12));
        assert!(close(m.pde_percent, 100.0 / 3.0, 1e-12));
        assert!(close(m.ate_m, 0.375f64.sqrt(), 1e-12));
        assert!(close(m.rte_1s_m, (0.5f64 / 3.0).sqrt(), 1e-12));
        assert!(close(m.rte_10s_m, 1.0, 1e-12));
        assert!(close(m.loop_closure_m, 13.6f64.sqrt(), 1e-12));
    }

    /// A random walk of the truth at irregular times, and an estimate drifting away from it.
    fn random_trial(rng: &mut Rng, n: usize) -> (Vec<f64>, Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let mut t = 0.0;
        let mut times = Vec::with_capacity(n);
        let mut truth = Vec::with_capacity(n);
        let mut est = Vec::with_capacity(n);
        let mut p = [rng.gauss(5.0), rng.gauss(5.0), 1.0];
        let mut drift = [0.0; 3];
        for _ in 0..n {
            times.push(t);
            truth.push(p);
            est.push([p[0] + drift[0], p[1] + drift[1], p[2] + drift[2]]);
            t += 0.02 + 0.05 * rng.uniform();
            for k in 0..3 {
                p[k] += rng.gauss(0.05);
                drift[k] += rng.gauss(0.01);
            }
        }
        (times, est, truth)
    }

    fn metric_values(m: &TrialMetrics) -> [f64; 9] {
        [
            m.duration_s,
            m.distance_m,
            m.cumulative_error_m,
            m.final_error_m,
            m.pde_percent,
            m.ate_m,
            m.rte_1s_m,
            m.rte_10s_m,
            m.loop_closure_m,
        ]
    }

    /// Every metric depends only on differences of positions and on horizontal or 3-D lengths, so
    /// rotating estimate and truth together about the vertical and shifting them changes none of
    /// them (beyond rounding, here below 1e-9).
    #[test]
    fn rotating_and_shifting_a_whole_trial_changes_no_metric() {
        let mut rng = Rng::new(42);
        let (times, est, truth) = random_trial(&mut rng, 400);
        let base = trial_metrics(&times, &est, &truth).unwrap();
        assert!(base.duration_s > 10.0, "both RTE windows are exercised");
        for angle in [0.3, -1.2, 2.0, std::f64::consts::PI, 5.5] {
            let shift = [rng.gauss(100.0), rng.gauss(100.0), rng.gauss(3.0)];
            let move_all = |v: &[[f64; 3]]| -> Vec<[f64; 3]> {
                v.iter()
                    .map(|x| {
                        let r = rotate_z(*x, angle);
                        [r[0] + shift[0], r[1] + shift[1], r[2] + shift[2]]
                    })
                    .collect()
            };
            let moved = trial_metrics(&times, &move_all(&est), &move_all(&truth)).unwrap();
            for (a, b) in metric_values(&base).iter().zip(metric_values(&moved)) {
                assert!(close(*a, b, 1e-9), "angle {angle}: {base:?} vs {moved:?}");
            }
        }
    }

    /// Times 0, 0.4, 0.7, 1.0, 1.4, 1.45, 2.2 and a 1 s window: from 0 the window closes at 1.0
    /// (index 3); from 0.4 at 1.4 (index 4), although `1.4 - 0.4` is 0.9999999999999999 in floating
    /// point, which the 1e-9 slack accepts; from 0.7 at 2.2 (6), from 1.0 at 2.2 (6); from 1.4 on
    /// nothing is 1 s later, so those are dropped. The truth moves only vertically and the estimate
    /// is at `x = 0, 1, 3, 7, 15, 31, 63` with arbitrary heights, so the horizontal pair errors are
    /// 7, 14, 60, 56 and `RTE = sqrt((49 + 196 + 3600 + 3136) / 4)`.
    #[test]
    fn rte_picks_the_first_frame_a_window_later_with_irregular_times() {
        let times = [0.0, 0.4, 0.7, 1.0, 1.4, 1.45, 2.2];
        assert!(times[4] - times[1] < 1.0, "the case exercises the slack");
        assert_eq!(rte_pairs(&times, 1.0), vec![(0, 3), (1, 4), (2, 6), (3, 6)]);
        let xs = [0.0, 1.0, 3.0, 7.0, 15.0, 31.0, 63.0];
        let est: Vec<[f64; 3]> = xs
            .iter()
            .enumerate()
            .map(|(k, x)| [*x, 0.0, (k * k) as f64])
            .collect();
        let truth: Vec<[f64; 3]> = times.iter().map(|t| [0.0, 0.0, *t]).collect();
        let expect = ((49.0 + 196.0 + 3600.0 + 3136.0) / 4.0f64).sqrt();
        assert!(close(rte(&times, &est, &truth, 1.0), expect, 1e-12));
    }

    /// A 0.5 s trial has no 1 s window, so the whole trial is the one window: the RTE is the
    /// horizontal `|(q_2 - q_0) - (p_2 - p_0)| = |(3, 4)| = 5`.
    #[test]
    fn a_trial_shorter_than_the_window_is_one_window() {
        let times = [0.0, 0.3, 0.5];
        assert_eq!(rte_pairs(&times, 1.0), vec![(0, 2)]);
        let truth = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]];
        let est = [[1.0, 1.0, 0.0], [9.0, -9.0, 9.0], [4.2, 5.0, -7.0]];
        assert!(close(rte(&times, &est, &truth, 1.0), 5.0, 1e-12));
        let m = trial_metrics(&times, &est, &truth).unwrap();
        assert!(close(m.rte_1s_m, 5.0, 1e-12) && close(m.rte_10s_m, 5.0, 1e-12));
        assert_eq!(rte_pairs(&times, f64::NAN), vec![(0, 2)]);
        assert_eq!(rte_pairs(&times, 0.0), vec![(0, 1), (1, 2)]);
        assert!(rte_pairs(&[], 1.0).is_empty());
    }

    /// Standing still: `L = 0`, so the PDE is NaN (not a panic, not infinity), written to JSON as
    /// `null` and read back as NaN; every other field survives the round trip exactly.
    #[test]
    fn pde_is_nan_when_no_distance_is_travelled_and_survives_json() {
        let times = [0.0, 0.5, 1.0];
        let truth = [[1.0, 2.0, 0.0]; 3];
        let est = [[1.0, 2.0, 0.0], [1.1, 2.0, 0.0], [1.3, 2.0, 0.0]];
        let m = trial_metrics(&times, &est, &truth).unwrap();
        assert_eq!(m.distance_m, 0.0);
        assert!(m.pde_percent.is_nan());
        assert!(pde_percent(0.0, 0.0).is_nan());
        assert!(close(m.final_error_m, 0.3, 1e-12));
        let json = serde_json::to_string(&m).unwrap();
        assert!(json.contains("\"pde_percent\":null"), "{json}");
        let back: TrialMetrics = serde_json::from_str(&json).unwrap();
        assert!(back.pde_percent.is_nan());
        assert_eq!(
            TrialMetrics {
                pde_percent: 0.0,
                ..back
            },
            TrialMetrics {
                pde_percent: 0.0,
                ..m
            }
        );
    }

    #[test]
    fn bad_inputs_name_the_input_and_the_index() {
        let (times, est, truth) = hand_case();
        assert_eq!(
            trial_metrics(&times, &est[..3], &truth),
            Err(MetricsError::LengthMismatch {
                input: "estimate",
                expected: 4,
                got: 3
            })
        );
        assert_eq!(
            trial_metrics(&times[..1], &est[..1], &truth[..1]),
            Err(MetricsError::TooFewFrames { frames: 1 })
        );
        let mut bad = truth.clone();
        bad[2][1] = f64::NAN;
        let e = trial_metrics(&times, &est, &bad).unwrap_err();
        assert!(matches!(
            e,
            MetricsError::NonFinite {
                input: "truth",
                index: 2,
                ..
            }
        ));
        assert!(e.to_string().starts_with("truth[2]: must be finite"), "{e}");
        let mut bad = est.clone();
        bad[3][0] = f64::INFINITY;
        assert!(matches!(
            trial_metrics(&times, &bad, &truth),
            Err(MetricsError::NonFinite {
                input: "estimate",
                index: 3,
                ..
            })
        ));
        let mut t = times.clone();
        t[2] = 1.0;
        assert_eq!(
            trial_metrics(&t, &est, &truth),
            Err(MetricsError::NonIncreasingTime {
                index: 2,
                time: 1.0,
                previous: 1.0
            })
        );
    }

    fn metrics_with(final_error_m: f64, cumulative_error_m: f64, pde: f64) -> TrialMetrics {
        TrialMetrics {
            duration_s: 1.0,
            distance_m: 1.0,
            cumulative_error_m,
            final_error_m,
            pde_percent: pde,
            ate_m: final_error_m / 2.0,
            rte_1s_m: 0.1,
            rte_10s_m: 0.2,
            loop_closure_m: 0.0,
        }
    }

    /// Three trials: manifold final errors 3, 1, 2 (median 2, max 3), baseline 1, 5, 2; the manifold
    /// wins only trial 2 on final error (trial 3 is a tie, not a win). Cumulative errors 1, 1, 1 vs
    /// 2, 0.5, 1: one win. Adding a fourth trial (manifold final error 10, baseline 20) makes the
    /// medians the means of the middle two: manifold (2 + 3) / 2 = 2.5, baseline (2 + 5) / 2 = 3.5.
    #[test]
    fn summaries_take_medians_maxima_and_strict_wins() {
        let mut pairs = vec![
            (metrics_with(3.0, 1.0, 30.0), metrics_with(1.0, 2.0, 10.0)),
            (metrics_with(1.0, 1.0, 10.0), metrics_with(5.0, 0.5, 50.0)),
            (
                metrics_with(2.0, 1.0, f64::NAN),
                metrics_with(2.0, 1.0, 20.0),
            ),
        ];
        let s = summarize(&pairs);
        assert_eq!(s.trials, 3);
        assert_eq!(s.manifold.median_final_error_m, 2.0);
        assert_eq!(s.manifold.max_final_error_m, 3.0);
        assert_eq!(s.manifold.median_ate_m, 1.0);
        assert_eq!(s.double_integration.median_final_error_m, 2.0);
        assert_eq!(s.double_integration.max_final_error_m, 5.0);
        assert_eq!(s.manifold_wins_final_error, 1);
        assert_eq!(s.manifold_wins_cumulative_error, 1);
        // The NaN PDE is left out: median of 10 and 30.
        assert_eq!(s.manifold.median_pde_percent, 20.0);
        assert_eq!(s.manifold.max_pde_percent, 30.0);
        assert_eq!(s.double_integration.median_pde_percent, 20.0);
        assert_eq!(s.manifold.median_rte_10s_m, 0.2);

        pairs.push((metrics_with(10.0, 0.0, 1.0), metrics_with(20.0, 3.0, 2.0)));
        let s = summarize(&pairs);
        assert_eq!(s.trials, 4);
        assert_eq!(s.manifold.median_final_error_m, 2.5);
        assert_eq!(s.manifold.max_final_error_m, 10.0);
        assert_eq!(s.double_integration.median_final_error_m, 3.5);
        assert_eq!(s.double_integration.max_final_error_m, 20.0);
        assert_eq!(s.manifold_wins_final_error, 2);
        assert_eq!(s.manifold_wins_cumulative_error, 2);

        let empty = summarize(&[]);
        assert_eq!(empty.trials, 0);
        assert!(empty.manifold.median_final_error_m.is_nan());
        assert_eq!(empty.manifold_wins_final_error, 0);
        assert!(median_and_max(&[f64::NAN, -f64::NAN]).0.is_nan());
        assert_eq!(
            median_and_max(&[4.0, -1.0, f64::INFINITY]),
            (4.0, f64::INFINITY)
        );
    }

    #[test]
    fn summary_json_uses_the_documented_field_names() {
        let s = summarize(&[(metrics_with(1.0, 1.0, 1.0), metrics_with(2.0, 2.0, 2.0))]);
        let v = serde_json::to_value(&s).unwrap();
        let mut keys: Vec<&str> = v["manifold"]
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        keys.sort_unstable();
        let mut expect = vec![
            "median_cumulative_error_m",
            "max_cumulative_error_m",
            "median_final_error_m",
            "max_final_error_m",
            "median_pde_percent",
            "max_pde_percent",
            "median_ate_m",
            "max_ate_m",
            "median_rte_1s_m",
            "max_rte_1s_m",
            "median_rte_10s_m",
            "max_rte_10s_m",
        ];
        expect.sort_unstable();
        assert_eq!(keys, expect);
        for k in [
            "trials",
            "manifold",
            "double_integration",
            "manifold_wins_final_error",
            "manifold_wins_cumulative_error",
        ] {
            assert!(v.get(k).is_some(), "{k}");
        }
        let back: ProtocolSummary = serde_json::from_value(v).unwrap();
        assert_eq!(back, s);
        // An empty summary (all NaN, written as null) reads back too.
        let empty = serde_json::to_string(&summarize(&[])).unwrap();
        let back: ProtocolSummary = serde_json::from_str(&empty).unwrap();
        assert!(back.double_integration.max_rte_10s_m.is_nan());
    }

    /// `n = 10` into 4 points: spacing 3, so 0, 3, 6, 9. `n = 11` into 4: spacing 10/3, so
    /// 0, 3.33 -> 3, 6.67 -> 7, 10.
    #[test]
    fn downsampling_keeps_the_ends_and_spaces_indices_evenly() {
        assert_eq!(downsample_indices(10, 4), vec![0, 3, 6, 9]);
        assert_eq!(downsample_indices(11, 4), vec![0, 3, 7, 10]);
        assert_eq!(downsample_indices(5, 5), vec![0, 1, 2, 3, 4]);
        assert_eq!(downsample_indices(3, 100), vec![0, 1, 2]);
        assert_eq!(downsample_indices(0, 10), Vec::<usize>::new());
        assert_eq!(downsample_indices(10, 0), Vec::<usize>::new());
        assert_eq!(downsample_indices(10, 1), vec![0]);
        assert_eq!(downsample_indices(1, 5), vec![0]);
        for n in 2..200 {
            for m in 2..60 {
                let idx = downsample_indices(n, m);
                assert_eq!(idx.len(), n.min(m), "n {n} m {m}");
                assert_eq!(idx[0], 0);
                assert_eq!(*idx.last().unwrap(), n - 1);
                assert!(idx.windows(2).all(|w| w[0] < w[1]), "n {n} m {m}: {idx:?}");
                let gaps: Vec<usize> = idx.windows(2).map(|w| w[1] - w[0]).collect();
                let (lo, hi) = (gaps.iter().min().unwrap(), gaps.iter().max().unwrap());
                assert!(hi - lo <= 1, "n {n} m {m}: uneven {gaps:?}");
            }
        }
        let big = downsample_indices(usize::MAX, 3);
        assert_eq!(big, vec![0, usize::MAX / 2, usize::MAX - 1]);
    }
}
