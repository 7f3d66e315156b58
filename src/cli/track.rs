//! `posetrack track`: a session without ground truth (or with it, which is then ignored)
//! tracked offline with a trained model, every frame, and the track written as CSV, JSON or
//! GeoJSON ([`crate::formats::track`]). The input is a session file or a real recording's vendor
//! files, read as `posetrack import` reads them. The same run as a track job of the service.

use super::import::{VendorArgs, import_vendor, is_vendor};
use crate::core::calibration::Calibration;
use crate::core::model::TranslationModel;
use crate::core::session::CaptureSession;
use crate::formats::track::{
    Origin, TrackFormat, TrackFormatError, TrackOptions, track_session, write_track,
};
use crate::protocols::load_session;
use clap::Args;
use std::error::Error;
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Arguments of `posetrack track`.
#[derive(Debug, Args)]
pub struct TrackArgs {
    /// The input: one session file (.json or .csv, as `posetrack import` writes them), or a real
    /// recording's files as `posetrack import` reads them (x-IMU3 unit folders or their folder,
    /// x-io CSVs, Xsens MT Manager .txt or DOT .csv files).
    #[arg(required = true, num_args = 1..)]
    files: Vec<PathBuf>,
    /// The model to track with (the JSON `posetrack eval --save-model` writes, or a version's
    /// download).
    #[arg(long)]
    model: PathBuf,
    /// A calibration (its JSON) to apply to the session first.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Output file; the extension (.csv, .json or .geojson) picks the form. Default: CSV (or
    /// --format) on standard output.
    #[arg(long)]
    to: Option<PathBuf>,
    /// The form on standard output, or instead of the extension's: csv, json or geojson.
    #[arg(long)]
    format: Option<TrackFormat>,
    /// WGS84 position of the start, LAT,LON[,HEIGHT] (degrees, degrees, metres); needed for
    /// GeoJSON. The track's x is north, y west, z up.
    #[arg(long, allow_hyphen_values = true)]
    origin: Option<Origin>,
    /// Start heading in radians, counter-clockwise from north (default: the first sample's
    /// heading as it is).
    #[arg(long, allow_hyphen_values = true)]
    initial_heading: Option<f64>,
    #[command(flatten)]
    vendor: VendorArgs,
}

fn read(path: &Path, what: &str) -> Result<String, Box<dyn Error>> {
    std::fs::read_to_string(path).map_err(|e| format!("{what} {}: {e}", path.display()).into())
}

/// The session the files hold: a session file as it is, vendor files imported (what the import
/// did goes to stderr).
fn load_input(a: &TrackArgs) -> Result<CaptureSession, Box<dyn Error>> {
    if is_vendor(&a.files) {
        import_vendor(&a.files, &a.vendor)
    } else {
        Ok(load_session(&a.files[0], &Default::default())?)
    }
}

/// The output form: the extension of `--to`, else `--format`, else CSV; both must agree.
fn output_format(a: &TrackArgs) -> Result<TrackFormat, Box<dyn Error>> {
    let from_path = match &a.to {
        Some(p) => Some(TrackFormat::from_path(p).ok_or_else(|| {
            format!(
                "--to {}: expected a .csv, .json or .geojson file",
                p.display()
            )
        })?),
        None => None,
    };
    match (from_path, a.format) {
        (Some(p), Some(f)) if p != f => Err(format!(
            "--format {} contradicts --to's extension .{}",
            f.extension(),
            p.extension()
        )
        .into()),
        (Some(p), _) => Ok(p),
        (None, f) => Ok(f.unwrap_or_default()),
    }
}

/// Runs `posetrack track`.
pub fn run(a: TrackArgs) -> Result<(), Box<dyn Error>> {
    let format = output_format(&a)?;
    if format == TrackFormat::Geojson && a.origin.is_none() {
        return Err(format!("--origin: {}", TrackFormatError::NeedsOrigin).into());
    }
    let model = TranslationModel::from_json(&read(&a.model, "--model")?)
        .map_err(|e| format!("--model {}: {e}", a.model.display()))?;
    model
        .validate()
        .map_err(|e| format!("--model {}: {e}", a.model.display()))?;
    let mut session = load_input(&a)?;
    if let Some(c) = &a.calibration {
        let cal = Calibration::from_json(&read(c, "--calibration")?)
            .map_err(|e| format!("--calibration {}: {e}", c.display()))?;
        session = cal
            .apply(&session)
            .map_err(|e| format!("--calibration {}: {e}", c.display()))?;
    }
    let track = track_session(
        &model,
        &session,
        &TrackOptions {
            initial_position: [0.0; 3],
            initial_heading: a.initial_heading,
        },
    )
    .map_err(|e| format!("{}: {e}", session.name))?;
    let text = write_track(&track, format, a.origin.as_ref())?;
    match &a.to {
        Some(p) => std::fs::write(p, text).map_err(|e| format!("--to {}: {e}", p.display()))?,
        None => std::io::stdout().lock().write_all(text.as_bytes())?,
    }
    let s = track.summary();
    let speed = s
        .mean_speed_m_s
        .map_or_else(|| "-".to_string(), |v| format!("{v:.3} m/s"));
    eprintln!(
        "tracked {:?}: {} frames, {:.2} s, path length {:.2} m, mean speed {speed}, {} gap(s){}",
        track.name,
        s.frames,
        s.duration_s,
        s.path_length_m,
        s.gaps,
        a.to.as_ref()
            .map(|p| format!("; wrote {}", p.display()))
            .unwrap_or_default()
    );
    Ok(())
}
