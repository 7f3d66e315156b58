//! `posetrack import`: mocap (BVH, ASF/AMC) to a capture session with virtual sensors, written as
//! the session's JSON or CSV form. Session files are converted between the two forms.

use crate::core::sensors::{NoisePreset, OrientationForm};
use crate::formats;
use crate::protocols::{LoadOptions, load_session};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `posetrack import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The input: .bvh, .amc (with its .asf beside it or given by --asf), .json or .csv.
    file: PathBuf,
    /// Output session file; the extension (.json or .csv) picks the form.
    #[arg(long)]
    to: PathBuf,
    /// Sensor error preset.
    #[arg(long, default_value = "ideal")]
    noise: NoisePreset,
    /// Seed of the sensor errors.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Segments to put devices on (comma-separated); default the seven of BENCHMARK.md.
    #[arg(long, value_delimiter = ',')]
    devices: Option<Vec<String>>,
    /// Device giving the heading.
    #[arg(long, default_value = "pelvis")]
    heading_device: String,
    /// Write orientations as Euler angles instead of quaternions.
    #[arg(long)]
    euler: bool,
    /// Metres per BVH unit (default centimetres).
    #[arg(long, default_value_t = 0.01)]
    scale: f64,
    /// ASF skeleton for an .amc input.
    #[arg(long)]
    asf: Option<PathBuf>,
}

/// Runs `posetrack import`.
pub fn run(a: ImportArgs) -> Result<(), Box<dyn std::error::Error>> {
    let mut opts = LoadOptions::with_noise(a.noise, a.seed);
    if let Some(d) = a.devices {
        opts.sensors.devices = d;
    }
    opts.sensors.heading_device = a.heading_device;
    if a.euler {
        opts.sensors.form = OrientationForm::Euler;
    }
    opts.bvh_scale = a.scale;
    opts.asf = a.asf;
    let session = load_session(&a.file, &opts)?;
    let ext =
        a.to.extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
    match ext.as_str() {
        "json" => formats::json::write_session_json(&a.to, &session)?,
        "csv" => formats::csv::write_session_csv(&a.to, &session)?,
        _ => return Err(format!("--to {}: expected a .json or .csv file", a.to.display()).into()),
    }
    eprintln!(
        "wrote {} ({} frames, {:.2} s, {} devices)",
        a.to.display(),
        session.frames.len(),
        session.duration(),
        session.devices.len()
    );
    Ok(())
}
