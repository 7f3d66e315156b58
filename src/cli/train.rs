//! `posetrack train`: a model from calibration sessions, written as the model's JSON (what
//! `posetrack track --model` and the service's model upload read). The sessions are files
//! (mocap through virtual sensors, session files), or `--s16`: the 48 locomotion trials of
//! subject 16 that protocol L trains on, for any subset of the seven devices.

use super::import::write_session;
use crate::core::features::FeatureEncoding;
use crate::core::model::{Method, TrainParams, train};
use crate::core::sensors::NoisePreset;
use crate::protocols::{LoadOptions, load_session, s16_locomotion};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `posetrack train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Training files (.bvh, .amc, session .json or .csv).
    #[arg(required_unless_present = "s16")]
    files: Vec<PathBuf>,
    /// Train on the 48 S16 locomotion trials (16_11 .. 16_58) under --data.
    #[arg(long)]
    s16: bool,
    /// Data directory for --s16.
    #[arg(long, env = "POSETRACK_DATA", default_value = "../shared/data")]
    data: PathBuf,
    /// Segments to put virtual devices on (comma-separated, mocap inputs); default all seven.
    /// A model for a recording's units: e.g. `pelvis,lfemur,rfemur,ltibia,rtibia` for the
    /// Xsens DOT layout.
    #[arg(long, value_delimiter = ',')]
    devices: Option<Vec<String>>,
    /// The device giving the heading (one of --devices).
    #[arg(long, default_value = "pelvis")]
    heading_device: String,
    /// Posture encoding.
    #[arg(long, default_value = "euler")]
    features: FeatureEncoding,
    /// How translation is produced: manifold (the paper), contact (contact odometry) or hybrid
    /// (both, blended per cluster as training learned); contact and hybrid need the seven leg
    /// devices and segment lengths (or optical positions to fit them).
    #[arg(long, default_value = "manifold")]
    method: Method,
    /// Sensor error preset of the virtual devices.
    #[arg(long, default_value = "mems")]
    noise: NoisePreset,
    /// Seed of the sensor errors and of k-means.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output model file (.json).
    #[arg(long)]
    to: PathBuf,
    /// Also write the first training session here (.json/.csv), to inspect what was trained on.
    #[arg(long)]
    sample_session: Option<PathBuf>,
}

/// Runs `posetrack train`.
pub fn run(a: TrainArgs) -> Result<(), Box<dyn std::error::Error>> {
    let mut opts = LoadOptions::with_noise(a.noise, a.seed);
    opts.sensors.heading_device = a.heading_device.clone();
    if let Some(d) = &a.devices {
        opts.sensors.devices = d.clone();
        if !d.contains(&opts.sensors.heading_device) {
            return Err(format!(
                "--devices: the heading device {:?} must be one of them",
                opts.sensors.heading_device
            )
            .into());
        }
    }
    let mut files = a.files.clone();
    if a.s16 {
        let dir = a.data.join("cmu/subject16_snu_retargeted_30fps");
        files.extend(
            s16_locomotion()
                .iter()
                .map(|t| dir.join(format!("{t}.bvh"))),
        );
    }
    let sessions = files
        .iter()
        .map(|f| load_session(f, &opts))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(p) = &a.sample_session {
        write_session(p, &sessions[0])?;
    }
    let params = TrainParams {
        method: a.method,
        features: a.features,
        latent_dim: a.features.default_latent_dim(),
        seed: a.seed,
        ..TrainParams::default()
    };
    params.check()?;
    let refs: Vec<_> = sessions.iter().collect();
    let model = train(&refs, &params)?;
    std::fs::write(&a.to, model.to_json()).map_err(|e| format!("--to {}: {e}", a.to.display()))?;
    let names: Vec<&str> = model
        .features
        .devices
        .iter()
        .map(|d| d.name.as_str())
        .collect();
    eprintln!(
        "wrote {} ({} method, {} encoding, devices {}, {} clusters, {} training sessions)",
        a.to.display(),
        a.method,
        a.features,
        names.join(", "),
        model.clusters.len(),
        sessions.len()
    );
    Ok(())
}
