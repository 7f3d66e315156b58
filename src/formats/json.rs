//! The session's JSON form, and [`FormatError`], the error of every session reader and writer.
//!
//! The JSON form of a [`CaptureSession`] is its serde form (the derives in
//! [`crate::core::session`]): an object with `format_version`, `name`, `devices`,
//! `heading_device`, `acceleration_frame`, optional `segment_lengths` and `frames`; each frame has
//! `t`, `orientations` (each `{"quat":[w,x,y,z]}` or `{"euler":[a,b,c]}`) and, where present,
//! `position`, `heading` and `acceleration`.
//!
//! # Layout written
//!
//! [`session_to_json`] writes the fields in struct order, one per line, and every element of a
//! top-level array (each device, each frame) compact on a line of its own, so a file reads and
//! diffs frame by frame without spending thirty lines on each:
//!
//! ```text
//! {
//!   "format_version": 1,
//!   "name": "walk-01",
//!   "devices": [
//!     {"name":"pelvis","segment":"pelvis","euler":"ZYX"}
//!   ],
//!   "heading_device": "pelvis",
//!   "acceleration_frame": "world",
//!   "frames": [
//!     {"t":0.0,"orientations":[{"quat":[1.0,0.0,0.0,0.0]}]},
//!     {"t":0.01,"orientations":[{"quat":[1.0,0.0,0.0,0.0]}]}
//!   ]
//! }
//! ```
//!
//! Numbers are written by serde_json in their shortest round-trip form. Any valid JSON layout is
//! read.
//!
//! # Exact numbers
//!
//! serde_json without its `float_roundtrip` feature parses decimals on a fast path that is off by
//! one unit in the last place for about one value in five (`0.9008966719419211` reads back as
//! `0.9008966719419212`). The crate now enables that feature (the service's WebSocket messages
//! need exact numbers too), but the reader here keeps its own small JSON parser: it reads every
//! number with [`str::parse::<f64>`] (correctly rounded) into a [`serde_json::Value`] and records
//! the path and line of every value for error messages, then deserializes the session from that:
//! a write followed by a read gives back every `f64` bit for bit.
//!
//! # Errors
//!
//! A syntax error, or a value of the wrong type or shape, is a [`FormatError::Json`] with the line
//! and column of the offending value and its path in the document, such as `frames[12].t` or
//! `devices[1].euler`; a missing field is reported at the object that lacks it (`frames[3]:
//! missing field `t``). A session that parses but fails [`CaptureSession::validate`] is a
//! [`FormatError::Invalid`] with the [`SessionError`] (field and frame index).

use crate::core::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SegmentLengths, SessionError,
};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Number, Value};
use std::io;
use std::path::{Path, PathBuf};

/// What went wrong reading or writing a session file. Every message names the field or column
/// and, for frames, the frame index (and the line, for text that was read).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FormatError {
    /// The file could not be read or written.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// The JSON text is malformed, or a value has the wrong type or shape.
    #[error("JSON line {line} column {column}: {}{message}", at_field(.field))]
    Json {
        /// Path of the offending value, such as `frames[12].t`; empty for the document itself
        /// (or when a syntax error could not be placed).
        field: String,
        /// What is wrong.
        message: String,
        /// 1-based line of the offending value.
        line: usize,
        /// 1-based column (in characters) of the offending value.
        column: usize,
    },
    /// The CSV text is malformed.
    #[error("CSV line {line}: {message}")]
    Csv {
        /// 1-based line of the problem.
        line: usize,
        /// The frame (0-based data row) for problems in a data row.
        frame: Option<usize>,
        /// The column name, where one is at fault.
        column: Option<String>,
        /// What is wrong; names the frame and column too.
        message: String,
    },
    /// A valid session that the format cannot express (e.g. a device name with a comma in CSV).
    #[error("cannot be written as {format}: {field}: {message}")]
    Unwritable {
        /// `"CSV"` or `"JSON"`.
        format: &'static str,
        /// The offending field, `frames[3].orientations[1]` style.
        field: String,
        /// Why.
        message: String,
    },
    /// The text parsed but the session is not valid.
    #[error("invalid session: {0}")]
    Invalid(#[from] SessionError),
}

fn at_field(field: &str) -> String {
    if field.is_empty() {
        String::new()
    } else {
        format!("{field}: ")
    }
}

/// The frame index in a `frames[12]...` field path.
fn frame_of_field(field: &str) -> Option<usize> {
    field
        .strip_prefix("frames[")?
        .split(']')
        .next()?
        .parse()
        .ok()
}

impl FormatError {
    /// The frame index of the problem, where it is in a frame.
    pub fn frame_index(&self) -> Option<usize> {
        match self {
            FormatError::Csv { frame, .. } => *frame,
            FormatError::Json { field, .. } | FormatError::Unwritable { field, .. } => {
                frame_of_field(field)
            }
            FormatError::Invalid(e) => e.frame_index(),
            FormatError::Io { .. } => None,
        }
    }

    /// The 1-based line of the problem in the text read, for JSON and CSV errors.
    pub fn line(&self) -> Option<usize> {
        match self {
            FormatError::Json { line, .. } | FormatError::Csv { line, .. } => Some(*line),
            _ => None,
        }
    }

    pub(crate) fn io(path: &Path, source: io::Error) -> Self {
        FormatError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Writing

/// The session as JSON in the layout described in the module documentation, ending with a
/// newline. Does not validate: a non-finite number is written as `null` (as serde_json does), which
/// does not read back; [`write_session_json`] validates first.
pub fn session_to_json(s: &CaptureSession) -> String {
    let mut out = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut out, LayoutFormatter::default());
    s.serialize(&mut ser)
        .expect("a session has only string keys, so it always serializes");
    out.push(b'\n');
    String::from_utf8(out).expect("serde_json writes UTF-8")
}

/// Validates the session and writes it to `path` as [`session_to_json`] does.
pub fn write_session_json(path: impl AsRef<Path>, s: &CaptureSession) -> Result<(), FormatError> {
    let path = path.as_ref();
    s.validate()?;
    std::fs::write(path, session_to_json(s)).map_err(|e| FormatError::io(path, e))
}

/// Pretty at the two outer levels (the session's fields, and the elements of its arrays), compact
/// inside them.
#[derive(Default)]
struct LayoutFormatter {
    /// Nesting depth of the container being written (1 for the session object).
    depth: usize,
    has_value: bool,
}

/// Containers at this depth or less put each member on its own line.
const PRETTY_DEPTH: usize = 2;

impl LayoutFormatter {
    fn newline<W: ?Sized + io::Write>(&self, w: &mut W, depth: usize) -> io::Result<()> {
        w.write_all(b"\n")?;
        for _ in 0..depth {
            w.write_all(b"  ")?;
        }
        Ok(())
    }

    fn begin_member<W: ?Sized + io::Write>(&self, w: &mut W, first: bool) -> io::Result<()> {
        if !first {
            w.write_all(b",")?;
        }
        if self.depth <= PRETTY_DEPTH {
            self.newline(w, self.depth)?;
        }
        Ok(())
    }

    fn end_container<W: ?Sized + io::Write>(&mut self, w: &mut W, close: &[u8]) -> io::Result<()> {
        if self.depth <= PRETTY_DEPTH && self.has_value {
            self.newline(w, self.depth - 1)?;
        }
        self.depth -= 1;
        w.write_all(close)
    }
}

impl serde_json::ser::Formatter for LayoutFormatter {
    fn begin_array<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.depth += 1;
        self.has_value = false;
        w.write_all(b"[")
    }

    fn end_array<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.end_container(w, b"]")
    }

    fn begin_array_value<W: ?Sized + io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> io::Result<()> {
        self.begin_member(w, first)
    }

    fn end_array_value<W: ?Sized + io::Write>(&mut self, _w: &mut W) -> io::Result<()> {
        self.has_value = true;
        Ok(())
    }

    fn begin_object<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.depth += 1;
        self.has_value = false;
        w.write_all(b"{")
    }

    fn end_object<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.end_container(w, b"}")
    }

    fn begin_object_key<W: ?Sized + io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> io::Result<()> {
        self.begin_member(w, first)
    }

    fn begin_object_value<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        w.write_all(if self.depth <= PRETTY_DEPTH {
            b": "
        } else {
            b":"
        })
    }

    fn end_object_value<W: ?Sized + io::Write>(&mut self, _w: &mut W) -> io::Result<()> {
        self.has_value = true;
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// Reading

/// Parses a session from JSON text and validates it. See the module documentation for the errors.
pub fn session_from_json(text: &str) -> Result<CaptureSession, FormatError> {
    let value = parse_value(text)?;
    let session = match CaptureSession::deserialize(&value) {
        Ok(s) => s,
        Err(whole) => {
            let (path, message) = locate_session(&value).unwrap_or((Vec::new(), whole.to_string()));
            let offset = offset_of(text, &path);
            let (line, column) = line_column(text, offset);
            return Err(FormatError::Json {
                field: path_string(&path),
                message,
                line,
                column,
            });
        }
    };
    session.validate()?;
    Ok(session)
}

/// Reads and validates a session from a JSON file.
pub fn read_session_json(path: impl AsRef<Path>) -> Result<CaptureSession, FormatError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| FormatError::io(path, e))?;
    session_from_json(&text)
}

/// One step of a path into a JSON document.
#[derive(Clone, Debug, PartialEq)]
enum Seg {
    Key(String),
    Index(usize),
}

/// `frames[12].t` for `[Key(frames), Index(12), Key(t)]`.
fn path_string(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) => {
                if !s.is_empty() {
                    s.push('.');
                }
                s.push_str(k);
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

// --- Locating a deserialization error -----------------------------------------------------------

/// A problem: the path to the offending value (relative to where the search started) and serde's
/// message.
type Located = (Vec<Seg>, String);
type Locator = fn(&Value) -> Option<Located>;

/// If `v` is not a valid `T`, the problem: the one `deeper` finds inside `v`, else `v` itself.
fn locate_as<T: DeserializeOwned>(v: &Value, deeper: Locator) -> Option<Located> {
    let message = T::deserialize(v).err()?.to_string();
    Some(deeper(v).unwrap_or((Vec::new(), message)))
}

fn nowhere(_: &Value) -> Option<Located> {
    None
}

fn leaf<T: DeserializeOwned>(v: &Value) -> Option<Located> {
    locate_as::<T>(v, nowhere)
}

/// The first problem among the named members of an object.
fn in_fields(v: &Value, fields: &[(&str, Locator)]) -> Option<Located> {
    let obj = v.as_object()?;
    fields.iter().find_map(|(key, locate)| {
        let (mut path, message) = locate(obj.get(*key)?)?;
        path.insert(0, Seg::Key((*key).to_string()));
        Some((path, message))
    })
}

/// The first problem among the elements of an array.
fn in_elements(v: &Value, locate: Locator) -> Option<Located> {
    v.as_array()?.iter().enumerate().find_map(|(i, x)| {
        let (mut path, message) = locate(x)?;
        path.insert(0, Seg::Index(i));
        Some((path, message))
    })
}

fn floats<const N: usize>(v: &Value) -> Option<Located>
where
    [f64; N]: DeserializeOwned,
{
    locate_as::<[f64; N]>(v, |v| in_elements(v, leaf::<f64>))
}

fn locate_session(v: &Value) -> Option<Located> {
    locate_as::<CaptureSession>(v, |v| {
        in_fields(
            v,
            &[
                ("format_version", leaf::<u32>),
                ("name", leaf::<String>),
                ("devices", |v| {
                    locate_as::<Vec<Device>>(v, |v| in_elements(v, locate_device))
                }),
                ("heading_device", leaf::<String>),
                ("acceleration_frame", leaf::<AccelerationFrame>),
                ("segment_lengths", |v| {
                    locate_as::<Option<SegmentLengths>>(v, locate_segment_lengths)
                }),
                ("frames", |v| {
                    locate_as::<Vec<Frame>>(v, |v| in_elements(v, locate_frame))
                }),
            ],
        )
    })
}

fn locate_device(v: &Value) -> Option<Located> {
    locate_as::<Device>(v, |v| {
        in_fields(
            v,
            &[
                ("name", leaf::<String>),
                ("segment", leaf::<String>),
                ("euler", leaf::<crate::core::math::EulerConvention>),
            ],
        )
    })
}

fn locate_segment_lengths(v: &Value) -> Option<Located> {
    in_fields(
        v,
        &[
            ("hip_width", leaf::<f64>),
            ("thigh", leaf::<f64>),
            ("shank", leaf::<f64>),
            ("foot", leaf::<f64>),
        ],
    )
}

fn locate_frame(v: &Value) -> Option<Located> {
    locate_as::<Frame>(v, |v| {
        in_fields(
            v,
            &[
                ("t", leaf::<f64>),
                ("position", |v| {
                    locate_as::<Option<[f64; 3]>>(v, floats::<3>)
                }),
                ("orientations", |v| {
                    locate_as::<Vec<Orientation>>(v, |v| in_elements(v, locate_orientation))
                }),
                ("heading", leaf::<Option<f64>>),
                ("acceleration", |v| {
                    locate_as::<Option<[f64; 3]>>(v, floats::<3>)
                }),
            ],
        )
    })
}

fn locate_orientation(v: &Value) -> Option<Located> {
    locate_as::<Orientation>(v, |v| {
        // Only a one-member object can be looked into; otherwise the object itself is at fault.
        if v.as_object()?.len() != 1 {
            return None;
        }
        in_fields(v, &[("quat", floats::<4>), ("euler", floats::<3>)])
    })
}

// --- The parser ---------------------------------------------------------------------------------

/// serde_json's nesting limit.
const MAX_DEPTH: usize = 128;

/// Why parsing stopped.
enum Stop {
    /// A syntax error at a byte offset.
    Syntax(usize, String),
    /// Locating: the target value starts at this byte offset.
    Found(usize),
}

/// A JSON parser into [`Value`] that reads numbers exactly. With `tracking`, it keeps the path of
/// the value being parsed, to stop at `target` or to say where a syntax error is.
struct Parser<'a> {
    src: &'a str,
    bytes: &'a [u8],
    pos: usize,
    tracking: bool,
    target: Option<&'a [Seg]>,
    path: Vec<Seg>,
    error_path: Vec<Seg>,
}

/// Parses JSON text into a value whose numbers are exact (see the module documentation).
fn parse_value(text: &str) -> Result<Value, FormatError> {
    match Parser::new(text, false, None).document() {
        Ok(v) => Ok(v),
        Err(Stop::Syntax(..)) | Err(Stop::Found(_)) => {
            // Parse again keeping the path, to say where the error is.
            let mut p = Parser::new(text, true, None);
            let (offset, message) = match p.document() {
                Err(Stop::Syntax(offset, message)) => (offset, message),
                _ => unreachable!("the same text fails the same way"),
            };
            let (line, column) = line_column(text, offset);
            Err(FormatError::Json {
                field: path_string(&p.error_path),
                message,
                line,
                column,
            })
        }
    }
}

/// The byte offset where the value at `path` starts (0 when it cannot be found).
fn offset_of(text: &str, path: &[Seg]) -> usize {
    match Parser::new(text, true, Some(path)).document() {
        Err(Stop::Found(offset)) => offset,
        _ => 0,
    }
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    (line, before[line_start..].chars().count() + 1)
}

impl<'a> Parser<'a> {
    fn new(src: &'a str, tracking: bool, target: Option<&'a [Seg]>) -> Self {
        Parser {
            src,
            bytes: src.as_bytes(),
            pos: 0,
            tracking,
            target,
            path: Vec::new(),
            error_path: Vec::new(),
        }
    }

    fn document(&mut self) -> Result<Value, Stop> {
        let v = self.value(0)?;
        self.skip_ws();
        if self.pos < self.bytes.len() {
            return Err(self.error_here("trailing characters after the JSON value"));
        }
        Ok(v)
    }

    fn error_at(&mut self, offset: usize, message: impl Into<String>) -> Stop {
        if self.tracking {
            self.error_path = self.path.clone();
        }
        Stop::Syntax(offset, message.into())
    }

    fn error_here(&mut self, message: impl Into<String>) -> Stop {
        self.error_at(self.pos, message)
    }

    fn peek(&self) -> Option<u8> {
        self.bytes.get(self.pos).copied()
    }

    fn eat(&mut self, b: u8) -> bool {
        if self.peek() == Some(b) {
            self.pos += 1;
            true
        } else {
            false
        }
    }

    fn skip_ws(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\n' | b'\r')) {
            self.pos += 1;
        }
    }

    fn value(&mut self, depth: usize) -> Result<Value, Stop> {
        self.skip_ws();
        if self.target.is_some_and(|t| t == self.path.as_slice()) {
            return Err(Stop::Found(self.pos));
        }
        match self.peek() {
            None => Err(self.error_here("unexpected end of input, expected a JSON value")),
            Some(b'{' | b'[') if depth >= MAX_DEPTH => {
                Err(self.error_here(format!("nested more than {MAX_DEPTH} levels deep")))
            }
            Some(b'{') => self.object(depth),
            Some(b'[') => self.array(depth),
            Some(b'"') => self.string().map(Value::String),
            Some(b't') => self.literal("true", Value::Bool(true)),
            Some(b'f') => self.literal("false", Value::Bool(false)),
            Some(b'n') => self.literal("null", Value::Null),
            Some(b'-' | b'0'..=b'9') => self.number(),
            Some(_) => Err(self.error_here("expected a JSON value")),
        }
    }

    fn literal(&mut self, word: &str, v: Value) -> Result<Value, Stop> {
        if self.src[self.pos..].starts_with(word) {
            self.pos += word.len();
            Ok(v)
        } else {
            Err(self.error_here("expected a JSON value"))
        }
    }

    fn object(&mut self, depth: usize) -> Result<Value, Stop> {
        self.pos += 1;
        let mut map = Map::new();
        self.skip_ws();
        if self.eat(b'}') {
            return Ok(Value::Object(map));
        }
        loop {
            self.skip_ws();
            if self.peek() != Some(b'"') {
                return Err(self.error_here("expected a string key"));
            }
            let key_at = self.pos;
            let key = self.string()?;
            if map.contains_key(&key) {
                return Err(self.error_at(key_at, format!("duplicate key {key:?}")));
            }
            self.skip_ws();
            if !self.eat(b':') {
                return Err(self.error_here("expected ':' after an object key"));
            }
            if self.tracking {
                self.path.push(Seg::Key(key.clone()));
            }
            let v = self.value(depth + 1)?;
            if self.tracking {
                self.path.pop();
            }
            map.insert(key, v);
            self.skip_ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b'}') => {
                    self.pos += 1;
                    return Ok(Value::Object(map));
                }
                _ => return Err(self.error_here("expected ',' or '}' in an object")),
            }
        }
    }

    fn array(&mut self, depth: usize) -> Result<Value, Stop> {
        self.pos += 1;
        let mut items = Vec::new();
        self.skip_ws();
        if self.eat(b']') {
            return Ok(Value::Array(items));
        }
        loop {
            if self.tracking {
                self.path.push(Seg::Index(items.len()));
            }
            let v = self.value(depth + 1)?;
            if self.tracking {
                self.path.pop();
            }
            items.push(v);
            self.skip_ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b']') => {
                    self.pos += 1;
                    return Ok(Value::Array(items));
                }
                _ => return Err(self.error_here("expected ',' or ']' in an array")),
            }
        }
    }

    fn string(&mut self) -> Result<String, Stop> {
        let open = self.pos;
        self.pos += 1;
        let mut out = String::new();
        loop {
            let run = self.pos;
            while matches!(self.peek(), Some(b) if b != b'"' && b != b'\\' && b >= 0x20) {
                self.pos += 1;
            }
            // The run stops only at ASCII bytes, so both ends are character boundaries.
            out.push_str(&self.src[run..self.pos]);
            match self.peek() {
                None => return Err(self.error_at(open, "unterminated string")),
                Some(b'"') => {
                    self.pos += 1;
                    return Ok(out);
                }
                Some(b'\\') => {
                    self.pos += 1;
                    let c = self.escape()?;
                    out.push(c);
                }
                Some(_) => {
                    return Err(self.error_here("control character in a string (escape it)"));
                }
            }
        }
    }

    /// The character of an escape, after its backslash.
    fn escape(&mut self) -> Result<char, Stop> {
        let at = self.pos - 1;
        let c = match self.peek() {
            Some(b'"') => '"',
            Some(b'\\') => '\\',
            Some(b'/') => '/',
            Some(b'b') => '\u{8}',
            Some(b'f') => '\u{c}',
            Some(b'n') => '\n',
            Some(b'r') => '\r',
            Some(b't') => '\t',
            Some(b'u') => {
                self.pos += 1;
                let hi = self.hex4()?;
                let code = if (0xD800..0xDC00).contains(&hi) {
                    if !self.src[self.pos..].starts_with("\\u") {
                        return Err(self.error_at(at, "unpaired surrogate in \\u escape"));
                    }
                    self.pos += 2;
                    let lo = self.hex4()?;
                    if !(0xDC00..0xE000).contains(&lo) {
                        return Err(self.error_at(at, "unpaired surrogate in \\u escape"));
                    }
                    0x10000 + ((hi - 0xD800) << 10) + (lo - 0xDC00)
                } else {
                    hi
                };
                return char::from_u32(code)
                    .ok_or_else(|| self.error_at(at, "unpaired surrogate in \\u escape"));
            }
            _ => return Err(self.error_at(at, "invalid escape in a string")),
        };
        self.pos += 1;
        Ok(c)
    }

    fn hex4(&mut self) -> Result<u32, Stop> {
        let digits = self
            .src
            .get(self.pos..self.pos + 4)
            .filter(|d| d.bytes().all(|b| b.is_ascii_hexdigit()));
        match digits {
            Some(d) => {
                self.pos += 4;
                Ok(u32::from_str_radix(d, 16).expect("four hex digits"))
            }
            None => Err(self.error_here("expected four hex digits in a \\u escape")),
        }
    }

    fn digits(&mut self) -> usize {
        let start = self.pos;
        while matches!(self.peek(), Some(b'0'..=b'9')) {
            self.pos += 1;
        }
        self.pos - start
    }

    fn number(&mut self) -> Result<Value, Stop> {
        let start = self.pos;
        let negative = self.eat(b'-');
        match self.peek() {
            Some(b'0') => self.pos += 1,
            Some(b'1'..=b'9') => {
                self.digits();
            }
            _ => return Err(self.error_at(start, "invalid number")),
        }
        let mut integer = true;
        if self.eat(b'.') {
            integer = false;
            if self.digits() == 0 {
                return Err(self.error_here("invalid number: expected a digit after '.'"));
            }
        }
        if matches!(self.peek(), Some(b'e' | b'E')) {
            integer = false;
            self.pos += 1;
            if matches!(self.peek(), Some(b'+' | b'-')) {
                self.pos += 1;
            }
            if self.digits() == 0 {
                return Err(self.error_here("invalid number: expected a digit in the exponent"));
            }
        }
        let text = &self.src[start..self.pos];
        if integer {
            if !negative {
                if let Ok(u) = text.parse::<u64>() {
                    return Ok(Value::Number(u.into()));
                }
            } else if let Ok(i) = text.parse::<i64>() {
                // `-0` stays a float so that its sign survives (as serde_json does).
                if i != 0 {
                    return Ok(Value::Number(i.into()));
                }
            }
        }
        let f: f64 = text
            .parse()
            .map_err(|_| self.error_at(start, format!("invalid number {text}")))?;
        match Number::from_f64(f) {
            Some(n) => Ok(Value::Number(n)),
            None => Err(self.error_at(start, format!("number {text} is out of range"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Value {
        parse_value(text).unwrap()
    }

    #[test]
    fn the_parser_agrees_with_serde_json_on_ordinary_documents() {
        let text = r#" {"a": [1, -2, 3.5, -0.0, 1e-300, 18446744073709551615, -9223372036854775808],
            "b": {"c": "x\"\\\/\b\f\n\r\t\u00e9\ud83d\ude00", "d": [true, false, null, [], {}]}} "#;
        assert_eq!(parse(text), serde_json::from_str::<Value>(text).unwrap());
        assert!(parse("-0").as_f64().unwrap().is_sign_negative());
    }

    #[test]
    fn the_parser_reads_numbers_exactly() {
        for x in [
            0.9008966719419211_f64,
            -1.81996730402717e-179,
            1.0715660391465826e-75,
        ] {
            let v = parse(&serde_json::to_string(&x).unwrap());
            assert_eq!(v.as_f64().unwrap().to_bits(), x.to_bits());
        }
    }

    #[test]
    fn syntax_errors_give_line_column_and_path() {
        let text = "{\n  \"frames\": [\n    {\"t\": 0.0},\n    {\"t\": 1.}\n  ]\n}";
        match parse_value(text).unwrap_err() {
            FormatError::Json {
                field,
                line,
                column,
                ..
            } => {
                assert_eq!(field, "frames[1].t");
                assert_eq!((line, column), (4, 13));
            }
            e => panic!("{e}"),
        }
        for bad in [
            "",
            "[1,]",
            "{\"a\" 1}",
            "[1 2]",
            "\"abc",
            "01",
            "1e",
            "tru",
            "{\"a\":1,\"a\":2}",
            "[1] x",
            "\"\\ud800\"",
            "1e400",
        ] {
            assert!(
                matches!(parse_value(bad), Err(FormatError::Json { .. })),
                "{bad:?} should fail"
            );
        }
        let deep = "[".repeat(200) + &"]".repeat(200);
        assert!(parse_value(&deep).is_err());
    }

    #[test]
    fn the_layout_is_pretty_outside_and_compact_inside() {
        #[derive(Serialize)]
        struct S {
            a: Vec<Vec<u8>>,
            b: Vec<u8>,
            c: u8,
        }
        let mut out = Vec::new();
        let mut ser = serde_json::Serializer::with_formatter(&mut out, LayoutFormatter::default());
        S {
            a: vec![vec![1, 2], vec![]],
            b: vec![],
            c: 3,
        }
        .serialize(&mut ser)
        .unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "{\n  \"a\": [\n    [1,2],\n    []\n  ],\n  \"b\": [],\n  \"c\": 3\n}"
        );
    }
}
