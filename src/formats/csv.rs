//! The session's CSV form: a self-describing table, one row per frame, that round-trips a
//! [`CaptureSession`] exactly (every `f64` bit for bit, and write → read → write gives the same
//! text).
//!
//! # Format (`posetrack-session v1`)
//!
//! A file is UTF-8 text: metadata lines starting with `#`, then a header row, then one data row
//! per frame. Lines end with `\n` (`\r\n` is accepted); blank lines and a leading byte-order
//! mark are ignored; there is no quoting: cells are separated by commas, and spaces around a cell
//! are ignored.
//!
//! ```text
//! # posetrack-session v1
//! # name: walk-01
//! # heading_device: pelvis
//! # acceleration_frame: world
//! # segment_lengths: hip_width=0.2,thigh=0.45,shank=0.42,foot=0.15
//! # device: pelvis,pelvis,ZYX
//! # device: lfemur,lfemur,ZYX
//! t,x,y,z,pelvis.qw,pelvis.qx,pelvis.qy,pelvis.qz,lfemur.e1,lfemur.e2,lfemur.e3,heading,ax,ay,az
//! 0,0,0,1,1,0,0,0,0,0,0,0,0,0,0
//! 0.01,0.012,-0.001,1.002,0.9999875,0,0,0.005,0.1,-0.25,0,0.01,1.5,0,-0.2
//! 0.02,0.025,-0.002,1.001,0.99995,0,0,0.01,0.2,-0.5,0,0.02,1.25,0.1,-0.1
//! ```
//!
//! ## Metadata lines
//!
//! Each is `# key: value` (spaces around key and value are ignored). The first must be
//! `# posetrack-session v1`; after it, in any order:
//!
//! | line | meaning | if absent |
//! |---|---|---|
//! | `# name: <text>` | [`CaptureSession::name`] (the rest of the line; commas allowed) | empty |
//! | `# heading_device: <device>` | [`CaptureSession::heading_device`] | the first device |
//! | `# acceleration_frame: world\|sensor` | [`CaptureSession::acceleration_frame`] | `world` |
//! | `# segment_lengths: hip_width=<m>,thigh=<m>,shank=<m>,foot=<m>` | [`SegmentLengths`] (all four, any order) | none |
//! | `# initial_heading: <radians>` | [`CaptureSession::initial_heading`] (true heading at frame 0) | none |
//! | `# device: <name>,<segment>,<convention>` | one [`Device`] per line, in session order; the Euler convention such as `ZYX` may be left out (`ZYX`) | — |
//!
//! Every key but `device` appears at most once, and a line with any other key is an error: there
//! are no free comments. The writer always writes the magic line, `name`, `heading_device`,
//! `acceleration_frame`, `segment_lengths` and `initial_heading` when the session has them, and one `device` line per
//! device.
//!
//! ## Header and data rows
//!
//! The header names the columns; they may come in any order (the writer uses the one below), and
//! each appears once:
//!
//! | columns | meaning |
//! |---|---|
//! | `t` | time in seconds (required) |
//! | `x,y,z` | optical position in metres (all three or none) |
//! | `<dev>.qw,<dev>.qx,<dev>.qy,<dev>.qz` | the device's orientation as a quaternion `[w,x,y,z]` |
//! | `<dev>.e1,<dev>.e2,<dev>.e3` | or as Euler angles in radians, in the device's convention |
//! | `heading` | heading in radians (optional) |
//! | `ax,ay,az` | root acceleration in m/s² (all three or none) |
//!
//! Every declared device has exactly one complete set of orientation columns, quaternion or
//! Euler, so one device cannot switch representation between frames: such a session cannot be
//! written as CSV (use JSON). An optional group the session lacks is left out of the header (cells
//! are never empty). Any other column is an error.
//!
//! A data row has one cell per header column. Numbers are read with [`str::parse::<f64>`] and
//! written in Rust's shortest round-trip form: plain decimal (`{}`, e.g. `0.1`, `-0`,
//! `1234567890000000`) when the magnitude is zero or in `[1e-6, 1e21)`, scientific (`{:e}`,
//! e.g. `1e-7`, `1e-300`, `1.5e21`) otherwise (the same split as JavaScript), so that no cell is
//! hundreds of digits long. Frame `i` is the `i`-th data row, counting from 0.
//!
//! ## Without metadata
//!
//! A file whose first non-blank line is the header (no `#` lines) is also read: the devices are
//! the device prefixes of the orientation columns in order of first appearance, each on the
//! segment of its own name with convention `ZYX`; the heading device is the first device, the name
//! is empty and the acceleration frame `world`:
//!
//! ```text
//! t,pelvis.qw,pelvis.qx,pelvis.qy,pelvis.qz
//! 0,1,0,0,0
//! 0.01,1,0,0,0
//! ```
//!
//! ## Names
//!
//! Device names and segments must not contain a comma or a line break, and the session name no
//! line break; none may start or end with whitespace. A device name may contain dots (the column
//! `l.femur.qw` is device `l.femur`). The writer refuses other names with
//! [`FormatError::Unwritable`].
//!
//! ## Errors
//!
//! Reading reports the first problem as [`FormatError::Csv`] with the 1-based line, and for data
//! rows the frame index and column: a bad metadata line, an unknown or repeated column, a column
//! of an undeclared device, a device without orientation columns, a `#` line after the header, a
//! row with the wrong number of cells, a cell that is not a number. The session read is then
//! validated ([`CaptureSession::validate`]) and a failure is [`FormatError::Invalid`], naming the
//! field and frame index. Writing validates first too.

use super::json::FormatError;
use crate::core::math::EulerConvention;
use crate::core::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
    SegmentLengths,
};
use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::path::Path;

/// The first line of every session CSV file with metadata.
pub const CSV_MAGIC: &str = "# posetrack-session v1";

const QUAT_SUFFIXES: [&str; 4] = ["qw", "qx", "qy", "qz"];
const EULER_SUFFIXES: [&str; 3] = ["e1", "e2", "e3"];
const POSITION_COLUMNS: [&str; 3] = ["x", "y", "z"];
const ACCELERATION_COLUMNS: [&str; 3] = ["ax", "ay", "az"];
const SEGMENT_KEYS: [&str; 4] = ["hip_width", "thigh", "shank", "foot"];

// ------------------------------------------------------------------------------------------------
// Writing

/// Appends `x` in the shortest form that reads back to the same `f64` (see the module docs).
fn push_f64(out: &mut String, x: f64) {
    let a = x.abs();
    if a == 0.0 || (1e-6..1e21).contains(&a) {
        write!(out, "{x}").expect("writing to a String");
    } else {
        write!(out, "{x:e}").expect("writing to a String");
    }
}

fn unwritable(field: String, message: impl Into<String>) -> FormatError {
    FormatError::Unwritable {
        format: "CSV",
        field,
        message: message.into(),
    }
}

/// Checks a name can be written: no line break, no surrounding whitespace, and no comma unless
/// `commas` (then it must not be empty either: an empty cell reads as nothing).
fn check_name(field: String, value: &str, commas: bool) -> Result<(), FormatError> {
    if value.contains(['\n', '\r']) {
        return Err(unwritable(
            field,
            format!("{value:?} contains a line break"),
        ));
    }
    if !commas && value.contains(',') {
        return Err(unwritable(field, format!("{value:?} contains a comma")));
    }
    if value.trim() != value {
        return Err(unwritable(
            field,
            format!("{value:?} starts or ends with whitespace"),
        ));
    }
    Ok(())
}

/// The session as CSV text (see the module documentation). Validates the session first; a
/// session whose names the format cannot hold, or whose frames give one device's orientation
/// both as quaternions and as Euler angles, is [`FormatError::Unwritable`], naming the device and
/// frame.
pub fn session_to_csv(s: &CaptureSession) -> Result<String, FormatError> {
    s.validate()?;
    check_name("name".into(), &s.name, true)?;
    for (k, d) in s.devices.iter().enumerate() {
        check_name(format!("devices[{k}].name"), &d.name, false)?;
        check_name(format!("devices[{k}].segment"), &d.segment, false)?;
    }
    // validate() guarantees at least two frames, one orientation per device, and optional groups
    // on every frame or none.
    let first = &s.frames[0];
    let quat: Vec<bool> = first
        .orientations
        .iter()
        .map(|o| matches!(o, Orientation::Quat(_)))
        .collect();
    for (i, f) in s.frames.iter().enumerate() {
        for (k, o) in f.orientations.iter().enumerate() {
            if matches!(o, Orientation::Quat(_)) != quat[k] {
                let (was, is) = if quat[k] {
                    ("quaternions", "Euler angles")
                } else {
                    ("Euler angles", "a quaternion")
                };
                return Err(unwritable(
                    format!("frames[{i}].orientations[{k}]"),
                    format!(
                        "device {:?} is given as {was} on frame 0 but as {is} on frame {i}; \
                         CSV has one set of columns per device",
                        s.devices[k].name
                    ),
                ));
            }
        }
    }

    let mut out = String::new();
    out.push_str(CSV_MAGIC);
    out.push('\n');
    if s.name.is_empty() {
        out.push_str("# name:\n");
    } else {
        writeln!(out, "# name: {}", s.name).expect("writing to a String");
    }
    writeln!(out, "# heading_device: {}", s.heading_device).expect("writing to a String");
    let frame = match s.acceleration_frame {
        AccelerationFrame::World => "world",
        AccelerationFrame::Sensor => "sensor",
    };
    writeln!(out, "# acceleration_frame: {frame}").expect("writing to a String");
    if let Some(l) = &s.segment_lengths {
        out.push_str("# segment_lengths: ");
        for (j, (key, v)) in SEGMENT_KEYS
            .iter()
            .zip([l.hip_width, l.thigh, l.shank, l.foot])
            .enumerate()
        {
            if j > 0 {
                out.push(',');
            }
            out.push_str(key);
            out.push('=');
            push_f64(&mut out, v);
        }
        out.push('\n');
    }
    if let Some(h) = s.initial_heading {
        out.push_str("# initial_heading: ");
        push_f64(&mut out, h);
        out.push('\n');
    }
    for d in &s.devices {
        writeln!(out, "# device: {},{},{}", d.name, d.segment, d.euler)
            .expect("writing to a String");
    }

    let mut header = vec!["t".to_string()];
    if first.position.is_some() {
        header.extend(POSITION_COLUMNS.map(String::from));
    }
    for (d, &q) in s.devices.iter().zip(&quat) {
        let suffixes: &[&str] = if q { &QUAT_SUFFIXES } else { &EULER_SUFFIXES };
        header.extend(suffixes.iter().map(|x| format!("{}.{x}", d.name)));
    }
    if first.heading.is_some() {
        header.push("heading".into());
    }
    if first.acceleration.is_some() {
        header.extend(ACCELERATION_COLUMNS.map(String::from));
    }
    out.push_str(&header.join(","));
    out.push('\n');

    for f in &s.frames {
        let mut cells = vec![f.t];
        cells.extend(f.position.iter().flatten());
        for o in &f.orientations {
            match o {
                Orientation::Quat(q) => cells.extend(q),
                Orientation::Euler(e) => cells.extend(e),
            }
        }
        cells.extend(f.heading);
        cells.extend(f.acceleration.iter().flatten());
        for (j, &x) in cells.iter().enumerate() {
            if j > 0 {
                out.push(',');
            }
            push_f64(&mut out, x);
        }
        out.push('\n');
    }
    Ok(out)
}

/// Writes the session to `path` as [`session_to_csv`] does.
pub fn write_session_csv(path: impl AsRef<Path>, s: &CaptureSession) -> Result<(), FormatError> {
    let path = path.as_ref();
    let text = session_to_csv(s)?;
    std::fs::write(path, text).map_err(|e| FormatError::io(path, e))
}

// ------------------------------------------------------------------------------------------------
// Reading

fn csv_error(
    line: usize,
    frame: Option<usize>,
    column: Option<&str>,
    message: impl Into<String>,
) -> FormatError {
    FormatError::Csv {
        line,
        frame,
        column: column.map(String::from),
        message: message.into(),
    }
}

/// The metadata read so far.
#[derive(Default)]
struct Meta {
    /// Whether there were metadata lines at all.
    present: bool,
    name: Option<String>,
    heading_device: Option<String>,
    acceleration_frame: Option<AccelerationFrame>,
    segment_lengths: Option<SegmentLengths>,
    initial_heading: Option<f64>,
    devices: Vec<Device>,
    /// Index of each device by name (lookups stay linear in the number of lines and columns).
    device_index: HashMap<String, usize>,
}

impl Meta {
    /// Reads one metadata line (`rest` follows its `#`).
    fn read_line(&mut self, line: usize, rest: &str) -> Result<(), FormatError> {
        let err = |message: String| Err(csv_error(line, None, None, message));
        let magic = &CSV_MAGIC[1..];
        if !self.present {
            self.present = true;
            let rest = rest.trim();
            if rest == magic.trim() {
                return Ok(());
            }
            if let Some(v) = rest.strip_prefix("posetrack-session ") {
                return err(format!(
                    "unsupported format version {:?}: this build reads v{SESSION_FORMAT_VERSION}",
                    v.trim()
                ));
            }
            return err(format!(
                "the first metadata line must be `{CSV_MAGIC}`, got `#{rest}`"
            ));
        }
        let Some((key, value)) = rest.split_once(':') else {
            if rest.trim().starts_with("posetrack-session") {
                return err("repeated `posetrack-session` line".into());
            }
            return err(format!(
                "metadata line `#{rest}` is not `# key: value` (there are no free comments)"
            ));
        };
        let (key, value) = (key.trim(), value.trim());
        let repeated = |set: bool| -> Result<(), FormatError> {
            if set {
                Err(csv_error(
                    line,
                    None,
                    None,
                    format!("repeated metadata `{key}`"),
                ))
            } else {
                Ok(())
            }
        };
        match key {
            "name" => {
                repeated(self.name.is_some())?;
                self.name = Some(value.to_string());
            }
            "heading_device" => {
                repeated(self.heading_device.is_some())?;
                self.heading_device = Some(value.to_string());
            }
            "acceleration_frame" => {
                repeated(self.acceleration_frame.is_some())?;
                self.acceleration_frame = Some(match value {
                    "world" => AccelerationFrame::World,
                    "sensor" => AccelerationFrame::Sensor,
                    _ => {
                        return err(format!(
                            "acceleration_frame: expected `world` or `sensor`, got {value:?}"
                        ));
                    }
                });
            }
            "segment_lengths" => {
                repeated(self.segment_lengths.is_some())?;
                self.segment_lengths = Some(read_segment_lengths(line, value)?);
            }
            "initial_heading" => {
                repeated(self.initial_heading.is_some())?;
                match value.parse::<f64>() {
                    Ok(h) => self.initial_heading = Some(h),
                    Err(_) => {
                        return err(format!("initial_heading: {value:?} is not a number"));
                    }
                }
            }
            "device" => {
                let parts: Vec<&str> = value.split(',').map(str::trim).collect();
                if !(2..=3).contains(&parts.len()) {
                    return err(format!(
                        "device: expected `<name>,<segment>,<convention>`, got {value:?}"
                    ));
                }
                let name = parts[0];
                if name.is_empty() {
                    return err("device: the name is empty".into());
                }
                if self.device_index.contains_key(name) {
                    return err(format!("device: {name:?} is declared twice"));
                }
                let euler = match parts.get(2) {
                    None => EulerConvention::default(),
                    Some(c) => match c.parse() {
                        Ok(c) => c,
                        Err(e) => return err(format!("device {name:?}: {e}")),
                    },
                };
                self.device_index
                    .insert(name.to_string(), self.devices.len());
                self.devices.push(Device {
                    name: name.to_string(),
                    segment: parts[1].to_string(),
                    euler,
                });
            }
            _ => {
                return err(format!(
                    "unknown metadata `{key}`: expected name, heading_device, \
                     acceleration_frame, segment_lengths, initial_heading or device"
                ));
            }
        }
        Ok(())
    }
}

fn read_segment_lengths(line: usize, value: &str) -> Result<SegmentLengths, FormatError> {
    let err = |message: String| Err(csv_error(line, None, None, message));
    let mut got = [None; 4];
    for part in value.split(',') {
        let Some((key, v)) = part.split_once('=') else {
            return err(format!(
                "segment_lengths: expected `key=metres`, got {:?}",
                part.trim()
            ));
        };
        let key = key.trim();
        let Some(k) = SEGMENT_KEYS.iter().position(|s| *s == key) else {
            return err(format!(
                "segment_lengths: unknown length {key:?}: expected hip_width, thigh, shank and foot"
            ));
        };
        if got[k].is_some() {
            return err(format!("segment_lengths.{key}: given twice"));
        }
        match v.trim().parse::<f64>() {
            Ok(x) => got[k] = Some(x),
            Err(_) => {
                return err(format!(
                    "segment_lengths.{key}: {:?} is not a number",
                    v.trim()
                ));
            }
        }
    }
    match got {
        [Some(hip_width), Some(thigh), Some(shank), Some(foot)] => Ok(SegmentLengths {
            hip_width,
            thigh,
            shank,
            foot,
        }),
        _ => {
            let missing: Vec<&str> = (0..4)
                .filter(|&k| got[k].is_none())
                .map(|k| SEGMENT_KEYS[k])
                .collect();
            err(format!("segment_lengths: missing {}", missing.join(", ")))
        }
    }
}

/// What a column holds.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum Col {
    T,
    Position(usize),
    Heading,
    Acceleration(usize),
    Quat(usize, usize),
    Euler(usize, usize),
}

/// Where each value of a frame is among a row's cells.
struct Layout {
    t: usize,
    position: Option<[usize; 3]>,
    devices: Vec<DeviceCols>,
    heading: Option<usize>,
    acceleration: Option<[usize; 3]>,
}

enum DeviceCols {
    Quat([usize; 4]),
    Euler([usize; 3]),
}

/// All of a group of columns, none, or an error naming the first missing one.
fn group<const N: usize>(
    found: [Option<usize>; N],
    names: impl Fn(usize) -> String,
    line: usize,
    what: &str,
) -> Result<Option<[usize; N]>, FormatError> {
    if found.iter().all(Option::is_none) {
        return Ok(None);
    }
    let mut out = [0; N];
    for (k, f) in found.iter().enumerate() {
        match f {
            Some(j) => out[k] = *j,
            None => {
                let name = names(k);
                return Err(csv_error(
                    line,
                    None,
                    Some(&name),
                    format!("missing column {name}: {what} needs all of its columns"),
                ));
            }
        }
    }
    Ok(Some(out))
}

/// Reads the header row: the layout, adding the devices when there is no metadata.
fn read_header(
    line: usize,
    header: &str,
    meta: &mut Meta,
) -> Result<(Vec<String>, Layout), FormatError> {
    let names: Vec<String> = header.split(',').map(|c| c.trim().to_string()).collect();
    let mut cols = Vec::with_capacity(names.len());
    // Sets and maps rather than scans: a header of many thousand columns must not take
    // quadratic time.
    let mut seen: HashSet<&str> = HashSet::with_capacity(names.len());
    for name in &names {
        let err = |message: String| Err(csv_error(line, None, Some(name), message));
        if !seen.insert(name.as_str()) {
            return err(format!("repeated column {name:?}"));
        }
        let col = if name == "t" {
            Col::T
        } else if name == "heading" {
            Col::Heading
        } else if let Some(k) = POSITION_COLUMNS.iter().position(|c| c == name) {
            Col::Position(k)
        } else if let Some(k) = ACCELERATION_COLUMNS.iter().position(|c| c == name) {
            Col::Acceleration(k)
        } else {
            let device_col = name.rsplit_once('.').and_then(|(dev, suffix)| {
                let q = QUAT_SUFFIXES.iter().position(|s| *s == suffix);
                let e = EULER_SUFFIXES.iter().position(|s| *s == suffix);
                (!dev.is_empty() && (q.is_some() || e.is_some())).then_some((dev, q, e))
            });
            let Some((dev, q, e)) = device_col else {
                return err(format!(
                    "unknown column {name:?}: expected t, x, y, z, heading, ax, ay, az, \
                     <device>.qw/qx/qy/qz or <device>.e1/e2/e3"
                ));
            };
            let d = match meta.device_index.get(dev) {
                Some(&d) => d,
                None if !meta.present => {
                    meta.device_index
                        .insert(dev.to_string(), meta.devices.len());
                    meta.devices.push(Device {
                        name: dev.to_string(),
                        segment: dev.to_string(),
                        euler: EulerConvention::default(),
                    });
                    meta.devices.len() - 1
                }
                None => {
                    return err(format!(
                        "column {name:?} is of device {dev:?}, which has no `# device:` line"
                    ));
                }
            };
            match (q, e) {
                (Some(k), _) => Col::Quat(d, k),
                (_, Some(k)) => Col::Euler(d, k),
                _ => unreachable!("checked above"),
            }
        };
        cols.push(col);
    }
    if meta.devices.is_empty() {
        return Err(csv_error(
            line,
            None,
            None,
            "no devices: declare each with a `# device:` line and give its orientation columns",
        ));
    }
    // Column names are unique, so each column kind is at one position.
    let position: HashMap<Col, usize> = cols.iter().enumerate().map(|(j, c)| (*c, j)).collect();
    let find = |c: Col| position.get(&c).copied();
    let Some(t) = find(Col::T) else {
        return Err(csv_error(line, None, Some("t"), "missing column t (time)"));
    };
    let position = group(
        [0, 1, 2].map(|k| find(Col::Position(k))),
        |k| POSITION_COLUMNS[k].to_string(),
        line,
        "the position",
    )?;
    let acceleration = group(
        [0, 1, 2].map(|k| find(Col::Acceleration(k))),
        |k| ACCELERATION_COLUMNS[k].to_string(),
        line,
        "the acceleration",
    )?;
    let mut devices = Vec::with_capacity(meta.devices.len());
    for (d, dev) in meta.devices.iter().enumerate() {
        let name = &dev.name;
        let quat = group(
            [0, 1, 2, 3].map(|k| find(Col::Quat(d, k))),
            |k| format!("{name}.{}", QUAT_SUFFIXES[k]),
            line,
            &format!("the quaternion of device {name:?}"),
        )?;
        let euler = group(
            [0, 1, 2].map(|k| find(Col::Euler(d, k))),
            |k| format!("{name}.{}", EULER_SUFFIXES[k]),
            line,
            &format!("the Euler angles of device {name:?}"),
        )?;
        devices.push(match (quat, euler) {
            (Some(q), None) => DeviceCols::Quat(q),
            (None, Some(e)) => DeviceCols::Euler(e),
            (Some(_), Some(_)) => {
                return Err(csv_error(
                    line,
                    None,
                    Some(&format!("{name}.e1")),
                    format!("device {name:?} has both quaternion and Euler columns; give one set"),
                ));
            }
            (None, None) => {
                return Err(csv_error(
                    line,
                    None,
                    None,
                    format!(
                        "device {name:?} has no orientation columns: give {name}.qw,{name}.qx,\
                         {name}.qy,{name}.qz or {name}.e1,{name}.e2,{name}.e3"
                    ),
                ));
            }
        });
    }
    let layout = Layout {
        t,
        position,
        devices,
        heading: find(Col::Heading),
        acceleration,
    };
    Ok((names, layout))
}

/// Parses a session from CSV text (see the module documentation) and validates it.
pub fn session_from_csv(text: &str) -> Result<CaptureSession, FormatError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .split('\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
        .filter(|(_, l)| !l.trim().is_empty());

    let mut meta = Meta::default();
    let (header_line, header) = loop {
        match lines.next() {
            Some((n, l)) => match l.strip_prefix('#') {
                Some(rest) => meta.read_line(n, rest)?,
                None => break (n, l),
            },
            None => {
                let last = text.split('\n').count();
                return Err(csv_error(last, None, None, "no header row"));
            }
        }
    };
    let (names, layout) = read_header(header_line, header, &mut meta)?;

    let mut frames = Vec::new();
    let mut cells = Vec::with_capacity(names.len());
    for (n, row) in lines {
        let index = frames.len();
        if row.starts_with('#') {
            return Err(csv_error(
                n,
                Some(index),
                None,
                format!(
                    "metadata line in the data (frame {index}): `#` lines come before the header"
                ),
            ));
        }
        let count = row.split(',').count();
        if count != names.len() {
            return Err(csv_error(
                n,
                Some(index),
                None,
                format!(
                    "frame {index}: {count} cells, but the header (line {header_line}) has {} columns",
                    names.len()
                ),
            ));
        }
        cells.clear();
        for (cell, column) in row.split(',').zip(&names) {
            let cell = cell.trim();
            match cell.parse::<f64>() {
                Ok(x) => cells.push(x),
                Err(_) => {
                    let what = if cell.is_empty() {
                        "empty cell".to_string()
                    } else {
                        format!("{cell:?} is not a number")
                    };
                    return Err(csv_error(
                        n,
                        Some(index),
                        Some(column),
                        format!("frame {index}, column {column}: {what}"),
                    ));
                }
            }
        }
        let c = &cells;
        frames.push(Frame {
            t: c[layout.t],
            position: layout.position.map(|p| p.map(|j| c[j])),
            orientations: layout
                .devices
                .iter()
                .map(|d| match d {
                    DeviceCols::Quat(q) => Orientation::Quat(q.map(|j| c[j])),
                    DeviceCols::Euler(e) => Orientation::Euler(e.map(|j| c[j])),
                })
                .collect(),
            heading: layout.heading.map(|j| c[j]),
            acceleration: layout.acceleration.map(|a| a.map(|j| c[j])),
        });
    }

    let heading_device = meta
        .heading_device
        .unwrap_or_else(|| meta.devices[0].name.clone());
    let session = CaptureSession {
        format_version: SESSION_FORMAT_VERSION,
        name: meta.name.unwrap_or_default(),
        devices: meta.devices,
        heading_device,
        acceleration_frame: meta.acceleration_frame.unwrap_or_default(),
        segment_lengths: meta.segment_lengths,
        initial_heading: meta.initial_heading,
        frames,
    };
    session.validate()?;
    Ok(session)
}

/// Reads and validates a session from a CSV file.
pub fn read_session_csv(path: impl AsRef<Path>) -> Result<CaptureSession, FormatError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| FormatError::io(path, e))?;
    session_from_csv(&text)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Magnitudes a valid session cannot hold (its bounds are far below 1e21) are still written
    /// in their shortest exact form, plain below 1e21 and scientific from it on.
    #[test]
    fn numbers_beyond_the_session_bounds_are_written_shortest_and_exact() {
        for (x, text) in [
            (123456.789e10, "1234567890000000"),
            (1e21, "1e21"),
            (f64::MAX, "1.7976931348623157e308"),
            (-1e-7, "-1e-7"),
            (1e-6, "0.000001"),
        ] {
            let mut out = String::new();
            push_f64(&mut out, x);
            assert_eq!(out, text);
            assert_eq!(out.parse::<f64>().unwrap().to_bits(), x.to_bits());
        }
    }
}
