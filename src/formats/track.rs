//! Tracks: the positions a model's tracker gives, frame by frame, for a session without (or
//! with) ground truth, and their three written forms: CSV, JSON and GeoJSON (RFC 7946).
//!
//! A [`Track`] is plain data: per frame the time `t` (seconds, the session's clock), the position
//! `x, y, z` in metres, the `heading` in radians, the tracker's flags (`cluster`: the cluster
//! chosen for the interval ending at the frame, none on the first frame and on gaps; `gap`: the
//! interval was longer than the model's gap limit and was not integrated, the position is held),
//! and the estimate's uncertainty (`sigma_m`, the radial RMS horizontal error in metres; `cov`,
//! the horizontal covariance `[xx, xy, yy]` in m^2; `novelty` and `novel`, how unlike training the
//! posture change is; all zero for a model without an error model).
//! [`track_session`] makes one by running [`Tracker`] over every frame of a session, exactly as
//! evaluation does. Nothing here does I/O but [`write_track_file`].
//!
//! # The local frame: NWU
//!
//! Positions are in the posetrack world frame, which the real-sensor importers produce for real
//! devices (x-io and Xsens MTw earth frames are NWU; DOT's ENU is turned into it): **x north,
//! y west, z up**, metres from the start. The heading is the yaw of the heading device's forward
//! axis, counter-clockwise seen from above, 0 facing north (+x) and `pi / 2` facing west (+y); a
//! compass bearing (clockwise from north) is `-heading`. Sessions from mocap (virtual sensors)
//! have no geographic frame; their x and y are the capture volume's.
//!
//! # CSV (`posetrack-track v2`)
//!
//! ```text
//! # posetrack-track v2
//! # name: walk-01
//! t,x,y,z,heading,cluster,gap,sigma_m,cov_xx,cov_xy,cov_yy,novelty,novel
//! 0,0,0,0,0.25,,0,0,0,0,0,0,0
//! 0.01,0.0121,-0.0003,0.0001,0.2501,17,0,0.0014,0.000001,0,0.000001,0.4,0
//! 1.7,0.0121,-0.0003,0.0001,0.31,,1,0.0014,0.000001,0,0.000001,0,0
//! ```
//!
//! The magic line first, then optionally `# name: <text>` (the rest of the line, spaces around it
//! ignored; a name's control characters are written as spaces, the one thing that does not
//! round-trip), then exactly this header and one row per frame. `cluster` is empty when there is
//! none, `gap` and `novel` are `0` or `1`. Version 1 (`# posetrack-track v1`, the header without
//! the last six columns, written before estimates carried their uncertainty) is read too, with
//! zero uncertainty. Numbers are written in Rust's shortest round-trip form (plain
//! decimal when the magnitude is zero or in `[1e-6, 1e21)`, scientific otherwise), so a track
//! read back is the same track, every `f64` bit for bit. Lines end with `\n` (`\r\n` is read).
//!
//! # JSON
//!
//! ```text
//! {"format_version": 2, "name": "walk-01", "points": [
//! {"t":0.0,"x":0.0,"y":0.0,"z":0.0,"heading":0.25,"cluster":null,"gap":false,"sigma_m":0.0,"cov":[0.0,0.0,0.0],"novelty":0.0,"novel":false},
//! ...
//! ]}
//! ```
//!
//! One point per line; numbers as serde_json writes them (shortest round-trip), read back exactly.
//! A version-1 document (points without the uncertainty) reads with zero uncertainty, as version 2.
//!
//! # GeoJSON
//!
//! A `FeatureCollection` with one `Feature`: a `LineString` (a `Point` for a one-frame track) of
//! `[longitude, latitude, height]` positions in WGS84 degrees and metres, one per frame, and as
//! properties the name, the frame times (`times`, seconds), the summary, the origin and the local
//! frame, and per frame `sigma_m` and `novel` (arrays beside `times`). GeoJSON needs geographic coordinates, so it needs an [`Origin`]: the WGS84 latitude,
//! longitude and ellipsoidal height of the track's start (its local `(0, 0, 0)`); without one
//! it is refused ([`TrackFormatError::NeedsOrigin`]).
//!
//! Local metres become degrees by a **local tangent-plane approximation**: with the WGS84
//! meridian radius `M` and prime-vertical radius `N` at the origin's latitude `phi0` (and its
//! height `h0`),
//!
//! ```text
//!     lat = lat0 + x / (M + h0)                    (radians; x is north)
//!     lon = lon0 - y / ((N + h0) cos phi0)         (y is west, so east is -y)
//!     height = h0 + z
//! ```
//!
//! Against the exact conversion of a point on the tangent plane (local east-north-up, through
//! Earth-centred coordinates to geodetic ones), the horizontal error at a distance `d` from the
//! origin is at most `0.58 d^2 tan|phi0| / R + d^3 / R^2` with `R` = 6,371 km (the second-order
//! terms, derived in the tests and checked there against the exact conversion): **0.8 m at 3 km
//! and 2.3 m at 5 km at 45 degrees of latitude**, 1.4 m and 3.9 m at 60 degrees, under 1 cm at
//! the equator. A track drifts by a few percent of the distance walked (tens to hundreds of
//! metres over kilometres), far more. The height is the origin's plus `z`: a walker follows the
//! ground, not the tangent plane, which rises `d^2 / 2R` above the ellipsoid (0.7 m at 3 km).
//! Origins within 5 degrees of a pole are refused (there `tan phi0` grows without bound).
//! Coordinates are rounded to 1e-8 degree (about 1 mm) and heights to 1 mm.

use crate::core::math::EulerConvention;
use crate::core::model::TranslationModel;
use crate::core::session::{CaptureSession, Orientation, SessionError};
use crate::core::tracker::{Estimate, Sample, TrackError, Tracker, TrackerConfig};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;
use std::str::FromStr;

/// The version of the track's JSON form written by this build (1 is read too).
pub const TRACK_FORMAT_VERSION: u32 = 2;

/// The first line of a track CSV.
pub const TRACK_CSV_MAGIC: &str = "# posetrack-track v2";

/// The header row of a track CSV.
pub const TRACK_CSV_HEADER: &str =
    "t,x,y,z,heading,cluster,gap,sigma_m,cov_xx,cov_xy,cov_yy,novelty,novel";

/// The first line and header of a version-1 track CSV (read, never written).
pub const TRACK_CSV_MAGIC_V1: &str = "# posetrack-track v1";
pub const TRACK_CSV_HEADER_V1: &str = "t,x,y,z,heading,cluster,gap";

/// WGS84 semi-major axis, metres.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

/// The largest origin latitude (degrees) the tangent-plane approximation is used at.
pub const MAX_ORIGIN_LATITUDE_DEG: f64 = 85.0;

/// Largest origin height magnitude, metres (above any mountain, below any orbit).
pub const MAX_ORIGIN_HEIGHT_M: f64 = 100_000.0;

/// One frame of a track.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackPoint {
    /// Time, seconds (the session's clock).
    pub t: f64,
    /// Position in metres: north.
    pub x: f64,
    /// West.
    pub y: f64,
    /// Up.
    pub z: f64,
    /// Heading, radians, counter-clockwise from north.
    pub heading: f64,
    /// The cluster chosen for the interval ending here; none on the first frame and on gaps.
    #[serde(default)]
    pub cluster: Option<u32>,
    /// The interval ending here was a gap (not integrated; the position is held).
    #[serde(default)]
    pub gap: bool,
    /// The radial RMS horizontal error the model expects, metres (0 in version 1).
    #[serde(default)]
    pub sigma_m: f64,
    /// The horizontal covariance `[xx, xy, yy]`, m^2.
    #[serde(default)]
    pub cov: [f64; 3],
    /// Distance to the nearest cluster centre over that cluster's RMS member distance.
    #[serde(default)]
    pub novelty: f64,
    /// `novelty` above the model's threshold.
    #[serde(default)]
    pub novel: bool,
}

impl From<&Estimate> for TrackPoint {
    fn from(e: &Estimate) -> TrackPoint {
        TrackPoint {
            t: e.t,
            x: e.position[0],
            y: e.position[1],
            z: e.position[2],
            heading: e.heading,
            cluster: e.cluster,
            gap: e.gap,
            sigma_m: e.sigma_m,
            cov: e.cov,
            novelty: e.novelty,
            novel: e.novel,
        }
    }
}

/// A tracked session: its name and one point per frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Track {
    /// [`TRACK_FORMAT_VERSION`] when written by this build.
    pub format_version: u32,
    /// The session's name.
    #[serde(default)]
    pub name: String,
    /// The frames, in time order.
    pub points: Vec<TrackPoint>,
}

/// Frames, duration, path length, mean speed and gaps of a track.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct TrackSummary {
    pub frames: usize,
    /// Last time minus first, seconds.
    pub duration_s: f64,
    /// Horizontal length of the path, metres.
    pub path_length_m: f64,
    /// Path length over duration, m/s; null for a track of no duration.
    pub mean_speed_m_s: Option<f64>,
    /// Intervals longer than the model's gap limit (not integrated).
    pub gaps: usize,
}

impl Track {
    /// A track of the tracker's estimates.
    pub fn from_estimates(name: &str, estimates: &[Estimate]) -> Track {
        Track {
            format_version: TRACK_FORMAT_VERSION,
            name: name.to_string(),
            points: estimates.iter().map(TrackPoint::from).collect(),
        }
    }

    /// Checks the track and names the first bad field: the version, at least one point, every
    /// number finite, times strictly increasing.
    pub fn validate(&self) -> Result<(), TrackFormatError> {
        if self.format_version != TRACK_FORMAT_VERSION {
            return Err(invalid(
                "format_version",
                format!(
                    "unsupported version {}, this build reads {TRACK_FORMAT_VERSION}",
                    self.format_version
                ),
            ));
        }
        if self.points.is_empty() {
            return Err(invalid("points", "a track has at least one point"));
        }
        let mut prev = f64::NEG_INFINITY;
        for (i, p) in self.points.iter().enumerate() {
            for (name, v) in [
                ("t", p.t),
                ("x", p.x),
                ("y", p.y),
                ("z", p.z),
                ("heading", p.heading),
                ("sigma_m", p.sigma_m),
                ("cov[0]", p.cov[0]),
                ("cov[1]", p.cov[1]),
                ("cov[2]", p.cov[2]),
                ("novelty", p.novelty),
            ] {
                if !v.is_finite() {
                    return Err(invalid(
                        format!("points[{i}].{name}"),
                        format!("must be a finite number, got {v}"),
                    ));
                }
            }
            if p.t <= prev {
                return Err(invalid(
                    format!("points[{i}].t"),
                    format!("times must increase: {} follows {prev}", p.t),
                ));
            }
            prev = p.t;
        }
        Ok(())
    }

    /// The summary (a track of no points has zero frames, duration and length).
    pub fn summary(&self) -> TrackSummary {
        let (first, last) = match (self.points.first(), self.points.last()) {
            (Some(a), Some(b)) => (a.t, b.t),
            _ => (0.0, 0.0),
        };
        let duration_s = last - first;
        let path_length_m: f64 = self
            .points
            .windows(2)
            .map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y))
            .sum();
        TrackSummary {
            frames: self.points.len(),
            duration_s,
            path_length_m,
            mean_speed_m_s: (duration_s > 0.0).then(|| path_length_m / duration_s),
            gaps: self.points.iter().filter(|p| p.gap).count(),
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Errors

/// What is wrong with a track, its text, or a request to write it. Each names the field (or the
/// line and column of the text).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrackFormatError {
    /// A field of the track is wrong (`points[12].t`).
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    /// The CSV text is malformed.
    #[error("CSV line {line}: {message}")]
    Csv {
        line: usize,
        column: Option<String>,
        message: String,
    },
    /// The JSON text is malformed.
    #[error("JSON line {line} column {column}: {field}: {message}")]
    Json {
        field: String,
        message: String,
        line: usize,
        column: usize,
    },
    /// GeoJSON was asked for without an origin.
    #[error(
        "origin: GeoJSON needs the WGS84 origin of the track (LAT,LON[,HEIGHT]): the track is in \
         local metres (x north, y west, z up) and GeoJSON in longitude and latitude"
    )]
    NeedsOrigin,
    /// An origin that does not parse or is out of range.
    #[error("origin: {0}")]
    Origin(String),
    /// A file could not be written.
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

impl TrackFormatError {
    /// The offending field (`points[3].x`, `origin`, a CSV column, or `body`).
    pub fn field(&self) -> String {
        match self {
            TrackFormatError::Invalid { field, .. } | TrackFormatError::Json { field, .. } => {
                field.clone()
            }
            TrackFormatError::Csv { column, .. } => column.clone().unwrap_or_else(|| "body".into()),
            TrackFormatError::NeedsOrigin | TrackFormatError::Origin(_) => "origin".into(),
            TrackFormatError::Io { .. } => "path".into(),
        }
    }
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> TrackFormatError {
    TrackFormatError::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

// ------------------------------------------------------------------------------------------------
// Formats

/// The three written forms.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum TrackFormat {
    /// `posetrack-track v1` CSV.
    #[default]
    Csv,
    /// The track's JSON.
    Json,
    /// RFC 7946 GeoJSON (needs an origin).
    Geojson,
}

impl TrackFormat {
    /// The format a file name's extension (`.csv`, `.json`, `.geojson`) says, if any.
    pub fn from_path(path: &Path) -> Option<TrackFormat> {
        let ext = path.extension()?.to_string_lossy().to_ascii_lowercase();
        ext.parse().ok()
    }

    /// The file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            TrackFormat::Csv => "csv",
            TrackFormat::Json => "json",
            TrackFormat::Geojson => "geojson",
        }
    }

    /// The media type.
    pub fn content_type(self) -> &'static str {
        match self {
            TrackFormat::Csv => "text/csv",
            TrackFormat::Json => "application/json",
            TrackFormat::Geojson => "application/geo+json",
        }
    }
}

impl FromStr for TrackFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<TrackFormat, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "csv" => Ok(TrackFormat::Csv),
            "json" => Ok(TrackFormat::Json),
            "geojson" => Ok(TrackFormat::Geojson),
            other => Err(format!(
                "unknown track format {other:?}: expected csv, json or geojson"
            )),
        }
    }
}

/// The track in `format` (GeoJSON needs `origin`). Validates the track first.
pub fn write_track(
    track: &Track,
    format: TrackFormat,
    origin: Option<&Origin>,
) -> Result<String, TrackFormatError> {
    match format {
        TrackFormat::Csv => track_to_csv(track),
        TrackFormat::Json => track_to_json(track),
        TrackFormat::Geojson => {
            track_to_geojson(track, origin.ok_or(TrackFormatError::NeedsOrigin)?)
        }
    }
}

/// Writes the track to `path` in the format its extension names (`.csv`, `.json`, `.geojson`).
pub fn write_track_file(
    path: &Path,
    track: &Track,
    origin: Option<&Origin>,
) -> Result<TrackFormat, TrackFormatError> {
    let format = TrackFormat::from_path(path).ok_or_else(|| {
        invalid(
            "path",
            format!(
                "{}: expected a .csv, .json or .geojson file",
                path.display()
            ),
        )
    })?;
    let text = write_track(track, format, origin)?;
    std::fs::write(path, text).map_err(|source| TrackFormatError::Io {
        path: path.display().to_string(),
        source,
    })?;
    Ok(format)
}

/// Appends `x` in the shortest form that reads back to the same `f64` (as the session CSV).
fn push_f64(out: &mut String, x: f64) {
    let a = x.abs();
    if a == 0.0 || (1e-6..1e21).contains(&a) {
        write!(out, "{x}").expect("writing to a String");
    } else {
        write!(out, "{x:e}").expect("writing to a String");
    }
}

/// The track as CSV (see the module documentation).
pub fn track_to_csv(track: &Track) -> Result<String, TrackFormatError> {
    track.validate()?;
    let mut out = String::with_capacity(64 + track.points.len() * 120);
    out.push_str(TRACK_CSV_MAGIC);
    out.push('\n');
    let name: String = track
        .name
        .chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect();
    let name = name.trim();
    if !name.is_empty() {
        writeln!(out, "# name: {name}").expect("writing to a String");
    }
    out.push_str(TRACK_CSV_HEADER);
    out.push('\n');
    for p in &track.points {
        for v in [p.t, p.x, p.y, p.z, p.heading] {
            push_f64(&mut out, v);
            out.push(',');
        }
        if let Some(c) = p.cluster {
            write!(out, "{c}").expect("writing to a String");
        }
        out.push_str(if p.gap { ",1" } else { ",0" });
        for v in [p.sigma_m, p.cov[0], p.cov[1], p.cov[2], p.novelty] {
            out.push(',');
            push_f64(&mut out, v);
        }
        out.push_str(if p.novel { ",1\n" } else { ",0\n" });
    }
    Ok(out)
}

fn csv_err(line: usize, column: Option<&str>, message: impl Into<String>) -> TrackFormatError {
    TrackFormatError::Csv {
        line,
        column: column.map(str::to_string),
        message: message.into(),
    }
}

/// Reads a track CSV (see the module documentation) and validates it. Errors name the line and
/// the column.
pub fn track_from_csv(text: &str) -> Result<Track, TrackFormatError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .split('\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
        .filter(|(_, l)| !l.trim().is_empty());
    let expected = match lines.next() {
        Some((_, l)) if l.trim() == TRACK_CSV_MAGIC => TRACK_CSV_HEADER,
        Some((_, l)) if l.trim() == TRACK_CSV_MAGIC_V1 => TRACK_CSV_HEADER_V1,
        Some((n, _)) => {
            return Err(csv_err(
                n,
                None,
                format!("the first line must be {TRACK_CSV_MAGIC:?} (or {TRACK_CSV_MAGIC_V1:?})"),
            ));
        }
        None => return Err(csv_err(1, None, "the text is empty")),
    };
    let mut name = String::new();
    let mut header = None;
    for (n, l) in lines.by_ref() {
        if let Some(meta) = l.trim().strip_prefix('#') {
            match meta.split_once(':') {
                Some((k, v)) if k.trim() == "name" && name.is_empty() => {
                    name = v.trim().to_string()
                }
                _ => {
                    return Err(csv_err(
                        n,
                        None,
                        format!("unexpected metadata line {l:?}: only one \"# name: ...\" line"),
                    ));
                }
            }
            continue;
        }
        header = Some((n, l));
        break;
    }
    let Some((hn, h)) = header else {
        return Err(csv_err(1, None, "no header row"));
    };
    let cols: Vec<&str> = h.split(',').map(str::trim).collect();
    if cols.join(",") != expected {
        return Err(csv_err(
            hn,
            None,
            format!("the header must be {expected:?}, got {h:?}"),
        ));
    }
    let mut points = Vec::new();
    for (n, l) in lines {
        points.push(csv_row(n, l, points.len(), expected)?);
    }
    let track = Track {
        format_version: TRACK_FORMAT_VERSION,
        name,
        points,
    };
    track.validate()?;
    Ok(track)
}

fn csv_row(n: usize, l: &str, frame: usize, header: &str) -> Result<TrackPoint, TrackFormatError> {
    let cells: Vec<&str> = l.split(',').map(str::trim).collect();
    let names: Vec<&str> = header.split(',').collect();
    if cells.len() != names.len() {
        return Err(csv_err(
            n,
            None,
            format!(
                "frame {frame}: {} cells, the header has {}",
                cells.len(),
                names.len()
            ),
        ));
    }
    let mut nums = [0.0f64; 5];
    for (k, v) in nums.iter_mut().enumerate() {
        *v = cells[k].parse().map_err(|_| {
            csv_err(
                n,
                Some(names[k]),
                format!("frame {frame}: {}: not a number: {:?}", names[k], cells[k]),
            )
        })?;
    }
    let cluster = match cells[5] {
        "" => None,
        c => Some(c.parse::<u32>().map_err(|_| {
            csv_err(
                n,
                Some("cluster"),
                format!("frame {frame}: cluster: not a cluster index or empty: {c:?}"),
            )
        })?),
    };
    let flag = |k: usize| match cells[k] {
        "0" => Ok(false),
        "1" => Ok(true),
        g => Err(csv_err(
            n,
            Some(names[k]),
            format!("frame {frame}: {}: expected 0 or 1, got {g:?}", names[k]),
        )),
    };
    let gap = flag(6)?;
    // Version 2's uncertainty (version 1 has none: zeros).
    let mut unc = [0.0f64; 5];
    let mut novel = false;
    if names.len() > 7 {
        for (k, v) in unc.iter_mut().enumerate() {
            *v = cells[7 + k].parse().map_err(|_| {
                csv_err(
                    n,
                    Some(names[7 + k]),
                    format!(
                        "frame {frame}: {}: not a number: {:?}",
                        names[7 + k],
                        cells[7 + k]
                    ),
                )
            })?;
        }
        novel = flag(12)?;
    }
    Ok(TrackPoint {
        t: nums[0],
        x: nums[1],
        y: nums[2],
        z: nums[3],
        heading: nums[4],
        cluster,
        gap,
        sigma_m: unc[0],
        cov: [unc[1], unc[2], unc[3]],
        novelty: unc[4],
        novel,
    })
}

/// The track as JSON (see the module documentation), ending with a newline.
pub fn track_to_json(track: &Track) -> Result<String, TrackFormatError> {
    track.validate()?;
    let mut out = String::with_capacity(64 + track.points.len() * 100);
    write!(
        out,
        "{{\"format_version\": {}, \"name\": {}, \"points\": [",
        track.format_version,
        json(&track.name)
    )
    .expect("writing to a String");
    for (i, p) in track.points.iter().enumerate() {
        out.push_str(if i == 0 { "\n" } else { ",\n" });
        out.push_str(&json(p));
    }
    out.push_str("\n]}\n");
    Ok(out)
}

/// serde_json to a string, for the values written here (none can fail: string keys, and
/// finite numbers after validation).
fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("string keys and finite numbers serialise")
}

/// Reads a track's JSON and validates it. Errors name the field path, line and column.
pub fn track_from_json(text: &str) -> Result<Track, TrackFormatError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let mut track: Track = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let field = e.path().to_string();
        let inner = e.into_inner();
        json_err(if field == "." { "body".into() } else { field }, &inner)
    })?;
    de.end().map_err(|e| json_err("body".into(), &e))?;
    // Version 1 is version 2 without the uncertainty (read as zeros): read, then held as 2.
    if track.format_version == 1 {
        track.format_version = TRACK_FORMAT_VERSION;
    }
    track.validate()?;
    Ok(track)
}

fn json_err(field: String, e: &serde_json::Error) -> TrackFormatError {
    let full = e.to_string();
    let message = match full.rfind(" at line ") {
        Some(i) => full[..i].to_string(),
        None => full,
    };
    TrackFormatError::Json {
        field,
        message,
        line: e.line(),
        column: e.column(),
    }
}

// ------------------------------------------------------------------------------------------------
// GeoJSON

/// The WGS84 position of a track's start (its local origin).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Origin {
    /// Latitude, degrees north, at most [`MAX_ORIGIN_LATITUDE_DEG`] in magnitude.
    pub lat_deg: f64,
    /// Longitude, degrees east, -180 to 180.
    pub lon_deg: f64,
    /// Ellipsoidal height, metres (0 unless given).
    pub height_m: f64,
}

impl Origin {
    /// An origin, checked (finite, latitude within [`MAX_ORIGIN_LATITUDE_DEG`], longitude within
    /// +-180, height within [`MAX_ORIGIN_HEIGHT_M`]).
    pub fn new(lat_deg: f64, lon_deg: f64, height_m: f64) -> Result<Origin, TrackFormatError> {
        let bad = |m: String| Err(TrackFormatError::Origin(m));
        if !(lat_deg.is_finite() && lat_deg.abs() <= MAX_ORIGIN_LATITUDE_DEG) {
            return bad(format!(
                "latitude must be a number of degrees within +-{MAX_ORIGIN_LATITUDE_DEG} (the \
                 tangent-plane approximation is not used nearer the poles), got {lat_deg}"
            ));
        }
        if !(lon_deg.is_finite() && lon_deg.abs() <= 180.0) {
            return bad(format!(
                "longitude must be a number of degrees within +-180, got {lon_deg}"
            ));
        }
        if !(height_m.is_finite() && height_m.abs() <= MAX_ORIGIN_HEIGHT_M) {
            return bad(format!(
                "height must be a number of metres within +-{MAX_ORIGIN_HEIGHT_M}, got {height_m}"
            ));
        }
        Ok(Origin {
            lat_deg,
            lon_deg,
            height_m,
        })
    }

    /// `[lat, lon, height]`.
    pub fn to_array(self) -> [f64; 3] {
        [self.lat_deg, self.lon_deg, self.height_m]
    }

    /// The WGS84 `[longitude, latitude, height]` of the local point `(x north, y west, z up)`
    /// by the tangent-plane approximation of the module documentation (not rounded).
    pub fn to_wgs84(&self, x: f64, y: f64, z: f64) -> [f64; 3] {
        let e2 = WGS84_F * (2.0 - WGS84_F);
        let phi0 = self.lat_deg.to_radians();
        let (s, c) = phi0.sin_cos();
        let w = (1.0 - e2 * s * s).sqrt();
        let n = WGS84_A / w;
        let m = WGS84_A * (1.0 - e2) / (w * w * w);
        let lat = self.lat_deg + (x / (m + self.height_m)).to_degrees();
        let mut lon = self.lon_deg + (-y / ((n + self.height_m) * c)).to_degrees();
        if lon > 180.0 {
            lon -= 360.0;
        } else if lon < -180.0 {
            lon += 360.0;
        }
        [lon, lat, self.height_m + z]
    }
}

impl FromStr for Origin {
    type Err = TrackFormatError;
    /// `LAT,LON` or `LAT,LON,HEIGHT` (degrees, degrees, metres).
    fn from_str(s: &str) -> Result<Origin, TrackFormatError> {
        // At most four parts are looked at, however long the text.
        let parts: Vec<&str> = s.splitn(4, ',').map(str::trim).collect();
        if !(2..=3).contains(&parts.len()) {
            return Err(TrackFormatError::Origin(format!(
                "expected LAT,LON or LAT,LON,HEIGHT (degrees, degrees, metres), got {s:?}"
            )));
        }
        let mut v = [0.0f64; 3];
        for (k, p) in parts.iter().enumerate() {
            v[k] = p.parse().map_err(|_| {
                TrackFormatError::Origin(format!(
                    "{}: not a number: {p:?}",
                    ["latitude", "longitude", "height"][k]
                ))
            })?;
        }
        Origin::new(v[0], v[1], v[2])
    }
}

/// `v` rounded to `1 / scale` (`scale` a power of ten), written shortest.
fn push_rounded(out: &mut String, v: f64, scale: f64) {
    let r = (v * scale).round() / scale;
    push_f64(out, if r == 0.0 { 0.0 } else { r });
}

/// The track as GeoJSON (see the module documentation).
pub fn track_to_geojson(track: &Track, origin: &Origin) -> Result<String, TrackFormatError> {
    track.validate()?;
    let origin = Origin::new(origin.lat_deg, origin.lon_deg, origin.height_m)?;
    let mut coords = String::with_capacity(track.points.len() * 40);
    let mut times = String::with_capacity(track.points.len() * 12);
    let mut sigmas = String::with_capacity(track.points.len() * 12);
    let mut novel = String::with_capacity(track.points.len() * 6);
    for (i, p) in track.points.iter().enumerate() {
        if i > 0 {
            coords.push(',');
            times.push(',');
            sigmas.push(',');
            novel.push(',');
        }
        push_f64(&mut sigmas, p.sigma_m);
        novel.push_str(if p.novel { "true" } else { "false" });
        let [lon, lat, h] = origin.to_wgs84(p.x, p.y, p.z);
        coords.push('[');
        push_rounded(&mut coords, lon, 1e8);
        coords.push(',');
        push_rounded(&mut coords, lat, 1e8);
        coords.push(',');
        push_rounded(&mut coords, h, 1e3);
        coords.push(']');
        push_f64(&mut times, p.t);
    }
    let geometry = if track.points.len() == 1 {
        format!("{{\"type\":\"Point\",\"coordinates\":{coords}}}")
    } else {
        format!("{{\"type\":\"LineString\",\"coordinates\":[{coords}]}}")
    };
    let summary = track.summary();
    let props = serde_json::json!({
        "name": track.name,
        "frames": summary.frames,
        "start_t": track.points[0].t,
        "duration_s": summary.duration_s,
        "path_length_m": summary.path_length_m,
        "mean_speed_m_s": summary.mean_speed_m_s,
        "gaps": summary.gaps,
        "origin": {"lat": origin.lat_deg, "lon": origin.lon_deg, "height_m": origin.height_m},
        "local_frame": "NWU: x north, y west, z up, metres from the origin",
    });
    let mut props = props.to_string();
    // The frame times, without building a JSON value per frame.
    props.pop();
    write!(
        props,
        ",\"times\":[{times}],\"sigma_m\":[{sigmas}],\"novel\":[{novel}]}}"
    )
    .expect("writing to a String");
    Ok(format!(
        "{{\"type\":\"FeatureCollection\",\"features\":[{{\"type\":\"Feature\",\
         \"geometry\":{geometry},\"properties\":{props}}}]}}\n"
    ))
}

// ------------------------------------------------------------------------------------------------
// Tracking a session

/// Where a track starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackOptions {
    /// Start position, metres (default the origin).
    pub initial_position: [f64; 3],
    /// Start heading, radians; `None`: the first sample's heading as it is.
    pub initial_heading: Option<f64>,
}

impl Default for TrackOptions {
    fn default() -> TrackOptions {
        TrackOptions {
            initial_position: [0.0; 3],
            initial_heading: None,
        }
    }
}

/// Why a session could not be tracked.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TrackRunError {
    #[error("{0}")]
    Session(#[from] SessionError),
    /// The session lacks devices the model reads.
    #[error(
        "devices: the session lacks the model's device(s) {missing:?} (the model reads \
         {model:?}, the session has {session:?})"
    )]
    MissingDevices {
        missing: Vec<String>,
        model: Vec<String>,
        session: Vec<String>,
    },
    /// A device of the model's is on another segment in the session.
    #[error("devices: {0}")]
    Devices(String),
    #[error("frame {index}: {source}")]
    Track {
        index: usize,
        #[source]
        source: TrackError,
    },
}

impl TrackRunError {
    /// The offending field (`frames[12].t`, `devices`, `config`).
    pub fn field(&self) -> String {
        match self {
            TrackRunError::Session(e) => e.field(),
            TrackRunError::MissingDevices { .. } | TrackRunError::Devices(_) => "devices".into(),
            TrackRunError::Track { index, source } => match source {
                TrackError::Config(_) => "config".into(),
                s => format!("frames[{index}].{}", s.field()),
            },
        }
    }
}

/// The model's device names the session (with these device names) lacks, in model order.
pub fn missing_devices(model: &TranslationModel, session_devices: &[String]) -> Vec<String> {
    model
        .features
        .devices
        .iter()
        .filter(|d| !session_devices.contains(&d.name))
        .map(|d| d.name.clone())
        .collect()
}

/// How each model device is read from a session frame: the session's index, and the session
/// device's Euler convention where it differs from the model's (its Euler angles then become a
/// quaternion, which the tracker reads in any convention). Devices are matched as
/// [`crate::core::features::FeatureSpec::select`] matches them (by name, in any order, extras
/// ignored, the segment the model's), without copying the session.
fn device_plan(
    model: &TranslationModel,
    session: &CaptureSession,
) -> Result<Vec<(usize, Option<EulerConvention>)>, TrackRunError> {
    let names: Vec<String> = session.devices.iter().map(|d| d.name.clone()).collect();
    let missing = missing_devices(model, &names);
    if !missing.is_empty() {
        return Err(TrackRunError::MissingDevices {
            missing,
            model: model
                .features
                .devices
                .iter()
                .map(|d| d.name.clone())
                .collect(),
            session: names,
        });
    }
    model
        .features
        .devices
        .iter()
        .map(|md| {
            let i = names.iter().position(|n| *n == md.name).expect("checked");
            let sd = &session.devices[i];
            if sd.segment != md.segment {
                return Err(TrackRunError::Devices(format!(
                    "device {:?} is on {:?} in the model and on {:?} in the session",
                    md.name, md.segment, sd.segment
                )));
            }
            Ok((i, (sd.euler != md.euler).then_some(sd.euler)))
        })
        .collect()
}

/// Tracks every frame of `session` with `model` (see [`track_session_with_progress`]).
pub fn track_session(
    model: &TranslationModel,
    session: &CaptureSession,
    opts: &TrackOptions,
) -> Result<Track, TrackRunError> {
    track_session_with_progress(model, session, opts, &mut |_| {})
}

/// Frames between two progress reports.
const PROGRESS_EVERY: usize = 4096;

/// Tracks every frame of `session` with `model`, the tracker started as `opts` says and with the
/// model's gap limit: an interval longer than it (frames missing) is a gap, flagged, the position
/// held and the posture reference restarted, as live tracking does. The session's devices are
/// matched to the model's by name, in any order and with any others beside them; the session's
/// explicit headings are used only when its heading device is the model's (otherwise the
/// tracker takes the yaw of the model's heading device). Positions in the session, if any, are
/// ignored. `progress` gets the fraction of frames done now and then.
pub fn track_session_with_progress(
    model: &TranslationModel,
    session: &CaptureSession,
    opts: &TrackOptions,
    progress: &mut dyn FnMut(f64),
) -> Result<Track, TrackRunError> {
    session.validate()?;
    let plan = device_plan(model, session)?;
    let same_heading =
        model.features.devices[model.features.heading_device].name == session.heading_device;
    let mut tracker = Tracker::new(
        model,
        TrackerConfig {
            initial_position: opts.initial_position,
            initial_heading: opts.initial_heading,
            max_gap_s: model.params.max_gap_s,
        },
    )
    .map_err(|source| TrackRunError::Track { index: 0, source })?;
    let n = session.frames.len();
    let mut points = Vec::with_capacity(n);
    let mut orientations = Vec::with_capacity(plan.len());
    for (index, f) in session.frames.iter().enumerate() {
        orientations.clear();
        orientations.extend(
            plan.iter()
                .map(|&(i, conv)| match (f.orientations[i], conv) {
                    (Orientation::Euler(e), Some(c)) => {
                        match Orientation::Euler(e).to_quaternion(&c) {
                            Some(q) => Orientation::Quat([q.w, q.i, q.j, q.k]),
                            None => Orientation::Euler(e),
                        }
                    }
                    (o, _) => o,
                }),
        );
        let e = tracker
            .step(&Sample {
                t: f.t,
                orientations: &orientations,
                heading: if same_heading { f.heading } else { None },
            })
            .map_err(|source| TrackRunError::Track { index, source })?;
        points.push(TrackPoint::from(&e));
        if (index + 1) % PROGRESS_EVERY == 0 {
            progress((index + 1) as f64 / n as f64);
        }
    }
    progress(1.0);
    Ok(Track {
        format_version: TRACK_FORMAT_VERSION,
        name: session.name.clone(),
        points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_track() -> Track {
        Track {
            format_version: TRACK_FORMAT_VERSION,
            name: "walk, one".into(),
            points: vec![
                TrackPoint {
                    t: 0.0,
                    x: 0.0,
                    y: -0.0,
                    z: 0.0,
                    heading: 0.1,
                    cluster: None,
                    gap: false,
                    ..TrackPoint::default()
                },
                TrackPoint {
                    t: 0.01,
                    x: 0.1 + 0.2,
                    y: -1e-7,
                    z: 1.0 / 3.0,
                    heading: -std::f64::consts::PI,
                    cluster: Some(17),
                    gap: false,
                    sigma_m: 0.1f64.hypot(0.2),
                    cov: [0.01, -1e-300, 0.04],
                    novelty: 2.0 / 3.0,
                    novel: true,
                },
                TrackPoint {
                    t: 1234.5678901234567,
                    x: 1e21,
                    y: 5e-324,
                    z: -123456.789,
                    heading: 3.0,
                    cluster: None,
                    gap: true,
                    ..TrackPoint::default()
                },
            ],
        }
    }

    fn bits(t: &Track) -> Vec<[u64; 10]> {
        t.points
            .iter()
            .map(|p| {
                [
                    p.t, p.x, p.y, p.z, p.heading, p.sigma_m, p.cov[0], p.cov[1], p.cov[2],
                    p.novelty,
                ]
                .map(f64::to_bits)
            })
            .collect()
    }

    /// Tracks written before the uncertainty (version 1, both forms) read back with zero
    /// uncertainty, and are written again as version 2.
    #[test]
    fn version_1_tracks_read_with_zero_uncertainty() {
        let csv = "# posetrack-track v1\n# name: old\nt,x,y,z,heading,cluster,gap\n0,0,0,0,0.5,,0\n0.5,1.25,-2,0,0.5,3,1\n";
        let t = track_from_csv(csv).unwrap();
        assert_eq!(t.format_version, TRACK_FORMAT_VERSION);
        assert_eq!(
            (t.points[1].x, t.points[1].cluster, t.points[1].gap),
            (1.25, Some(3), true)
        );
        for p in &t.points {
            assert_eq!(
                (p.sigma_m, p.cov, p.novelty, p.novel),
                (0.0, [0.0; 3], 0.0, false)
            );
        }
        assert!(
            track_to_csv(&t)
                .unwrap()
                .starts_with("# posetrack-track v2\n")
        );
        // A version-1 header under the version-2 magic (and the reverse) is refused.
        let e = track_from_csv(&csv.replace("v1", "v2")).unwrap_err();
        assert!(matches!(e, TrackFormatError::Csv { line: 3, .. }), "{e}");
        let json = r#"{"format_version": 1, "name": "old", "points": [
{"t":0.0,"x":0.0,"y":0.0,"z":0.0,"heading":0.5,"cluster":null,"gap":false}
]}"#;
        let t = track_from_json(json).unwrap();
        assert_eq!(t.format_version, TRACK_FORMAT_VERSION);
        assert_eq!(
            t.points[0],
            TrackPoint {
                heading: 0.5,
                ..TrackPoint::default()
            }
        );
        assert!(
            track_from_json(&json.replace("\"format_version\": 1", "\"format_version\": 3"))
                .is_err()
        );
    }

    /// Write, read, write: the same track (every bit, `-0` included) and the same text.
    #[test]
    fn csv_round_trips_exactly() {
        let t = sample_track();
        let text = track_to_csv(&t).unwrap();
        assert!(
            text.starts_with("# posetrack-track v2\n# name: walk, one\n"),
            "{text}"
        );
        let back = track_from_csv(&text).unwrap();
        assert_eq!(back, t);
        assert_eq!(bits(&back), bits(&t));
        assert_eq!(track_to_csv(&back).unwrap(), text);
        let crlf = text.replace('\n', "\r\n");
        assert_eq!(track_from_csv(&crlf).unwrap(), t);
    }

    #[test]
    fn json_round_trips_exactly() {
        let t = sample_track();
        let text = track_to_json(&t).unwrap();
        let back = track_from_json(&text).unwrap();
        assert_eq!(back, t);
        assert_eq!(bits(&back), bits(&t));
        assert_eq!(track_to_json(&back).unwrap(), text);
        // It is plain JSON of the documented shape.
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["points"][1]["cluster"], 17);
        assert_eq!(v["points"][2]["gap"], true);
    }

    #[test]
    fn reading_names_the_line_and_the_field() {
        let text = track_to_csv(&sample_track()).unwrap();
        let bad = text.replace("0.01,", "0.01x,");
        let e = track_from_csv(&bad).unwrap_err();
        assert!(matches!(&e, TrackFormatError::Csv { line: 5, .. }), "{e}");
        assert_eq!(e.field(), "t");
        let bad = text.replace(",17,0", ",17,2");
        assert_eq!(track_from_csv(&bad).unwrap_err().field(), "gap");
        // Times that do not increase.
        let bad = text.replace("0.01,", "0,");
        let e = track_from_csv(&bad).unwrap_err();
        assert_eq!(e.field(), "points[1].t", "{e}");
        let json = track_to_json(&sample_track()).unwrap();
        let e = track_from_json(&json.replace("\"gap\":true", "\"gap\":3")).unwrap_err();
        assert_eq!(e.field(), "points[2].gap", "{e}");
        let e = track_from_json(&json.replace("\"x\":0.0", "\"x\":\"a\"")).unwrap_err();
        assert_eq!(e.field(), "points[0].x", "{e}");
    }

    #[test]
    fn geojson_without_an_origin_is_refused() {
        let e = write_track(&sample_track(), TrackFormat::Geojson, None).unwrap_err();
        assert!(matches!(e, TrackFormatError::NeedsOrigin));
        assert_eq!(e.field(), "origin");
        assert!(e.to_string().contains("LAT,LON"), "{e}");
    }

    #[test]
    fn origins_parse_and_are_checked() {
        let o: Origin = "55.9445, -3.1892".parse().unwrap();
        assert_eq!(o.to_array(), [55.9445, -3.1892, 0.0]);
        let o: Origin = "1,2,30.5".parse().unwrap();
        assert_eq!(o.height_m, 30.5);
        for bad in [
            "", "1", "1,2,3,4", "a,2", "91,0", "86,0", "0,181", "0,0,nan", "0,0,1e6",
        ] {
            assert!(bad.parse::<Origin>().is_err(), "{bad}");
        }
    }

    /// At the equator (`phi0 = 0`, `sin phi0 = 0`) the WGS84 radii are `N = a = 6,378,137 m` and
    /// `M = a (1 - e^2)` with `e^2 = f (2 - f) = 0.00669437999014` (f = 1/298.257223563), so
    /// `M = 6,335,439.327 m`. One kilometre north is `1000 / M` rad = 0.00904369477 degree of
    /// latitude; one kilometre east (`y = -1000`, y is west) is `1000 / N` rad = 0.00898315284
    /// degree of longitude; rounded to 1e-8 degree: 0.00904369 and 0.00898315 (plus the origin's
    /// longitude, 10). `z = 2` over a height of 100 m is 102 m. At 60 degrees north
    /// (`sin^2 = 0.75`, `w = sqrt(1 - 0.75 e^2) = 0.99748645`), `N = a / w = 6,394,209.17 m`
    /// and `cos = 0.5`: one kilometre west is `-1000 / (0.5 N)` rad = -0.01792115 degree.
    #[test]
    fn geojson_coordinates_match_the_hand_derivation() {
        let track = Track {
            format_version: TRACK_FORMAT_VERSION,
            name: "square".into(),
            points: vec![
                TrackPoint {
                    t: 0.0,
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    heading: 0.0,
                    cluster: None,
                    gap: false,
                    ..TrackPoint::default()
                },
                TrackPoint {
                    t: 1.0,
                    x: 1000.0,
                    y: 0.0,
                    z: 2.0,
                    heading: 0.0,
                    cluster: Some(1),
                    gap: false,
                    ..TrackPoint::default()
                },
                TrackPoint {
                    t: 2.0,
                    x: 1000.0,
                    y: -1000.0,
                    z: 2.0,
                    heading: 0.0,
                    cluster: Some(1),
                    gap: false,
                    ..TrackPoint::default()
                },
            ],
        };
        let o = Origin::new(0.0, 10.0, 100.0).unwrap();
        // Height 100 m changes the radii by 100 m: redo the numbers with M + h, N + h.
        let m = WGS84_A * (1.0 - WGS84_F * (2.0 - WGS84_F));
        assert!((m - 6_335_439.327).abs() < 1e-3, "{m}");
        let text = track_to_geojson(&track, &o).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["type"], "FeatureCollection");
        let f = &v["features"][0];
        assert_eq!(f["geometry"]["type"], "LineString");
        let c = f["geometry"]["coordinates"].as_array().unwrap();
        let at = |i: usize| -> Vec<f64> {
            c[i].as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        };
        assert_eq!(at(0), vec![10.0, 0.0, 100.0]);
        // 1000 / (M + 100) rad = 0.0090435520 degree; 1000 / (N + 100) rad = 0.0089830120.
        assert_eq!(at(1), vec![10.0, 0.00904355, 102.0]);
        assert_eq!(at(2), vec![10.00898301, 0.00904355, 102.0]);
        // Without the height the hand numbers above, exactly.
        let o0 = Origin::new(0.0, 10.0, 0.0).unwrap();
        let text = track_to_geojson(&track, &o0).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let c = v["features"][0]["geometry"]["coordinates"][2].clone();
        assert_eq!(
            serde_json::from_value::<[f64; 3]>(c).unwrap(),
            [10.00898315, 0.00904369, 2.0]
        );
        // At 60 degrees north, west is negative longitude, twice as many degrees per metre.
        let o60 = Origin::new(60.0, 0.0, 0.0).unwrap();
        let [lon, _, _] = o60.to_wgs84(0.0, 1000.0, 0.0);
        assert!((lon - -0.01792115).abs() < 5e-9, "{lon}");
        let props = &v["features"][0]["properties"];
        let times: Vec<f64> = serde_json::from_value(props["times"].clone()).unwrap();
        assert_eq!(times, [0.0, 1.0, 2.0]);
        // Each frame's uncertainty beside its time.
        let sigmas: Vec<f64> = serde_json::from_value(props["sigma_m"].clone()).unwrap();
        let novel: Vec<bool> = serde_json::from_value(props["novel"].clone()).unwrap();
        assert_eq!(
            sigmas,
            track.points.iter().map(|p| p.sigma_m).collect::<Vec<_>>()
        );
        assert_eq!(
            novel,
            track.points.iter().map(|p| p.novel).collect::<Vec<_>>()
        );
        let text = track_to_geojson(&sample_track(), &Origin::new(0.0, 0.0, 0.0).unwrap()).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let p = &v["features"][0]["properties"];
        assert_eq!(
            (p["sigma_m"][1].as_f64(), &p["novel"]),
            (
                Some(0.1f64.hypot(0.2)),
                &serde_json::json!([false, true, false])
            )
        );
        assert_eq!(props["frames"], 3);
        assert_eq!(props["path_length_m"], 2000.0);
    }

    /// The exact position of a tangent-plane point: local east-north-up to Earth-centred,
    /// Earth-fixed coordinates, then back to geodetic latitude and longitude (fixed-point
    /// iteration, converged far below a millimetre).
    fn exact(o: &Origin, north: f64, east: f64) -> (f64, f64) {
        let e2 = WGS84_F * (2.0 - WGS84_F);
        let (p, l) = (o.lat_deg.to_radians(), o.lon_deg.to_radians());
        let (sp, cp, sl, cl) = (p.sin(), p.cos(), l.sin(), l.cos());
        let n = WGS84_A / (1.0 - e2 * sp * sp).sqrt();
        let x = n * cp * cl - sl * east - sp * cl * north;
        let y = n * cp * sl + cl * east - sp * sl * north;
        let z = n * (1.0 - e2) * sp + cp * north;
        let r = x.hypot(y);
        let mut phi = z.atan2(r * (1.0 - e2));
        for _ in 0..20 {
            let nn = WGS84_A / (1.0 - e2 * phi.sin().powi(2)).sqrt();
            let h = r / phi.cos() - nn;
            phi = z.atan2(r * (1.0 - e2 * nn / (nn + h)));
        }
        (phi.to_degrees(), y.atan2(x).to_degrees())
    }

    /// The stated bound. On a sphere of radius R, the point at distance `s` and azimuth `a` from
    /// latitude `phi0` is, to second order, `phi0 + s cos a / R - s^2 sin^2 a tan phi0 / 2R^2` and
    /// `lon0 + s sin a / (R cos phi0) + s^2 sin a cos a tan phi0 / (R^2 cos phi0)`; the
    /// approximation keeps the first-order terms, so its error in metres is
    /// `(d^2 tan phi0 / R) sin a sqrt(sin^2 a / 4 + cos^2 a)`, largest (0.577) at `sin^2 a = 2/3`;
    /// the ellipsoid's radii change the terms by under 1 %, and the next terms are of order
    /// `d^3 / R^2`. So `0.58 d^2 tan|phi0| / R + d^3 / R^2`, checked here up to 10 km and 85
    /// degrees.
    #[test]
    fn tangent_plane_error_is_within_the_stated_bound() {
        let r = 6_371_000.0;
        let e2 = WGS84_F * (2.0 - WGS84_F);
        let mut worst_45_5km: f64 = 0.0;
        for lat in [0.0, 30.0, 45.0, 60.0, 70.0, 80.0, -85.0] {
            let o = Origin::new(lat, 10.0, 0.0).unwrap();
            for d in [1000.0, 3000.0, 5000.0, 10_000.0] {
                let bound =
                    0.58 * d * d * f64::tan(f64::abs(lat).to_radians()) / r + d * d * d / (r * r);
                for az in (0..360).step_by(5) {
                    let a = (az as f64).to_radians();
                    let (north, east) = (d * a.cos(), d * a.sin());
                    let [lon, lat_a, _] = o.to_wgs84(north, -east, 0.0);
                    let (lat_e, lon_e) = exact(&o, north, east);
                    let p = lat_e.to_radians();
                    let w = (1.0 - e2 * p.sin().powi(2)).sqrt();
                    let dn = (lat_a - lat_e).to_radians() * WGS84_A * (1.0 - e2) / w.powi(3);
                    let de = (lon - lon_e).to_radians() * WGS84_A / w * p.cos();
                    let err = dn.hypot(de);
                    assert!(
                        err <= bound,
                        "lat {lat}, {d} m, azimuth {az}: {err} m > {bound} m"
                    );
                    if lat == 45.0 && d == 5000.0 {
                        worst_45_5km = worst_45_5km.max(err);
                    }
                }
            }
        }
        // The figure the documentation gives.
        assert!((2.2..2.3).contains(&worst_45_5km), "{worst_45_5km}");
    }

    #[test]
    fn summary_counts_frames_length_speed_and_gaps() {
        let s = Track {
            format_version: TRACK_FORMAT_VERSION,
            name: String::new(),
            points: vec![
                TrackPoint {
                    t: 1.0,
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    heading: 0.0,
                    cluster: None,
                    gap: false,
                    ..TrackPoint::default()
                },
                TrackPoint {
                    t: 2.0,
                    x: 3.0,
                    y: 4.0,
                    z: 9.0,
                    heading: 0.0,
                    cluster: Some(0),
                    gap: false,
                    ..TrackPoint::default()
                },
                TrackPoint {
                    t: 5.0,
                    x: 3.0,
                    y: 4.0,
                    z: 9.0,
                    heading: 0.0,
                    cluster: None,
                    gap: true,
                    ..TrackPoint::default()
                },
            ],
        }
        .summary();
        assert_eq!(s.frames, 3);
        assert_eq!(s.duration_s, 4.0);
        assert_eq!(s.path_length_m, 5.0);
        assert_eq!(s.mean_speed_m_s, Some(1.25));
        assert_eq!(s.gaps, 1);
    }
}
