//! BVH (Biovision Hierarchy) motion capture files into a [`Motion`].
//!
//! A BVH file has a `HIERARCHY` section (one `ROOT` with nested `JOINT`s and `End Site`s, each
//! with an `OFFSET` and, for joints, a `CHANNELS` list) followed by a `MOTION` section (`Frames:`,
//! `Frame Time:` and one line of channel values per frame, in the order the channels were declared).
//!
//! Conventions of this reader:
//! - **Units.** Offsets and position channels are multiplied by [`BvhOptions::scale`] (metres per
//!   file unit; the default `0.01` reads centimetres). Rotation channels are degrees. Axes are left
//!   as in the file (Y up for the files posetrack uses).
//! - **Rotations.** A joint's local rotation is the product of its rotation channels in the order
//!   listed: `Zrotation Xrotation Yrotation` with values `(a, b, c)` is `Rz(a) * Rx(b) * Ry(c)`.
//!   Any number of rotation channels (including repeated axes) is accepted; none gives identity.
//! - **Root translation.** The root's position channels *replace* its `OFFSET` (CMU files repeat
//!   the first frame's position in the root `OFFSET`, so adding would double it). Axes without a
//!   position channel keep the `OFFSET` value. A root without position channels stays at its
//!   `OFFSET`. The result is [`Motion::root_positions`]; the root joint's `offset` keeps the scaled
//!   `OFFSET`.
//! - **Non-root position channels.** [`Motion`] has one fixed offset per joint, so a non-root joint
//!   may have position channels only if they are constant: the first frame's values replace the
//!   `OFFSET` (per axis listed), and a later frame that differs from them by more than 10 µm (after
//!   scaling) is rejected with [`BvhError::MovingJointTranslation`]. This accepts the common export
//!   style with six channels on every joint while never silently dropping real translation.
//! - **End Sites** go into [`Joint::end_site`] (scaled). A joint may have at most one.
//! - **Layout.** LF or CRLF line endings, tabs or spaces, blank lines anywhere, a leading UTF-8 BOM,
//!   and braces on their own line or attached to other tokens are all accepted. Keywords are
//!   case-insensitive. A joint name is the rest of its `ROOT`/`JOINT` line (so it may contain
//!   spaces); names must be unique. A missing `CHANNELS` line means zero channels; `OFFSET` is
//!   required. Only one `ROOT` is supported. Each frame is one line; blank lines in the motion
//!   data are skipped, except that a hierarchy with no channels at all (e.g. a root with only an
//!   `End Site`) has empty frame lines, so its frame count is taken from `Frames:` and any
//!   non-blank motion line is an error.
//! - **Joint order** is the order of declaration (depth first), so parents precede children and
//!   joint 0 is the root.
//! - **Limits.** No count in the file sizes an allocation before the data is there: `Frames:`
//!   reserves at most one frame per remaining line, and a count that disagrees with the lines is
//!   [`BvhError::FrameCountMismatch`] (for a file without channels, at most
//!   [`MAX_UNBACKED_JOINT_FRAMES`] joint-frames may lack their empty line). Joints nest at most
//!   [`MAX_DEPTH`] deep, and a hierarchy has at most [`MAX_JOINTS_WITHOUT_VALUES`] joints more
//!   than channels ([`BvhError::TooLarge`]), so memory stays proportional to the file.
//!
//! Every error names the 1-based line, and errors in motion data also the 0-based frame index
//! (the first line after `Frame Time:` is frame 0) and what was expected.

use crate::core::math::Axis;
use crate::core::skeleton::{Joint, Motion, Skeleton};
use nalgebra::{UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Options of the BVH reader.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BvhOptions {
    /// Metres per file length unit; must be finite and positive. Default `0.01` (centimetres).
    pub scale: f64,
}

impl Default for BvhOptions {
    fn default() -> Self {
        BvhOptions { scale: 0.01 }
    }
}

/// Why a BVH file could not be read. Every parse error names the 1-based line; errors in motion
/// data also name the 0-based frame index.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BvhError {
    /// The file could not be read.
    #[error("cannot read BVH file {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The options are unusable (e.g. a non-positive scale).
    #[error("invalid BVH options: {0}")]
    InvalidOptions(String),
    /// A token or line other than the one the grammar expects.
    #[error("line {line}: expected {expected}, found {found}")]
    Syntax {
        line: usize,
        expected: String,
        found: String,
    },
    /// A required element is missing.
    #[error("line {line}: missing {what}")]
    Missing { line: usize, what: String },
    /// A `{` without `}` or a `}` without `{`.
    #[error("line {line}: unbalanced braces: {detail}")]
    UnbalancedBraces { line: usize, detail: String },
    /// A channel name other than `X/Y/Zposition` and `X/Y/Zrotation`.
    #[error(
        "line {line}: unknown channel {name:?}: expected Xposition, Yposition, Zposition, \
         Xrotation, Yrotation or Zrotation"
    )]
    UnknownChannel { line: usize, name: String },
    /// The same position channel listed twice for one joint.
    #[error("line {line}: channel {name} listed twice for joint {joint:?}")]
    DuplicateChannel {
        line: usize,
        joint: String,
        name: String,
    },
    /// Two joints with the same name.
    #[error("line {line}: duplicate joint name {name:?} (first defined at line {first_line})")]
    DuplicateJoint {
        line: usize,
        name: String,
        first_line: usize,
    },
    /// A hierarchy number (offset, channel count, frame count) that does not parse.
    #[error("line {line}: {what}: expected {expected}, got {token:?}")]
    BadNumber {
        line: usize,
        what: String,
        expected: &'static str,
        token: String,
    },
    /// A NaN or infinite number in the hierarchy.
    #[error("line {line}: {what}: expected a finite number, got {token}")]
    NonFinite {
        line: usize,
        what: String,
        token: String,
    },
    /// `Frame Time:` missing its value, or not a positive finite number of seconds.
    #[error("line {line}: expected a positive finite frame time in seconds, got {token:?}")]
    BadFrameTime { line: usize, token: String },
    /// A motion line with the wrong number of values.
    #[error("line {line}: frame {frame}: expected {expected} values, got {got}")]
    WrongValueCount {
        line: usize,
        frame: usize,
        expected: usize,
        got: usize,
    },
    /// A motion value that is not a number.
    #[error(
        "line {line}: frame {frame}: value {index} ({channel}): expected a number, got {token:?}"
    )]
    BadValue {
        line: usize,
        frame: usize,
        /// 0-based column in the frame line.
        index: usize,
        /// Joint and channel of the column, e.g. `lfemur Zrotation`.
        channel: String,
        token: String,
    },
    /// A motion value that is NaN or infinite.
    #[error(
        "line {line}: frame {frame}: value {index} ({channel}): expected a finite number, got {token}"
    )]
    NonFiniteValue {
        line: usize,
        frame: usize,
        index: usize,
        channel: String,
        token: String,
    },
    /// `Frames:` disagrees with the number of motion lines.
    #[error("line {line}: Frames: declares {declared} frames but {found} motion lines follow")]
    FrameCountMismatch {
        line: usize,
        declared: usize,
        found: usize,
    },
    /// A hierarchy or motion beyond the reader's limits (see the module doc): nesting deeper
    /// than [`MAX_DEPTH`], or more than [`MAX_JOINTS_WITHOUT_VALUES`] joints beyond the number of
    /// channels.
    #[error("line {line}: too large: {detail}")]
    TooLarge { line: usize, detail: String },
    /// Position channels of a non-root joint that change over time (see the module doc).
    #[error(
        "line {line}: frame {frame}: joint {joint:?} moves its {channel} channel away from the \
         first frame's value; translation of non-root joints is not supported"
    )]
    MovingJointTranslation {
        line: usize,
        frame: usize,
        joint: String,
        channel: String,
    },
}

/// Reads a BVH file; see [`parse_bvh`]. I/O errors are [`BvhError::Io`] and name the path.
pub fn read_bvh(path: &Path, opts: &BvhOptions) -> Result<Motion, BvhError> {
    let text = std::fs::read_to_string(path).map_err(|source| BvhError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_bvh(&text, opts)
}

/// Parses BVH text into a [`Motion`] in metres (scaled by `opts.scale`), source axes, with local
/// rotations as described in the module doc. Fails on the first problem, naming its line (and
/// frame for motion data).
pub fn parse_bvh(text: &str, opts: &BvhOptions) -> Result<Motion, BvhError> {
    if !(opts.scale.is_finite() && opts.scale > 0.0) {
        return Err(BvhError::InvalidOptions(format!(
            "scale must be a positive finite number of metres per unit, got {}",
            opts.scale
        )));
    }
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let lines: Vec<&str> = text.lines().collect();
    let mut cur = Cursor::new(&lines);
    let joints = parse_hierarchy(&mut cur)?;
    let motion_start = cur.next_line_index();
    build_motion(joints, &lines, motion_start, opts.scale)
}

/// A channel of a joint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Channel {
    Position(Axis),
    Rotation(Axis),
}

impl Channel {
    fn parse(s: &str) -> Option<Channel> {
        let lower = s.to_ascii_lowercase();
        let (axis, kind) = lower.split_at_checked(1)?;
        let axis = Axis::from_char(axis.chars().next()?)?;
        match kind {
            "position" => Some(Channel::Position(axis)),
            "rotation" => Some(Channel::Rotation(axis)),
            _ => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Channel::Position(Axis::X) => "Xposition",
            Channel::Position(Axis::Y) => "Yposition",
            Channel::Position(Axis::Z) => "Zposition",
            Channel::Rotation(Axis::X) => "Xrotation",
            Channel::Rotation(Axis::Y) => "Yrotation",
            Channel::Rotation(Axis::Z) => "Zrotation",
        }
    }
}

/// A joint as declared in the hierarchy, in file units.
#[derive(Debug)]
struct JointSpec {
    name: String,
    parent: Option<usize>,
    offset: Vector3<f64>,
    channels: Vec<Channel>,
    end_site: Option<Vector3<f64>>,
}

/// Token cursor over the hierarchy: whitespace-separated tokens, with `{` and `}` always tokens
/// of their own, each tagged with its 1-based line.
struct Cursor<'a> {
    lines: &'a [&'a str],
    /// Index of the next line to tokenize.
    next_line: usize,
    /// Tokens left on the current line, in order, with the current line's number.
    pending: std::collections::VecDeque<&'a str>,
    pending_line: usize,
}

impl<'a> Cursor<'a> {
    fn new(lines: &'a [&'a str]) -> Self {
        Cursor {
            lines,
            next_line: 0,
            pending: Default::default(),
            pending_line: 0,
        }
    }

    fn fill(&mut self) {
        while self.pending.is_empty() && self.next_line < self.lines.len() {
            let line = self.lines[self.next_line];
            self.next_line += 1;
            self.pending_line = self.next_line;
            for word in line.split_whitespace() {
                let mut rest = word;
                while let Some(pos) = rest.find(['{', '}']) {
                    if pos > 0 {
                        self.pending.push_back(&rest[..pos]);
                    }
                    self.pending.push_back(&rest[pos..pos + 1]);
                    rest = &rest[pos + 1..];
                }
                if !rest.is_empty() {
                    self.pending.push_back(rest);
                }
            }
        }
    }

    /// The next token and its line, or `None` at the end of the text.
    fn next(&mut self) -> Option<(usize, &'a str)> {
        self.fill();
        let t = self.pending.pop_front()?;
        Some((self.pending_line, t))
    }

    /// The next token without consuming it.
    fn peek(&mut self) -> Option<(usize, &'a str)> {
        self.fill();
        self.pending.front().map(|t| (self.pending_line, *t))
    }

    /// The tokens left on the line of the last token returned, consumed.
    fn rest_of_line(&mut self) -> (usize, Vec<&'a str>) {
        (self.pending_line, self.pending.drain(..).collect())
    }

    /// Number of the last line read (for end-of-file errors).
    fn last_line(&self) -> usize {
        self.lines.len().max(1)
    }

    /// Index (0-based) of the first line not yet tokenized. Only meaningful when no tokens are
    /// pending.
    fn next_line_index(&self) -> usize {
        self.next_line
    }
}

fn kw(tok: &str, keyword: &str) -> bool {
    tok.eq_ignore_ascii_case(keyword)
}

struct HierarchyParser<'c, 'a> {
    cur: &'c mut Cursor<'a>,
    joints: Vec<JointSpec>,
    names: HashMap<String, usize>,
    /// Nesting depth of the joint being parsed (the root is 1).
    depth: usize,
}

/// Deepest joint nesting accepted. The hierarchy is parsed recursively, so an unbounded depth
/// would let a few kilobytes of `JOINT {` overflow the stack (the service parses on threads with
/// 2 MiB stacks); real skeletons are at most a few dozen joints deep.
pub const MAX_DEPTH: usize = 256;

/// How many joints more than channels a hierarchy may have. Every frame stores a rotation for
/// every joint, but a joint without channels costs no bytes in the frame lines, so without a
/// bound a few kilobytes of channel-less joints and one-value frames would ask for memory
/// thousands of times the size of the file. Real files have about three channels per joint (a
/// few channel-less leaf joints at most); with this bound a motion holds at most about 1 KB per
/// byte of motion data.
pub const MAX_JOINTS_WITHOUT_VALUES: usize = 64;

/// How many frames a file without any channel may declare beyond the (empty) frame lines it
/// has, counted in joint-frames (frames times joints): such frames have no data to back them.
/// 2^20 joint-frames are 32 MiB of rotations.
pub const MAX_UNBACKED_JOINT_FRAMES: usize = 1 << 20;

/// Parses `HIERARCHY ... MOTION`, leaving the cursor at the line after `MOTION`.
fn parse_hierarchy(cur: &mut Cursor<'_>) -> Result<Vec<JointSpec>, BvhError> {
    match cur.next() {
        Some((_, t)) if kw(t, "HIERARCHY") => {}
        Some((line, t)) => {
            return Err(BvhError::Syntax {
                line,
                expected: "HIERARCHY".into(),
                found: format!("{t:?}"),
            });
        }
        None => {
            return Err(BvhError::Missing {
                line: 1,
                what: "HIERARCHY (the text is empty)".into(),
            });
        }
    }
    match cur.next() {
        Some((_, t)) if kw(t, "ROOT") => {}
        Some((line, t)) => {
            return Err(BvhError::Syntax {
                line,
                expected: "ROOT".into(),
                found: format!("{t:?}"),
            });
        }
        None => {
            return Err(BvhError::Missing {
                line: cur.last_line(),
                what: "ROOT".into(),
            });
        }
    }
    let mut p = HierarchyParser {
        cur,
        joints: Vec::new(),
        names: HashMap::new(),
        depth: 0,
    };
    p.joint(None)?;
    let HierarchyParser { cur, joints, .. } = p;
    match cur.next() {
        Some((line, t)) if kw(t, "MOTION") => {
            let (_, rest) = cur.rest_of_line();
            if let Some(t) = rest.first() {
                return Err(BvhError::Syntax {
                    line,
                    expected: "end of line after MOTION".into(),
                    found: format!("{t:?}"),
                });
            }
        }
        Some((line, "}")) => {
            return Err(BvhError::UnbalancedBraces {
                line,
                detail: "'}' without a matching '{'".into(),
            });
        }
        Some((line, t)) if kw(t, "ROOT") => {
            return Err(BvhError::Syntax {
                line,
                expected: "MOTION (only one ROOT is supported)".into(),
                found: "a second ROOT".into(),
            });
        }
        Some((line, t)) => {
            return Err(BvhError::Syntax {
                line,
                expected: "MOTION".into(),
                found: format!("{t:?}"),
            });
        }
        None => {
            return Err(BvhError::Missing {
                line: cur.last_line(),
                what: "MOTION section".into(),
            });
        }
    }
    Ok(joints)
}

impl HierarchyParser<'_, '_> {
    /// Parses a joint after its `ROOT`/`JOINT` keyword: name, braces and body.
    fn joint(&mut self, parent: Option<usize>) -> Result<(), BvhError> {
        let (line, name_toks) = self.name_tokens();
        if name_toks.is_empty() {
            let found = match self.cur.peek() {
                Some((_, t)) => format!("{t:?}"),
                None => "end of file".into(),
            };
            return Err(BvhError::Syntax {
                line,
                expected: "a joint name on the same line as ROOT/JOINT".into(),
                found,
            });
        }
        let name = name_toks.join(" ");
        if let Some(&first) = self.names.get(&name) {
            return Err(BvhError::DuplicateJoint {
                line,
                name,
                first_line: first,
            });
        }
        self.names.insert(name.clone(), line);
        let open_line = self.open_brace(&format!("'{{' after joint {name:?}"))?;
        let index = self.joints.len();
        self.joints.push(JointSpec {
            name: name.clone(),
            parent,
            offset: Vector3::zeros(),
            channels: Vec::new(),
            end_site: None,
        });
        let mut have_offset = false;
        let mut have_channels = false;
        loop {
            let Some((line, t)) = self.cur.next() else {
                return Err(BvhError::UnbalancedBraces {
                    line: self.cur.last_line(),
                    detail: format!(
                        "end of file inside joint {name:?}, whose '{{' at line {open_line} is not closed"
                    ),
                });
            };
            if t == "}" {
                break;
            } else if kw(t, "OFFSET") {
                if have_offset {
                    return Err(BvhError::Syntax {
                        line,
                        expected: format!("one OFFSET for joint {name:?}"),
                        found: "a second OFFSET".into(),
                    });
                }
                have_offset = true;
                self.joints[index].offset =
                    self.vector(line, &format!("OFFSET of joint {name:?}"))?;
            } else if kw(t, "CHANNELS") {
                if have_channels {
                    return Err(BvhError::Syntax {
                        line,
                        expected: format!("one CHANNELS line for joint {name:?}"),
                        found: "a second CHANNELS".into(),
                    });
                }
                have_channels = true;
                self.joints[index].channels = self.channels(line, &name)?;
            } else if kw(t, "JOINT") {
                if self.depth >= MAX_DEPTH {
                    return Err(BvhError::TooLarge {
                        line,
                        detail: format!("joints nested more than {MAX_DEPTH} deep"),
                    });
                }
                self.depth += 1;
                self.joint(Some(index))?;
                self.depth -= 1;
            } else if kw(t, "End") {
                self.end_site(line, index)?;
            } else if kw(t, "MOTION") || kw(t, "ROOT") {
                return Err(BvhError::UnbalancedBraces {
                    line,
                    detail: format!(
                        "{t} inside joint {name:?}, whose '{{' at line {open_line} is not closed"
                    ),
                });
            } else {
                return Err(BvhError::Syntax {
                    line,
                    expected: format!(
                        "OFFSET, CHANNELS, JOINT, End Site or '}}' in joint {name:?}"
                    ),
                    found: format!("{t:?}"),
                });
            }
        }
        if !have_offset {
            return Err(BvhError::Missing {
                line: open_line,
                what: format!("OFFSET in joint {name:?}"),
            });
        }
        Ok(())
    }

    /// The remaining tokens of the current line up to a `{`, which is left in place.
    fn name_tokens(&mut self) -> (usize, Vec<String>) {
        let (line, rest) = self.cur.rest_of_line();
        let mut name = Vec::new();
        let mut iter = rest.into_iter();
        for t in iter.by_ref() {
            if t == "{" || t == "}" {
                // Put the brace and everything after it back.
                let mut back: std::collections::VecDeque<&str> = std::iter::once(t).collect();
                back.extend(iter);
                self.cur.pending = back;
                break;
            }
            name.push(t.to_string());
        }
        (line, name)
    }

    fn open_brace(&mut self, what: &str) -> Result<usize, BvhError> {
        match self.cur.next() {
            Some((line, "{")) => Ok(line),
            Some((line, t)) => Err(BvhError::Syntax {
                line,
                expected: what.into(),
                found: format!("{t:?}"),
            }),
            None => Err(BvhError::Missing {
                line: self.cur.last_line(),
                what: what.into(),
            }),
        }
    }

    fn number(&mut self, kw_line: usize, what: &str) -> Result<f64, BvhError> {
        let Some((line, t)) = self.cur.next() else {
            return Err(BvhError::Missing {
                line: kw_line,
                what: format!("a number for {what} before the end of file"),
            });
        };
        let v: f64 = t.parse().map_err(|_| BvhError::BadNumber {
            line,
            what: what.into(),
            expected: "a number",
            token: t.into(),
        })?;
        if !v.is_finite() {
            return Err(BvhError::NonFinite {
                line,
                what: what.into(),
                token: t.into(),
            });
        }
        Ok(v)
    }

    fn vector(&mut self, line: usize, what: &str) -> Result<Vector3<f64>, BvhError> {
        let x = self.number(line, what)?;
        let y = self.number(line, what)?;
        let z = self.number(line, what)?;
        Ok(Vector3::new(x, y, z))
    }

    fn channels(&mut self, line: usize, joint: &str) -> Result<Vec<Channel>, BvhError> {
        let what = format!("channel count of joint {joint:?}");
        let (count_line, count_tok) = match self.cur.peek() {
            Some((l, t)) if l == line => {
                self.cur.next();
                (l, t)
            }
            _ => {
                return Err(BvhError::Missing {
                    line,
                    what: format!("{what} after CHANNELS"),
                });
            }
        };
        let count: usize = count_tok.parse().map_err(|_| BvhError::BadNumber {
            line: count_line,
            what,
            expected: "a non-negative integer",
            token: count_tok.into(),
        })?;
        // Channel names are the rest of the CHANNELS line (up to a brace).
        let mut names = Vec::new();
        while let Some((l, t)) = self.cur.peek() {
            if l != line || t == "{" || t == "}" {
                break;
            }
            self.cur.next();
            names.push(t);
        }
        if names.len() != count {
            return Err(BvhError::Syntax {
                line,
                expected: format!(
                    "{count} channel names after CHANNELS {count} of joint {joint:?}"
                ),
                found: format!("{}", names.len()),
            });
        }
        // Sized by the names actually present, never by the declared count.
        let mut out: Vec<Channel> = Vec::with_capacity(names.len());
        for n in names {
            let c = Channel::parse(n).ok_or_else(|| BvhError::UnknownChannel {
                line,
                name: n.into(),
            })?;
            if matches!(c, Channel::Position(_)) && out.contains(&c) {
                return Err(BvhError::DuplicateChannel {
                    line,
                    joint: joint.into(),
                    name: c.name().into(),
                });
            }
            out.push(c);
        }
        Ok(out)
    }

    /// Parses `Site { OFFSET x y z }` after `End`.
    fn end_site(&mut self, line: usize, joint: usize) -> Result<(), BvhError> {
        match self.cur.next() {
            Some((_, t)) if kw(t, "Site") => {}
            Some((l, t)) => {
                return Err(BvhError::Syntax {
                    line: l,
                    expected: "Site after End".into(),
                    found: format!("{t:?}"),
                });
            }
            None => {
                return Err(BvhError::Missing {
                    line,
                    what: "Site after End".into(),
                });
            }
        }
        let name = self.joints[joint].name.clone();
        if self.joints[joint].end_site.is_some() {
            return Err(BvhError::Syntax {
                line,
                expected: format!("at most one End Site in joint {name:?}"),
                found: "a second End Site".into(),
            });
        }
        let open_line = self.open_brace("'{' after End Site")?;
        let what = format!("End Site OFFSET of joint {name:?}");
        match self.cur.next() {
            Some((l, t)) if kw(t, "OFFSET") => {
                let v = self.vector(l, &what)?;
                self.joints[joint].end_site = Some(v);
            }
            Some((l, t)) => {
                return Err(BvhError::Syntax {
                    line: l,
                    expected: format!("OFFSET in the End Site of joint {name:?}"),
                    found: format!("{t:?}"),
                });
            }
            None => {
                return Err(BvhError::UnbalancedBraces {
                    line: self.cur.last_line(),
                    detail: format!("end of file inside the End Site opened at line {open_line}"),
                });
            }
        }
        match self.cur.next() {
            Some((_, "}")) => Ok(()),
            Some((l, t)) => Err(BvhError::Syntax {
                line: l,
                expected: format!(
                    "'}}' closing the End Site of joint {name:?} (opened at line {open_line})"
                ),
                found: format!("{t:?}"),
            }),
            None => Err(BvhError::UnbalancedBraces {
                line: self.cur.last_line(),
                detail: format!("end of file inside the End Site opened at line {open_line}"),
            }),
        }
    }
}

/// Largest drift, in metres, tolerated in the position channels of a non-root joint.
const JOINT_TRANSLATION_TOLERANCE_M: f64 = 1e-5;

/// Parses the `MOTION` section (from line index `start`) and assembles the motion.
fn build_motion(
    specs: Vec<JointSpec>,
    lines: &[&str],
    start: usize,
    scale: f64,
) -> Result<Motion, BvhError> {
    // Header: Frames: and Frame Time:, in either order, blank lines allowed.
    let mut frames: Option<(usize, usize)> = None; // (line, declared)
    let mut frame_time: Option<f64> = None;
    let mut i = start;
    while i < lines.len() && (frames.is_none() || frame_time.is_none()) {
        let line_no = i + 1;
        let t = lines[i].trim();
        i += 1;
        if t.is_empty() {
            continue;
        }
        if let Some(rest) = strip_prefix_ci(t, "Frames:") {
            let rest = rest.trim();
            let n: usize = rest.parse().map_err(|_| BvhError::BadNumber {
                line: line_no,
                what: "Frames:".into(),
                expected: "a non-negative integer frame count",
                token: rest.into(),
            })?;
            frames = Some((line_no, n));
        } else if let Some(rest) = strip_frame_time(t) {
            let rest = rest.trim();
            let v: f64 = rest.parse().unwrap_or(f64::NAN);
            if !(v.is_finite() && v > 0.0) {
                return Err(BvhError::BadFrameTime {
                    line: line_no,
                    token: rest.into(),
                });
            }
            frame_time = Some(v);
        } else {
            let expected = if frames.is_none() {
                "Frames: <count>"
            } else {
                "Frame Time: <seconds>"
            };
            return Err(BvhError::Syntax {
                line: line_no,
                expected: expected.into(),
                found: format!("{t:?}"),
            });
        }
    }
    let Some((frames_line, declared)) = frames else {
        return Err(BvhError::Missing {
            line: lines.len().max(1),
            what: "Frames: line after MOTION".into(),
        });
    };
    let Some(frame_time) = frame_time else {
        return Err(BvhError::Missing {
            line: lines.len().max(1),
            what: "Frame Time: line after MOTION".into(),
        });
    };

    // Column layout.
    let mut columns: Vec<(usize, Channel)> = Vec::new(); // (joint, channel) per column
    for (j, s) in specs.iter().enumerate() {
        for &c in &s.channels {
            columns.push((j, c));
        }
    }
    let n_values = columns.len();
    if specs.len() > n_values.saturating_add(MAX_JOINTS_WITHOUT_VALUES) {
        return Err(BvhError::TooLarge {
            line: frames_line,
            detail: format!(
                "{} joints but only {n_values} channels per frame; at most \
                 {MAX_JOINTS_WITHOUT_VALUES} joints more than channels are accepted",
                specs.len()
            ),
        });
    }
    let describe = |col: usize| {
        let (j, c) = columns[col];
        format!("{} {}", specs[j].name, c.name())
    };

    // `Frames:` is only a claim: reserve no more frames than there are lines left to hold them
    // (each frame is one line), so a huge count cannot size an allocation.
    let capacity = declared.min(lines.len() - i);
    let mut root_positions = Vec::with_capacity(capacity);
    let mut rotations: Vec<Vec<UnitQuaternion<f64>>> = Vec::with_capacity(capacity);
    // Non-root translation: first frame's values per column.
    let mut first_values: Vec<f64> = Vec::new();
    let mut offsets: Vec<Vector3<f64>> = specs.iter().map(|s| s.offset).collect();
    let mut values: Vec<f64> = Vec::with_capacity(n_values);
    let mut frame = 0usize;
    while i < lines.len() {
        let line_no = i + 1;
        let text = lines[i];
        i += 1;
        if text.trim().is_empty() {
            if n_values == 0 && frame < declared {
                // Without any channel a frame line is empty (see the module doc).
            } else {
                continue;
            }
        }
        values.clear();
        for (index, tok) in text.split_whitespace().enumerate() {
            if index >= n_values {
                return Err(BvhError::WrongValueCount {
                    line: line_no,
                    frame,
                    expected: n_values,
                    got: text.split_whitespace().count(),
                });
            }
            let v: f64 = tok.parse().map_err(|_| BvhError::BadValue {
                line: line_no,
                frame,
                index,
                channel: describe(index),
                token: tok.into(),
            })?;
            if !v.is_finite() {
                return Err(BvhError::NonFiniteValue {
                    line: line_no,
                    frame,
                    index,
                    channel: describe(index),
                    token: tok.into(),
                });
            }
            values.push(v);
        }
        if values.len() != n_values {
            return Err(BvhError::WrongValueCount {
                line: line_no,
                frame,
                expected: n_values,
                got: values.len(),
            });
        }

        let mut local = vec![UnitQuaternion::identity(); specs.len()];
        let mut root = specs.first().map(|s| s.offset).unwrap_or_default();
        for (col, (&(j, c), &v)) in columns.iter().zip(values.iter()).enumerate() {
            match c {
                Channel::Rotation(axis) => local[j] *= axis.rotation(v.to_radians()),
                Channel::Position(axis) if j == 0 => root[axis.index()] = v,
                Channel::Position(axis) => {
                    if frame == 0 {
                        offsets[j][axis.index()] = v;
                    } else if (v - first_values[col]).abs() * scale > JOINT_TRANSLATION_TOLERANCE_M
                    {
                        return Err(BvhError::MovingJointTranslation {
                            line: line_no,
                            frame,
                            joint: specs[j].name.clone(),
                            channel: c.name().into(),
                        });
                    }
                }
            }
        }
        if frame == 0 {
            first_values = values.clone();
        }
        root_positions.push(root * scale);
        rotations.push(local);
        frame += 1;
    }
    if n_values == 0 && frame < declared {
        // Trailing frame lines of a channel-less file may be missing altogether, but only so
        // many: nothing in the file backs those frames.
        let unbacked = (declared - frame).saturating_mul(specs.len().max(1));
        if unbacked > MAX_UNBACKED_JOINT_FRAMES {
            return Err(BvhError::FrameCountMismatch {
                line: frames_line,
                declared,
                found: frame,
            });
        }
        while frame < declared {
            root_positions.push(specs.first().map(|s| s.offset).unwrap_or_default() * scale);
            rotations.push(vec![UnitQuaternion::identity(); specs.len()]);
            frame += 1;
        }
    }
    if frame != declared {
        return Err(BvhError::FrameCountMismatch {
            line: frames_line,
            declared,
            found: frame,
        });
    }

    let joints = specs
        .into_iter()
        .zip(offsets)
        .map(|(s, offset)| Joint {
            name: s.name,
            parent: s.parent,
            offset: offset * scale,
            end_site: s.end_site.map(|e| e * scale),
        })
        .collect();
    Ok(Motion {
        skeleton: Skeleton { joints },
        frame_time,
        root_positions,
        rotations,
    })
}

fn strip_prefix_ci<'a>(s: &'a str, prefix: &str) -> Option<&'a str> {
    let head = s.get(..prefix.len())?;
    head.eq_ignore_ascii_case(prefix)
        .then(|| &s[prefix.len()..])
}

/// `Frame Time:` with any whitespace between the two words.
fn strip_frame_time(s: &str) -> Option<&str> {
    let rest = strip_prefix_ci(s, "Frame")?;
    let trimmed = rest.trim_start();
    if trimmed.len() == rest.len() {
        return None;
    }
    strip_prefix_ci(trimmed, "Time:")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two joints; the root lists its positions as Z X Y and rotations as X Y Z, the child
    /// rotations as Y X. Values in centimetres and degrees.
    const TINY: &str = "HIERARCHY
ROOT hips
{
  OFFSET 1 2 3
  CHANNELS 6 Zposition Xposition Yposition Xrotation Yrotation Zrotation
  JOINT knee
  {
    OFFSET 0 -40 0
    CHANNELS 2 Yrotation Xrotation
    End Site
    {
      OFFSET 0 -45 5
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
30 10 20 90 90 0 0 0
-5 0 100 0 0 45 90 -30
";

    fn parse(text: &str) -> Result<Motion, BvhError> {
        parse_bvh(text, &BvhOptions::default())
    }

    fn close(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> bool {
        a.angle_to(b) < 1e-12
    }

    #[test]
    fn lf_and_crlf_text_give_the_same_motion() {
        let lf = parse(TINY).unwrap();
        let crlf = parse(&TINY.replace('\n', "\r\n")).unwrap();
        assert_eq!(lf, crlf);
        let tabs = parse(&TINY.replace("  ", "\t").replace('\n', "\n\n")).unwrap();
        assert_eq!(lf, tabs);
    }

    #[test]
    fn skeleton_offsets_and_end_site_are_scaled_to_metres() {
        let m = parse(TINY).unwrap();
        let j = &m.skeleton.joints;
        assert_eq!(j.len(), 2);
        assert_eq!((j[0].name.as_str(), j[0].parent), ("hips", None));
        assert_eq!((j[1].name.as_str(), j[1].parent), ("knee", Some(0)));
        assert!((j[0].offset - Vector3::new(0.01, 0.02, 0.03)).norm() < 1e-15);
        assert!((j[1].offset - Vector3::new(0.0, -0.4, 0.0)).norm() < 1e-15);
        assert_eq!(j[0].end_site, None);
        assert!((j[1].end_site.unwrap() - Vector3::new(0.0, -0.45, 0.05)).norm() < 1e-15);
        assert_eq!(m.frame_time, 0.04);
        assert_eq!(m.len(), 2);
    }

    #[test]
    fn position_channels_in_any_order_replace_the_root_offset() {
        let m = parse(TINY).unwrap();
        // Frame 0 lists Z=30, X=10, Y=20 (cm).
        assert!((m.root_positions[0] - Vector3::new(0.1, 0.2, 0.3)).norm() < 1e-15);
        assert!((m.root_positions[1] - Vector3::new(0.0, 1.0, -0.05)).norm() < 1e-15);
        // Another scale: inches.
        let inches = parse_bvh(TINY, &BvhOptions { scale: 0.0254 }).unwrap();
        assert!((inches.root_positions[0] - Vector3::new(0.254, 0.508, 0.762)).norm() < 1e-12);
        assert!((inches.skeleton.joints[1].offset.y + 40.0 * 0.0254).abs() < 1e-12);
    }

    #[test]
    fn rotation_channels_multiply_in_the_listed_order() {
        let m = parse(TINY).unwrap();
        let d = |a: f64| a.to_radians();
        // Root frame 0: Xrotation 90, Yrotation 90, Zrotation 0 -> Rx(90) * Ry(90).
        let q = m.rotations[0][0];
        assert!(close(
            &q,
            &(Axis::X.rotation(d(90.0)) * Axis::Y.rotation(d(90.0)))
        ));
        // By hand: Ry(90) carries x to -z, then Rx(90) carries -z to +y.
        assert!((q * Vector3::x() - Vector3::y()).norm() < 1e-12);
        // The other order would have left x at -z.
        let other = Axis::Y.rotation(d(90.0)) * Axis::X.rotation(d(90.0));
        assert!((other * Vector3::x() + Vector3::z()).norm() < 1e-12);
        // Child frame 1: Yrotation 90, Xrotation -30 -> Ry(90) * Rx(-30).
        let k = m.rotations[1][1];
        assert!(close(
            &k,
            &(Axis::Y.rotation(d(90.0)) * Axis::X.rotation(d(-30.0)))
        ));
        // Root frame 1: Zrotation 45 only.
        assert!(close(&m.rotations[1][0], &Axis::Z.rotation(d(45.0))));
        assert!(close(&m.rotations[0][1], &UnitQuaternion::identity()));
    }

    #[test]
    fn a_wrong_value_count_names_line_and_frame() {
        let bad = TINY.replace("-5 0 100 0 0 45 90 -30", "-5 0 100 0 0 45 90");
        let e = parse(&bad).unwrap_err();
        assert!(matches!(
            e,
            BvhError::WrongValueCount {
                line: 20,
                frame: 1,
                expected: 8,
                got: 7
            }
        ));
        assert_eq!(e.to_string(), "line 20: frame 1: expected 8 values, got 7");
        let extra = TINY.replace("30 10 20 90 90 0 0 0", "30 10 20 90 90 0 0 0 1");
        let e = parse(&extra).unwrap_err();
        assert_eq!(e.to_string(), "line 19: frame 0: expected 8 values, got 9");
    }

    #[test]
    fn nan_and_infinite_values_are_rejected_with_line_and_frame() {
        let bad = TINY.replace("90 -30", "NaN -30");
        let e = parse(&bad).unwrap_err();
        assert!(matches!(
            e,
            BvhError::NonFiniteValue {
                line: 20,
                frame: 1,
                index: 6,
                ..
            }
        ));
        let msg = e.to_string();
        assert!(
            msg.starts_with("line 20: frame 1: value 6 (knee Yrotation)"),
            "{msg}"
        );
        let inf = TINY.replace("30 10 20", "inf 10 20");
        assert!(matches!(
            parse(&inf).unwrap_err(),
            BvhError::NonFiniteValue {
                line: 19,
                frame: 0,
                index: 0,
                ..
            }
        ));
        let offset = TINY.replace("OFFSET 0 -40 0", "OFFSET 0 nan 0");
        assert!(matches!(
            parse(&offset).unwrap_err(),
            BvhError::NonFinite { line: 8, .. }
        ));
    }

    #[test]
    fn a_non_numeric_value_names_line_frame_and_channel() {
        let bad = TINY.replace("0 0 45", "0 abc 45");
        let e = parse(&bad).unwrap_err();
        assert_eq!(
            e.to_string(),
            "line 20: frame 1: value 4 (hips Yrotation): expected a number, got \"abc\""
        );
    }

    #[test]
    fn a_frames_count_that_disagrees_with_the_data_is_rejected() {
        let e = parse(&TINY.replace("Frames: 2", "Frames: 3")).unwrap_err();
        assert!(matches!(
            e,
            BvhError::FrameCountMismatch {
                line: 17,
                declared: 3,
                found: 2
            }
        ));
        assert!(e.to_string().starts_with("line 17: "));
        let e = parse(&TINY.replace("Frames: 2", "Frames: 1")).unwrap_err();
        assert!(matches!(
            e,
            BvhError::FrameCountMismatch {
                declared: 1,
                found: 2,
                ..
            }
        ));
        let e = parse(&TINY.replace("Frames: 2", "Frames: two")).unwrap_err();
        assert!(matches!(e, BvhError::BadNumber { line: 17, .. }));
    }

    #[test]
    fn missing_zero_or_negative_frame_times_are_rejected() {
        for bad in [
            "Frame Time: 0",
            "Frame Time: -0.1",
            "Frame Time:",
            "Frame Time: x",
        ] {
            let e = parse(&TINY.replace("Frame Time: 0.04", bad)).unwrap_err();
            assert!(
                matches!(e, BvhError::BadFrameTime { line: 18, .. }),
                "{bad}: {e}"
            );
        }
        let e = parse(&TINY.replace("Frame Time: 0.04\n", "")).unwrap_err();
        assert!(matches!(e, BvhError::Syntax { line: 18, .. }), "{e}");
        let no_data = TINY.split("Frame Time").next().unwrap();
        let e = parse(no_data).unwrap_err();
        assert!(matches!(e, BvhError::Missing { .. }), "{e}");
    }

    #[test]
    fn unbalanced_braces_are_reported_with_the_opening_line() {
        // Drop the knee's closing brace: MOTION arrives with hips still open.
        let bad = TINY.replacen("    }\n  }\n}", "    }\n}", 1);
        let e = parse(&bad).unwrap_err();
        assert!(
            matches!(e, BvhError::UnbalancedBraces { line: 15, .. }),
            "{e}"
        );
        assert!(e.to_string().contains("line 3"), "{e}");
        let extra = TINY.replace("}\nMOTION", "}\n}\nMOTION");
        let e = parse(&extra).unwrap_err();
        assert!(
            matches!(e, BvhError::UnbalancedBraces { line: 16, .. }),
            "{e}"
        );
        let eof = TINY
            .split("MOTION")
            .next()
            .unwrap()
            .trim_end()
            .trim_end_matches('}');
        assert!(matches!(
            parse(eof).unwrap_err(),
            BvhError::UnbalancedBraces { .. }
        ));
    }

    #[test]
    fn unknown_channels_and_duplicate_joints_are_rejected() {
        let e = parse(&TINY.replace("Yrotation Xrotation", "Yrotation Wrotation")).unwrap_err();
        assert!(matches!(e, BvhError::UnknownChannel { line: 9, ref name } if name == "Wrotation"));
        let e = parse(&TINY.replace("JOINT knee", "JOINT hips")).unwrap_err();
        assert!(
            matches!(
                e,
                BvhError::DuplicateJoint {
                    line: 6,
                    first_line: 2,
                    ..
                }
            ),
            "{e}"
        );
        let e = parse(&TINY.replace("CHANNELS 2", "CHANNELS 3")).unwrap_err();
        assert!(matches!(e, BvhError::Syntax { line: 9, .. }), "{e}");
    }

    #[test]
    fn constant_non_root_position_channels_replace_the_offset_and_moving_ones_are_rejected() {
        let text = TINY
            .replace(
                "CHANNELS 2 Yrotation Xrotation",
                "CHANNELS 3 Yposition Yrotation Xrotation",
            )
            .replace("30 10 20 90 90 0 0 0", "30 10 20 90 90 0 -42 0 0")
            .replace("-5 0 100 0 0 45 90 -30", "-5 0 100 0 0 45 -42 90 -30");
        let m = parse(&text).unwrap();
        assert!((m.skeleton.joints[1].offset - Vector3::new(0.0, -0.42, 0.0)).norm() < 1e-15);
        let moving = text.replace("45 -42 90", "45 -41 90");
        let e = parse(&moving).unwrap_err();
        assert!(
            matches!(
                e,
                BvhError::MovingJointTranslation {
                    line: 20,
                    frame: 1,
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn names_with_spaces_and_attached_braces_are_accepted() {
        let text = TINY.replace("JOINT knee\n  {", "JOINT left knee {");
        let m = parse(&text).unwrap();
        assert_eq!(m.skeleton.joints[1].name, "left knee");
        assert_eq!(m.rotations, parse(TINY).unwrap().rotations);
    }

    #[test]
    fn invalid_scale_is_rejected() {
        assert!(matches!(
            parse_bvh(TINY, &BvhOptions { scale: 0.0 }),
            Err(BvhError::InvalidOptions(_))
        ));
    }
}
