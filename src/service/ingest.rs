//! Turning uploads into validated capture sessions: the session JSON, the documented CSV, or
//! mocap (BVH, ASF + AMC) through virtual sensors. Errors name the field and, for frames, the
//! frame index; nothing is stored until every session of an upload is valid.

use crate::core::sensors::{
    NoisePreset, OrientationForm, SensorError, VirtualSensorSpec, synthesize,
};
use crate::core::session::CaptureSession;
use crate::formats::asf_amc::{AsfError, AsfOptions, parse_amc, parse_asf};
use crate::formats::bvh::{BvhError, BvhOptions, parse_bvh};
use crate::formats::csv::session_from_csv;
use crate::formats::json::{FormatError, session_from_json, session_to_json};
use crate::service::error::{Location, ServiceError, ServiceResult};
use crate::storage::NewSession;

/// Uploads parsed at once (BVH and ASF/AMC through virtual sensors are CPU-bound: a 150 MB BVH
/// takes seconds of a core). One per core of the project's 2-core machines would leave nothing
/// for the live path, so one runs and the others wait for it, holding only their connection:
/// the body is read after the permit is granted.
pub const HEAVY_UPLOADS: usize = 1;
/// How long an upload waits for its turn before it is answered 503.
pub const UPLOAD_WAIT: std::time::Duration = std::time::Duration::from_secs(120);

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
pub fn format_error(file: &str, e: &FormatError) -> ServiceError {
    let field = match e {
        FormatError::Json { field, .. } | FormatError::Unwritable { field, .. } => field.clone(),
        FormatError::Csv { column, .. } => column.clone().unwrap_or_default(),
        FormatError::Invalid(s) => s.field(),
        FormatError::Io { .. } => String::new(),
    };
    ServiceError::invalid_at(
        Location {
            field,
            frame_index: e.frame_index(),
            file: Some(file.to_string()),
            line: e.line(),
        },
        format!("{file}: {e}"),
    )
}

/// The session JSON upload.
pub fn from_json(file: &str, text: &str) -> ServiceResult<CaptureSession> {
    session_from_json(text).map_err(|e| format_error(file, &e))
}

/// The CSV upload.
pub fn from_csv(file: &str, text: &str) -> ServiceResult<CaptureSession> {
    session_from_csv(text).map_err(|e| format_error(file, &e))
}

fn stem(file: &str) -> String {
    std::path::Path::new(file)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| file.to_string())
}

fn sensor_error(file: &str, e: SensorError) -> ServiceError {
    // A problem of the motion itself is reported on the sensor options, as the upload's request.
    let field = e.field().unwrap_or("devices").to_string();
    ServiceError::invalid_at(
        Location {
            field,
            file: Some(file.to_string()),
            ..Location::default()
        },
        format!("{file}: {e}"),
    )
}

/// A mocap file's parse error, with its line and frame.
fn mocap_error(
    field: &str,
    file: &str,
    e: &dyn std::fmt::Display,
    (line, frame_index): (Option<usize>, Option<usize>),
) -> ServiceError {
    ServiceError::invalid_at(
        Location {
            field: field.to_string(),
            file: Some(file.to_string()),
            line,
            frame_index,
        },
        format!("{file}: {e}"),
    )
}

/// Line and frame index of a BVH error, where it has them.
fn bvh_location(e: &BvhError) -> (Option<usize>, Option<usize>) {
    use BvhError as B;
    match e {
        B::WrongValueCount { line, frame, .. }
        | B::BadValue { line, frame, .. }
        | B::NonFiniteValue { line, frame, .. }
        | B::MovingJointTranslation { line, frame, .. } => (Some(*line), Some(*frame)),
        B::Syntax { line, .. }
        | B::Missing { line, .. }
        | B::UnbalancedBraces { line, .. }
        | B::UnknownChannel { line, .. }
        | B::DuplicateChannel { line, .. }
        | B::DuplicateJoint { line, .. }
        | B::BadNumber { line, .. }
        | B::NonFinite { line, .. }
        | B::BadFrameTime { line, .. }
        | B::FrameCountMismatch { line, .. } => (Some(*line), None),
        _ => (None, None),
    }
}

/// Line and frame index of an ASF/AMC error, where it has them.
fn asf_location(e: &AsfError) -> (Option<usize>, Option<usize>) {
    use AsfError as A;
    match e {
        A::FrameNumber { line, frame, .. }
        | A::UnknownBone { line, frame, .. }
        | A::DuplicateBoneInFrame { line, frame, .. }
        | A::MissingBone { line, frame, .. }
        | A::WrongValueCount { line, frame, .. }
        | A::BadValue { line, frame, .. } => (Some(*line), Some(*frame)),
        A::AsfSyntax { line, .. }
        | A::AsfMissing { line, .. }
        | A::AsfNumber { line, .. }
        | A::DuplicateBone { line, .. }
        | A::UndefinedBone { line, .. }
        | A::Hierarchy { line, .. }
        | A::AmcSyntax { line, .. } => (Some(*line), None),
        _ => (None, None),
    }
}

/// A session name must be a valid name (a file stem may not be: `"` and control characters are
/// refused rather than stored).
fn session_name(opts: &MocapOptions, file: &str) -> ServiceResult<String> {
    let name = opts.name.clone().unwrap_or_else(|| stem(file));
    super::limits::check_name(if opts.name.is_some() { "name" } else { "file" }, &name)?;
    Ok(name)
}

/// A BVH upload through virtual sensors.
pub fn from_bvh(file: &str, text: &str, opts: &MocapOptions) -> ServiceResult<CaptureSession> {
    let scale = opts.scale.unwrap_or(BvhOptions::default().scale);
    let name = session_name(opts, file)?;
    let m = parse_bvh(text, &BvhOptions { scale })
        .map_err(|e| mocap_error("bvh", file, &e, bvh_location(&e)))?;
    synthesize(&m, &opts.spec(), &name).map_err(|e| sensor_error(file, e))
}

/// An ASF + AMC upload through virtual sensors.
pub fn from_asf_amc(
    asf_file: &str,
    asf: &str,
    amc_file: &str,
    amc: &str,
    opts: &MocapOptions,
) -> ServiceResult<CaptureSession> {
    let ao = AsfOptions::default();
    let name = session_name(opts, amc_file)?;
    let sk = parse_asf(asf, &ao).map_err(|e| mocap_error("asf", asf_file, &e, asf_location(&e)))?;
    let m =
        parse_amc(amc, &sk, &ao).map_err(|e| mocap_error("amc", amc_file, &e, asf_location(&e)))?;
    synthesize(&m, &opts.spec(), &name).map_err(|e| sensor_error(amc_file, e))
}

/// Validates a session and prepares its row: the body is the engine's JSON export.
pub fn prepare(file: &str, source: &str, s: &CaptureSession) -> ServiceResult<NewSession> {
    super::limits::check_name("name", &s.name).map_err(|e| match e {
        ServiceError::Invalid { message, .. } => ServiceError::invalid_at(
            Location {
                field: "name".into(),
                file: Some(file.to_string()),
                ..Location::default()
            },
            format!("{file}: session {message}"),
        ),
        other => other,
    })?;
    s.validate().map_err(|e| {
        ServiceError::invalid_at(
            Location {
                field: e.field(),
                frame_index: e.frame_index(),
                file: Some(file.to_string()),
                line: None,
            },
            format!("{file}: {e}"),
        )
    })?;
    let times: Vec<f64> = s.frames.iter().map(|f| f.t).collect();
    crate::core::sync::check_seconds(&times).map_err(|m| {
        ServiceError::invalid_at(
            Location {
                field: "frames[].t".into(),
                file: Some(file.to_string()),
                ..Location::default()
            },
            format!("{file}: frames: {m}"),
        )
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

/// An upload as the HTTP layer read it: the files' bytes, not yet parsed.
#[derive(Clone, Debug, Default)]
pub struct Upload {
    /// `(file name, bytes)` of `.bvh`, `.json` or `.csv` files.
    pub files: Vec<(String, bytes::Bytes)>,
    /// An ASF skeleton and its AMC motions.
    pub asf: Option<(String, bytes::Bytes)>,
    pub amcs: Vec<(String, bytes::Bytes)>,
    pub opts: MocapOptions,
    /// `(path inside the recording, bytes)` of a real recording's files: one session.
    pub recording: Vec<(String, bytes::Bytes)>,
    pub recording_opts: super::recording::RecordingOptions,
}

/// The kind of a file, by its extension.
fn source_of(file: &str) -> ServiceResult<&'static str> {
    let ext = std::path::Path::new(file)
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "bvh" => Ok("bvh"),
        "json" => Ok("json"),
        "csv" => Ok("csv"),
        _ => Err(ServiceError::invalid_at(
            Location {
                field: "file".into(),
                file: Some(file.to_string()),
                ..Location::default()
            },
            format!(
                "{file}: unknown file type; expected .bvh, .json or .csv (ASF/AMC go in the asf \
                 and amc parts)"
            ),
        )),
    }
}

/// UTF-8 text of an uploaded part, without copying the bytes.
fn text(field: &str, file: &str, b: bytes::Bytes) -> ServiceResult<String> {
    String::from_utf8(Vec::from(b)).map_err(|e| {
        ServiceError::invalid_at(
            Location {
                field: field.to_string(),
                file: Some(file.to_string()),
                ..Location::default()
            },
            format!(
                "{file}: not UTF-8 text (invalid byte at offset {})",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

impl Upload {
    /// Checks the shape of the upload (which parts go together) before any parsing.
    pub fn check(&self) -> ServiceResult<()> {
        if !self.recording.is_empty() {
            if !self.files.is_empty() || self.asf.is_some() || !self.amcs.is_empty() {
                return Err(ServiceError::invalid(
                    "recording",
                    "a recording upload holds one recording's files only (no file, asf or amc parts)",
                ));
            }
            for (name, _) in &self.recording {
                super::recording::part_path(name)?;
            }
            return Ok(());
        }
        if self.asf.is_some() == self.amcs.is_empty() {
            return Err(ServiceError::invalid(
                if self.asf.is_some() { "amc" } else { "asf" },
                "an ASF skeleton needs at least one amc part, and amc parts need the asf part",
            ));
        }
        if self.files.is_empty() && self.amcs.is_empty() {
            return Err(ServiceError::invalid("file", "no file in the upload"));
        }
        if self.opts.name.is_some() && self.files.len() + self.amcs.len() > 1 {
            return Err(ServiceError::invalid(
                "name",
                "name can only be given for a single file",
            ));
        }
        for (f, _) in &self.files {
            source_of(f)?;
        }
        Ok(())
    }

    /// Parses and validates every session (CPU-bound: call off the async runtime). Each file's
    /// text is dropped as soon as its session is made, so peak memory is about one file's text
    /// and its session on top of the upload's bytes.
    pub fn sessions(self) -> ServiceResult<Vec<NewSession>> {
        self.check()?;
        if !self.recording.is_empty() {
            let mut ro = self.recording_opts;
            ro.name = ro.name.or(self.opts.name);
            let s = super::recording::session_of(self.recording, &ro)?;
            let file = s.name.clone();
            return Ok(vec![prepare(&file, "recording", &s)?]);
        }
        let mut out = Vec::new();
        for (f, bytes) in self.files {
            let source = source_of(&f)?;
            let t = text("file", &f, bytes)?;
            let s = match source {
                "bvh" => from_bvh(&f, &t, &self.opts)?,
                "json" => from_json(&f, &t)?,
                _ => from_csv(&f, &t)?,
            };
            drop(t);
            out.push(prepare(&f, source, &s)?);
        }
        if let Some((af, abytes)) = self.asf {
            let atext = text("asf", &af, abytes)?;
            for (mf, mbytes) in self.amcs {
                let mtext = text("amc", &mf, mbytes)?;
                let s = from_asf_amc(&af, &atext, &mf, &mtext, &self.opts)?;
                drop(mtext);
                out.push(prepare(&mf, "asf_amc", &s)?);
            }
        }
        Ok(out)
    }
}

/// A session file sent as the whole body (`application/json` or `text/csv`).
pub fn body_session(source: &'static str, bytes: bytes::Bytes) -> ServiceResult<NewSession> {
    let t = text("body", "body", bytes)?;
    let s = if source == "csv" {
        from_csv("body", &t)?
    } else {
        from_json("body", &t)?
    };
    drop(t);
    prepare("body", source, &s)
}

/// Waits for a turn to parse a heavy upload (see [`HEAVY_UPLOADS`]); 503 after [`UPLOAD_WAIT`].
pub async fn permit(state: &super::AppState) -> ServiceResult<tokio::sync::OwnedSemaphorePermit> {
    match tokio::time::timeout(UPLOAD_WAIT, state.uploads.clone().acquire_owned()).await {
        Ok(Ok(p)) => Ok(p),
        Ok(Err(_)) => Err(ServiceError::internal("the upload semaphore is closed")),
        Err(_) => Err(ServiceError::Busy(format!(
            "the service is busy with other uploads; waited {} s, try again later",
            UPLOAD_WAIT.as_secs()
        ))),
    }
}

/// Parses sessions off the async runtime and stores them, all or none.
pub async fn store_upload<F>(
    state: &super::AppState,
    subject_id: i64,
    parse: F,
    idem: Option<&super::idempotency::IdemRequest>,
) -> ServiceResult<Vec<crate::storage::SessionRow>>
where
    F: FnOnce() -> ServiceResult<Vec<NewSession>> + Send + 'static,
{
    let sessions = tokio::task::spawn_blocking(parse)
        .await
        .map_err(|e| ServiceError::internal(format!("upload task: {e}")))??;
    let rows = state
        .store
        .insert_sessions(subject_id, &sessions, idem.map(|r| &r.claim))
        .await?;
    Ok(rows)
}
