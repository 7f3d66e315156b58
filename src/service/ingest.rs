//! Turning uploads into validated capture sessions: the session JSON, the documented CSV, or
//! mocap (BVH, ASF + AMC) through virtual sensors. Errors name the field and, for frames, the
//! frame index; nothing is stored until every session of an upload is valid.

use crate::core::sensors::{
    NoisePreset, OrientationForm, SensorError, VirtualSensorSpec, synthesize,
};
use crate::core::session::CaptureSession;
use crate::formats::asf_amc::{AsfOptions, parse_amc, parse_asf};
use crate::formats::bvh::{BvhOptions, parse_bvh};
use crate::formats::csv::session_from_csv;
use crate::formats::json::{FormatError, session_from_json, session_to_json};
use crate::http::error::ApiError;
use crate::storage::NewSession;

/// Virtual-sensor options of a mocap upload (multipart text fields of the same names).
#[derive(Clone, Debug, Default)]
pub struct MocapOptions {
    /// Comma-separated segment names (default: the seven of BENCHMARK.md).
    pub devices: Option<Vec<String>>,
    pub heading_device: Option<String>,
    pub noise: Option<NoisePreset>,
    pub seed: Option<u64>,
    /// `quat` (default) or `euler`.
    pub form: Option<OrientationForm>,
    /// Metres per BVH unit (default 0.01, centimetres).
    pub scale: Option<f64>,
    /// Session name (default: the file name without extension, which also selects the noise
    /// stream, exactly as `posetrack import` and `posetrack eval` name trials).
    pub name: Option<String>,
}

impl MocapOptions {
    fn spec(&self) -> VirtualSensorSpec {
        let mut spec = VirtualSensorSpec::default();
        if let Some(d) = &self.devices {
            spec.devices = d.clone();
        }
        if let Some(h) = &self.heading_device {
            spec.heading_device = h.clone();
        }
        if let Some(n) = self.noise {
            spec.noise = n;
        }
        if let Some(s) = self.seed {
            spec.seed = s;
        }
        if let Some(f) = self.form {
            spec.form = f;
        }
        spec
    }
}

/// The error of a session file, as the API reports it (field, frame index, line).
pub fn format_error(file: &str, e: &FormatError) -> ApiError {
    let field = match e {
        FormatError::Json { field, .. } | FormatError::Unwritable { field, .. } => field.clone(),
        FormatError::Csv { column, .. } => column.clone().unwrap_or_default(),
        FormatError::Invalid(s) => s.field(),
        FormatError::Io { .. } => String::new(),
    };
    let mut err = ApiError::invalid_frame(field, e.frame_index(), format!("{file}: {e}"));
    err = err.with("file", file);
    if let Some(l) = e.line() {
        err = err.with("line", l);
    }
    err
}

/// The session JSON upload.
pub fn from_json(file: &str, text: &str) -> Result<CaptureSession, ApiError> {
    session_from_json(text).map_err(|e| format_error(file, &e))
}

/// The CSV upload.
pub fn from_csv(file: &str, text: &str) -> Result<CaptureSession, ApiError> {
    session_from_csv(text).map_err(|e| format_error(file, &e))
}

fn stem(file: &str) -> String {
    std::path::Path::new(file)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| file.to_string())
}

fn sensor_error(file: &str, e: SensorError) -> ApiError {
    // A problem of the motion itself is reported on the sensor options, as the upload's request.
    let field = e.field().unwrap_or("devices");
    ApiError::invalid(field, format!("{file}: {e}")).with("file", file)
}

/// A BVH upload through virtual sensors.
pub fn from_bvh(file: &str, text: &str, opts: &MocapOptions) -> Result<CaptureSession, ApiError> {
    let scale = opts.scale.unwrap_or(BvhOptions::default().scale);
    let m = parse_bvh(text, &BvhOptions { scale })
        .map_err(|e| ApiError::invalid("bvh", format!("{file}: {e}")).with("file", file))?;
    let name = opts.name.clone().unwrap_or_else(|| stem(file));
    synthesize(&m, &opts.spec(), &name).map_err(|e| sensor_error(file, e))
}

/// An ASF + AMC upload through virtual sensors.
pub fn from_asf_amc(
    asf_file: &str,
    asf: &str,
    amc_file: &str,
    amc: &str,
    opts: &MocapOptions,
) -> Result<CaptureSession, ApiError> {
    let ao = AsfOptions::default();
    let sk = parse_asf(asf, &ao)
        .map_err(|e| ApiError::invalid("asf", format!("{asf_file}: {e}")).with("file", asf_file))?;
    let m = parse_amc(amc, &sk, &ao)
        .map_err(|e| ApiError::invalid("amc", format!("{amc_file}: {e}")).with("file", amc_file))?;
    let name = opts.name.clone().unwrap_or_else(|| stem(amc_file));
    synthesize(&m, &opts.spec(), &name).map_err(|e| sensor_error(amc_file, e))
}

/// Validates a session and prepares its row: the body is the engine's JSON export.
pub fn prepare(file: &str, source: &str, s: &CaptureSession) -> Result<NewSession, ApiError> {
    s.validate().map_err(|e| {
        ApiError::invalid_frame(e.field(), e.frame_index(), format!("{file}: {e}"))
            .with("file", file)
    })?;
    let distance = if s.has_ground_truth() {
        Some(s.distance_travelled())
    } else {
        None
    };
    Ok(NewSession {
        name: s.name.clone(),
        source: source.to_string(),
        frames: s.frames.len() as i64,
        duration_s: s.duration(),
        devices: s.devices.iter().map(|d| d.name.clone()).collect(),
        distance_m: distance,
        has_ground_truth: s.has_ground_truth(),
        has_acceleration: s.has_acceleration(),
        body: session_to_json(s),
    })
}
