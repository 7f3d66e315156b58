//! Beyond the paper: contact odometry as a model kind, the learned hybrid of contact odometry and
//! the manifold, and the error model every kind carries (uncertainty and novelty).
//!
//! Training ([`complete`]) runs after the paper's fit, which it leaves untouched (the manifold's
//! numbers are the paper's to the last digit whatever the method):
//!
//! 1. **Segment lengths.** The subject's when the sessions give them; otherwise fitted to the
//!    optical positions ([`fit_segment_lengths`]). The fit is reported either way, when the
//!    sessions have optical positions, as a check of the given lengths.
//! 2. **Held-out manifold predictions.** The sessions are dealt into up to [`FOLDS`] folds; each
//!    fold's intervals are predicted by a manifold trained on the other folds with the same
//!    parameters. In-sample predictions flatter the manifold (each cluster's map was fitted to
//!    those very points, 60 or so per cluster), and a blend or an error model learned from them
//!    would trust it too much. With one session the predictions are in-sample (recorded as 0
//!    folds).
//! 3. **Blend (hybrid).** Per cluster of the full model, the horizontal velocity is
//!    `a v_contact + b v_manifold`, `(a, b)` by least squares of 2 s windows' displacements on the held-out
//!    predictions, pulled towards a prior: `a` the cluster's planted-foot fraction times the
//!    subject's contact gain (a rolling foot's joints under-report the stride; a segment-length
//!    error scales it), `b` the rest ([`fit_blends`]). `b` takes over where no foot is planted
//!    (the flight of a run, where contact odometry reports the swing of the lowest foot). There is no
//!    intercept: a posture change of zero (standing) is a velocity of zero, so standing and
//!    turning on the spot cannot invent translation.
//! 4. **Error model.** Per cluster, the second moments of the horizontal body-frame velocity
//!    residual of the method's own held-out predictions; the tracker adds `g dt^2 R S R^T` to the
//!    position covariance at every interval (`R` the heading rotation, `S` the cluster's moments).
//!    `g`, the correlation gain, accounts for residuals of neighbouring intervals being
//!    correlated (a stride's error does not average out within the stride): the ratio of the
//!    squared summed residual over windows of [`CORRELATION_WINDOW_S`] to the sum of the squared
//!    residuals in them, pooled over the training sessions. Novelty: the nearest-centre distance
//!    over the RMS distance of that cluster's training members; `novel` above the 99th
//!    percentile of training.

use super::contact::{
    ContactError, ContactSpec, LengthFit, NOMINAL_LENGTHS, displacement, fit_segment_lengths,
    heights, leg_devices, next_support, support_heights,
};
use super::math::heading_of;
use super::model::{FitError, Method, TrainParams, TrainingPairs, TranslationModel};
use super::session::CaptureSession;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Trains a manifold on some of the sessions (the held-out predictions' folds).
pub type FitManifold =
    dyn Fn(&[&CaptureSession], &TrainParams) -> Result<TranslationModel, FitError>;

/// Folds of the held-out predictions (at most; fewer with fewer sessions).
pub const FOLDS: usize = 4;

/// The window over which residuals are summed to measure their correlation, seconds: about one
/// stride (a walking stride lasts 1 to 1.2 s), the period over which a contact or manifold error
/// repeats.
pub const CORRELATION_WINDOW_S: f64 = 1.0;

/// The weight of the pull of each cluster's blend towards `(1, 0)`, as a fraction of the
/// cluster's mean squared input: weak (1e-3), so a cluster with tens of points follows its data.
pub const BLEND_PRIOR: f64 = 1e-3;

/// A cluster whose training intervals have a planted foot at least this often is a stance
/// cluster, trusted fully to contact odometry; below it the trust is the planted fraction. On
/// protocol L (mems, seed 0) cuts of 0.3, 0.5 and 0.7 gave median PDE 0.64, 0.64 and 0.62 % and
/// max 1.66, 1.66, 1.63 %; the plain fraction (no cut) 0.73 / 1.96 %: a walking cluster with
/// some noisy "unplanted" intervals should not hand a third of its translation to the manifold.
pub const STANCE_CLUSTER: f64 = 0.5;

/// The windows over which the blends are fitted by least squares ([`stack_blends`]), seconds:
/// two strides. Drift is what a blend must avoid, and a bias shows over a window as the sum of its
/// intervals' errors; over one stride the manifold's held-out error is as small as contact
/// odometry's noise, and S16's clips (1.7 to 4.9 s) leave few longer windows. See
/// [`STACK_PRIOR`] for the measured grid.
pub const STACK_WINDOW_S: f64 = 2.0;

/// The pull of the fitted blends towards the planted-fraction blends ([`fit_blends`]), as a
/// fraction of the normal matrix's mean diagonal: weak, so the runs' clusters can hand their
/// flight to the manifold. Measured over windows of 1, 2 and 3 s (mems, seed 0, median / max PDE, B
/// with kinematic features, L with euler):
///
/// | window | prior | B | L |
/// |---|---|---|---|
/// | 1 s | 0.1 / 1 / 10 | 2.84 / 18.57, 2.61 / 18.40, 2.72 / 19.69 | 0.89 / 1.36, 0.89 / 1.15, 0.86 / 1.17 |
/// | 2 s | 0.1 / 1 / 10 | **2.67 / 14.54**, 2.37 / 17.39, 2.87 / 19.73 | **0.82 / 1.22**, 0.78 / 0.99, 0.81 / 1.13 |
/// | 3 s | 0.1 / 1 / 10 | 3.52 / 16.07, 2.80 / 18.31, 3.61 / 20.43 | 0.82 / 1.32, 0.76 / 0.99, 0.78 / 1.11 |
///
/// Chosen on B (cross-validation on the training subject): the only cell within B's 15 %
/// maximum. L, seen too, has no cell within its 0.75 % median.
pub const STACK_PRIOR: f64 = 0.1;

/// Pseudo-counts of planted intervals added to every cluster's trust (a cluster with few points
/// trusts the contact).
pub const TRUST_PRIOR: f64 = 2.0;

/// The novelty percentile of training above which a posture change is `novel`.
pub const NOVELTY_PERCENTILE: f64 = 0.99;

/// One cluster's blend of contact odometry and the manifold, per body axis (x forward, y left, z
/// up): `v = contact * v_contact + manifold * v_manifold`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Blend {
    pub contact: [f64; 3],
    pub manifold: [f64; 3],
}

/// What a contact or hybrid model adds to the manifold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContactModel {
    /// Devices, lengths, margin.
    pub spec: ContactSpec,
    /// True when the lengths came with the sessions; false when fitted.
    pub lengths_given: bool,
    /// Per cluster (hybrid only; empty for contact odometry alone).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub blend: Vec<Blend>,
}

/// One cluster's error statistics.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClusterError {
    /// Second moments `[xx, xy, yy]` of the horizontal body-frame velocity residual, (m/s)^2.
    pub velocity_moments: [f64; 3],
    /// RMS latent distance of the cluster's training members to its centre.
    pub spread: f64,
    /// This cluster's correlation gain: how much of its per-interval error variance survives
    /// summing over a window (below 1 where errors cancel, above where they add up).
    #[serde(default = "one")]
    pub gain: f64,
}

fn one() -> f64 {
    1.0
}

/// The learned error model of a tracker (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorModel {
    /// Per cluster of the model.
    pub clusters: Vec<ClusterError>,
    /// The correlation gain `g`: above 1 when neighbouring residuals add up (the manifold's
    /// bias), below 1 when they cancel (contact odometry's noise of a difference).
    pub correlation_gain: f64,
    /// Novelty above this is `novel`.
    pub novelty_threshold: f64,
    /// Folds of the held-out predictions it was learned from (0: in-sample, one session).
    pub folds: usize,
    /// RMS horizontal step error of the method's held-out predictions over the training
    /// intervals, metres.
    pub step_rms_m: f64,
}

/// The contact-odometry part of a model's training summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContactSummary {
    /// The segment-length fit to the optical positions (when there were any).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length_fit: Option<LengthFit>,
    /// Training-set RMS of the horizontal body velocity error of contact odometry alone, of the
    /// held-out manifold, and of the method (m/s).
    pub rmse_contact_m_per_s: f64,
    pub rmse_manifold_m_per_s: f64,
    pub rmse_method_m_per_s: f64,
}

/// Per training interval (the order of [`TrainingPairs`]): the session it is in, and contact
/// odometry's body-frame velocity (zero without a contact spec).
struct Intervals {
    session: Vec<usize>,
    contact: Vec<[f64; 3]>,
    /// A foot point was planted (see [`PLANTED_M`]); false without a contact spec.
    planted: Vec<bool>,
}

/// A foot point is planted over an interval when, over the [`PLANTED_SPAN`] frames around it, it
/// moves less than this in the world (optical pelvis plus the point relative to it), metres.
/// Over 0.1 s (3 frames at 30 Hz) a swinging foot moves 15 to 40 cm (1.5 to 4 m/s); the
/// orientation noise of the `mems` preset moves a point's estimate by about 1 cm a frame, so 5 cm
/// separates the two.
pub const PLANTED_M: f64 = 0.05;

/// Frames each side of an interval over which [`PLANTED_M`] is measured.
pub const PLANTED_SPAN: usize = 1;

fn intervals(
    sessions: &[&CaptureSession],
    contact: Option<&ContactSpec>,
    max_gap_s: f64,
) -> Intervals {
    let mut out = Intervals {
        session: Vec::new(),
        contact: Vec::new(),
        planted: Vec::new(),
    };
    for (si, s) in sessions.iter().enumerate() {
        let hd = s.heading_device_index().expect("validated");
        // The four points (pelvis-relative) and the heading device's yaw on every frame, and the
        // points' world positions (optical pelvis plus the points).
        let raw: Vec<([Vector3<f64>; 4], f64)> = match contact {
            Some(c) => s
                .frames
                .iter()
                .map(|f| {
                    let q = c.rotations(&f.orientations, &s.devices);
                    let yaw = device_yaw(&q, c, &f.orientations, hd, &s.devices);
                    (c.points(&q), yaw)
                })
                .collect(),
            None => Vec::new(),
        };
        let world: Vec<[Vector3<f64>; 4]> = raw
            .iter()
            .zip(&s.frames)
            .map(|((pts, _), f)| {
                let p = f.position.map_or(Vector3::zeros(), Vector3::from);
                pts.map(|q| q + p)
            })
            .collect();
        let planted_at = |k: usize| -> bool {
            if world.is_empty() {
                return false;
            }
            let a = k.saturating_sub(1 + PLANTED_SPAN);
            let b = (k + PLANTED_SPAN).min(world.len() - 1);
            (0..4).any(|i| (world[b][i] - world[a][i]).norm() < PLANTED_M)
        };
        let mut support = None;
        let mut prev: Option<([Vector3<f64>; 4], f64)> = None;
        let mut prev_h: Option<[f64; 4]> = None;
        let mut prev_t = f64::NAN;
        for (k, f) in s.frames.iter().enumerate() {
            let keep = k > 0 && f.t - prev_t <= max_gap_s;
            let cur = raw.get(k).copied();
            let cur_h = cur
                .as_ref()
                .map(|(pts, _)| support_heights(prev_h.as_ref().filter(|_| keep), pts));
            if k > 0 {
                let dt = f.t - prev_t;
                if dt > max_gap_s {
                    support = None;
                } else {
                    out.session.push(si);
                    out.planted.push(planted_at(k));
                    let v = match (&prev, &cur, contact) {
                        (Some((pp, yaw)), Some((cp, _)), Some(c)) => {
                            let sup = support.unwrap_or_else(|| {
                                next_support(
                                    None,
                                    &prev_h.unwrap_or(heights(pp)),
                                    c.switch_margin_m,
                                )
                            });
                            let d = displacement(pp, cp, sup);
                            body_velocity(d, *yaw, dt)
                        }
                        _ => [0.0; 3],
                    };
                    out.contact.push(v);
                }
            }
            if let (Some(h), Some(c)) = (&cur_h, contact) {
                support = Some(next_support(support, h, c.switch_margin_m));
            }
            prev = cur;
            prev_h = cur_h;
            prev_t = f.t;
        }
    }
    out
}

/// The yaw of the heading device in the devices' own frame: from the pelvis rotation `q[0]`
/// already converted when the heading device is the pelvis device (the usual set-up), else
/// converted from its orientation.
#[inline]
pub fn device_yaw(
    q: &[nalgebra::UnitQuaternion<f64>; 7],
    contact: &ContactSpec,
    orientations: &[super::session::Orientation],
    heading_device: usize,
    devices: &[super::session::Device],
) -> f64 {
    let hd = heading_device;
    if hd == contact.devices[0] {
        return heading_of(&q[0]);
    }
    orientations[hd]
        .to_quaternion(&devices[hd].euler)
        .map_or(0.0, |q| heading_of(&q))
}

/// A world-oriented displacement over `dt` as a body-frame velocity (rotated by minus `yaw`).
#[inline]
pub fn body_velocity(d: Vector3<f64>, yaw: f64, dt: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    let inv = 1.0 / dt;
    [
        (c * d.x + s * d.y) * inv,
        (-s * d.x + c * d.y) * inv,
        d.z * inv,
    ]
}

/// The cluster, the latent distance to its centre and the body velocity a model predicts for a
/// posture change `x` (a plain scan, ties to the lowest index, as the tracker).
pub fn predict_row(model: &TranslationModel, x: &[f64], phi: &mut [f64]) -> (usize, f64, [f64; 3]) {
    model.pca.project_into(x, model.params.centre, phi);
    let d = model.pca.dim_out;
    let mut best = (0, f64::INFINITY);
    for (i, c) in model.clusters.iter().enumerate() {
        let d2: f64 = c
            .centre
            .iter()
            .zip(&phi[..d])
            .map(|(a, b)| (a - b) * (a - b))
            .sum();
        if d2 < best.1 {
            best = (i, d2);
        }
    }
    let p = model.map_width();
    let w = &model.clusters[best.0].weights;
    let mut v = [0.0; 3];
    for (a, out) in v.iter_mut().enumerate() {
        let row = &w[a * p..(a + 1) * p];
        let mut s: f64 = row[..d].iter().zip(&phi[..d]).map(|(w, x)| w * x).sum();
        if p > d {
            s += row[d];
        }
        *out = s;
    }
    (best.0, best.1.sqrt(), v)
}

/// The contact spec of a training run: the sessions' lengths when given, else fitted.
fn contact_spec(
    sessions: &[&CaptureSession],
    max_gap_s: f64,
) -> Result<(ContactSpec, bool, Option<LengthFit>), FitError> {
    let first = sessions[0];
    let devices = leg_devices(&first.devices).map_err(|e| contact_err(0, e))?;
    for (i, s) in sessions.iter().enumerate().skip(1) {
        leg_devices(&s.devices).map_err(|e| contact_err(i, e))?;
    }
    let given = first.segment_lengths;
    let with_truth = sessions.iter().all(|s| s.has_ground_truth());
    let fit = if with_truth {
        fit_segment_lengths(sessions, given.unwrap_or(NOMINAL_LENGTHS), max_gap_s)
    } else {
        None
    };
    let lengths = match (given, &fit) {
        (Some(l), _) => l,
        (None, Some(f)) => f.lengths,
        (None, None) => return Err(contact_err(0, ContactError::MissingSegmentLengths)),
    };
    let spec = ContactSpec::new(&first.devices, lengths).map_err(|e| contact_err(0, e))?;
    debug_assert_eq!(spec.devices, devices);
    Ok((spec, given.is_some(), fit))
}

fn contact_err(index: usize, e: ContactError) -> FitError {
    FitError::Contact {
        index,
        message: e.to_string(),
    }
}

/// Held-out manifold predictions of every training interval (see the module docs), and the
/// number of folds (0: in-sample).
fn held_out_predictions(
    model: &TranslationModel,
    sessions: &[&CaptureSession],
    params: &TrainParams,
    pairs: &TrainingPairs,
    session_of: &[usize],
    fit: &FitManifold,
) -> (Vec<[f64; 3]>, usize) {
    let n = pairs.dt.len();
    let dim = pairs.dpi.ncols();
    let row = |r: usize| -> Vec<f64> { (0..dim).map(|c| pairs.dpi[(r, c)]).collect() };
    let mut phi = vec![0.0; model.pca.dim_out];
    let in_sample = |phi: &mut Vec<f64>| -> Vec<[f64; 3]> {
        (0..n).map(|r| predict_row(model, &row(r), phi).2).collect()
    };
    let folds = FOLDS.min(sessions.len());
    if folds < 2 {
        return (in_sample(&mut phi), 0);
    }
    let mut out = vec![[0.0; 3]; n];
    for f in 0..folds {
        let train: Vec<&CaptureSession> = sessions
            .iter()
            .enumerate()
            .filter(|(i, _)| i % folds != f)
            .map(|(_, s)| *s)
            .collect();
        let Ok(m) = fit(&train, params) else {
            return (in_sample(&mut phi), 0);
        };
        let mut phi = vec![0.0; m.pca.dim_out];
        for r in (0..n).filter(|&r| session_of[r] % folds == f) {
            out[r] = predict_row(&m, &row(r), &mut phi).2;
        }
    }
    (out, folds)
}

/// Completes a freshly fitted manifold `model` for `params.method`: the contact model (contact
/// and hybrid) and the error model (every method). `fit` trains a manifold on a subset of the
/// sessions (for the held-out predictions).
pub fn complete(
    model: &mut TranslationModel,
    sessions: &[&CaptureSession],
    params: &TrainParams,
    pairs: &TrainingPairs,
    fit: &FitManifold,
) -> Result<(), FitError> {
    let n = pairs.dt.len();
    let method = params.method;
    let contact = match method {
        Method::Manifold => None,
        Method::Contact | Method::Hybrid => Some(contact_spec(sessions, params.max_gap_s)?),
    };
    let iv = intervals(sessions, contact.as_ref().map(|c| &c.0), params.max_gap_s);
    assert_eq!(iv.session.len(), n, "the intervals are the training pairs'");
    let (manifold, folds) = held_out_predictions(model, sessions, params, pairs, &iv.session, fit);
    // The full model's cluster and latent distance of every interval.
    let dim = pairs.dpi.ncols();
    let mut phi = vec![0.0; model.pca.dim_out];
    let mut x = vec![0.0; dim];
    let mut labels = Vec::with_capacity(n);
    let mut dists = Vec::with_capacity(n);
    for r in 0..n {
        for (c, v) in x.iter_mut().enumerate() {
            *v = pairs.dpi[(r, c)];
        }
        let (c, dist, _) = predict_row(model, &x, &mut phi);
        labels.push(c);
        dists.push(dist);
    }
    let k = model.clusters.len();
    let truth = |r: usize| [pairs.dp[(r, 0)], pairs.dp[(r, 1)], pairs.dp[(r, 2)]];
    let blend = if method == Method::Hybrid {
        fit_blends(
            k,
            &labels,
            &iv.contact,
            &manifold,
            &truth,
            &pairs.dt,
            &iv.session,
            &iv.planted,
        )
    } else {
        Vec::new()
    };
    let predicted: Vec<[f64; 3]> = (0..n)
        .map(|r| match method {
            Method::Manifold => manifold[r],
            Method::Contact => iv.contact[r],
            Method::Hybrid => {
                let b = &blend[labels[r]];
                [0, 1, 2].map(|a| b.contact[a] * iv.contact[r][a] + b.manifold[a] * manifold[r][a])
            }
        })
        .collect();
    model.error_model = Some(error_model(
        k,
        &labels,
        &dists,
        &predicted,
        &truth,
        pairs,
        &iv.session,
        folds,
    ));
    let rmse = |p: &[[f64; 3]]| {
        let s: f64 = (0..n)
            .map(|r| {
                let t = truth(r);
                (p[r][0] - t[0]).powi(2) + (p[r][1] - t[1]).powi(2)
            })
            .sum();
        (s / n.max(1) as f64).sqrt()
    };
    if let Some((spec, lengths_given, length_fit)) = contact {
        model.summary.contact = Some(ContactSummary {
            length_fit,
            rmse_contact_m_per_s: rmse(&iv.contact),
            rmse_manifold_m_per_s: rmse(&manifold),
            rmse_method_m_per_s: rmse(&predicted),
        });
        model.contact = Some(ContactModel {
            spec,
            lengths_given,
            blend,
        });
    }
    Ok(())
}

/// Sliding windows of about [`CORRELATION_WINDOW_S`] within sessions (one starting at every
/// interval; those shorter than half the span at a session's end are left out), as index ranges.
fn windows(dt: &[f64], session_of: &[usize]) -> Vec<std::ops::Range<usize>> {
    windows_of(dt, session_of, CORRELATION_WINDOW_S)
}

/// Every window of `win` seconds within one session, one starting at each interval (those cut
/// short by the session's end kept from half the span).
fn windows_of(dt: &[f64], session_of: &[usize], win: f64) -> Vec<std::ops::Range<usize>> {
    let n = dt.len();
    let mut out = Vec::with_capacity(n);
    for start in 0..n {
        let (mut span, mut r) = (0.0, start);
        while r < n && session_of[r] == session_of[start] && span < win {
            span += dt[r];
            r += 1;
        }
        if span >= 0.5 * win {
            out.push(start..r);
        }
    }
    out
}

/// The blends, in two stages. First a prior blend per cluster, `v = w_c g v_contact + (1 - w_c)
/// v_manifold`: the trust `w_c` is how often a foot is planted in that kind of motion (the
/// fraction of the cluster's training intervals with a planted point, [`PLANTED_M`], measured on
/// the optical positions, with [`TRUST_PRIOR`] pseudo-counts towards 1, and 1 for a stance cluster,
/// [`STANCE_CLUSTER`]); the gain `g`, one per axis for the subject, is the correction contact
/// odometry needs (the foot rolls over the ground ahead of the ankle and toe joints, so the
/// joints of a planted foot under-report the stride: 5 to 6 % on the straight walks of S16 and
/// of L alike, by forward kinematics of the captures with their exact skeleton), fitted over
/// windows of [`CORRELATION_WINDOW_S`] whose intervals are all planted, `y - (1 - w) v_m = g (w
/// v_c)`, pulled to 1 with a weight of [`BLEND_PRIOR`]. Then [`stack_blends`] fits the weights to
/// the training windows, pulled towards that prior: where no foot is planted (a run's flight)
/// contact odometry reports the swing of the lowest foot, and the manifold takes over.
#[allow(clippy::too_many_arguments)]
fn fit_blends(
    k: usize,
    labels: &[usize],
    contact: &[[f64; 3]],
    manifold: &[[f64; 3]],
    truth: &dyn Fn(usize) -> [f64; 3],
    dt: &[f64],
    session_of: &[usize],
    planted: &[bool],
) -> Vec<Blend> {
    let wins = windows(dt, session_of);
    // Trusts: the fraction of the cluster's intervals with a planted foot.
    let mut planted_n = vec![0usize; k];
    let mut n_c = vec![0usize; k];
    for (r, &c) in labels.iter().enumerate() {
        n_c[c] += 1;
        planted_n[c] += usize::from(planted[r]);
    }
    let trust: Vec<f64> = (0..k)
        .map(|c| (planted_n[c] as f64 + TRUST_PRIOR) / (n_c[c] as f64 + TRUST_PRIOR))
        .map(|f| if f >= STANCE_CLUSTER { 1.0 } else { f })
        .collect();
    // Gains, per axis: y - (1 - w) v_m = g (w v_c).
    let mut gain = [1.0; 3];
    for (a, g) in gain.iter_mut().enumerate() {
        let (mut sxx, mut sxy) = (0.0, 0.0);
        for w in &wins {
            let (mut x, mut y) = (0.0, 0.0);
            if !w.clone().all(|r| planted[r]) {
                continue;
            }
            for r in w.clone() {
                let tc = trust[labels[r]];
                x += dt[r] * tc * contact[r][a];
                y += dt[r] * (truth(r)[a] - (1.0 - tc) * manifold[r][a]);
            }
            sxx += x * x;
            sxy += x * y;
        }
        let lambda = BLEND_PRIOR * sxx;
        if sxx > 0.0 && sxx.is_finite() {
            *g = (sxy + lambda) / (sxx + lambda);
        }
    }
    let base: Vec<Blend> = trust
        .iter()
        .map(|&w| Blend {
            contact: gain.map(|g| w * g),
            manifold: [1.0 - w; 3],
        })
        .collect();
    let wins = windows_of(dt, session_of, STACK_WINDOW_S);
    stack_blends(base, labels, contact, manifold, truth, dt, &wins)
}

/// The blends fitted to the training windows: per cluster `c`, one contact weight `a_c` and one
/// manifold weight `b_c` shared by the horizontal axes, all clusters together by least squares of
/// each window's summed horizontal displacement, `sum dt y = sum dt (a_c v_contact + b_c
/// v_manifold)` (a window touches the clusters of its intervals), pulled towards `base` (the
/// planted-fraction trust times the learned gain) with a weight of [`STACK_PRIOR`] times the mean
/// diagonal. The vertical weights stay `base`'s. `base` when the system is singular.
#[allow(clippy::too_many_arguments)]
fn stack_blends(
    base: Vec<Blend>,
    labels: &[usize],
    contact: &[[f64; 3]],
    manifold: &[[f64; 3]],
    truth: &dyn Fn(usize) -> [f64; 3],
    dt: &[f64],
    wins: &[std::ops::Range<usize>],
) -> Vec<Blend> {
    let k = base.len();
    let m = 2 * k;
    let mut ata = nalgebra::DMatrix::<f64>::zeros(m, m);
    let mut atb = nalgebra::DVector::<f64>::zeros(m);
    let mut row = vec![0.0f64; m];
    let mut touched: Vec<usize> = Vec::new();
    for w in wins {
        for a in 0..2 {
            touched.clear();
            let mut y = 0.0;
            for r in w.clone() {
                let c = labels[r];
                if !touched.contains(&c) {
                    touched.push(c);
                    row[c] = 0.0;
                    row[k + c] = 0.0;
                }
                row[c] += dt[r] * contact[r][a];
                row[k + c] += dt[r] * manifold[r][a];
                y += dt[r] * truth(r)[a];
            }
            for &c1 in &touched {
                for &c2 in &touched {
                    ata[(c1, c2)] += row[c1] * row[c2];
                    ata[(c1, k + c2)] += row[c1] * row[k + c2];
                    ata[(k + c1, c2)] += row[k + c1] * row[c2];
                    ata[(k + c1, k + c2)] += row[k + c1] * row[k + c2];
                }
                atb[c1] += row[c1] * y;
                atb[k + c1] += row[k + c1] * y;
            }
        }
    }
    let mean_diag = (0..m).map(|i| ata[(i, i)]).sum::<f64>() / m as f64;
    let lambda = STACK_PRIOR * mean_diag;
    for c in 0..k {
        ata[(c, c)] += lambda;
        ata[(k + c, k + c)] += lambda;
        atb[c] += lambda * base[c].contact[0];
        atb[k + c] += lambda * base[c].manifold[0];
    }
    let Some(u) = ata.cholesky().map(|ch| ch.solve(&atb)) else {
        return base;
    };
    (0..k)
        .map(|c| Blend {
            contact: [u[c], u[c], base[c].contact[2]],
            manifold: [u[k + c], u[k + c], base[c].manifold[2]],
        })
        .collect()
}

/// How far a cluster's correlation gain may be from the global one (a factor either way).
pub const GAIN_RANGE: f64 = 100.0;

/// Per-cluster correlation gains `g_c`: least squares of the squared horizontal error summed over
/// each sliding window of [`CORRELATION_WINDOW_S`] and of twice that against `a + sum over the
/// window of g_c dt^2 tr(S_c)` (the variance the tracker adds), all clusters together, pulled
/// towards the global gain with a weight of [`BLEND_PRIOR`] times the mean diagonal, and kept
/// within a factor of [`GAIN_RANGE`] of it. One global gain mixes a run's flight, where contact
/// odometry's errors add up, with walking, where they cancel. The intercept `a` (not used by the
/// tracker) takes the part of a window's error that does not grow with its length: the noise of
/// the samples a window starts and ends on, which telescopes away in between; without it the
/// gains took that noise for growth. Measured (L, mems, seed 0, within 1 / 2 sigma): manifold
/// euler 51 / 97 % before, 71 / 100 % with it; kinematic 68 / 87 % and 71 / 93 %; hybrid euler
/// 97 / 99 % both.
fn cluster_gains(
    clusters: &mut [ClusterError],
    global: f64,
    labels: &[usize],
    resid: &[[f64; 2]],
    pairs: &TrainingPairs,
    session_of: &[usize],
) {
    let k = clusters.len();
    let dt = &pairs.dt;
    let tr: Vec<f64> = clusters
        .iter()
        .map(|c| c.velocity_moments[0] + c.velocity_moments[2])
        .collect();
    // Unknowns: the k gains, then the intercept (the bounded part of a window's squared error).
    let m = k + 1;
    let mut ata = nalgebra::DMatrix::<f64>::zeros(m, m);
    let mut atb = nalgebra::DVector::<f64>::zeros(m);
    let mut row = vec![0.0f64; k];
    let mut touched: Vec<usize> = Vec::new();
    let mut wins = windows(dt, session_of);
    wins.extend(windows_of(dt, session_of, 2.0 * CORRELATION_WINDOW_S));
    for w in wins {
        touched.clear();
        let (mut ex, mut ey) = (0.0, 0.0);
        for r in w {
            let c = labels[r];
            if !touched.contains(&c) {
                touched.push(c);
                row[c] = 0.0;
            }
            row[c] += dt[r] * dt[r] * tr[c];
            ex += dt[r] * resid[r][0];
            ey += dt[r] * resid[r][1];
        }
        let e2 = ex * ex + ey * ey;
        for &i in &touched {
            atb[i] += row[i] * e2;
            ata[(i, k)] += row[i];
            ata[(k, i)] += row[i];
            for &j in &touched {
                ata[(i, j)] += row[i] * row[j];
            }
        }
        ata[(k, k)] += 1.0;
        atb[k] += e2;
    }
    let mean_diag = (0..k).map(|i| ata[(i, i)]).sum::<f64>() / k.max(1) as f64;
    let lambda = BLEND_PRIOR * mean_diag;
    if !(lambda > 0.0 && lambda.is_finite()) {
        clusters.iter_mut().for_each(|c| c.gain = global);
        return;
    }
    for c in 0..k {
        ata[(c, c)] += lambda;
        atb[c] += lambda * global;
    }
    ata[(k, k)] *= 1.0 + BLEND_PRIOR;
    let x = ata.cholesky().map(|ch| ch.solve(&atb));
    for (c, cl) in clusters.iter_mut().enumerate() {
        let g = x.as_ref().map_or(global, |x| x[c]);
        cl.gain = if g.is_finite() {
            g.clamp(global / GAIN_RANGE, global * GAIN_RANGE)
        } else {
            global
        };
    }
}

#[allow(clippy::too_many_arguments)]
fn error_model(
    k: usize,
    labels: &[usize],
    dists: &[f64],
    predicted: &[[f64; 3]],
    truth: &dyn Fn(usize) -> [f64; 3],
    pairs: &TrainingPairs,
    session_of: &[usize],
    folds: usize,
) -> ErrorModel {
    let n = labels.len();
    let mut mom = vec![[0.0f64; 3]; k];
    let mut d2 = vec![0.0f64; k];
    let mut count = vec![0usize; k];
    let resid: Vec<[f64; 2]> = (0..n)
        .map(|r| {
            let t = truth(r);
            [t[0] - predicted[r][0], t[1] - predicted[r][1]]
        })
        .collect();
    for r in 0..n {
        let c = labels[r];
        let [ex, ey] = resid[r];
        mom[c][0] += ex * ex;
        mom[c][1] += ex * ey;
        mom[c][2] += ey * ey;
        d2[c] += dists[r] * dists[r];
        count[c] += 1;
    }
    let global_spread = (d2.iter().sum::<f64>() / n.max(1) as f64).sqrt();
    let clusters: Vec<ClusterError> = (0..k)
        .map(|c| {
            let m = count[c].max(1) as f64;
            let spread = (d2[c] / m).sqrt();
            ClusterError {
                velocity_moments: mom[c].map(|v| v / m),
                spread: if count[c] >= 2 && spread > 0.0 {
                    spread
                } else {
                    global_spread.max(f64::MIN_POSITIVE)
                },
                gain: 1.0,
            }
        })
        .collect();
    // Correlation gain over windows of about a stride, within sessions.
    let (mut num, mut den) = (0.0, 0.0);
    let mut r = 0;
    while r < n {
        let (mut sx, mut sy, mut sq, mut span) = (0.0, 0.0, 0.0, 0.0);
        let s = session_of[r];
        while r < n && session_of[r] == s && span < CORRELATION_WINDOW_S {
            let dt = pairs.dt[r];
            let (ex, ey) = (dt * resid[r][0], dt * resid[r][1]);
            sx += ex;
            sy += ey;
            sq += ex * ex + ey * ey;
            span += dt;
            r += 1;
        }
        num += sx * sx + sy * sy;
        den += sq;
    }
    let gain = if den > 0.0 && num > 0.0 {
        num / den
    } else {
        1.0
    };
    let mut clusters = clusters;
    cluster_gains(&mut clusters, gain, labels, &resid, pairs, session_of);
    let mut novelty: Vec<f64> = (0..n)
        .map(|r| dists[r] / clusters[labels[r]].spread)
        .collect();
    novelty.sort_by(f64::total_cmp);
    let threshold = if n > 0 {
        novelty[((NOVELTY_PERCENTILE * n as f64) as usize).min(n - 1)]
    } else {
        f64::INFINITY
    };
    let step = (0..n)
        .map(|r| {
            let dt = pairs.dt[r];
            dt * dt * (resid[r][0].powi(2) + resid[r][1].powi(2))
        })
        .sum::<f64>();
    ErrorModel {
        clusters,
        correlation_gain: gain,
        novelty_threshold: threshold,
        folds,
        step_rms_m: (step / n.max(1) as f64).sqrt(),
    }
}
