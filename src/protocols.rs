//! Loading trials from files and running evaluations over them: the named protocols of
//! BENCHMARK.md (A, B, L) and any explicit train/test split.
//!
//! This is the layer between the pure engine ([`crate::core`]) and the callers that read files
//! (the command line now, the service later). Mocap files become sessions through the virtual
//! sensors; session files (JSON, CSV) are read as they are. Under the `field` preset a mocap file
//! becomes a field recording (per-device streams) first, and a session through
//! [`crate::field`]'s pipeline ([`LoadOptions::field`]: sync and calibration on, or off).

use crate::core::eval::{EvalError, TrialEvaluation, evaluate_session};
use crate::core::metrics::{ProtocolSummary, TrialMetrics, UncertaintyMetrics, summarize};
use crate::core::model::{FitError, Method, TrainParams, TranslationModel, train};
use crate::core::sensors::{
    FieldSession, NoisePreset, VirtualSensorSpec, synthesize, synthesize_field,
};
use crate::core::session::CaptureSession;
use crate::core::skeleton::Motion;
use crate::field::{self, FieldOptions};
use crate::formats;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Folder of the 58 retargeted subject-16 trials, relative to the data directory.
pub const S16_DIR: &str = "cmu/subject16_snu_retargeted_30fps";
/// Folder of the 8 long walks, relative to the data directory.
pub const LONG_WALK_DIR: &str = "snu_long_walks_30fps";

/// Protocol A's training trials (the paper's split).
pub const PROTOCOL_A_TRAIN: [&str; 11] = [
    "16_11", "16_13", "16_15", "16_17", "16_19", "16_21", "16_35", "16_37", "16_39", "16_41",
    "16_43",
];
/// Protocol A's test trials.
pub const PROTOCOL_A_TEST: [&str; 12] = [
    "16_12", "16_14", "16_16", "16_18", "16_20", "16_22", "16_36", "16_38", "16_40", "16_42",
    "16_44", "16_45",
];
/// The long walks of protocol L.
pub const LONG_WALKS: [&str; 8] = [
    "walk_fast_stright",
    "walk_normal_left_135",
    "walk_normal_left_45",
    "walk_normal_right_180",
    "walk_normal_right_90",
    "walk_normal_style_1",
    "walk_normal_style_3",
    "walk_slow_stright",
];

/// The 48 locomotion trials of S16, 16_11 to 16_58.
pub fn s16_locomotion() -> Vec<String> {
    (11..=58).map(|i| format!("16_{i:02}")).collect()
}

/// A named protocol of BENCHMARK.md.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Protocol {
    /// The paper's split of S16.
    A,
    /// Leave one out over the 48 S16 trials.
    B,
    /// Train on all of S16, test on the long walks.
    L,
}

impl FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "A" | "a" => Ok(Protocol::A),
            "B" | "b" => Ok(Protocol::B),
            "L" | "l" => Ok(Protocol::L),
            _ => Err(format!("unknown protocol {s:?}: expected A, B or L")),
        }
    }
}

impl fmt::Display for Protocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{self:?}")
    }
}

/// One train/test split.
#[derive(Clone, Debug, PartialEq)]
pub struct Split {
    pub train: Vec<PathBuf>,
    pub test: Vec<PathBuf>,
}

impl Protocol {
    /// The splits of the protocol over `data_dir` (one for A and L, 48 for B).
    pub fn splits(&self, data_dir: &Path) -> Vec<Split> {
        let s16 = |n: &str| data_dir.join(S16_DIR).join(format!("{n}.bvh"));
        match self {
            Protocol::A => vec![Split {
                train: PROTOCOL_A_TRAIN.iter().map(|n| s16(n)).collect(),
                test: PROTOCOL_A_TEST.iter().map(|n| s16(n)).collect(),
            }],
            Protocol::B => {
                let all = s16_locomotion();
                all.iter()
                    .map(|held| Split {
                        train: all.iter().filter(|n| *n != held).map(|n| s16(n)).collect(),
                        test: vec![s16(held)],
                    })
                    .collect()
            }
            Protocol::L => vec![Split {
                train: s16_locomotion().iter().map(|n| s16(n)).collect(),
                test: LONG_WALKS
                    .iter()
                    .map(|n| data_dir.join(LONG_WALK_DIR).join(format!("{n}.bvh")))
                    .collect(),
            }],
        }
    }
}

/// How mocap files become sessions.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadOptions {
    /// Virtual sensors (devices, noise preset, seed).
    pub sensors: VirtualSensorSpec,
    /// Metres per BVH unit.
    pub bvh_scale: f64,
    /// The ASF skeleton for AMC files; by default `<subject>.asf` beside the AMC file, where the
    /// subject is the part of the AMC file name before `_`.
    pub asf: Option<PathBuf>,
    /// Under the `field` preset: how the per-device streams become a session.
    pub field: FieldOptions,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            sensors: VirtualSensorSpec::default(),
            bvh_scale: formats::bvh::BvhOptions::default().scale,
            asf: None,
            field: FieldOptions::default(),
        }
    }
}

impl LoadOptions {
    /// Default sensors with the given noise preset and seed.
    pub fn with_noise(noise: NoisePreset, seed: u64) -> LoadOptions {
        LoadOptions {
            sensors: VirtualSensorSpec {
                noise,
                seed,
                ..Default::default()
            },
            ..Default::default()
        }
    }
}

/// A file that could not be turned into a session.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct LoadError {
    pub path: String,
    pub message: String,
}

fn load_err(path: &Path, e: impl fmt::Display) -> LoadError {
    LoadError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// The trial name of a file: its stem (`16_12` for `.../16_12.bvh`).
pub fn trial_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Reads a mocap file (`.bvh`, or `.amc` with its ASF) as a motion; `None` for other files.
fn read_motion(path: &Path, opts: &LoadOptions) -> Option<Result<Motion, LoadError>> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let name = trial_name(path);
    match ext.as_str() {
        "bvh" => Some(
            formats::bvh::read_bvh(
                path,
                &formats::bvh::BvhOptions {
                    scale: opts.bvh_scale,
                },
            )
            .map_err(|e| load_err(path, e)),
        ),
        "amc" => {
            let asf = match &opts.asf {
                Some(a) => a.clone(),
                None => {
                    let subject = name.split('_').next().unwrap_or(&name).to_string();
                    path.with_file_name(format!("{subject}.asf"))
                }
            };
            Some(
                formats::asf_amc::read_asf_amc(
                    &asf,
                    path,
                    &formats::asf_amc::AsfOptions::default(),
                )
                .map_err(|e| load_err(path, e)),
            )
        }
        _ => None,
    }
}

/// Reads one file as a session: `.bvh` and `.amc` through the virtual sensors (named after the
/// file stem, which also picks the noise stream; under the `field` preset through
/// [`load_field_recording`] and `opts.field`'s pipeline), `.json` and `.csv` as session files.
pub fn load_session(path: &Path, opts: &LoadOptions) -> Result<CaptureSession, LoadError> {
    if let Some(m) = read_motion(path, opts) {
        let m = m?;
        let name = trial_name(path);
        return if opts.sensors.noise == NoisePreset::Field {
            let fs = synthesize_field(&m, &opts.sensors, &name).map_err(|e| load_err(path, e))?;
            field::to_session(&fs, &opts.field).map_err(|e| load_err(path, e))
        } else {
            synthesize(&m, &opts.sensors, &name).map_err(|e| load_err(path, e))
        };
    }
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "json" => formats::json::read_session_json(path).map_err(|e| load_err(path, e)),
        "csv" => formats::csv::read_session_csv(path).map_err(|e| load_err(path, e)),
        _ => Err(load_err(
            path,
            "unknown file type: expected .bvh, .amc, .json or .csv",
        )),
    }
}

/// Reads a mocap file as a field recording (per-device streams on their own clocks, named after
/// the file stem) with `opts.sensors`, whatever its preset.
pub fn load_field_recording(path: &Path, opts: &LoadOptions) -> Result<FieldSession, LoadError> {
    let m = read_motion(path, opts).unwrap_or_else(|| {
        Err(load_err(
            path,
            "a field recording is simulated from .bvh or .amc",
        ))
    })?;
    synthesize_field(&m, &opts.sensors, &trial_name(path)).map_err(|e| load_err(path, e))
}

/// The per-method figures of one trial, as `posetrack eval --json` prints them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodReport {
    pub cumulative_error_m: f64,
    pub final_error_m: f64,
    pub pde_percent: f64,
    pub ate_m: f64,
    pub rte_1s_m: f64,
    pub rte_10s_m: f64,
    pub loop_closure_m: f64,
}

impl From<&TrialMetrics> for MethodReport {
    fn from(m: &TrialMetrics) -> Self {
        MethodReport {
            cumulative_error_m: m.cumulative_error_m,
            final_error_m: m.final_error_m,
            pde_percent: m.pde_percent,
            ate_m: m.ate_m,
            rte_1s_m: m.rte_1s_m,
            rte_10s_m: m.rte_10s_m,
            loop_closure_m: m.loop_closure_m,
        }
    }
}

/// One test trial of a report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialReport {
    pub trial: String,
    pub duration_s: f64,
    pub distance_m: f64,
    /// The model's estimate (whatever its method; named `manifold` as before methods existed).
    pub manifold: MethodReport,
    pub double_integration: MethodReport,
    /// The model's uncertainty against its error.
    pub uncertainty: UncertaintyMetrics,
}

/// The result of an evaluation run: per trial, then the summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The model's method.
    pub method: Method,
    pub trials: Vec<TrialReport>,
    pub summary: ProtocolSummary,
    /// The uncertainty metrics of all trials' frames together.
    pub uncertainty: UncertaintyMetrics,
}

/// Why an evaluation run failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunError {
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error("training: {0}")]
    Fit(#[from] FitError),
    #[error("{trial}: {source}")]
    Eval {
        trial: String,
        #[source]
        source: EvalError,
    },
    #[error("no test trials")]
    NoTests,
}

/// Builds a report from evaluated trials.
pub fn report(method: Method, evals: &[TrialEvaluation]) -> Report {
    let trials = evals
        .iter()
        .map(|e| TrialReport {
            trial: e.trial.clone(),
            duration_s: e.manifold_metrics.duration_s,
            distance_m: e.manifold_metrics.distance_m,
            manifold: (&e.manifold_metrics).into(),
            double_integration: (&e.baseline_metrics).into(),
            uncertainty: e.uncertainty,
        })
        .collect();
    let pairs: Vec<(TrialMetrics, TrialMetrics)> = evals
        .iter()
        .map(|e| (e.manifold_metrics.clone(), e.baseline_metrics.clone()))
        .collect();
    let u: Vec<UncertaintyMetrics> = evals.iter().map(|e| e.uncertainty).collect();
    Report {
        method,
        trials,
        summary: summarize(&pairs),
        uncertainty: UncertaintyMetrics::pooled(&u),
    }
}

/// Trains on `train` and evaluates every session of `test`.
pub fn train_and_evaluate(
    train_sessions: &[&CaptureSession],
    test_sessions: &[&CaptureSession],
    params: &TrainParams,
) -> Result<(TranslationModel, Vec<TrialEvaluation>), RunError> {
    let model = train(train_sessions, params)?;
    let evals = test_sessions
        .iter()
        .map(|s| {
            evaluate_session(&model, s).map_err(|source| RunError::Eval {
                trial: s.name.clone(),
                source,
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((model, evals))
}

/// Loads files once each, however many splits use them.
#[derive(Default)]
struct SessionCache {
    sessions: HashMap<PathBuf, CaptureSession>,
}

impl SessionCache {
    /// The session of `path`, loading it on first use.
    fn get(&mut self, path: &Path, opts: &LoadOptions) -> Result<&CaptureSession, LoadError> {
        if !self.sessions.contains_key(path) {
            let s = load_session(path, opts)?;
            self.sessions.insert(path.to_path_buf(), s);
        }
        Ok(&self.sessions[path])
    }
}

/// What [`run_splits`] produces.
#[derive(Clone, Debug)]
pub struct SplitsRun {
    /// The evaluations of all splits, in order (for B, one per held-out trial).
    pub evaluations: Vec<TrialEvaluation>,
    /// The model trained on the last split's training files.
    pub last_model: TranslationModel,
}

/// Runs every split: trains on its training files and evaluates its test files.
pub fn run_splits(
    splits: &[Split],
    opts: &LoadOptions,
    params: &TrainParams,
) -> Result<SplitsRun, RunError> {
    let mut cache = SessionCache::default();
    for s in splits {
        for p in s.train.iter().chain(&s.test) {
            cache.get(p, opts)?;
        }
    }
    let mut evaluations = Vec::new();
    let mut last_model = None;
    for s in splits {
        let train: Vec<&CaptureSession> = s.train.iter().map(|p| &cache.sessions[p]).collect();
        let test: Vec<&CaptureSession> = s.test.iter().map(|p| &cache.sessions[p]).collect();
        if test.is_empty() {
            return Err(RunError::NoTests);
        }
        let (model, evals) = train_and_evaluate(&train, &test, params)?;
        evaluations.extend(evals);
        last_model = Some(model);
    }
    Ok(SplitsRun {
        evaluations,
        last_model: last_model.ok_or(RunError::NoTests)?,
    })
}
