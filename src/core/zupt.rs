//! Foot-mounted inertial navigation with zero-velocity updates (ZUPT): an error-state Kalman
//! filter with accelerometer and gyroscope bias states, in the style of OpenShoe (Nilsson, Skog,
//! Händel and Hari, "Foot-mounted INS for everybody – an open-source embedded implementation",
//! IEEE/ION PLANS 2012), for a unit strapped to a shoe. It gives the foot's trajectory from raw
//! gyroscope and accelerometer samples alone; it is not an orientation filter for other segments
//! (see [`crate::core::ahrs`]) and knows nothing about the translation-manifold engine.
//!
//! # Method
//!
//! - **Frames.** The navigation frame is z up; its x axis is the sensor's x axis at the start,
//!   levelled (heading is not observable from gyroscope and accelerometer, so the start defines
//!   it). The attitude `q` is sensor to navigation; at rest the accelerometer reads `+g` along
//!   navigation up.
//! - **Alignment.** The first [`ZuptParams::align_s`] seconds must be still (a standing foot). Their
//!   mean specific force `f̄` gives roll and pitch, their mean angular rate the initial gyroscope
//!   bias (the earth's rotation, 7.3e-5 rad/s, is below the bias noise and ignored), and
//!   `|f̄| - g` along `f̄` the initial accelerometer bias (what a scale error shows at rest).
//! - **Strapdown mechanisation** at each sample, with the mean of the previous and the current
//!   sample (bias-corrected) over the interval: `q ← q ⊗ exp(ω dt)`, `a = R f - g ẑ`,
//!   `p ← p + v dt + a dt²/2`, `v ← v + a dt`.
//! - **Error state** `δx = [δp, δv, δθ, δb_a, δb_g]` (15), with the attitude error in the
//!   navigation frame (`R_true = (I + [δθ]×) R`): `δṗ = δv`, `δv̇ = -[R f]× δθ - R δb_a + w_a`,
//!   `δθ̇ = -R δb_g + w_g`, biases random walks; `Φ = I + F dt`, `Q` from the noise densities.
//! - **Zero-velocity detector**: the SHOE statistic (Skog, Händel, Nilsson and Rantakokko,
//!   "Zero-velocity detection — an algorithm evaluation", IEEE TBME 57(11), 2010) over the last
//!   [`ZuptParams::detector_window`] samples:
//!   `T = 1/W Σ (|f_k - g_s f̄_W/|f̄_W||² / σ_a² + |ω_k|² / σ_ω²)`, still when `T < γ`. `g_s` is the
//!   gravity as this accelerometer reads it (`|f̄|` from the alignment), so that a scale error of
//!   the sensor (0.6 % on x-io's long walk) does not read as motion. Stance begins
//!   [`ZuptParams::stance_delay_s`] into a still run (a foot settling after a heel strike is not
//!   at rest). [`ZuptFilter::step`] uses the window ending at the sample (causal);
//!   [`track_foot`] uses [`detect_stance`], a window centred on it.
//! - **Measurements in stance**: zero velocity (ZUPT, `v = 0` with [`ZuptParams::zupt_sigma`]) and,
//!   where the foot stands rather than rolls through a step ([`ZuptParams::zaru_threshold`]),
//!   zero angular rate (ZARU, `ω_m - b_g = 0` with [`ZuptParams::zaru_sigma`]), which makes the
//!   gyroscope bias, the vertical one included, observable. Each 3-axis measurement is its own
//!   update (Joseph form); the error is injected into the nominal state and reset to zero.
//! - **Smoothing** (offline, [`track_foot_smoothed`]): a Rauch-Tung-Striebel pass backwards over
//!   each stride carries every stance's correction into the swing before it. It straightens the
//!   path; it cannot change the last sample's estimate, hence the final displacement.
//!
//! Time is the samples' own (irregular intervals are integrated as they are); it must increase
//! strictly, and intervals longer than [`ZuptParams::max_dt_s`] are refused, since integrating
//! through a gap of lost packets would invent a motion. Non-finite input is refused naming the
//! sample and the field. [`ZuptFilter::step`] allocates nothing.

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

/// The gravity magnitude the mechanisation subtracts (m/s^2): 9.81, within 0.006 m/s^2 (0.06 %)
/// of the local gravity anywhere in the United Kingdom (9.811-9.816; x-io's recordings were made
/// there) and of standard gravity; the accelerometer-bias state absorbs the rest.
pub const GRAVITY: f64 = 9.81;

/// Longest detector window (samples) the fixed ring buffer holds.
pub const MAX_DETECTOR_WINDOW: usize = 64;

/// 15×15 error covariance and state-transition matrices.
type Mat15 = SMatrix<f64, 15, 15>;
type Vec15 = SVector<f64, 15>;

/// Error-state indices.
const P: usize = 0;
const V: usize = 3;
const TH: usize = 6;
const BA: usize = 9;
const BG: usize = 12;

/// Why the filter could not run: a parameter, or a sample (named by its 0-based index in the
/// stream and its field).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ZuptError {
    /// A parameter is out of its range.
    #[error("parameter {name} = {value} is invalid: {reason}")]
    InvalidParam {
        /// The [`ZuptParams`] field.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        reason: &'static str,
    },
    /// A sample's field is NaN or infinite.
    #[error("sample {index}: {field} is not finite")]
    NonFinite {
        /// 0-based sample index.
        index: usize,
        /// `"t"`, `"gyro"` or `"accel"` (with the axis: `"gyro[2]"`).
        field: &'static str,
    },
    /// Time did not increase.
    #[error("sample {index}: time {t} s does not increase (previous sample at {previous} s)")]
    TimeNotIncreasing {
        /// 0-based sample index.
        index: usize,
        /// This sample's time.
        t: f64,
        /// The previous sample's time.
        previous: f64,
    },
    /// The interval to the previous sample is longer than [`ZuptParams::max_dt_s`].
    #[error("sample {index}: {dt} s since the previous sample, more than the {max_dt} s allowed")]
    Gap {
        /// 0-based sample index.
        index: usize,
        /// The interval.
        dt: f64,
        /// The limit.
        max_dt: f64,
    },
    /// The alignment period was not still (the detector statistic over it above the threshold),
    /// or its specific force was zero.
    #[error(
        "the first {align_s} s (samples 0 to {index}) are not still: detector statistic {statistic:.1} \
         above the threshold {threshold} (the foot must stand still at the start)"
    )]
    NotStillAtStart {
        /// Index of the last alignment sample.
        index: usize,
        /// The alignment duration.
        align_s: f64,
        /// The SHOE statistic over the whole alignment period.
        statistic: f64,
        /// [`ZuptParams::detector_threshold`].
        threshold: f64,
    },
    /// Fewer samples than the alignment needs.
    #[error("{samples} samples covering {duration} s: the alignment alone needs {align_s} s")]
    TooShort {
        /// Samples given.
        samples: usize,
        /// Their time span.
        duration: f64,
        /// [`ZuptParams::align_s`].
        align_s: f64,
    },
}

/// The filter's parameters. The defaults are for a MEMS unit on a shoe at 100-1000 Hz (the
/// detector window is in samples: see [`ZuptParams::for_rate`]); `docs/zupt.md` derives each of
/// them and gives what they were checked on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ZuptParams {
    /// Gravity magnitude for the mechanisation (m/s^2); [`GRAVITY`].
    pub gravity: f64,
    /// Seconds of stillness at the start used for the alignment; 1 s (a bias averaged over
    /// 400 samples of 0.4 deg/s noise is within 0.02 deg/s; the zero angular rate updates of the
    /// rest of the standing refine it).
    pub align_s: f64,
    /// SHOE window length in samples (1..=[`MAX_DETECTOR_WINDOW`]); 5 (12.5 ms at 400 Hz).
    pub detector_window: usize,
    /// SHOE accelerometer scale σ_a (m/s^2); 0.2.
    pub detector_sigma_accel: f64,
    /// SHOE gyroscope scale σ_ω (rad/s); 0.01.
    pub detector_sigma_gyro: f64,
    /// SHOE threshold γ; 3e3: a window is still when its angular rate alone stays below
    /// σ_ω·√γ = 0.55 rad/s (31 deg/s; a foot in stance rolls at 5-35 deg/s, in swing at
    /// 100-650 deg/s on x-io's recordings), or its specific force alone within σ_a·√γ = 11 m/s^2
    /// of gravity, the two combined quadratically.
    pub detector_threshold: f64,
    /// Stance starts only once the detector has said still for this long (s): the end of a heel
    /// strike (the foot still settling onto its sole) is not zero velocity. 0.05 s.
    pub stance_delay_s: f64,
    /// The offline detector ([`detect_stance`]) can also end each stance this long (s) before
    /// the detector's still run ends (the causal filter cannot see an end coming); 0 (0.05 and
    /// 0.1 s measured no better on x-io's walks, see `docs/zupt.md`).
    pub stance_exit_s: f64,
    /// Accelerometer white-noise density (m/s^2/√Hz, velocity random walk), inflated over the
    /// sensor's datasheet (about 0.002) to cover vibration and model errors in swing; 0.02
    /// (OpenShoe's 0.5 m/s^2 per sample at 820 Hz is 0.017).
    pub accel_noise: f64,
    /// Gyroscope white-noise density (rad/s/√Hz, angle random walk); 3e-4 (OpenShoe's
    /// 0.5 deg/s per sample at 820 Hz).
    pub gyro_noise: f64,
    /// Accelerometer bias random walk (m/s^2/√s); 1e-4.
    pub accel_bias_walk: f64,
    /// Gyroscope bias random walk (rad/s/√s); 1e-5.
    pub gyro_bias_walk: f64,
    /// Zero-velocity measurement standard deviation (m/s); 0.05: the foot rolls through stance
    /// at up to 0.5 rad/s with the unit about 0.1 m from the rolling contact, so the unit itself
    /// moves at up to 0.05 m/s while the sole stands.
    pub zupt_sigma: f64,
    /// Apply zero angular rate updates (ZARU) where the foot stands (see
    /// [`ZuptParams::zaru_threshold`]); true. They make the vertical gyroscope bias, and with it
    /// the heading drift, observable while standing.
    pub zaru: bool,
    /// ZARU applies only to stance windows whose detector statistic is below this: 30, an
    /// angular rate below 0.055 rad/s (3 deg/s). A standing unit's noise gives 1-3 (0.4 deg/s
    /// per axis), a foot rolling through the stance of a step 60 and more: ZARU there would
    /// teach the bias the roll.
    pub zaru_threshold: f64,
    /// ZARU measurement standard deviation (rad/s); 0.02 (above the standing noise of 0.007 and
    /// the body's sway of about 0.005, which it must not learn as bias).
    pub zaru_sigma: f64,
    /// Initial velocity standard deviation (m/s); 0.01.
    pub init_sigma_velocity: f64,
    /// Initial roll and pitch standard deviation (rad); 0.01.
    pub init_sigma_tilt: f64,
    /// Initial accelerometer-bias standard deviation (m/s^2); 0.1.
    pub init_sigma_accel_bias: f64,
    /// Initial gyroscope-bias standard deviation (rad/s), after the alignment's mean; 1e-3.
    pub init_sigma_gyro_bias: f64,
    /// Longest accepted interval between samples (s); 0.1.
    pub max_dt_s: f64,
}

impl Default for ZuptParams {
    fn default() -> ZuptParams {
        ZuptParams {
            gravity: GRAVITY,
            align_s: 1.0,
            detector_window: 5,
            detector_sigma_accel: 0.2,
            detector_sigma_gyro: 0.01,
            detector_threshold: 3e3,
            stance_delay_s: 0.05,
            stance_exit_s: 0.0,
            accel_noise: 0.02,
            gyro_noise: 3e-4,
            accel_bias_walk: 1e-4,
            gyro_bias_walk: 1e-5,
            zupt_sigma: 0.05,
            zaru: true,
            zaru_threshold: 30.0,
            zaru_sigma: 0.02,
            init_sigma_velocity: 0.01,
            init_sigma_tilt: 0.01,
            init_sigma_accel_bias: 0.1,
            init_sigma_gyro_bias: 1e-3,
            max_dt_s: 0.1,
        }
    }
}

impl ZuptParams {
    /// The defaults with the detector window scaled to `rate_hz`: 12.5 ms of samples (5 at
    /// 400 Hz), at least 3 (so that one quiet sample in swing is not a stance) and at most
    /// [`MAX_DETECTOR_WINDOW`].
    pub fn for_rate(rate_hz: f64) -> ZuptParams {
        let w = if rate_hz.is_finite() && rate_hz > 0.0 {
            (rate_hz * 0.0125).round() as usize
        } else {
            5
        };
        ZuptParams {
            detector_window: w.clamp(3, MAX_DETECTOR_WINDOW),
            ..ZuptParams::default()
        }
    }

    /// Sets [`ZuptParams::zaru`].
    pub fn zaru(mut self, on: bool) -> ZuptParams {
        self.zaru = on;
        self
    }

    /// Sets [`ZuptParams::detector_threshold`].
    pub fn detector_threshold(mut self, gamma: f64) -> ZuptParams {
        self.detector_threshold = gamma;
        self
    }

    /// Sets [`ZuptParams::detector_window`].
    pub fn detector_window(mut self, samples: usize) -> ZuptParams {
        self.detector_window = samples;
        self
    }

    /// Checks every parameter: positive and finite (the walks and the initial bias sigmas may be
    /// zero), the window within 1..=[`MAX_DETECTOR_WINDOW`].
    pub fn check(&self) -> Result<(), ZuptError> {
        let positive = [
            ("gravity", self.gravity),
            ("align_s", self.align_s),
            ("detector_sigma_accel", self.detector_sigma_accel),
            ("detector_sigma_gyro", self.detector_sigma_gyro),
            ("detector_threshold", self.detector_threshold),
            ("accel_noise", self.accel_noise),
            ("gyro_noise", self.gyro_noise),
            ("zupt_sigma", self.zupt_sigma),
            ("zaru_sigma", self.zaru_sigma),
            ("zaru_threshold", self.zaru_threshold),
            ("max_dt_s", self.max_dt_s),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ZuptError::InvalidParam {
                    name,
                    value,
                    reason: "must be positive and finite",
                });
            }
        }
        let non_negative = [
            ("stance_delay_s", self.stance_delay_s),
            ("stance_exit_s", self.stance_exit_s),
            ("accel_bias_walk", self.accel_bias_walk),
            ("gyro_bias_walk", self.gyro_bias_walk),
            ("init_sigma_velocity", self.init_sigma_velocity),
            ("init_sigma_tilt", self.init_sigma_tilt),
            ("init_sigma_accel_bias", self.init_sigma_accel_bias),
            ("init_sigma_gyro_bias", self.init_sigma_gyro_bias),
        ];
        for (name, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ZuptError::InvalidParam {
                    name,
                    value,
                    reason: "must be zero or positive and finite",
                });
            }
        }
        if !(1..=MAX_DETECTOR_WINDOW).contains(&self.detector_window) {
            return Err(ZuptError::InvalidParam {
                name: "detector_window",
                value: self.detector_window as f64,
                reason: "must be 1 to 64 samples",
            });
        }
        Ok(())
    }
}

/// One raw inertial sample: time (s), angular rate (rad/s) and specific force (m/s^2), both in
/// the sensor frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuSample {
    /// Seconds.
    pub t: f64,
    /// Angular rate, rad/s.
    pub gyro: Vector3<f64>,
    /// Specific force, m/s^2.
    pub accel: Vector3<f64>,
}

/// The filter's estimate after one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootState {
    /// The sample's time.
    pub t: f64,
    /// Position in the navigation frame (m), zero at the start.
    pub position: Vector3<f64>,
    /// Velocity (m/s).
    pub velocity: Vector3<f64>,
    /// Sensor-to-navigation attitude.
    pub attitude: UnitQuaternion<f64>,
    /// Accelerometer bias estimate (sensor frame, m/s^2).
    pub accel_bias: Vector3<f64>,
    /// Gyroscope bias estimate (sensor frame, rad/s).
    pub gyro_bias: Vector3<f64>,
    /// The detector declared this sample stance (always true during the alignment).
    pub stance: bool,
    /// Still in the alignment period (position and velocity held at zero).
    pub aligning: bool,
    /// Horizontal position standard deviation from the covariance (m): `√(P_xx + P_yy)`, the RMS
    /// of the horizontal error, relative to the start (the start's heading is the frame's, so
    /// it carries no uncertainty of its own).
    pub sigma_horizontal: f64,
}

/// A stance decision for [`ZuptFilter::step_detected`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// Apply the zero-velocity update at this sample.
    pub stance: bool,
    /// The detector statistic (decides the zero angular rate update, see
    /// [`ZuptParams::zaru_threshold`]; NaN for none).
    pub statistic: f64,
}

/// Alignment sums.
#[derive(Clone, Copy, Debug)]
struct Align {
    n: usize,
    t0: f64,
    sum_f: Vector3<f64>,
    sum_f2: f64,
    sum_w: Vector3<f64>,
    sum_w2: f64,
}

/// The zero-velocity-aided inertial navigation filter (see the module docs). Feed it samples in
/// time order with [`ZuptFilter::step`].
#[derive(Clone, Debug)]
pub struct ZuptFilter {
    params: ZuptParams,
    /// Samples taken so far (the next one's index).
    index: usize,
    prev_t: f64,
    prev_gyro: Vector3<f64>,
    prev_accel: Vector3<f64>,
    align: Option<Align>,
    /// Gravity as the accelerometer reads it (`|f̄|` of the alignment), for the detector.
    g_sensor: f64,
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: UnitQuaternion<f64>,
    ba: Vector3<f64>,
    bg: Vector3<f64>,
    cov: Mat15,
    ring_f: [Vector3<f64>; MAX_DETECTOR_WINDOW],
    ring_w: [Vector3<f64>; MAX_DETECTOR_WINDOW],
    ring_len: usize,
    ring_next: usize,
    last_statistic: f64,
    /// Time of the first sample of the current run of still windows (NaN when moving).
    still_since: f64,
    /// The last propagation's error-state transition `Φ` (identity before the first), its
    /// predicted covariance (before the updates) and the error the last step's updates injected:
    /// what the smoother ([`track_foot_smoothed`]) needs of each step. Copies, no allocation.
    phi: Mat15,
    cov_prior: Mat15,
    injected: Vec15,
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

impl ZuptFilter {
    /// A filter at the origin, waiting for its alignment samples. Checks the parameters.
    pub fn new(params: ZuptParams) -> Result<ZuptFilter, ZuptError> {
        params.check()?;
        Ok(ZuptFilter {
            params,
            index: 0,
            prev_t: f64::NAN,
            prev_gyro: Vector3::zeros(),
            prev_accel: Vector3::zeros(),
            align: Some(Align {
                n: 0,
                t0: f64::NAN,
                sum_f: Vector3::zeros(),
                sum_f2: 0.0,
                sum_w: Vector3::zeros(),
                sum_w2: 0.0,
            }),
            g_sensor: params.gravity,
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            q: UnitQuaternion::identity(),
            ba: Vector3::zeros(),
            bg: Vector3::zeros(),
            cov: Mat15::zeros(),
            ring_f: [Vector3::zeros(); MAX_DETECTOR_WINDOW],
            ring_w: [Vector3::zeros(); MAX_DETECTOR_WINDOW],
            ring_len: 0,
            ring_next: 0,
            last_statistic: f64::NAN,
            still_since: f64::NAN,
            phi: Mat15::identity(),
            cov_prior: Mat15::zeros(),
            injected: Vec15::zeros(),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &ZuptParams {
        &self.params
    }

    /// The SHOE statistic of the last full window (NaN before the window is full).
    pub fn detector_statistic(&self) -> f64 {
        self.last_statistic
    }

    /// The error covariance (15×15, order `δp, δv, δθ, δb_a, δb_g`).
    pub fn covariance(&self) -> &SMatrix<f64, 15, 15> {
        &self.cov
    }

    /// Takes one sample (time in s, angular rate in rad/s, specific force in m/s^2, sensor frame)
    /// and returns the estimate at its time, with the causal detector (the window ending at this
    /// sample, stance after [`ZuptParams::stance_delay_s`] of still windows). Errors name the
    /// sample's 0-based index and leave the filter as it was, so a caller may skip the sample and
    /// go on.
    pub fn step(
        &mut self,
        t: f64,
        gyro: Vector3<f64>,
        accel: Vector3<f64>,
    ) -> Result<FootState, ZuptError> {
        self.step_inner(t, gyro, accel, None)
    }

    /// As [`ZuptFilter::step`], with the stance decision made by the caller (an offline detector
    /// that sees ahead, as [`detect_stance`]); the filter's own detector is not consulted.
    pub fn step_detected(
        &mut self,
        t: f64,
        gyro: Vector3<f64>,
        accel: Vector3<f64>,
        detection: Detection,
    ) -> Result<FootState, ZuptError> {
        self.step_inner(t, gyro, accel, Some(detection))
    }

    fn step_inner(
        &mut self,
        t: f64,
        gyro: Vector3<f64>,
        accel: Vector3<f64>,
        given: Option<Detection>,
    ) -> Result<FootState, ZuptError> {
        let index = self.index;
        check_sample(index, t, &gyro, &accel)?;
        let first = index == 0;
        let dt = t - self.prev_t;
        if !first {
            if dt <= 0.0 {
                return Err(ZuptError::TimeNotIncreasing {
                    index,
                    t,
                    previous: self.prev_t,
                });
            }
            if dt > self.params.max_dt_s {
                return Err(ZuptError::Gap {
                    index,
                    dt,
                    max_dt: self.params.max_dt_s,
                });
            }
        }
        let mut aligning = false;
        self.injected = Vec15::zeros();
        if let Some(mut a) = self.align {
            if first {
                a.t0 = t;
            }
            a.n += 1;
            a.sum_f += accel;
            a.sum_f2 += accel.norm_squared();
            a.sum_w += gyro;
            a.sum_w2 += gyro.norm_squared();
            if t - a.t0 >= self.params.align_s {
                self.finish_alignment(index, &a)?;
                self.align = None;
            } else {
                self.align = Some(a);
            }
            aligning = true;
        } else {
            self.propagate(dt, gyro, accel);
        }
        self.push_window(gyro, accel);
        let detection = match given {
            Some(d) => {
                self.last_statistic = d.statistic;
                d
            }
            None => {
                let still = self.detect();
                if !still {
                    self.still_since = f64::NAN;
                } else if self.still_since.is_nan() {
                    self.still_since = t;
                }
                Detection {
                    stance: still && t - self.still_since >= self.params.stance_delay_s,
                    statistic: self.last_statistic,
                }
            }
        };
        let stance = aligning || detection.stance;
        if stance && !aligning {
            self.update_stance(gyro, detection.statistic);
        }
        self.index += 1;
        self.prev_t = t;
        self.prev_gyro = gyro;
        self.prev_accel = accel;
        Ok(FootState {
            t,
            position: self.p,
            velocity: self.v,
            attitude: self.q,
            accel_bias: self.ba,
            gyro_bias: self.bg,
            stance,
            aligning: self.align.is_some(),
            sigma_horizontal: (self.cov[(P, P)] + self.cov[(P + 1, P + 1)])
                .max(0.0)
                .sqrt(),
        })
    }

    fn finish_alignment(&mut self, index: usize, a: &Align) -> Result<(), ZuptError> {
        let pr = &self.params;
        let n = a.n as f64;
        let f = a.sum_f / n;
        let w = a.sum_w / n;
        let g_sensor = f.norm();
        // The SHOE statistic over the whole period, with the mean specific force as gravity:
        // Σ|f_k - f̄|² = Σ|f_k|² - n|f̄|², Σ|ω_k|² as summed.
        let spread = (a.sum_f2 / n - g_sensor * g_sensor).max(0.0);
        let statistic = spread / (pr.detector_sigma_accel * pr.detector_sigma_accel)
            + a.sum_w2 / n / (pr.detector_sigma_gyro * pr.detector_sigma_gyro);
        // A NaN statistic (never from finite samples) counts as not still.
        let still = statistic < pr.detector_threshold;
        if !still || g_sensor < 0.5 * pr.gravity {
            return Err(ZuptError::NotStillAtStart {
                index,
                align_s: pr.align_s,
                statistic,
                threshold: pr.detector_threshold,
            });
        }
        let up = f / g_sensor;
        self.q = UnitQuaternion::rotation_between(&up, &Vector3::z()).unwrap_or_else(|| {
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
        });
        self.g_sensor = g_sensor;
        self.bg = w;
        self.ba = up * (g_sensor - pr.gravity);
        let mut cov = Mat15::zeros();
        for i in 0..3 {
            cov[(V + i, V + i)] = pr.init_sigma_velocity.powi(2);
            cov[(BA + i, BA + i)] = pr.init_sigma_accel_bias.powi(2);
            cov[(BG + i, BG + i)] = pr.init_sigma_gyro_bias.powi(2);
        }
        // Roll and pitch are uncertain; heading is the frame's definition.
        cov[(TH, TH)] = pr.init_sigma_tilt.powi(2);
        cov[(TH + 1, TH + 1)] = pr.init_sigma_tilt.powi(2);
        self.cov = cov;
        Ok(())
    }

    fn push_window(&mut self, gyro: Vector3<f64>, accel: Vector3<f64>) {
        let w = self.params.detector_window;
        self.ring_f[self.ring_next] = accel;
        self.ring_w[self.ring_next] = gyro;
        self.ring_next = (self.ring_next + 1) % w;
        self.ring_len = (self.ring_len + 1).min(w);
    }

    /// The SHOE test over the ring buffer (false until it is full).
    fn detect(&mut self) -> bool {
        let pr = &self.params;
        let w = pr.detector_window;
        if self.ring_len < w {
            return false;
        }
        let mut mean = Vector3::zeros();
        for f in &self.ring_f[..w] {
            mean += f;
        }
        let g_dir = match (mean / w as f64).try_normalize(1e-9) {
            Some(d) => d * self.g_sensor,
            None => return false,
        };
        let ia = 1.0 / (pr.detector_sigma_accel * pr.detector_sigma_accel);
        let ig = 1.0 / (pr.detector_sigma_gyro * pr.detector_sigma_gyro);
        let mut sum = 0.0;
        for k in 0..w {
            sum +=
                (self.ring_f[k] - g_dir).norm_squared() * ia + self.ring_w[k].norm_squared() * ig;
        }
        let statistic = sum / w as f64;
        self.last_statistic = statistic;
        statistic < pr.detector_threshold
    }

    /// Strapdown mechanisation over `dt` and the covariance prediction.
    fn propagate(&mut self, dt: f64, gyro: Vector3<f64>, accel: Vector3<f64>) {
        let pr = &self.params;
        let w = 0.5 * (gyro + self.prev_gyro) - self.bg;
        let f = 0.5 * (accel + self.prev_accel) - self.ba;
        // Specific force rotated with the attitude at the middle of the interval.
        let half = self.q * UnitQuaternion::from_scaled_axis(w * (0.5 * dt));
        let q_new = self.q * UnitQuaternion::from_scaled_axis(w * dt);
        let f_nav = half.transform_vector(&f);
        let a = f_nav - Vector3::new(0.0, 0.0, pr.gravity);
        self.p += self.v * dt + a * (0.5 * dt * dt);
        self.v += a * dt;
        self.q = q_new;

        let r = *half.to_rotation_matrix().matrix();
        let mut phi = Mat15::identity();
        for i in 0..3 {
            phi[(P + i, V + i)] = dt;
        }
        phi.fixed_view_mut::<3, 3>(V, TH)
            .copy_from(&(-skew(&f_nav) * dt));
        phi.fixed_view_mut::<3, 3>(V, BA).copy_from(&(-r * dt));
        phi.fixed_view_mut::<3, 3>(TH, BG).copy_from(&(-r * dt));
        let mut cov = phi * self.cov * phi.transpose();
        self.phi = phi;
        let qa = pr.accel_noise * pr.accel_noise * dt;
        let qg = pr.gyro_noise * pr.gyro_noise * dt;
        let qba = pr.accel_bias_walk * pr.accel_bias_walk * dt;
        let qbg = pr.gyro_bias_walk * pr.gyro_bias_walk * dt;
        for i in 0..3 {
            cov[(V + i, V + i)] += qa;
            cov[(TH + i, TH + i)] += qg;
            cov[(BA + i, BA + i)] += qba;
            cov[(BG + i, BG + i)] += qbg;
        }
        self.cov = cov;
        self.cov_prior = cov;
    }

    /// Zero-velocity (and zero angular rate) measurement updates, one 3-axis block after the
    /// other (the measurements' noises are independent, so sequential updates equal the joint).
    fn update_stance(&mut self, gyro: Vector3<f64>, statistic: f64) {
        let v = self.v;
        self.update_block(V, -v, self.params.zupt_sigma);
        if self.params.zaru && statistic < self.params.zaru_threshold {
            let y = gyro - self.bg;
            self.update_block(BG, y, self.params.zaru_sigma);
        }
    }

    /// A measurement `y = δx[at..at+3] + n`, `n ~ N(0, σ² I)`: gain, Joseph-form covariance,
    /// injection into the nominal state and reset.
    fn update_block(&mut self, at: usize, y: Vector3<f64>, sigma: f64) {
        let ph: SMatrix<f64, 15, 3> = self.cov.fixed_view::<15, 3>(0, at).into_owned();
        let s = ph.fixed_view::<3, 3>(at, 0).into_owned() + Matrix3::identity() * (sigma * sigma);
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        let k = ph * s_inv;
        let dx: Vec15 = k * y;
        // Joseph form: (I - K H) P (I - K H)^T + K R K^T.
        let mut ikh = Mat15::identity();
        {
            let mut block = ikh.fixed_view_mut::<15, 3>(0, at);
            block -= k;
        }
        let mut cov = ikh * self.cov * ikh.transpose() + k * k.transpose() * (sigma * sigma);
        cov = 0.5 * (cov + cov.transpose());
        self.cov = cov;
        self.injected += dx;
        self.p += dx.fixed_rows::<3>(P);
        self.v += dx.fixed_rows::<3>(V);
        self.q = UnitQuaternion::from_scaled_axis(dx.fixed_rows::<3>(TH).into_owned()) * self.q;
        self.ba += dx.fixed_rows::<3>(BA);
        self.bg += dx.fixed_rows::<3>(BG);
    }
}

fn check_sample(
    index: usize,
    t: f64,
    gyro: &Vector3<f64>,
    accel: &Vector3<f64>,
) -> Result<(), ZuptError> {
    const GYRO: [&str; 3] = ["gyro[0]", "gyro[1]", "gyro[2]"];
    const ACCEL: [&str; 3] = ["accel[0]", "accel[1]", "accel[2]"];
    if !t.is_finite() {
        return Err(ZuptError::NonFinite { index, field: "t" });
    }
    for i in 0..3 {
        if !gyro[i].is_finite() {
            return Err(ZuptError::NonFinite {
                index,
                field: GYRO[i],
            });
        }
        if !accel[i].is_finite() {
            return Err(ZuptError::NonFinite {
                index,
                field: ACCEL[i],
            });
        }
    }
    Ok(())
}

/// A foot's whole trajectory, one entry per sample.
#[derive(Clone, Debug, PartialEq)]
pub struct FootTrack {
    /// Sample times (s).
    pub t: Vec<f64>,
    /// Positions (m), navigation frame, the start at the origin.
    pub position: Vec<Vector3<f64>>,
    /// Sensor-to-navigation attitudes.
    pub attitude: Vec<UnitQuaternion<f64>>,
    /// Stance flags (the alignment counts as stance).
    pub stance: Vec<bool>,
    /// Horizontal position standard deviations (m), see [`FootState::sigma_horizontal`].
    pub sigma_horizontal: Vec<f64>,
    /// The gyroscope bias estimate at the end (rad/s).
    pub final_gyro_bias: Vector3<f64>,
    /// The accelerometer bias estimate at the end (m/s^2).
    pub final_accel_bias: Vector3<f64>,
}

impl FootTrack {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// True without samples (never, from [`track_foot`]).
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Last time minus first time (s).
    pub fn duration(&self) -> f64 {
        match (self.t.first(), self.t.last()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        }
    }

    /// `p_end - p_start`.
    pub fn final_displacement(&self) -> Vector3<f64> {
        match (self.position.first(), self.position.last()) {
            (Some(a), Some(b)) => b - a,
            _ => Vector3::zeros(),
        }
    }

    /// Horizontal norm of [`FootTrack::final_displacement`] (m).
    pub fn final_displacement_horizontal(&self) -> f64 {
        let d = self.final_displacement();
        d.x.hypot(d.y)
    }

    /// Fraction of samples in stance.
    pub fn stance_fraction(&self) -> f64 {
        if self.stance.is_empty() {
            return 0.0;
        }
        self.stance.iter().filter(|&&s| s).count() as f64 / self.stance.len() as f64
    }

    /// Stance phases as half-open sample ranges `[start, end)`, in order.
    pub fn stance_phases(&self) -> Vec<std::ops::Range<usize>> {
        let mut out = Vec::new();
        let mut start = None;
        for (i, &s) in self.stance.iter().enumerate() {
            match (s, start) {
                (true, None) => start = Some(i),
                (false, Some(a)) => {
                    out.push(a..i);
                    start = None;
                }
                _ => {}
            }
        }
        if let Some(a) = start {
            out.push(a..self.stance.len());
        }
        out
    }

    /// Distance walked (m): the horizontal length of the polyline through the foot's position at
    /// the start of each stance phase (one point per footfall, so that the jitter of the swing
    /// and of stance does not add length), plus the last sample.
    pub fn distance_walked(&self) -> f64 {
        let mut points: Vec<Vector3<f64>> = self
            .stance_phases()
            .iter()
            .map(|r| self.position[r.start])
            .collect();
        if let Some(last) = self.position.last() {
            points.push(*last);
        }
        points
            .windows(2)
            .map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y))
            .sum()
    }

    /// Number of strides: stance phases after the first, whose swing moved the foot more than
    /// 0.1 m horizontally.
    pub fn strides(&self) -> usize {
        let phases = self.stance_phases();
        phases
            .windows(2)
            .filter(|w| {
                let a = self.position[w[0].end - 1];
                let b = self.position[w[1].start];
                (b.x - a.x).hypot(b.y - a.y) > 0.1
            })
            .count()
    }
}

/// A stance phase long enough to be standing, and what the track did over it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Standing {
    /// Its first and last sample's times (s).
    pub start_t: f64,
    /// See `start_t`.
    pub end_t: f64,
    /// Horizontal distance between its first and last position (m).
    pub drift_horizontal: f64,
    /// Rotation about the vertical between its first and last attitude (rad, counter-clockwise
    /// seen from above): the heading drift while standing.
    pub heading_change: f64,
}

impl FootTrack {
    /// The stance phases lasting at least `min_s` seconds after their first `settle_s`, in order,
    /// with the position and heading change from `settle_s` into each to its end. The first
    /// updates of a stance move the position on purpose (they correct the swing before it through
    /// the position-velocity covariance; 1-15 cm over 0.3 s at 50 Hz), hence the settling time.
    /// After it, the zero-velocity updates hold the position by design, so the drift says how
    /// still the foot and the filter kept, not how accurate the track is; the heading change is
    /// free of that (only ZARU bounds it).
    pub fn standing(&self, min_s: f64, settle_s: f64) -> Vec<Standing> {
        self.stance_phases()
            .into_iter()
            .filter_map(|r| {
                let t0 = self.t[r.start] + settle_s;
                let a = r.start + self.t[r.clone()].partition_point(|&t| t < t0);
                let b = r.end - 1;
                (a <= b && self.t[b] - self.t[a] >= min_s).then_some((a, b))
            })
            .map(|(a, b)| {
                let d = self.position[b] - self.position[a];
                let rel = self.attitude[b] * self.attitude[a].inverse();
                // The twist of `rel` about z (swing-twist decomposition).
                let heading_change = 2.0 * rel.k.atan2(rel.w);
                Standing {
                    start_t: self.t[a],
                    end_t: self.t[b],
                    drift_horizontal: d.x.hypot(d.y),
                    heading_change: (heading_change + std::f64::consts::PI)
                        .rem_euclid(2.0 * std::f64::consts::PI)
                        - std::f64::consts::PI,
                }
            })
            .collect()
    }
}

/// Runs the filter over a whole recording. The first [`ZuptParams::align_s`] seconds must be
/// still. Errors name the sample (0-based index into `samples`) and field.
pub fn track_foot(samples: &[ImuSample], params: &ZuptParams) -> Result<FootTrack, ZuptError> {
    check_recording(samples, params)?;
    let detections = detect_stance(samples, params);
    let mut filter = ZuptFilter::new(*params)?;
    let mut track = FootTrack::with_capacity(samples.len());
    for (s, d) in samples.iter().zip(detections) {
        track.push(&filter.step_detected(s.t, s.gyro, s.accel, d)?);
    }
    Ok(track)
}

/// The checks of a whole recording before it is run: the parameters, every sample finite, and
/// at least [`ZuptParams::align_s`] seconds.
fn check_recording(samples: &[ImuSample], params: &ZuptParams) -> Result<(), ZuptError> {
    params.check()?;
    let duration = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) => b.t - a.t,
        _ => 0.0,
    };
    // A bad sample is named first, if there is one, since it is the likelier cause of a short
    // record too.
    for (i, s) in samples.iter().enumerate() {
        check_sample(i, s.t, &s.gyro, &s.accel)?;
    }
    if duration < params.align_s {
        return Err(ZuptError::TooShort {
            samples: samples.len(),
            duration,
            align_s: params.align_s,
        });
    }
    Ok(())
}

impl FootTrack {
    fn with_capacity(n: usize) -> FootTrack {
        FootTrack {
            t: Vec::with_capacity(n),
            position: Vec::with_capacity(n),
            attitude: Vec::with_capacity(n),
            stance: Vec::with_capacity(n),
            sigma_horizontal: Vec::with_capacity(n),
            final_gyro_bias: Vector3::zeros(),
            final_accel_bias: Vector3::zeros(),
        }
    }

    /// Appends a filter step.
    fn push(&mut self, st: &FootState) {
        self.t.push(st.t);
        self.position.push(st.position);
        self.attitude.push(st.attitude);
        self.stance.push(st.stance);
        self.sigma_horizontal.push(st.sigma_horizontal);
        self.final_gyro_bias = st.gyro_bias;
        self.final_accel_bias = st.accel_bias;
    }

    /// Appends `other`'s sample `i`.
    fn push_from(&mut self, other: &FootTrack, i: usize) {
        self.t.push(other.t[i]);
        self.position.push(other.position[i]);
        self.attitude.push(other.attitude[i]);
        self.stance.push(other.stance[i]);
        self.sigma_horizontal.push(other.sigma_horizontal[i]);
    }
}

/// The forward filter's track and the smoother's, of one recording (see
/// [`track_foot_smoothed`]).
#[derive(Clone, Debug, PartialEq)]
pub struct SmoothedTracks {
    /// The forward (causal in its filter, offline in its detector) track, as [`track_foot`].
    pub filtered: FootTrack,
    /// The fixed-interval smoothed track: each sample's estimate given the samples up to the end
    /// of the stance phase after it. Its stance flags are the filter's; `sigma_horizontal` is
    /// the smoothed covariance's.
    pub smoothed: FootTrack,
}

/// Most samples [`track_foot_smoothed`] holds for one backward pass (5.6 kB each): a stance
/// phase that would make a segment longer than this (5 s at 400 Hz) is cut there, which costs
/// nothing measurable (the zero-velocity updates pin the velocity in stance, so later samples
/// say almost nothing about earlier ones) and bounds the buffer at 11.5 MB; a swing is never
/// cut.
pub const MAX_SMOOTHING_SEGMENT: usize = 2048;

/// One forward step as the smoother needs it: the posterior nominal state and covariance, and
/// the transition from the previous step (`Φ`, the predicted covariance, the error the updates
/// injected).
#[derive(Clone, Copy)]
struct SmootherStep {
    index: usize,
    p: Vector3<f64>,
    q: UnitQuaternion<f64>,
    cov: Mat15,
    phi: Mat15,
    cov_prior: Mat15,
    injected: Vec15,
}

/// Runs the filter over a whole recording as [`track_foot`] does, and a Rauch-Tung-Striebel
/// smoother behind it (fixed-interval, on the error state; Colomar, Nilsson and Händel,
/// "Smoothing for ZUPT-aided INSs", IPIN 2012). The forward pass stores each step; at the last
/// sample of every stance phase (and of the recording) the steps since the previous one are
/// smoothed backwards from it: with `δx̂_k` the smoothed error of step k relative to the filter's
/// posterior nominal state and `e_{k+1} = δx_{k+1} + δx̂_{k+1}` that of step k+1 relative to its
/// predicted one (`δx_{k+1}` the error its updates injected: the error-state reset is part of
/// the transition, its Jacobian taken as identity),
/// `C_k = P_k Φ_kᵀ (P⁻_{k+1})⁻¹`, `δx̂_k = C_k e_{k+1}`,
/// `P̂_k = P_k + C_k (P̂_{k+1} - P⁻_{k+1}) C_kᵀ`, `δx̂` = 0 and `P̂ = P` at the segment's last
/// sample. The velocity error each stance reveals is so carried back into the swing before it
/// (for a velocity error that grows as a random walk, its conditional mean given the end value
/// is linear in time: x-io's linear drift removal is the special case). A segment ends at a
/// stance's last sample, where the velocity is pinned, so that later samples would say almost
/// nothing more; the memory is bounded by a stride (and [`MAX_SMOOTHING_SEGMENT`]).
///
/// What it does not change: the last sample's estimate is the filter's (it has no later data),
/// so the final displacement is the filter's; the smoother straightens the path between.
pub fn track_foot_smoothed(
    samples: &[ImuSample],
    params: &ZuptParams,
) -> Result<SmoothedTracks, ZuptError> {
    check_recording(samples, params)?;
    let detections = detect_stance(samples, params);
    let mut filter = ZuptFilter::new(*params)?;
    let mut filtered = FootTrack::with_capacity(samples.len());
    let mut segment: Vec<SmootherStep> =
        Vec::with_capacity(MAX_SMOOTHING_SEGMENT.min(samples.len()));
    let mut smoothed: Option<FootTrack> = None;
    for (k, (s, d)) in samples.iter().zip(&detections).enumerate() {
        let st = filter.step_detected(s.t, s.gyro, s.accel, *d)?;
        filtered.push(&st);
        if st.aligning {
            continue;
        }
        segment.push(SmootherStep {
            index: k,
            p: st.position,
            q: st.attitude,
            cov: filter.cov,
            phi: filter.phi,
            cov_prior: filter.cov_prior,
            injected: filter.injected,
        });
        let last = k + 1 == samples.len();
        let stance_ends = st.stance && detections.get(k + 1).is_some_and(|n| !n.stance);
        if last || stance_ends || (st.stance && segment.len() >= MAX_SMOOTHING_SEGMENT) {
            // The smoothed track starts as a copy of the filtered one up to here.
            let out = smoothed.get_or_insert_with(|| FootTrack::with_capacity(samples.len()));
            while out.len() <= k {
                out.push_from(&filtered, out.len());
            }
            smooth_segment(&segment, out);
            segment.clear();
        }
    }
    let mut smoothed = smoothed.unwrap_or_else(|| filtered.clone());
    while smoothed.len() < filtered.len() {
        smoothed.push_from(&filtered, smoothed.len());
    }
    smoothed.final_gyro_bias = filtered.final_gyro_bias;
    smoothed.final_accel_bias = filtered.final_accel_bias;
    Ok(SmoothedTracks { filtered, smoothed })
}

/// The backward pass over one segment (see [`track_foot_smoothed`]), writing the smoothed
/// position, attitude and horizontal sigma of its samples into `out`.
fn smooth_segment(segment: &[SmootherStep], out: &mut FootTrack) {
    let Some(last) = segment.last() else {
        return;
    };
    let mut dx = Vec15::zeros();
    let mut cov = last.cov;
    for j in (0..segment.len().saturating_sub(1)).rev() {
        let (here, next) = (&segment[j], &segment[j + 1]);
        // Cᵀ = (P⁻_{k+1})⁻¹ Φ_k P_k (P⁻ symmetric positive definite; if it is not numerically,
        // the step keeps the filter's estimate).
        let rhs = next.phi * here.cov;
        let ct = match next.cov_prior.cholesky() {
            Some(ch) => Some(ch.solve(&rhs)),
            None => next.cov_prior.try_inverse().map(|inv| inv * rhs),
        };
        let Some(ct) = ct else {
            dx = Vec15::zeros();
            cov = here.cov;
            continue;
        };
        let c = ct.transpose();
        dx = c * (next.injected + dx);
        cov = here.cov + c * (cov - next.cov_prior) * ct;
        cov = 0.5 * (cov + cov.transpose());
        let i = here.index;
        out.position[i] = here.p + dx.fixed_rows::<3>(P);
        out.attitude[i] =
            UnitQuaternion::from_scaled_axis(dx.fixed_rows::<3>(TH).into_owned()) * here.q;
        out.sigma_horizontal[i] = (cov[(P, P)] + cov[(P + 1, P + 1)]).max(0.0).sqrt();
    }
}

/// The offline zero-velocity detector [`track_foot`] uses: the SHOE statistic over a window
/// centred on each sample (gravity as the first [`ZuptParams::align_s`] seconds read it), still
/// where it is below [`ZuptParams::detector_threshold`], and each still run shortened by
/// [`ZuptParams::stance_delay_s`] at its start and [`ZuptParams::stance_exit_s`] at its end (the
/// foot rolling onto its sole after a heel strike and off it before a toe-off is not at zero
/// velocity). Samples must be finite (see [`track_foot`]); an empty input gives an empty output.
pub fn detect_stance(samples: &[ImuSample], params: &ZuptParams) -> Vec<Detection> {
    let n = samples.len();
    let Some(first) = samples.first() else {
        return Vec::new();
    };
    let mut sum = Vector3::zeros();
    let mut count = 0usize;
    for s in samples
        .iter()
        .take_while(|s| s.t - first.t <= params.align_s)
    {
        sum += s.accel;
        count += 1;
    }
    let g_sensor = (sum / count.max(1) as f64).norm();
    let w = params.detector_window.min(n).max(1);
    let ia = 1.0 / (params.detector_sigma_accel * params.detector_sigma_accel);
    let ig = 1.0 / (params.detector_sigma_gyro * params.detector_sigma_gyro);
    let mut out: Vec<Detection> = Vec::with_capacity(n);
    for k in 0..n {
        // The window [k - w/2, k - w/2 + w), moved inside the record at its ends.
        let start = k.saturating_sub(w / 2).min(n - w);
        let win = &samples[start..start + w];
        let mean: Vector3<f64> = win.iter().map(|s| s.accel).sum::<Vector3<f64>>() / w as f64;
        let statistic = match mean.try_normalize(1e-9) {
            Some(dir) => {
                let g = dir * g_sensor;
                win.iter()
                    .map(|s| (s.accel - g).norm_squared() * ia + s.gyro.norm_squared() * ig)
                    .sum::<f64>()
                    / w as f64
            }
            None => f64::INFINITY,
        };
        out.push(Detection {
            stance: statistic < params.detector_threshold,
            statistic,
        });
    }
    // Shorten each still run [a, b) at both ends.
    let mut k = 0;
    while k < n {
        if !out[k].stance {
            k += 1;
            continue;
        }
        let a = k;
        while k < n && out[k].stance {
            k += 1;
        }
        let b = k;
        let (ta, tb) = (samples[a].t, samples[b - 1].t);
        for i in a..b {
            let t = samples[i].t;
            out[i].stance = t - ta >= params.stance_delay_s && tb - t >= params.stance_exit_s;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;
    use nalgebra::Rotation3;

    const RATE: f64 = 400.0;

    /// A unit tilted by 10° about x and 20° about y (sensor to navigation), as a shoe unit sits.
    fn mounting() -> Rotation3<f64> {
        Rotation3::from_euler_angles(10f64.to_radians(), 20f64.to_radians(), 0.3)
    }

    /// The samples of a unit whose navigation-frame acceleration and pitch rate are given
    /// functions of time: specific force `R(t)^T (a(t) + g ẑ)` and angular rate `ω(t)` (about the
    /// sensor's y axis after the mounting), with optional white noise and constant biases.
    fn synthesize(
        duration: f64,
        accel_nav: impl Fn(f64) -> Vector3<f64>,
        pitch_rate: impl Fn(f64) -> f64,
        pitch: impl Fn(f64) -> f64,
        noise: Option<(&mut Rng, f64, f64)>,
        gyro_bias: Vector3<f64>,
    ) -> Vec<ImuSample> {
        let n = (duration * RATE) as usize;
        let m = mounting();
        let mut noise = noise;
        (0..n)
            .map(|k| {
                let t = k as f64 / RATE;
                // Attitude: the mounting, then a pitch about the navigation frame's y axis.
                let r = Rotation3::from_axis_angle(&Vector3::y_axis(), pitch(t)) * m;
                let f = r.inverse() * (accel_nav(t) + Vector3::new(0.0, 0.0, GRAVITY));
                let w = m.inverse() * Vector3::new(0.0, pitch_rate(t), 0.0);
                let (mut gn, mut an) = (Vector3::zeros(), Vector3::zeros());
                if let Some((rng, sg, sa)) = noise.as_mut() {
                    gn = Vector3::new(rng.gauss(*sg), rng.gauss(*sg), rng.gauss(*sg));
                    an = Vector3::new(rng.gauss(*sa), rng.gauss(*sa), rng.gauss(*sa));
                }
                ImuSample {
                    t: 100.0 + t,
                    gyro: w + gyro_bias + gn,
                    accel: f + an,
                }
            })
            .collect()
    }

    /// A still unit for 60 s with MEMS-like noise (0.4 deg/s and 0.03 m/s^2 per sample at
    /// 400 Hz, as x-io's NGIMU standing) and a 0.3 deg/s gyroscope bias. Every window is stance,
    /// so the zero-velocity updates hold it: the position may wander only by the velocity noise
    /// the updates leave, σ_v ≈ 0.05 m/s·√(dt/τ) integrated — bounded here at 5 mm. The zero
    /// angular rate updates must find the bias to within 0.02 deg/s (noise averaged over
    /// 24,000 samples: 0.4/√24000 = 0.003 deg/s, plus the bias walk).
    #[test]
    fn stationary_unit_stays_put_and_learns_its_gyro_bias() {
        let mut rng = Rng::new(7);
        let bias = Vector3::new(0.3, -0.2, 0.3).map(f64::to_radians);
        let samples = synthesize(
            60.0,
            |_| Vector3::zeros(),
            |_| 0.0,
            |_| 0.0,
            Some((&mut rng, 0.4f64.to_radians(), 0.03)),
            bias,
        );
        let track = track_foot(&samples, &ZuptParams::default()).unwrap();
        let worst = track.position.iter().map(|p| p.norm()).fold(0.0, f64::max);
        assert!(worst < 0.005, "wandered {worst} m");
        assert_eq!(track.stance_fraction(), 1.0);
        let err = (track.final_gyro_bias - bias).norm().to_degrees();
        assert!(err < 0.02, "gyro bias off by {err} deg/s");
        assert!(track.distance_walked() < 0.005);
    }

    /// One stride built by hand: 2 s standing, then in T = 0.5 s the foot moves forward with
    /// a(t) = A sin(2πt/T) along x, so v(t) = A T/(2π) (1 - cos(2πt/T)) and the displacement is
    /// x(T) = A T²/(2π); A = 2π/T² = 8π m/s^2 gives exactly 1 m. It pitches meanwhile at
    /// ω(t) = 3 sin(2πt/T) rad/s (up to 27° and back: the angle 3T/(2π)(1 - cos) returns to 0
    /// at T). Then it stands for 2 s. Noise-free, so the only errors are the mechanisation's and
    /// the detector's: it calls the first ~12 ms of the motion still (there |a| < 3 m/s^2,
    /// |ω| < 0.5 rad/s), where v < 0.023 m/s, a loss of at most 0.023 × 0.5 = 12 mm. The end
    /// must be 1 m ± 2 cm from the start horizontally (the navigation x axis is the sensor's
    /// levelled x, not the direction of motion, so the distance is what is checked) and at the
    /// same height within 1 cm, for the offline and the causal detector alike.
    #[test]
    fn hand_built_stride_ends_one_metre_forward() {
        let t_swing = 0.5;
        let a_peak = 2.0 * std::f64::consts::PI / (t_swing * t_swing);
        let w_peak = 3.0;
        let tau = 2.0 * std::f64::consts::PI / t_swing;
        let in_swing = |t: f64| (2.0..2.0 + t_swing).contains(&t);
        let samples = synthesize(
            4.5,
            |t| {
                if in_swing(t) {
                    Vector3::new(a_peak * (tau * (t - 2.0)).sin(), 0.0, 0.0)
                } else {
                    Vector3::zeros()
                }
            },
            |t| {
                if in_swing(t) {
                    w_peak * (tau * (t - 2.0)).sin()
                } else {
                    0.0
                }
            },
            |t| {
                if in_swing(t) {
                    w_peak / tau * (1.0 - (tau * (t - 2.0)).cos())
                } else {
                    0.0
                }
            },
            None,
            Vector3::zeros(),
        );
        for track in [
            track_foot(&samples, &ZuptParams::default()).unwrap(),
            causal_track(&samples, &ZuptParams::default()),
        ] {
            let d = track.final_displacement();
            let horizontal = d.x.hypot(d.y);
            assert!((horizontal - 1.0).abs() < 0.02, "moved {horizontal} m");
            assert!(d.z.abs() < 0.01, "height {} m", d.z);
            assert!((track.distance_walked() - 1.0).abs() < 0.02);
            assert_eq!(track.strides(), 1);
            // The standing after the stride holds the position.
            let last = track.position.len() - 1;
            let settled = track.position[last - (RATE as usize)];
            assert!((track.position[last] - settled).norm() < 1e-3);
        }
    }

    /// The smoother on the hand-built stride of the test above with a vertical specific-force
    /// error of b = 0.4 m/s^2 during the swing only (T = 0.5 s; as an accelerometer bias that
    /// the standing before could not reveal). The true foot stays at height 0; the filter's
    /// height error grows as b t²/2 through the swing (12.5 mm at mid-swing, 50 mm at its end),
    /// with a velocity error bT = 0.2 m/s that the first zero-velocity updates reveal. The
    /// derivation holds where the model explains that error as what it is, velocity error
    /// accumulated in the swing: `accel_noise` is raised to 0.3 m/s^2/√Hz, so that the
    /// velocity random walk over the swing (σ = 0.3·√T = 0.21 m/s) dominates every other
    /// source (with the default 0.02 it is 0.014 m/s, and the filter blames part of a 14σ
    /// error on the biases). Then the smoothed velocity error, a random walk conditioned on its
    /// end value bT, is b T · t/T = b t, the error itself, and its integral b t²/2 is removed at
    /// every sample: mid-swing within 2 mm where the filter is b t²/2 off, and nowhere further
    /// from the truth than the end of the swing (the one estimate both share: a smoother cannot
    /// change the last one's) plus 1 mm. The filter's own end is corrected through its
    /// position-velocity covariance to under 1 cm of the 5 cm. The smoothed uncertainty is
    /// nowhere above the filtered one.
    #[test]
    fn smoother_removes_a_swing_bias_from_the_whole_swing() {
        let t_swing = 0.5;
        let a_peak = 2.0 * std::f64::consts::PI / (t_swing * t_swing);
        let tau = 2.0 * std::f64::consts::PI / t_swing;
        let b = 0.4;
        let in_swing = |t: f64| (2.0..2.0 + t_swing).contains(&t);
        let samples = synthesize(
            4.5,
            |t| {
                if in_swing(t) {
                    Vector3::new(a_peak * (tau * (t - 2.0)).sin(), 0.0, b)
                } else {
                    Vector3::zeros()
                }
            },
            |t| {
                if in_swing(t) {
                    3.0 * (tau * (t - 2.0)).sin()
                } else {
                    0.0
                }
            },
            |t| {
                if in_swing(t) {
                    3.0 / tau * (1.0 - (tau * (t - 2.0)).cos())
                } else {
                    0.0
                }
            },
            None,
            Vector3::zeros(),
        );
        let params = ZuptParams {
            accel_noise: 0.3,
            ..ZuptParams::default()
        };
        let both = track_foot_smoothed(&samples, &params).unwrap();
        assert_eq!(both.filtered, track_foot(&samples, &params).unwrap());
        let (filtered, smoothed) = (&both.filtered, &both.smoothed);
        let z = |tr: &FootTrack, t: f64| tr.position[(t * RATE) as usize].z;
        let mid = 2.0 + t_swing / 2.0;
        let expected = b * (t_swing / 2.0).powi(2) / 2.0;
        let (zf, zs) = (z(filtered, mid), z(smoothed, mid));
        assert!(
            (zf - expected).abs() < 0.0015,
            "filtered {zf}, b t²/2 {expected}"
        );
        assert!(zs.abs() < 0.002, "smoothed {zs}");
        let end = filtered.position.last().unwrap().z;
        assert!(end.abs() < 0.01, "end {end}");
        assert_eq!(filtered.position.last(), smoothed.position.last());
        let worst = |tr: &FootTrack| tr.position.iter().map(|p| p.z.abs()).fold(0.0, f64::max);
        assert!(worst(smoothed) < end.abs() + 0.001, "{}", worst(smoothed));
        assert!(worst(filtered) > 0.04, "{}", worst(filtered));
        for (f, s) in filtered
            .sigma_horizontal
            .iter()
            .zip(&smoothed.sigma_horizontal)
        {
            assert!(*s <= f + 1e-9, "{s} > {f}");
        }
    }

    /// The filter's own causal detector, run sample by sample, as a track.
    fn causal_track(samples: &[ImuSample], params: &ZuptParams) -> FootTrack {
        let mut f = ZuptFilter::new(*params).unwrap();
        let mut track = FootTrack {
            t: vec![],
            position: vec![],
            attitude: vec![],
            stance: vec![],
            sigma_horizontal: vec![],
            final_gyro_bias: Vector3::zeros(),
            final_accel_bias: Vector3::zeros(),
        };
        for s in samples {
            let st = f.step(s.t, s.gyro, s.accel).unwrap();
            track.t.push(st.t);
            track.position.push(st.position);
            track.attitude.push(st.attitude);
            track.stance.push(st.stance);
            track.sigma_horizontal.push(st.sigma_horizontal);
        }
        track
    }

    /// The horizontal sigma grows through a swing (no measurement: 3.3 mm to 9.9 mm in this
    /// 0.5 s one) and hardly at all in stance, where the zero-velocity updates hold the velocity
    /// (a random walk of σ_v ≈ 0.05 m/s/√(400/s) per √s then: under 1 mm over 0.9 s).
    #[test]
    fn horizontal_sigma_grows_in_swing_only() {
        let samples = synthesize(
            4.0,
            |t| {
                if (2.0..2.5).contains(&t) {
                    Vector3::new(
                        10.0 * (4.0 * std::f64::consts::PI * (t - 2.0)).sin(),
                        0.0,
                        0.0,
                    )
                } else {
                    Vector3::zeros()
                }
            },
            |t| if (2.0..2.5).contains(&t) { 2.0 } else { 0.0 },
            |t| 2.0 * (t - 2.0).clamp(0.0, 0.5),
            None,
            Vector3::zeros(),
        );
        let track = track_foot(&samples, &ZuptParams::default()).unwrap();
        let at = |t: f64| track.sigma_horizontal[(t * RATE) as usize];
        assert!(at(2.45) > 2.0 * at(1.9), "{} vs {}", at(2.45), at(1.9));
        assert!(
            at(3.9) >= at(3.0) && at(3.9) - at(3.0) < 1e-3,
            "{} {}",
            at(3.0),
            at(3.9)
        );
    }

    fn still(n: usize) -> Vec<ImuSample> {
        (0..n)
            .map(|k| ImuSample {
                t: k as f64 / RATE,
                gyro: Vector3::zeros(),
                accel: Vector3::new(0.0, 0.0, GRAVITY),
            })
            .collect()
    }

    #[test]
    fn nan_input_names_the_sample_and_field() {
        let mut s = still(1000);
        s[700].gyro.y = f64::NAN;
        let e = track_foot(&s, &ZuptParams::default()).unwrap_err();
        assert_eq!(
            e,
            ZuptError::NonFinite {
                index: 700,
                field: "gyro[1]"
            }
        );
        assert!(e.to_string().contains("sample 700: gyro[1]"), "{e}");
        let mut s = still(1000);
        s[3].accel.z = f64::INFINITY;
        assert_eq!(
            track_foot(&s, &ZuptParams::default()).unwrap_err(),
            ZuptError::NonFinite {
                index: 3,
                field: "accel[2]"
            }
        );
        let mut s = still(1000);
        s[0].t = f64::NAN;
        assert_eq!(
            track_foot(&s, &ZuptParams::default()).unwrap_err(),
            ZuptError::NonFinite {
                index: 0,
                field: "t"
            }
        );
    }

    #[test]
    fn time_that_does_not_increase_is_refused_naming_the_sample() {
        let mut s = still(1000);
        s[500].t = s[499].t;
        let e = track_foot(&s, &ZuptParams::default()).unwrap_err();
        assert!(
            matches!(e, ZuptError::TimeNotIncreasing { index: 500, .. }),
            "{e}"
        );
        assert!(e.to_string().starts_with("sample 500: time"), "{e}");
        // The streaming filter refuses it too, and goes on with the next good sample.
        let mut f = ZuptFilter::new(ZuptParams::default()).unwrap();
        f.step(1.0, Vector3::zeros(), Vector3::z() * GRAVITY)
            .unwrap();
        let e = f.step(0.5, Vector3::zeros(), Vector3::z() * GRAVITY);
        assert!(matches!(
            e,
            Err(ZuptError::TimeNotIncreasing { index: 1, .. })
        ));
        f.step(1.0025, Vector3::zeros(), Vector3::z() * GRAVITY)
            .unwrap();
    }

    #[test]
    fn a_gap_a_moving_start_a_short_record_and_bad_params_are_refused() {
        let mut s = still(1000);
        for x in &mut s[600..] {
            x.t += 0.5;
        }
        assert!(matches!(
            track_foot(&s, &ZuptParams::default()),
            Err(ZuptError::Gap { index: 600, .. })
        ));
        let mut s = still(1000);
        for (k, x) in s.iter_mut().enumerate() {
            x.gyro = Vector3::new(0.0, 0.0, if k % 2 == 0 { 3.0 } else { -3.0 });
        }
        assert!(matches!(
            track_foot(&s, &ZuptParams::default()),
            Err(ZuptError::NotStillAtStart { .. })
        ));
        assert!(matches!(
            track_foot(&still(100), &ZuptParams::default()),
            Err(ZuptError::TooShort { samples: 100, .. })
        ));
        assert!(matches!(
            track_foot(&[], &ZuptParams::default()),
            Err(ZuptError::TooShort { samples: 0, .. })
        ));
        let bad = ZuptParams {
            zupt_sigma: 0.0,
            ..ZuptParams::default()
        };
        assert!(matches!(
            ZuptFilter::new(bad),
            Err(ZuptError::InvalidParam {
                name: "zupt_sigma",
                ..
            })
        ));
        assert!(matches!(
            ZuptParams::default().detector_window(65).check(),
            Err(ZuptError::InvalidParam {
                name: "detector_window",
                ..
            })
        ));
    }

    #[test]
    fn detector_window_scales_with_the_rate() {
        assert_eq!(ZuptParams::for_rate(400.0).detector_window, 5);
        assert_eq!(ZuptParams::for_rate(50.0).detector_window, 3);
        assert_eq!(ZuptParams::for_rate(1600.0).detector_window, 20);
        assert_eq!(
            ZuptParams::for_rate(1e6).detector_window,
            MAX_DETECTOR_WINDOW
        );
    }

    /// Stance phases and the distance through them, on a hand-made flag sequence.
    #[test]
    fn stance_phases_and_distance() {
        let track = FootTrack {
            t: (0..6).map(f64::from).collect(),
            position: vec![
                Vector3::zeros(),
                Vector3::zeros(),
                Vector3::new(0.5, 0.0, 0.1),
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(1.0, 1.0, 0.0),
            ],
            attitude: vec![UnitQuaternion::identity(); 6],
            stance: vec![true, true, false, true, true, false],
            sigma_horizontal: vec![0.0; 6],
            final_gyro_bias: Vector3::zeros(),
            final_accel_bias: Vector3::zeros(),
        };
        assert_eq!(track.stance_phases(), vec![0..2, 3..5]);
        assert!((track.distance_walked() - 2.0).abs() < 1e-12);
        assert_eq!(track.strides(), 1);
        assert!((track.stance_fraction() - 4.0 / 6.0).abs() < 1e-12);
        assert!((track.final_displacement_horizontal() - 2f64.sqrt()).abs() < 1e-12);
    }
}
