//! One recording, many files: the vendor inputs of one capture (x-io unit folders, Xsens MT
//! Manager or DOT files, an x-io Gait-Tracking CSV, and optionally one optical C3D or TRC file)
//! read by their formats, the inertial units assembled onto one grid ([`super::assemble`]), and
//! the optical root (the centroid of named pelvis markers, in metres, Z up) joined on the IMU
//! clock with the offset between the two clocks declared or estimated.
//!
//! The offset: the two systems were usually not triggered together, so each clock is taken from
//! its own first sample and the remaining offset `d` (optical time = IMU time + `d`) is found by
//! cross-correlating the pelvis unit's vertical acceleration (its accelerometer rotated into the
//! earth frame, less gravity) with the optical root's (second difference of its height), both on
//! the session's grid ([`crate::core::sync::estimate_offset`]). The IMU clock's zero is the
//! session's first frame, the optical clock's its first frame. Walking moves the pelvis up and
//! down twice per stride by about 4 cm, about ±2 m/s^2 of vertical acceleration: a strong,
//! periodic signal, unambiguous within half a stride (±0.5 s), so the search is limited to
//! [`ImportOptions::max_offset_s`] and a weak peak is refused.

use super::assemble::{AssembleError, AssembleOptions, AssembleReport, assemble};
use super::c3d::{C3dError, read_c3d};
use super::recording::{ImuRecording, MarkerRecording, Series};
use super::trc::{TrcError, read_trc};
use super::xio::{XioError, XioKind};
use super::xsens::{XsensError, XsensKind};
use crate::core::ahrs::STANDARD_GRAVITY;
use crate::core::session::CaptureSession;
use crate::core::sync::{estimate_offset, resample_vec3_at};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

/// Pelvis marker sets tried in order when none is named: the anterior and posterior superior
/// iliac spines as the common marker sets label them (Plug-in Gait `LASI`..; Qualisys/CAST
/// `L_IAS`..; names with the side last, as in the Vicon sample's `ASISl`..). A label with a
/// subject prefix (`Daphnee:ASISr`) matches by the part after the colon.
pub const DEFAULT_PELVIS_MARKERS: [[&str; 4]; 4] = [
    ["L_IAS", "R_IAS", "L_IPS", "R_IPS"],
    ["LASI", "RASI", "LPSI", "RPSI"],
    ["ASISl", "ASISr", "PSISl", "PSISr"],
    ["LASIS", "RASIS", "LPSIS", "RPSIS"],
];

/// The vertical axis of an optical file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Vertical {
    /// Z up (C3D files of Vicon, Qualisys, Optotrak as a rule).
    Z,
    /// Y up (OpenSim TRC): converted to Z up as the mocap importers do (x, y, z) -> (z, x, y).
    Y,
}

/// How to import.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Assembly of the inertial units (name, grid rate, gap limit, segment mapping, AHRS).
    pub assemble: AssembleOptions,
    /// Sample rate of an x-IMU CSV that has packet numbers and no time.
    pub raw_rate_hz: Option<f64>,
    /// The pelvis markers; default the first of [`DEFAULT_PELVIS_MARKERS`] the file has.
    pub pelvis_markers: Option<Vec<String>>,
    /// The optical file's vertical axis; default Z for C3D, Y for TRC.
    pub vertical: Option<Vertical>,
    /// The optical clock's offset (optical time = IMU time + offset, both from their first
    /// sample), seconds; default estimated.
    pub optical_offset_s: Option<f64>,
    /// Largest offset searched, seconds.
    pub max_offset_s: f64,
    /// Weakest cross-correlation peak accepted for an estimated offset.
    pub min_offset_correlation: f64,
}

impl Default for ImportOptions {
    fn default() -> ImportOptions {
        ImportOptions {
            assemble: AssembleOptions::default(),
            raw_rate_hz: None,
            pelvis_markers: None,
            vertical: None,
            optical_offset_s: None,
            max_offset_s: 0.5,
            min_offset_correlation: 0.5,
        }
    }
}

/// How the optical root was joined.
#[derive(Clone, Debug, PartialEq)]
pub struct OpticalReport {
    pub source: PathBuf,
    pub markers: Vec<String>,
    /// Optical time = IMU time + this, seconds.
    pub offset_s: f64,
    /// `"declared"` or `"estimated"`.
    pub offset_from: &'static str,
    /// The cross-correlation peak of an estimated offset.
    pub offset_correlation: Option<f64>,
    /// Session frames left out: outside the optical capture or in a marker gap.
    pub frames_dropped: usize,
}

/// What the import did.
#[derive(Clone, Debug, PartialEq)]
pub struct ImportReport {
    /// Each input and what it was read as.
    pub inputs: Vec<(PathBuf, &'static str)>,
    pub assemble: AssembleReport,
    pub optical: Option<OpticalReport>,
}

/// The session and its report.
#[derive(Clone, Debug)]
pub struct Imported {
    pub session: CaptureSession,
    pub report: ImportReport,
}

/// Why the inputs cannot become a session. Each names the file or the option at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImportError {
    #[error("no inputs")]
    NoInputs,
    #[error(
        "{}: not a recording this build reads (an x-IMU3 unit folder or a folder of them, an \
         x-io CSV, an Xsens MT Manager .txt or DOT .csv, a .c3d or .trc marker file)",
        .0.display()
    )]
    Unknown(PathBuf),
    #[error("{}: an x-IMU CSV without time: give its sample rate (raw_rate_hz)", .0.display())]
    NeedsRate(PathBuf),
    #[error("{} and {}: one optical file per recording", .0.display(), .1.display())]
    TwoOptical(PathBuf, PathBuf),
    #[error("{}: no inertial units among the inputs, only markers", .0.display())]
    OnlyOptical(PathBuf),
    #[error(transparent)]
    Xio(#[from] XioError),
    #[error(transparent)]
    Xsens(#[from] XsensError),
    #[error(transparent)]
    C3d(#[from] C3dError),
    #[error(transparent)]
    Trc(#[from] TrcError),
    #[error(transparent)]
    Assemble(#[from] AssembleError),
    #[error("{}: pelvis_markers: {message}", .file.display())]
    Markers { file: PathBuf, message: String },
    #[error("{}: optical_offset_s: {message}", .file.display())]
    Offset { file: PathBuf, message: String },
}

fn ext(p: &Path) -> String {
    p.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// What each input was read as.
type Inputs = Vec<(PathBuf, &'static str)>;

/// Reads every input; returns the units, the optical file (if any) and what each input was.
fn read_inputs(
    paths: &[PathBuf],
    opts: &ImportOptions,
) -> Result<(Vec<ImuRecording>, Option<MarkerRecording>, Inputs), ImportError> {
    let mut units = Vec::new();
    let mut optical: Option<MarkerRecording> = None;
    let mut inputs = Vec::new();
    let mut add_optical = |m: MarkerRecording, p: &Path| -> Result<(), ImportError> {
        if let Some(o) = &optical {
            return Err(ImportError::TwoOptical(o.source.clone(), p.to_path_buf()));
        }
        optical = Some(m);
        Ok(())
    };
    for p in paths {
        let what = match ext(p).as_str() {
            "c3d" => {
                add_optical(read_c3d(p)?, p)?;
                "c3d markers"
            }
            "trc" => {
                add_optical(read_trc(p)?, p)?;
                "trc markers"
            }
            _ => match (super::xio::detect(p), super::xsens::detect(p)) {
                (Some(XioKind::Ximu3Recording), _) => {
                    units.extend(super::xio::read_ximu3_recording(p)?);
                    "x-IMU3 recording"
                }
                (Some(XioKind::Ximu3Unit), _) => {
                    units.push(super::xio::read_ximu3_unit(p)?);
                    "x-IMU3 unit"
                }
                (Some(k @ (XioKind::GaitTrackingCsv | XioKind::PacketNumberCsv)), _) => {
                    if k.needs_rate() && opts.raw_rate_hz.is_none() {
                        return Err(ImportError::NeedsRate(p.clone()));
                    }
                    units.push(super::xio::read_gait_tracking_csv(p, opts.raw_rate_hz)?);
                    "x-io inertial CSV"
                }
                (None, Some(XsensKind::MtManagerTxt)) => {
                    units.push(super::xsens::read_mtmanager_txt(p)?);
                    "Xsens MT Manager text"
                }
                (None, Some(XsensKind::DotCsv)) => {
                    units.push(super::xsens::read_dot_csv(p)?);
                    "Xsens DOT CSV"
                }
                _ if p.is_dir() => {
                    // A folder of Xsens files: every file in it that is one.
                    let before = units.len();
                    let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                        .map_err(|_| ImportError::Unknown(p.clone()))?
                        .flatten()
                        .map(|e| e.path())
                        .collect();
                    files.sort();
                    for f in files {
                        match super::xsens::detect(&f) {
                            Some(XsensKind::MtManagerTxt) => {
                                units.push(super::xsens::read_mtmanager_txt(&f)?)
                            }
                            Some(XsensKind::DotCsv) => units.push(super::xsens::read_dot_csv(&f)?),
                            None => {}
                        }
                    }
                    if units.len() == before {
                        return Err(ImportError::Unknown(p.clone()));
                    }
                    "folder of Xsens files"
                }
                _ => return Err(ImportError::Unknown(p.clone())),
            },
        };
        inputs.push((p.clone(), what));
    }
    Ok((units, optical, inputs))
}

/// The inertial units of `paths` as read (the optical files among them ignored): for callers
/// that change them before [`import_units`].
pub fn read_units(
    paths: &[PathBuf],
    opts: &ImportOptions,
) -> Result<Vec<ImuRecording>, ImportError> {
    Ok(read_inputs(paths, opts)?.0)
}

/// Imports `paths` as one capture session (see the module comment).
pub fn import(paths: &[PathBuf], opts: &ImportOptions) -> Result<Imported, ImportError> {
    import_units(Vec::new(), paths, opts)
}

/// [`import`] of units already read (a gateway's, a simulation's) together with `paths`.
pub fn import_units(
    units: Vec<ImuRecording>,
    paths: &[PathBuf],
    opts: &ImportOptions,
) -> Result<Imported, ImportError> {
    if paths.is_empty() && units.is_empty() {
        return Err(ImportError::NoInputs);
    }
    let (more, optical, inputs) = read_inputs(paths, opts)?;
    let mut units = units;
    units.extend(more);
    if units.is_empty() {
        let src = optical.map(|o| o.source).unwrap_or_default();
        return Err(ImportError::OnlyOptical(src));
    }
    // Units the mapping marks "ignore" (an Xsens back unit on no lower-body segment) are left out.
    units.retain(|u| {
        let m = |k: &str| opts.assemble.segments.get(k).map(String::as_str);
        let given = m(&u.name).or_else(|| u.serial.as_deref().and_then(m));
        given != Some("ignore")
    });
    let (mut session, assembled) = assemble(&units, &opts.assemble)?;
    let mut report = ImportReport {
        inputs,
        assemble: assembled,
        optical: None,
    };
    if let Some(o) = optical {
        let pelvis = session
            .heading_device_index()
            .map(|d| session.devices[d].name.clone());
        let unit = pelvis.and_then(|name| {
            report
                .assemble
                .devices
                .iter()
                .find(|d| d.segment == name)
                .and_then(|d| units.iter().find(|u| u.name == d.unit))
        });
        let rep = join_optical(&mut session, &report.assemble, unit, &o, opts)?;
        if session.frames.len() < 2 {
            return Err(ImportError::Offset {
                file: o.source.clone(),
                message: format!(
                    "with the offset {:+.3} s the optical capture covers {} of the inertial \
                     frames; at least 2 are needed",
                    rep.offset_s,
                    session.frames.len()
                ),
            });
        }
        report.optical = Some(rep);
    }
    Ok(Imported { session, report })
}

/// The labels of `markers` in `rec` (exact, or after a subject prefix `Name:`).
fn marker_indices(rec: &MarkerRecording, markers: &[&str]) -> Option<Vec<usize>> {
    markers
        .iter()
        .map(|m| {
            rec.labels
                .iter()
                .position(|l| l == m || l.rsplit(':').next() == Some(*m))
        })
        .collect()
}

/// A root position per optical frame, `None` where it is not known.
pub type RootSeries = Vec<Option<[f64; 3]>>;

/// The root (pelvis-marker centroid) per optical frame, metres, Z up; `None` where a marker is
/// missing. Also the marker labels used.
pub fn marker_root(
    rec: &MarkerRecording,
    markers: Option<&[String]>,
    vertical: Vertical,
) -> Result<(RootSeries, Vec<String>), ImportError> {
    let idx = match markers {
        Some(m) => {
            let names: Vec<&str> = m.iter().map(String::as_str).collect();
            marker_indices(rec, &names).ok_or_else(|| ImportError::Markers {
                file: rec.source.clone(),
                message: format!(
                    "the file has no marker {:?}; it has {}",
                    names
                        .iter()
                        .find(|n| marker_indices(rec, &[n]).is_none())
                        .copied()
                        .unwrap_or_default(),
                    rec.labels.join(", ")
                ),
            })?
        }
        None => DEFAULT_PELVIS_MARKERS
            .iter()
            .find_map(|set| marker_indices(rec, set))
            .ok_or_else(|| ImportError::Markers {
                file: rec.source.clone(),
                message: format!(
                    "none of the known pelvis marker sets ({}) is in the file; name the markers \
                     whose centroid is the root (it has {})",
                    DEFAULT_PELVIS_MARKERS
                        .iter()
                        .map(|s| s.join("/"))
                        .collect::<Vec<_>>()
                        .join("; "),
                    rec.labels.join(", ")
                ),
            })?,
    };
    let k = rec.metres_per_unit;
    let root = rec
        .frames
        .iter()
        .map(|f| {
            let mut sum = Vector3::zeros();
            for &i in &idx {
                sum += Vector3::from(f[i]?);
            }
            let c = sum * (k / idx.len() as f64);
            let w = match vertical {
                Vertical::Z => c,
                Vertical::Y => crate::core::math::y_up_to_world(&c),
            };
            Some([w.x, w.y, w.z])
        })
        .collect();
    Ok((root, idx.iter().map(|&i| rec.labels[i].clone()).collect()))
}

/// The pelvis unit's vertical acceleration in the earth frame less gravity, at `times` (its own
/// clock), where it has accelerometer and orientation.
fn unit_vertical_accel(unit: &ImuRecording, times: &[f64]) -> Option<Vec<Option<f64>>> {
    let (acc, ori) = (unit.accel.as_ref()?, unit.orientation.as_ref()?);
    let qa = crate::core::sync::resample_quat_at(&ori.t, &ori.v, &acc.t, 0.1);
    let mut vert = Series::new();
    for ((&t, a), q) in acc.t.iter().zip(&acc.v).zip(qa) {
        if let Some(q) = q.and_then(crate::core::math::quat_from_wxyz) {
            let up = (q * Vector3::from(*a)).z - STANDARD_GRAVITY;
            vert.t.push(t);
            vert.v.push([up, 0.0, 0.0]);
        }
    }
    let v = resample_vec3_at(&vert.t, &vert.v, times, 0.1);
    Some(v.into_iter().map(|x| x.map(|x| x[0])).collect())
}

/// Second difference of a height series on step `dt`.
fn second_difference(z: &[Option<f64>], dt: f64) -> Vec<Option<f64>> {
    (0..z.len())
        .map(|i| {
            if i == 0 || i + 1 == z.len() {
                return None;
            }
            Some((z[i + 1]? - 2.0 * z[i]? + z[i - 1]?) / (dt * dt))
        })
        .collect()
}

/// Puts the optical root on the session's frames (see the module comment); frames outside the
/// capture or in a marker gap are left out.
fn join_optical(
    session: &mut CaptureSession,
    grid: &AssembleReport,
    pelvis_unit: Option<&ImuRecording>,
    rec: &MarkerRecording,
    opts: &ImportOptions,
) -> Result<OpticalReport, ImportError> {
    let vertical = opts.vertical.unwrap_or(if ext(&rec.source) == "trc" {
        Vertical::Y
    } else {
        Vertical::Z
    });
    let (root, markers) = marker_root(rec, opts.pelvis_markers.as_deref(), vertical)?;
    // Optical times from its first frame; IMU grid times from the grid's start.
    let ot: Vec<f64> = (0..root.len()).map(|i| i as f64 / rec.rate_hz).collect();
    let (mut ts, mut vs) = (Vec::new(), Vec::new());
    for (t, r) in ot.iter().zip(&root) {
        if let Some(r) = r {
            ts.push(*t);
            vs.push(*r);
        }
    }
    // Marker gaps up to two optical frames (or 50 ms) are bridged linearly.
    let max_gap = (2.5 / rec.rate_hz).max(0.05);
    let dt = grid.grid.dt;
    let (offset, from, score) = match opts.optical_offset_s {
        Some(d) if d.is_finite() => (d, "declared", None),
        Some(d) => {
            return Err(ImportError::Offset {
                file: rec.source.clone(),
                message: format!("must be a finite number of seconds, got {d}"),
            });
        }
        None => {
            let imu_t: Vec<f64> = (0..grid.grid.n)
                .map(|i| grid.grid.t0 + i as f64 * dt)
                .collect();
            let fail = |message: String| ImportError::Offset {
                file: rec.source.clone(),
                message,
            };
            let unit = pelvis_unit.ok_or_else(|| {
                fail("cannot be estimated without a pelvis unit; declare it".into())
            })?;
            let a = unit_vertical_accel(unit, &imu_t).ok_or_else(|| {
                fail(format!(
                    "cannot be estimated: unit {:?} has no accelerometer with its orientation; \
                     declare it",
                    unit.name
                ))
            })?;
            let rel: Vec<f64> = (0..grid.grid.n).map(|i| i as f64 * dt).collect();
            let heights: Vec<Option<f64>> = resample_vec3_at(&ts, &vs, &rel, max_gap)
                .into_iter()
                .map(|r| r.map(|r| r[2]))
                .collect();
            let b = second_difference(&heights, dt);
            // Missing values become the series' zero (no acceleration): few, and short.
            let a: Vec<f64> = a.into_iter().map(|x| x.unwrap_or(0.0)).collect();
            let b: Vec<f64> = b.into_iter().map(|x| x.unwrap_or(0.0)).collect();
            let (d, c) = estimate_offset(&b, &a, dt, opts.max_offset_s).ok_or_else(|| {
                fail("cannot be estimated: the two recordings overlap too little".into())
            })?;
            if c < opts.min_offset_correlation {
                return Err(fail(format!(
                    "estimated {d:+.3} s, but the vertical accelerations correlate only {c:.2} \
                     (at least {} wanted): declare it",
                    opts.min_offset_correlation
                )));
            }
            (d, "estimated", Some(c))
        }
    };
    let at: Vec<f64> = session.frames.iter().map(|f| f.t + offset).collect();
    let pos = resample_vec3_at(&ts, &vs, &at, max_gap);
    let before = session.frames.len();
    let mut frames = Vec::with_capacity(before);
    for (mut f, p) in std::mem::take(&mut session.frames).into_iter().zip(pos) {
        if let Some(p) = p {
            f.position = Some(p);
            frames.push(f);
        }
    }
    session.frames = frames;
    Ok(OpticalReport {
        source: rec.source.clone(),
        markers,
        offset_s: offset,
        offset_from: from,
        offset_correlation: score,
        frames_dropped: before - session.frames.len(),
    })
}
