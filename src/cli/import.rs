//! `posetrack import`: mocap (BVH, ASF/AMC) to a capture session with virtual sensors, or a real
//! recording's vendor files (x-io, Xsens, with a C3D/TRC optical file) to a capture session,
//! written as the session's JSON or CSV form. Session files are converted between the two forms.

use crate::core::sensors::{NoisePreset, OrientationForm};
use crate::core::session::CaptureSession;
use crate::formats;
use crate::formats::import::{ImportOptions, Vertical, import};
use crate::protocols::{LoadOptions, load_session};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `posetrack import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The input: .bvh, .amc (with its .asf beside it or given by --asf), a session .json or
    /// .csv; or a real recording's files: x-IMU3 unit folders (or the folder holding them), an
    /// x-io inertial CSV, Xsens MT Manager .txt / DOT .csv files (or their folder), plus at most
    /// one .c3d or .trc optical file.
    #[arg(required = true, num_args = 1..)]
    files: Vec<PathBuf>,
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
    #[command(flatten)]
    vendor: VendorArgs,
}

/// Options of a real recording's import.
#[derive(Debug, Args)]
pub struct VendorArgs {
    /// Segment of a unit whose name does not say it, by unit name or serial:
    /// `--segment 00B42279=pelvis` (repeatable); `=ignore` leaves a unit out.
    #[arg(long = "segment", value_name = "UNIT=SEGMENT")]
    segments: Vec<String>,
    /// Grid rate in Hz (default: the fastest unit's).
    #[arg(long)]
    rate: Option<f64>,
    /// Longest packet-loss gap bridged by interpolation, seconds.
    #[arg(long, default_value_t = 0.1)]
    max_gap: f64,
    /// Sample rate of an x-IMU CSV that has packet numbers and no time.
    #[arg(long)]
    raw_rate: Option<f64>,
    /// Compute orientations with the AHRS from the raw gyroscope, accelerometer (and magnetometer)
    /// even where the unit recorded its own.
    #[arg(long)]
    ahrs: bool,
    /// Pelvis markers whose centroid is the optical root (comma-separated; default the first
    /// known set in the file: L_IAS/R_IAS/L_IPS/R_IPS, LASI/RASI/LPSI/RPSI, ASISl/..).
    #[arg(long, value_delimiter = ',')]
    pelvis_markers: Option<Vec<String>>,
    /// Vertical axis of the optical file: z or y (default z for C3D, y for TRC).
    #[arg(long)]
    vertical: Option<String>,
    /// Optical clock offset, seconds (optical time = IMU time + offset); default estimated.
    #[arg(long, allow_hyphen_values = true)]
    optical_offset: Option<f64>,
}

impl VendorArgs {
    /// The import options these arguments ask for.
    pub fn options(&self, name: String) -> Result<ImportOptions, String> {
        let mut o = ImportOptions::default();
        o.assemble.name = name;
        for s in &self.segments {
            let (unit, seg) = s
                .split_once('=')
                .ok_or_else(|| format!("--segment {s:?}: expected UNIT=SEGMENT"))?;
            o.assemble
                .segments
                .insert(unit.trim().to_string(), seg.trim().to_string());
        }
        if let Some(r) = self.rate
            && !(r.is_finite() && r > 0.0)
        {
            return Err(format!("--rate {r}: must be a positive number of Hz"));
        }
        if !(self.max_gap.is_finite() && self.max_gap > 0.0) {
            return Err(format!(
                "--max-gap {}: must be positive seconds",
                self.max_gap
            ));
        }
        o.assemble.rate_hz = self.rate;
        o.assemble.max_gap_s = self.max_gap;
        o.raw_rate_hz = self.raw_rate;
        o.pelvis_markers = self.pelvis_markers.clone();
        o.vertical = match self.vertical.as_deref() {
            None => None,
            Some("z" | "Z") => Some(Vertical::Z),
            Some("y" | "Y") => Some(Vertical::Y),
            Some(v) => return Err(format!("--vertical {v:?}: expected z or y")),
        };
        o.optical_offset_s = self.optical_offset;
        Ok(o)
    }

    /// Whether to drop the units' own orientations.
    pub fn force_ahrs(&self) -> bool {
        self.ahrs
    }
}

/// True when `files` are a real recording's vendor files rather than one mocap or session file.
pub fn is_vendor(files: &[PathBuf]) -> bool {
    let mocap = |p: &PathBuf| {
        let e = p
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        matches!(e.as_str(), "bvh" | "amc" | "json") || (e == "csv" && is_session_csv(p))
    };
    !(files.len() == 1 && mocap(&files[0]))
}

/// A CSV that neither vendor reader recognises is taken for the session's own CSV form.
fn is_session_csv(p: &std::path::Path) -> bool {
    crate::formats::xio::detect(p).is_none() && crate::formats::xsens::detect(p).is_none()
}

/// Reads a real recording (see [`VendorArgs`]) and prints what the import did.
pub fn import_vendor(
    files: &[PathBuf],
    vendor: &VendorArgs,
) -> Result<CaptureSession, Box<dyn std::error::Error>> {
    let name = files
        .first()
        .and_then(|f| f.file_stem())
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let opts = vendor.options(name)?;
    let imported = if vendor.force_ahrs() {
        let mut units = Vec::new();
        let mut optical = Vec::new();
        for f in files {
            let e = f
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase());
            if matches!(e.as_deref(), Some("c3d" | "trc")) {
                optical.push(f.clone());
            } else {
                let one = crate::formats::import::read_units(std::slice::from_ref(f), &opts)?;
                units.extend(one);
            }
        }
        for u in &mut units {
            u.orientation = None;
        }
        crate::formats::import::import_units(units, &optical, &opts)?
    } else {
        import(files, &opts)?
    };
    let r = &imported.report;
    for (p, what) in &r.inputs {
        eprintln!("read {} as {what}", p.display());
    }
    for d in &r.assemble.devices {
        eprintln!(
            "  {:<22} -> {:<7} orientation from {}, starts {:+.4} s, {} grid times missing",
            d.unit, d.segment, d.orientation_from, d.start_offset_s, d.missing
        );
    }
    eprintln!(
        "grid {:.3} Hz, {} frames ({} dropped in gaps)",
        1.0 / r.assemble.grid.dt,
        imported.session.frames.len(),
        r.assemble.frames_dropped
    );
    if let Some(o) = &r.optical {
        eprintln!(
            "optical root from {} ({}): offset {:+.4} s {}{}, {} frames outside it dropped",
            o.source.display(),
            o.markers.join(", "),
            o.offset_s,
            o.offset_from,
            o.offset_correlation
                .map(|c| format!(" (correlation {c:.2})"))
                .unwrap_or_default(),
            o.frames_dropped
        );
    }
    for w in &r.assemble.warnings {
        eprintln!("warning: {w}");
    }
    Ok(imported.session)
}

/// Runs `posetrack import`.
pub fn run(a: ImportArgs) -> Result<(), Box<dyn std::error::Error>> {
    let session = if is_vendor(&a.files) {
        import_vendor(&a.files, &a.vendor)?
    } else {
        import_mocap(&a)?
    };
    write_session(&a.to, &session)
}

/// One mocap or session file through the virtual sensors (or as it is).
fn import_mocap(a: &ImportArgs) -> Result<CaptureSession, Box<dyn std::error::Error>> {
    let mut opts = LoadOptions::with_noise(a.noise, a.seed);
    if let Some(d) = &a.devices {
        opts.sensors.devices = d.clone();
    }
    opts.sensors.heading_device = a.heading_device.clone();
    if a.euler {
        opts.sensors.form = OrientationForm::Euler;
    }
    opts.bvh_scale = a.scale;
    opts.asf = a.asf.clone();
    Ok(load_session(&a.files[0], &opts)?)
}

/// Writes `session` in the form the extension of `to` names.
pub fn write_session(
    to: &std::path::Path,
    session: &CaptureSession,
) -> Result<(), Box<dyn std::error::Error>> {
    let ext = to
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "json" => formats::json::write_session_json(to, session)?,
        "csv" => formats::csv::write_session_csv(to, session)?,
        _ => return Err(format!("--to {}: expected a .json or .csv file", to.display()).into()),
    }
    eprintln!(
        "wrote {} ({} frames, {:.2} s, {} devices)",
        to.display(),
        session.frames.len(),
        session.duration(),
        session.devices.len()
    );
    Ok(())
}
