//! Acclaim ASF (skeleton) and AMC (motion) files, as in the CMU motion capture database, into a
//! BVH-like [`Motion`].
//!
//! [`parse_asf`] reads the skeleton into an [`AsfSkeleton`]; [`parse_amc`] reads frames against it
//! and converts them; [`read_asf_amc`] does both from files.
//!
//! Conventions (checked by hand against CMU trial 16_15 and its BVH conversion):
//! - **Units.** `:units length L` means `base_unit_m / L` metres per file unit ([`AsfOptions`];
//!   CMU's `0.45` with the default inch base gives 1/0.45 inch per unit; `L` defaults to 1).
//!   `angle deg|rad` gives the unit of the ASF's angles (`axis`, root `orientation`); `mass` and
//!   other unit keys are ignored.
//! - **Axis strings** list rotations in the order they are applied, so the first is rightmost in
//!   the product: `axis 0 0 20 XYZ` is `C = Rz(20°) * Ry(0) * Rx(0)`; the three numbers are always
//!   the x, y and z angles. The root's `C` comes from `:root axis` with angles from `orientation`.
//! - **Dofs** likewise: `dof rx ry rz` with AMC values `(a, b, c)` is `M = Rz(c) * Ry(b) * Rx(a)`,
//!   `dof rz rx` with `(a, b)` is `M = Rx(b) * Rz(a)`. The root's `M` uses the `RX RY RZ` columns
//!   of `:root order` the same way. A bone without dof has `M = I`.
//! - **Translation dofs** (`tx ty tz l` on bones) are accepted and their AMC columns consumed, but
//!   their values are ignored: a [`Motion`] has fixed bone offsets. The root's `TX TY TZ` columns
//!   give [`Motion::root_positions`] (scaled); an axis without a column keeps `:root position`.
//! - **Conversion.** Joint 0 is the root, named `root`; then one joint per bone, named as in the
//!   ASF, in depth-first order of `:hierarchy` (children in listed order). For bone `i` with parent
//!   `p` (the root counting as a bone with its `C` and zero length), the local rotation is
//!   `L_i = C_p⁻¹ * C_i * M_i` and, for the root, `L_root = C_root * M_root`. The joint of a bone
//!   sits at the bone's start; its offset is `C_p⁻¹ * direction_p * length_p * scale` (zero for
//!   children of the root); the root joint's offset is `:root position` (scaled). A bone without
//!   children gets `end_site = C_i⁻¹ * direction_i * length_i * scale`. Directions are normalised.
//!   In this representation the all-identity pose is the one of the CMU BVH conversions (every
//!   bone frame aligned with the source axes), which is what makes the BVH and ASF/AMC copies of a
//!   trial give the same global rotations.
//! - **AMC angle unit.** An AMC `:DEGREES` or `:RADIANS` line describes the numbers of that file
//!   and wins; without one, the ASF's `angle` unit is used.
//! - **AMC layout.** `#` comment lines, `:` header lines (`:FULLY-SPECIFIED`, `:DEGREES`,
//!   `:RADIANS`; others are ignored) before the first frame; then per frame a line with the frame
//!   number (consecutive integers, any start) and one `bone v1 v2 ...` line per bone with dofs, in
//!   any order. Every bone with dofs (and the root, if its `order` is not empty) must appear exactly
//!   once per frame; bones without dofs may be omitted (or listed with no values).
//! - **ASF layout.** `#` comments; sections `:version`, `:name`, `:units`, `:documentation`,
//!   `:root`, `:bonedata`, `:hierarchy`; unknown sections are skipped and unknown keys inside
//!   `:root` and bone blocks (e.g. `bodymass`) ignored. Bone blocks need `name`, `direction` and
//!   `length`; `axis` defaults to `0 0 0 XYZ`; `limits` (on one or several lines) is ignored. Every
//!   bone must be reachable from `root` in `:hierarchy`. Keywords are case-insensitive; LF or CRLF.
//!
//! - **Limits.** Nothing in either file sizes an allocation before its data is read; frame
//!   numbers are checked without overflow (`9223372036854775807` cannot be followed); lengths
//!   and `:root position` must stay finite in metres; and reading frames needs a skeleton with at
//!   most [`MAX_JOINTS_WITHOUT_VALUES`] joints more than values per frame
//!   ([`AsfError::TooLarge`]), so a motion's memory stays proportional to the AMC text.
//!
//! Every error names the 1-based line and, for AMC frames, the 0-based frame index (with the frame
//! number as written) and the bone.

use crate::core::math::{Axis, EulerConvention};
use crate::core::skeleton::{Joint, Motion, Skeleton};
use nalgebra::{UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Options of the ASF/AMC reader.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AsfOptions {
    /// Metres per ASF length unit before `:units length` is applied; default `0.0254` (inches, as
    /// in the CMU files). Must be finite and positive.
    pub base_unit_m: f64,
    /// Seconds between AMC frames (AMC files do not say); default `1/120` (CMU). Must be finite
    /// and positive.
    pub frame_time: f64,
}

impl Default for AsfOptions {
    fn default() -> Self {
        AsfOptions {
            base_unit_m: 0.0254,
            frame_time: 1.0 / 120.0,
        }
    }
}

/// Unit of angles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AngleUnit {
    Degrees,
    Radians,
}

impl AngleUnit {
    fn to_radians(self, v: f64) -> f64 {
        match self {
            AngleUnit::Degrees => v.to_radians(),
            AngleUnit::Radians => v,
        }
    }
}

/// A degree of freedom of a bone (`dof`) or of the root (`order`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dof {
    /// Rotation about an axis.
    Rotation(Axis),
    /// Translation along an axis.
    Translation(Axis),
    /// Change of bone length (`l`).
    Length,
}

impl Dof {
    fn parse(s: &str) -> Option<Dof> {
        let lower = s.to_ascii_lowercase();
        if lower == "l" {
            return Some(Dof::Length);
        }
        let mut chars = lower.chars();
        let kind = chars.next()?;
        let axis = Axis::from_char(chars.next()?)?;
        if chars.next().is_some() {
            return None;
        }
        match kind {
            'r' => Some(Dof::Rotation(axis)),
            't' => Some(Dof::Translation(axis)),
            _ => None,
        }
    }
}

/// The `:root` section.
#[derive(Clone, Debug, PartialEq)]
pub struct AsfRoot {
    /// The AMC columns of the root, in order (`TX TY TZ RX RY RZ` for CMU).
    pub order: Vec<Dof>,
    /// `C_root` from `axis` and `orientation`.
    pub axis: UnitQuaternion<f64>,
    /// `position`, in metres.
    pub position: Vector3<f64>,
}

/// One bone of `:bonedata`.
#[derive(Clone, Debug, PartialEq)]
pub struct AsfBone {
    /// `id`, if given.
    pub id: Option<i64>,
    /// `name`.
    pub name: String,
    /// `direction`, normalised (zero if given as zero), source axes.
    pub direction: Vector3<f64>,
    /// `length`, in metres.
    pub length: f64,
    /// `C` from `axis` (the bone's local frame).
    pub axis: UnitQuaternion<f64>,
    /// `dof`, in order (the AMC columns of the bone).
    pub dof: Vec<Dof>,
    /// Parent bone as an index into [`AsfSkeleton::bones`]; `None` when the parent is the root.
    pub parent: Option<usize>,
    /// Line of the bone's `begin`.
    pub line: usize,
}

/// A parsed ASF skeleton, ready to read AMC files against.
#[derive(Clone, Debug, PartialEq)]
pub struct AsfSkeleton {
    name: Option<String>,
    length_scale: f64,
    angle_unit: AngleUnit,
    root: AsfRoot,
    bones: Vec<AsfBone>,
    skeleton: Skeleton,
    by_name: HashMap<String, usize>,
}

impl AsfSkeleton {
    /// `:name`, if given.
    pub fn name(&self) -> Option<&str> {
        self.name.as_deref()
    }

    /// Metres per ASF/AMC length unit.
    pub fn length_scale(&self) -> f64 {
        self.length_scale
    }

    /// `:units angle` (degrees when not given).
    pub fn angle_unit(&self) -> AngleUnit {
        self.angle_unit
    }

    /// The root section.
    pub fn root(&self) -> &AsfRoot {
        &self.root
    }

    /// The bones in joint order: parents before children; bone `i` is joint `i + 1` of
    /// [`AsfSkeleton::skeleton`].
    pub fn bones(&self) -> &[AsfBone] {
        &self.bones
    }

    /// Index of the bone called `name` in [`AsfSkeleton::bones`].
    pub fn bone_index(&self, name: &str) -> Option<usize> {
        self.by_name.get(name).copied()
    }

    /// The BVH-like skeleton of the converted [`Motion`] (see the module doc).
    pub fn skeleton(&self) -> &Skeleton {
        &self.skeleton
    }
}

/// Why an ASF or AMC file could not be read. Messages say which of the two files and the 1-based
/// line; AMC frame errors also give the 0-based frame index, the frame number as written, and the
/// bone.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AsfError {
    /// A file could not be read.
    #[error("cannot read {} file {}: {source}", kind, path.display())]
    Io {
        /// `"ASF"` or `"AMC"`.
        kind: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The options are unusable.
    #[error("invalid ASF/AMC options: {0}")]
    InvalidOptions(String),
    /// ASF text that does not follow the grammar.
    #[error("ASF line {line}: expected {expected}, found {found}")]
    AsfSyntax {
        line: usize,
        expected: String,
        found: String,
    },
    /// A missing required ASF element.
    #[error("ASF line {line}: missing {what}")]
    AsfMissing { line: usize, what: String },
    /// An ASF number that does not parse or is not finite (or not positive where it must be).
    #[error("ASF line {line}: {what}: expected {expected}, got {token:?}")]
    AsfNumber {
        line: usize,
        what: String,
        expected: &'static str,
        token: String,
    },
    /// Two bones with the same name.
    #[error("ASF line {line}: duplicate bone name {name:?} (first defined at line {first_line})")]
    DuplicateBone {
        line: usize,
        name: String,
        first_line: usize,
    },
    /// `:hierarchy` names a bone that `:bonedata` does not define.
    #[error("ASF line {line}: :hierarchy names bone {name:?}, which is not defined in :bonedata")]
    UndefinedBone { line: usize, name: String },
    /// A structural problem of `:hierarchy` (second parent, unreachable bone, root as child).
    #[error("ASF line {line}: {detail}")]
    Hierarchy { line: usize, detail: String },
    /// AMC text that does not follow the grammar.
    #[error("AMC line {line}: expected {expected}, found {found}")]
    AmcSyntax {
        line: usize,
        expected: String,
        found: String,
    },
    /// A frame number that does not follow the previous one.
    #[error("AMC line {line}: frame index {frame}: expected frame number {expected}, got {got}")]
    FrameNumber {
        line: usize,
        frame: usize,
        expected: i64,
        got: i64,
    },
    /// An AMC bone line for a bone the skeleton does not have.
    #[error("AMC line {line}: frame index {frame} (frame {number}): unknown bone {bone:?}")]
    UnknownBone {
        line: usize,
        frame: usize,
        number: i64,
        bone: String,
    },
    /// The same bone twice in one frame.
    #[error(
        "AMC line {line}: frame index {frame} (frame {number}): bone {bone:?} listed twice \
         (first at line {first_line})"
    )]
    DuplicateBoneInFrame {
        line: usize,
        frame: usize,
        number: i64,
        bone: String,
        first_line: usize,
    },
    /// A bone with dofs that has no line in a frame.
    #[error(
        "AMC line {line}: frame index {frame} (frame {number}): bone {bone:?} has no values in \
         this frame"
    )]
    MissingBone {
        line: usize,
        frame: usize,
        number: i64,
        bone: String,
    },
    /// A bone line whose number of values differs from the bone's dofs.
    #[error(
        "AMC line {line}: frame index {frame} (frame {number}): bone {bone:?}: expected \
         {expected} values, got {got}"
    )]
    WrongValueCount {
        line: usize,
        frame: usize,
        number: i64,
        bone: String,
        expected: usize,
        got: usize,
    },
    /// A skeleton or motion beyond the reader's limits (see the module doc).
    #[error("{kind} line {line}: too large: {detail}")]
    TooLarge {
        /// `"ASF"` or `"AMC"`.
        kind: &'static str,
        line: usize,
        detail: String,
    },
    /// A value that is not a number, or NaN/infinite.
    #[error(
        "AMC line {line}: frame index {frame} (frame {number}): bone {bone:?}: value {index}: \
         expected a finite number, got {token:?}"
    )]
    BadValue {
        line: usize,
        frame: usize,
        number: i64,
        bone: String,
        /// 0-based position among the bone's values.
        index: usize,
        token: String,
    },
}

/// Reads an ASF skeleton and an AMC motion from files; see [`parse_asf`] and [`parse_amc`]. I/O
/// errors are [`AsfError::Io`] and name the path.
pub fn read_asf_amc(asf: &Path, amc: &Path, opts: &AsfOptions) -> Result<Motion, AsfError> {
    let read = |kind, path: &Path| {
        std::fs::read_to_string(path).map_err(|source| AsfError::Io {
            kind,
            path: path.to_path_buf(),
            source,
        })
    };
    let asf_text = read("ASF", asf)?;
    let amc_text = read("AMC", amc)?;
    let skeleton = parse_asf(&asf_text, opts)?;
    parse_amc(&amc_text, &skeleton, opts)
}

fn check_options(opts: &AsfOptions) -> Result<(), AsfError> {
    if !(opts.base_unit_m.is_finite() && opts.base_unit_m > 0.0) {
        return Err(AsfError::InvalidOptions(format!(
            "base_unit_m must be a positive finite number of metres, got {}",
            opts.base_unit_m
        )));
    }
    if !(opts.frame_time.is_finite() && opts.frame_time > 0.0) {
        return Err(AsfError::InvalidOptions(format!(
            "frame_time must be a positive finite number of seconds, got {}",
            opts.frame_time
        )));
    }
    Ok(())
}

/// Lines with their 1-based numbers, trimmed, without blank and `#` comment lines.
fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Order of rotations from an axis string such as `XYZ` (first listed is applied first).
fn rotation_order(line: usize, token: &str) -> Result<[Axis; 3], AsfError> {
    token
        .parse::<EulerConvention>()
        .map(|c| c.axes())
        .map_err(|_| AsfError::AsfSyntax {
            line,
            expected: "an axis order of three distinct letters such as XYZ".into(),
            found: format!("{token:?}"),
        })
}

/// `R = R_{order[2]} * R_{order[1]} * R_{order[0]}` with angles (radians) taken per axis from
/// `xyz`.
fn axis_rotation(order: [Axis; 3], xyz: [f64; 3]) -> UnitQuaternion<f64> {
    order.iter().fold(UnitQuaternion::identity(), |acc, &a| {
        a.rotation(xyz[a.index()]) * acc
    })
}

fn asf_number(line: usize, what: &str, token: &str) -> Result<f64, AsfError> {
    match token.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(AsfError::AsfNumber {
            line,
            what: what.into(),
            expected: "a finite number",
            token: token.into(),
        }),
    }
}

fn asf_numbers<const N: usize>(
    line: usize,
    what: &str,
    tokens: &[&str],
) -> Result<[f64; N], AsfError> {
    if tokens.len() < N {
        return Err(AsfError::AsfSyntax {
            line,
            expected: format!("{N} numbers for {what}"),
            found: format!("{}", tokens.len()),
        });
    }
    let mut out = [0.0; N];
    for (o, t) in out.iter_mut().zip(tokens) {
        *o = asf_number(line, what, t)?;
    }
    Ok(out)
}

fn parse_dofs(line: usize, what: &str, tokens: &[&str]) -> Result<Vec<Dof>, AsfError> {
    let mut out: Vec<Dof> = Vec::with_capacity(tokens.len());
    for t in tokens {
        let d = Dof::parse(t).ok_or_else(|| AsfError::AsfSyntax {
            line,
            expected: format!("{what}: one of rx ry rz tx ty tz l"),
            found: format!("{t:?}"),
        })?;
        if out.contains(&d) {
            return Err(AsfError::AsfSyntax {
                line,
                expected: format!("{what}: each degree of freedom once"),
                found: format!("{t:?} twice"),
            });
        }
        out.push(d);
    }
    Ok(out)
}

/// A bone as written, in file units.
struct RawBone {
    line: usize,
    name_line: usize,
    /// Line of `length`.
    length_line: usize,
    id: Option<i64>,
    name: Option<String>,
    direction: Option<Vector3<f64>>,
    length: Option<f64>,
    axis: ([f64; 3], [Axis; 3]),
    dof: Vec<Dof>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Section {
    Preamble,
    Units,
    Root,
    Bonedata,
    Hierarchy,
    Skip,
}

/// Parses an ASF skeleton. Lengths are converted to metres with `opts.base_unit_m / L` where `L`
/// is `:units length`. Fails on the first problem, naming its line.
pub fn parse_asf(text: &str, opts: &AsfOptions) -> Result<AsfSkeleton, AsfError> {
    check_options(opts)?;
    let mut section = Section::Preamble;
    let mut name = None;
    let mut length_unit = 1.0;
    let mut angle_unit = AngleUnit::Degrees;
    let mut root_order: Vec<Dof> = Vec::new();
    let mut root_axis_order = [Axis::X, Axis::Y, Axis::Z];
    let mut root_position = [0.0; 3];
    let mut root_position_line = 1;
    let mut root_orientation = [0.0; 3];
    let mut raw: Vec<RawBone> = Vec::new();
    let mut current: Option<RawBone> = None;
    let mut hierarchy_begun = false;
    let mut hierarchy_ended = false;
    let mut links: Vec<(usize, String, String)> = Vec::new(); // (line, parent, child)
    let mut last_line = 1;

    for (line, l) in content_lines(text) {
        last_line = line;
        let tokens: Vec<&str> = l.split_whitespace().collect();
        let key = tokens[0];
        if key.starts_with(':') {
            if let Some(b) = &current {
                return Err(AsfError::AsfSyntax {
                    line,
                    expected: format!("end of the bone block begun at line {}", b.line),
                    found: format!("{key:?}"),
                });
            }
            if section == Section::Hierarchy && hierarchy_begun && !hierarchy_ended {
                return Err(AsfError::AsfSyntax {
                    line,
                    expected: "end of :hierarchy".into(),
                    found: format!("{key:?}"),
                });
            }
            section = match key.to_ascii_lowercase().as_str() {
                ":name" => {
                    name = Some(tokens[1..].join(" "));
                    Section::Preamble
                }
                ":version" => Section::Preamble,
                ":units" => Section::Units,
                ":root" => Section::Root,
                ":bonedata" => Section::Bonedata,
                ":hierarchy" => {
                    hierarchy_begun = false;
                    hierarchy_ended = false;
                    Section::Hierarchy
                }
                // :documentation and anything unknown.
                _ => Section::Skip,
            };
            continue;
        }
        let args = &tokens[1..];
        let lower = key.to_ascii_lowercase();
        match section {
            Section::Preamble => {
                return Err(AsfError::AsfSyntax {
                    line,
                    expected: "a section keyword such as :units or :root".into(),
                    found: format!("{key:?}"),
                });
            }
            Section::Skip => {}
            Section::Units => match lower.as_str() {
                "length" => {
                    let t = args.first().copied().unwrap_or("");
                    match t.parse::<f64>() {
                        Ok(v) if v.is_finite() && v > 0.0 => length_unit = v,
                        _ => {
                            return Err(AsfError::AsfNumber {
                                line,
                                what: ":units length".into(),
                                expected: "a positive finite number",
                                token: t.into(),
                            });
                        }
                    }
                }
                "angle" => {
                    let t = args.first().copied().unwrap_or("");
                    angle_unit = match t.to_ascii_lowercase().as_str() {
                        "deg" | "degree" | "degrees" => AngleUnit::Degrees,
                        "rad" | "radian" | "radians" => AngleUnit::Radians,
                        _ => {
                            return Err(AsfError::AsfSyntax {
                                line,
                                expected: ":units angle deg or rad".into(),
                                found: format!("{t:?}"),
                            });
                        }
                    }
                }
                _ => {}
            },
            Section::Root => match lower.as_str() {
                "order" => {
                    root_order = parse_dofs(line, ":root order", args)?;
                    if root_order.contains(&Dof::Length) {
                        return Err(AsfError::AsfSyntax {
                            line,
                            expected: ":root order of TX TY TZ RX RY RZ".into(),
                            found: "L".into(),
                        });
                    }
                }
                "axis" => {
                    let t = args.first().copied().unwrap_or("");
                    root_axis_order = rotation_order(line, t)?;
                }
                "position" => {
                    root_position = asf_numbers::<3>(line, ":root position", args)?;
                    root_position_line = line;
                }
                "orientation" => {
                    root_orientation = asf_numbers::<3>(line, ":root orientation", args)?
                }
                _ => {}
            },
            Section::Bonedata => {
                let Some(b) = current.as_mut() else {
                    if lower == "begin" {
                        current = Some(RawBone {
                            line,
                            name_line: line,
                            length_line: line,
                            id: None,
                            name: None,
                            direction: None,
                            length: None,
                            axis: ([0.0; 3], [Axis::X, Axis::Y, Axis::Z]),
                            dof: Vec::new(),
                        });
                        continue;
                    }
                    return Err(AsfError::AsfSyntax {
                        line,
                        expected: "begin (a bone block)".into(),
                        found: format!("{key:?}"),
                    });
                };
                match lower.as_str() {
                    "end" => raw.push(current.take().expect("inside a bone block")),
                    "id" => {
                        let t = args.first().copied().unwrap_or("");
                        b.id = Some(t.parse().map_err(|_| AsfError::AsfNumber {
                            line,
                            what: "bone id".into(),
                            expected: "an integer",
                            token: t.into(),
                        })?);
                    }
                    "name" => {
                        if args.is_empty() {
                            return Err(AsfError::AsfMissing {
                                line,
                                what: "the bone's name after name".into(),
                            });
                        }
                        b.name = Some(args.join(" "));
                        b.name_line = line;
                    }
                    "direction" => {
                        b.direction = Some(asf_numbers::<3>(line, "direction", args)?.into());
                    }
                    "length" => {
                        let t = args.first().copied().unwrap_or("");
                        let v = asf_number(line, "length", t)?;
                        if v < 0.0 {
                            return Err(AsfError::AsfNumber {
                                line,
                                what: "length".into(),
                                expected: "a non-negative number",
                                token: t.into(),
                            });
                        }
                        b.length = Some(v);
                        b.length_line = line;
                    }
                    "axis" => {
                        let angles = asf_numbers::<3>(line, "axis", args)?;
                        let t = args.get(3).copied().unwrap_or("");
                        b.axis = (angles, rotation_order(line, t)?);
                    }
                    "dof" => b.dof = parse_dofs(line, "dof", args)?,
                    // limits, its continuation lines "(a b)", bodymass, cofmass, ...
                    _ => {}
                }
            }
            Section::Hierarchy => {
                if !hierarchy_begun {
                    if lower == "begin" {
                        hierarchy_begun = true;
                        continue;
                    }
                    return Err(AsfError::AsfSyntax {
                        line,
                        expected: "begin after :hierarchy".into(),
                        found: format!("{key:?}"),
                    });
                }
                if hierarchy_ended {
                    return Err(AsfError::AsfSyntax {
                        line,
                        expected: "a section keyword after the end of :hierarchy".into(),
                        found: format!("{key:?}"),
                    });
                }
                if lower == "end" {
                    hierarchy_ended = true;
                    continue;
                }
                for child in args {
                    links.push((line, key.to_string(), child.to_string()));
                }
            }
        }
    }
    if let Some(b) = &current {
        return Err(AsfError::AsfMissing {
            line: last_line,
            what: format!("end of the bone block begun at line {}", b.line),
        });
    }
    if section == Section::Hierarchy && hierarchy_begun && !hierarchy_ended {
        return Err(AsfError::AsfMissing {
            line: last_line,
            what: "end of :hierarchy".into(),
        });
    }

    let scale = opts.base_unit_m / length_unit;
    let angle = |v: [f64; 3]| v.map(|a| angle_unit.to_radians(a));
    // A file length in metres; `:units length` may be tiny, so the product can overflow.
    let scaled = |line: usize, what: &str, v: f64| -> Result<f64, AsfError> {
        let m = v * scale;
        if m.is_finite() {
            Ok(m)
        } else {
            Err(AsfError::AsfNumber {
                line,
                what: what.into(),
                expected: "a length that is finite in metres (after :units length)",
                token: v.to_string(),
            })
        }
    };
    for v in root_position {
        scaled(root_position_line, ":root position", v)?;
    }

    // Bones in file order, validated.
    let mut file_bones: Vec<AsfBone> = Vec::with_capacity(raw.len());
    let mut first_line: HashMap<String, usize> = HashMap::new();
    for r in raw {
        let Some(bname) = r.name else {
            return Err(AsfError::AsfMissing {
                line: r.line,
                what: "name in the bone block".into(),
            });
        };
        let Some(direction) = r.direction else {
            return Err(AsfError::AsfMissing {
                line: r.line,
                what: format!("direction of bone {bname:?}"),
            });
        };
        let Some(length) = r.length else {
            return Err(AsfError::AsfMissing {
                line: r.line,
                what: format!("length of bone {bname:?}"),
            });
        };
        if bname.eq_ignore_ascii_case("root") {
            return Err(AsfError::AsfSyntax {
                line: r.line,
                expected: "a bone name other than root".into(),
                found: format!("{bname:?}"),
            });
        }
        if let Some(&first) = first_line.get(&bname) {
            return Err(AsfError::DuplicateBone {
                line: r.name_line,
                name: bname,
                first_line: first,
            });
        }
        first_line.insert(bname.clone(), r.name_line);
        let n = direction.norm();
        let direction = if n.is_finite() {
            if n > 0.0 { direction / n } else { direction }
        } else {
            // The squares overflowed (components near f64::MAX): normalise a scaled copy.
            let m = direction.amax();
            let d = direction / m;
            d / d.norm()
        };
        let length = scaled(r.length_line, &format!("length of bone {bname:?}"), length)?;
        file_bones.push(AsfBone {
            id: r.id,
            name: bname,
            direction,
            length,
            axis: axis_rotation(r.axis.1, angle(r.axis.0)),
            dof: r.dof,
            parent: None,
            line: r.line,
        });
    }

    // Hierarchy: parent of every bone, children lists in listed order. `usize::MAX` is the root.
    const ROOT: usize = usize::MAX;
    let index: HashMap<&str, usize> = file_bones
        .iter()
        .enumerate()
        .map(|(i, b)| (b.name.as_str(), i))
        .collect();
    let mut parent_of: Vec<Option<(usize, usize)>> = vec![None; file_bones.len()]; // (parent, line)
    let mut children: HashMap<usize, Vec<usize>> = HashMap::new();
    for (line, parent, child) in &links {
        let p = if parent.eq_ignore_ascii_case("root") {
            ROOT
        } else {
            *index
                .get(parent.as_str())
                .ok_or_else(|| AsfError::UndefinedBone {
                    line: *line,
                    name: parent.clone(),
                })?
        };
        if child.eq_ignore_ascii_case("root") {
            return Err(AsfError::Hierarchy {
                line: *line,
                detail: "root cannot be the child of a bone".into(),
            });
        }
        let c = *index
            .get(child.as_str())
            .ok_or_else(|| AsfError::UndefinedBone {
                line: *line,
                name: child.clone(),
            })?;
        if let Some((_, first)) = parent_of[c] {
            return Err(AsfError::Hierarchy {
                line: *line,
                detail: format!(
                    "bone {child:?} already has a parent (given at line {first}); a bone has one parent"
                ),
            });
        }
        parent_of[c] = Some((p, *line));
        children.entry(p).or_default().push(c);
    }

    // Depth-first order from the root.
    let mut order: Vec<usize> = Vec::with_capacity(file_bones.len());
    let mut stack: Vec<usize> = children.get(&ROOT).cloned().unwrap_or_default();
    stack.reverse();
    while let Some(b) = stack.pop() {
        order.push(b);
        if let Some(ch) = children.get(&b) {
            stack.extend(ch.iter().rev());
        }
    }
    if order.len() != file_bones.len() {
        let mut reached = vec![false; file_bones.len()];
        for &b in &order {
            reached[b] = true;
        }
        let lost = (0..file_bones.len())
            .find(|&b| !reached[b])
            .expect("a bone");
        let b = &file_bones[lost];
        let detail = match parent_of[lost] {
            None => format!("bone {:?} has no parent in :hierarchy", b.name),
            Some(_) => format!(
                "bone {:?} is not connected to root in :hierarchy (cycle)",
                b.name
            ),
        };
        let line = parent_of[lost].map(|(_, l)| l).unwrap_or(b.line);
        return Err(AsfError::Hierarchy { line, detail });
    }
    let mut new_index = vec![0usize; file_bones.len()];
    for (k, &b) in order.iter().enumerate() {
        new_index[b] = k;
    }
    let mut slots: Vec<Option<AsfBone>> = file_bones.into_iter().map(Some).collect();
    let mut bones: Vec<AsfBone> = Vec::with_capacity(order.len());
    for &b in &order {
        let mut bone = slots[b].take().expect("each bone once");
        bone.parent = match parent_of[b] {
            Some((p, _)) if p != ROOT => Some(new_index[p]),
            _ => None,
        };
        bones.push(bone);
    }

    let root = AsfRoot {
        order: root_order,
        axis: axis_rotation(root_axis_order, angle(root_orientation)),
        position: Vector3::from(root_position) * scale,
    };
    let skeleton = build_skeleton(&root, &bones);
    let by_name = bones
        .iter()
        .enumerate()
        .map(|(i, b)| (b.name.clone(), i))
        .collect();
    Ok(AsfSkeleton {
        name,
        length_scale: scale,
        angle_unit,
        root,
        bones,
        skeleton,
        by_name,
    })
}

/// The BVH-like skeleton: root then bones, offsets and end sites in the parent's bone frame.
fn build_skeleton(root: &AsfRoot, bones: &[AsfBone]) -> Skeleton {
    let mut has_children = vec![false; bones.len()];
    for b in bones {
        if let Some(p) = b.parent {
            has_children[p] = true;
        }
    }
    let mut joints = Vec::with_capacity(bones.len() + 1);
    joints.push(Joint {
        name: "root".into(),
        parent: None,
        offset: root.position,
        end_site: None,
    });
    for (i, b) in bones.iter().enumerate() {
        let offset = match b.parent {
            None => Vector3::zeros(),
            Some(p) => {
                let pb = &bones[p];
                pb.axis.inverse() * (pb.direction * pb.length)
            }
        };
        joints.push(Joint {
            name: b.name.clone(),
            parent: Some(b.parent.map_or(0, |p| p + 1)),
            offset,
            end_site: (!has_children[i]).then(|| b.axis.inverse() * (b.direction * b.length)),
        });
    }
    Skeleton { joints }
}

/// `M` from dof values in radians (translations and length skipped): the first listed rotation
/// is applied first (rightmost).
fn dof_rotation(dofs: &[Dof], values: &[f64]) -> UnitQuaternion<f64> {
    dofs.iter()
        .zip(values)
        .fold(UnitQuaternion::identity(), |acc, (d, &v)| match d {
            Dof::Rotation(a) => a.rotation(v) * acc,
            _ => acc,
        })
}

/// How many joints more than values per frame a skeleton may have for reading AMC frames. Every
/// frame stores a rotation for every joint, but bones without dofs cost no bytes in the AMC, so
/// without a bound a skeleton of thousands of dof-less bones would make each two-byte frame-number
/// line ask for tens of kilobytes. Real skeletons have one to three dofs per bone (CMU: 62 values
/// for 31 joints).
pub const MAX_JOINTS_WITHOUT_VALUES: usize = 64;

fn check_joints_without_values(asf: &AsfSkeleton, line: usize) -> Result<(), AsfError> {
    let values: usize = asf.root.order.len() + asf.bones.iter().map(|b| b.dof.len()).sum::<usize>();
    let joints = asf.bones.len() + 1;
    if joints > values.saturating_add(MAX_JOINTS_WITHOUT_VALUES) {
        return Err(AsfError::TooLarge {
            kind: "AMC",
            line,
            detail: format!(
                "the skeleton has {joints} joints but only {values} values per frame; at most \
                 {MAX_JOINTS_WITHOUT_VALUES} joints more than values are accepted"
            ),
        });
    }
    Ok(())
}

/// Parses AMC text against `asf` into a [`Motion`] with `opts.frame_time` (see the module doc for
/// the conversion). Fails on the first problem, naming its line, frame and bone.
pub fn parse_amc(text: &str, asf: &AsfSkeleton, opts: &AsfOptions) -> Result<Motion, AsfError> {
    check_options(opts)?;
    let n_bones = asf.bones.len();
    // Constant part of each bone's local rotation: C_p^-1 * C_i.
    let pre: Vec<UnitQuaternion<f64>> = asf
        .bones
        .iter()
        .map(|b| {
            let cp = b.parent.map_or(asf.root.axis, |p| asf.bones[p].axis);
            cp.inverse() * b.axis
        })
        .collect();
    let mut unit = asf.angle_unit;
    let mut header = true;
    let mut root_positions: Vec<Vector3<f64>> = Vec::new();
    let mut rotations: Vec<Vec<UnitQuaternion<f64>>> = Vec::new();

    // State of the frame being read.
    struct Frame {
        line: usize,
        number: i64,
        seen: Vec<Option<usize>>, // line of each joint's values (root = 0)
        local: Vec<UnitQuaternion<f64>>,
        root: Vector3<f64>,
    }
    let mut frame: Option<Frame> = None;
    let mut values: Vec<f64> = Vec::new();

    let finish = |f: Frame,
                  index: usize,
                  root_positions: &mut Vec<Vector3<f64>>,
                  rotations: &mut Vec<Vec<UnitQuaternion<f64>>>|
     -> Result<(), AsfError> {
        let root_needed = !asf.root.order.is_empty();
        if root_needed && f.seen[0].is_none() {
            return Err(AsfError::MissingBone {
                line: f.line,
                frame: index,
                number: f.number,
                bone: "root".into(),
            });
        }
        for (i, b) in asf.bones.iter().enumerate() {
            if !b.dof.is_empty() && f.seen[i + 1].is_none() {
                return Err(AsfError::MissingBone {
                    line: f.line,
                    frame: index,
                    number: f.number,
                    bone: b.name.clone(),
                });
            }
        }
        root_positions.push(f.root);
        rotations.push(f.local);
        Ok(())
    };

    for (line, l) in content_lines(text) {
        let tokens: Vec<&str> = l.split_whitespace().collect();
        let key = tokens[0];
        if key.starts_with(':') {
            if !header {
                return Err(AsfError::AmcSyntax {
                    line,
                    expected: "frame data (header keywords come before the first frame)".into(),
                    found: format!("{key:?}"),
                });
            }
            match key.to_ascii_uppercase().as_str() {
                ":DEGREES" => unit = AngleUnit::Degrees,
                ":RADIANS" => unit = AngleUnit::Radians,
                _ => {}
            }
            continue;
        }
        if tokens.len() == 1
            && let Ok(number) = key.parse::<i64>()
        {
            // A new frame.
            if header {
                check_joints_without_values(asf, line)?;
            }
            header = false;
            let index = rotations.len() + usize::from(frame.is_some());
            if let Some(f) = frame.take() {
                let Some(expected) = f.number.checked_add(1) else {
                    return Err(AsfError::AmcSyntax {
                        line,
                        expected: format!("no frame after frame number {}", f.number),
                        found: format!("frame {number}"),
                    });
                };
                finish(f, index - 1, &mut root_positions, &mut rotations)?;
                if number != expected {
                    return Err(AsfError::FrameNumber {
                        line,
                        frame: index,
                        expected,
                        got: number,
                    });
                }
            }
            let mut local = Vec::with_capacity(n_bones + 1);
            local.push(asf.root.axis);
            local.extend(pre.iter().copied());
            frame = Some(Frame {
                line,
                number,
                seen: vec![None; n_bones + 1],
                local,
                root: asf.root.position,
            });
            continue;
        }
        let index = rotations.len();
        let Some(f) = frame.as_mut() else {
            return Err(AsfError::AmcSyntax {
                line,
                expected: "a frame number before the first bone line".into(),
                found: format!("{key:?}"),
            });
        };
        let (joint, dofs) = if key == "root" {
            (0, asf.root.order.as_slice())
        } else if let Some(b) = asf.bone_index(key) {
            (b + 1, asf.bones[b].dof.as_slice())
        } else {
            return Err(AsfError::UnknownBone {
                line,
                frame: index,
                number: f.number,
                bone: key.into(),
            });
        };
        if let Some(first_line) = f.seen[joint] {
            return Err(AsfError::DuplicateBoneInFrame {
                line,
                frame: index,
                number: f.number,
                bone: key.into(),
                first_line,
            });
        }
        f.seen[joint] = Some(line);
        let args = &tokens[1..];
        if args.len() != dofs.len() {
            return Err(AsfError::WrongValueCount {
                line,
                frame: index,
                number: f.number,
                bone: key.into(),
                expected: dofs.len(),
                got: args.len(),
            });
        }
        values.clear();
        for (i, (t, d)) in args.iter().zip(dofs).enumerate() {
            let v = match t.parse::<f64>() {
                Ok(v) if v.is_finite() => v,
                _ => {
                    return Err(AsfError::BadValue {
                        line,
                        frame: index,
                        number: f.number,
                        bone: key.into(),
                        index: i,
                        token: (*t).into(),
                    });
                }
            };
            values.push(match d {
                Dof::Rotation(_) => unit.to_radians(v),
                _ => v,
            });
        }
        if joint == 0 {
            for (d, &v) in dofs.iter().zip(&values) {
                if let Dof::Translation(a) = d {
                    f.root[a.index()] = v * asf.length_scale;
                }
            }
            f.local[0] = asf.root.axis * dof_rotation(dofs, &values);
        } else {
            f.local[joint] = pre[joint - 1] * dof_rotation(dofs, &values);
        }
    }
    if let Some(f) = frame.take() {
        let index = rotations.len();
        finish(f, index, &mut root_positions, &mut rotations)?;
    }
    Ok(Motion {
        skeleton: asf.skeleton.clone(),
        frame_time: opts.frame_time,
        root_positions,
        rotations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    /// Root, a "hip" bone with no dof, a "thigh" with `dof rx ry rz` and a tilted axis, a "shin"
    /// with `dof rz rx`. Length unit 0.5 -> 2 inches per unit.
    const ASF: &str = "# tiny
:version 1.10
:name test
:units
  mass 1.0
  length 0.5
  angle ANGLE
:documentation
  anything here
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name hip
     direction 1 0 0
     length 2
     axis 0 0 0 XYZ
  end
  begin
     id 2
     name thigh
     direction 0 -1 0
     length 10
     axis 0 0 Z20 XYZ
    dof rx ry rz
    limits (-160.0 20.0)
           (-70.0 70.0)
           (-60.0 70.0)
  end
  begin
     id 3
     name shin
     direction 0 -1 0
     length 8
     axis 0 0 0 XYZ
    dof rz rx
    limits (-10.0 170.0)
           (-10.0 170.0)
  end
:hierarchy
  begin
    root hip
    hip thigh
    thigh shin
  end
";

    fn asf_deg() -> String {
        ASF.replace("ANGLE", "deg").replace("Z20", "20")
    }

    fn asf_rad() -> String {
        ASF.replace("ANGLE", "rad")
            .replace("Z20", &20f64.to_radians().to_string())
    }

    const AMC_DEG: &str = ":FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 90 0 0
thigh 10 20 30
shin 90 -90
2
root 0 0 0 0 0 0
shin 0 0
thigh 0 0 0
";

    fn amc_rad() -> String {
        let d = |x: f64| x.to_radians().to_string();
        format!(
            ":FULLY-SPECIFIED\n:RADIANS\n1\nroot 1 2 3 {} 0 0\nthigh {} {} {}\nshin {} {}\n2\n\
             root 0 0 0 0 0 0\nshin 0 0\nthigh 0 0 0\n",
            d(90.0),
            d(10.0),
            d(20.0),
            d(30.0),
            d(90.0),
            d(-90.0)
        )
    }

    fn opts() -> AsfOptions {
        AsfOptions::default()
    }

    fn deg_motion() -> Motion {
        let asf = parse_asf(&asf_deg(), &opts()).unwrap();
        parse_amc(AMC_DEG, &asf, &opts()).unwrap()
    }

    fn close(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> bool {
        a.angle_to(b) < 1e-12
    }

    #[test]
    fn radians_and_degrees_give_the_same_rotations() {
        let deg = deg_motion();
        let asf_r = parse_asf(&asf_rad(), &opts()).unwrap();
        let rad = parse_amc(&amc_rad(), &asf_r, &opts()).unwrap();
        assert_eq!(deg.len(), 2);
        assert_eq!(rad.len(), 2);
        for f in 0..2 {
            for j in 0..4 {
                assert!(
                    deg.rotations[f][j].angle_to(&rad.rotations[f][j]) < 1e-12,
                    "frame {f} joint {j}"
                );
            }
            assert!((deg.root_positions[f] - rad.root_positions[f]).norm() < 1e-15);
        }
        // The AMC's own :DEGREES wins over a radian ASF.
        let mixed = parse_amc(AMC_DEG, &asf_r, &opts()).unwrap();
        for (a, b) in mixed
            .rotations
            .iter()
            .flatten()
            .zip(deg.rotations.iter().flatten())
        {
            assert!(a.angle_to(b) < 1e-12);
        }
        // Without an AMC angle line the ASF's unit applies.
        let no_kw = AMC_DEG.replace(":DEGREES\n", "");
        let asf_d = parse_asf(&asf_deg(), &opts()).unwrap();
        assert_eq!(parse_amc(&no_kw, &asf_d, &opts()).unwrap(), deg);
        let as_rad = parse_amc(&no_kw, &asf_r, &opts()).unwrap();
        assert!(close(&as_rad.rotations[0][0], &Axis::X.rotation(90.0)));
    }

    #[test]
    fn joints_offsets_and_end_sites_follow_the_bone_axes() {
        let m = deg_motion();
        let j = &m.skeleton.joints;
        let names: Vec<&str> = j.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ["root", "hip", "thigh", "shin"]);
        assert_eq!(
            j.iter().map(|j| j.parent).collect::<Vec<_>>(),
            [None, Some(0), Some(1), Some(2)]
        );
        let unit = 0.0254 / 0.5; // metres per file unit
        assert!(
            j[1].offset.norm() < 1e-15,
            "children of the root sit at the root"
        );
        // thigh sits at the end of hip: C_hip = I, so (2, 0, 0) units.
        assert!((j[2].offset - Vector3::new(2.0 * unit, 0.0, 0.0)).norm() < 1e-15);
        // shin sits at the end of thigh, in thigh's frame C = Rz(20):
        // Rz(-20) * (0, -10, 0) = (-10 sin 20, -10 cos 20, 0).
        let s = 20f64.to_radians();
        let expect = Vector3::new(-10.0 * s.sin(), -10.0 * s.cos(), 0.0) * unit;
        assert!((j[3].offset - expect).norm() < 1e-12, "{}", j[3].offset);
        assert!((j[3].end_site.unwrap() - Vector3::new(0.0, -8.0 * unit, 0.0)).norm() < 1e-15);
        assert_eq!(j[0].end_site, None);
        assert_eq!(j[2].end_site, None);
        // Root translation scaled.
        assert!((m.root_positions[0] - Vector3::new(1.0, 2.0, 3.0) * unit).norm() < 1e-15);
    }

    #[test]
    fn local_rotations_are_parent_axis_inverse_times_axis_times_dofs() {
        let m = deg_motion();
        let d = |a: f64| a.to_radians();
        let r = &m.rotations[0];
        // Root: RX 90 only -> Rx(90).
        assert!(close(&r[0], &Axis::X.rotation(FRAC_PI_2)));
        // hip: no dof, C = I -> identity.
        assert!(close(&r[1], &UnitQuaternion::identity()));
        // thigh: C_hip^-1 * Rz(20) * (Rz(30) Ry(20) Rx(10)).
        let thigh = Axis::Z.rotation(d(20.0))
            * Axis::Z.rotation(d(30.0))
            * Axis::Y.rotation(d(20.0))
            * Axis::X.rotation(d(10.0));
        assert!(close(&r[2], &thigh));
        // shin: Rz(-20) * I * Rx(-90) * Rz(90) (dof rz rx: rz applied first).
        let shin =
            Axis::Z.rotation(d(-20.0)) * Axis::X.rotation(d(-90.0)) * Axis::Z.rotation(d(90.0));
        assert!(close(&r[3], &shin));
        // Frame 2 is the rest pose: only the constant axis parts remain.
        let r = &m.rotations[1];
        assert!(close(&r[2], &Axis::Z.rotation(d(20.0))));
        assert!(close(&r[3], &Axis::Z.rotation(d(-20.0))));
    }

    #[test]
    fn dof_order_matters() {
        // dof rz rx with values (90, -90): M = Rx(-90) * Rz(90). By hand, Rz(90) carries x to y
        // and Rx(-90) carries y to -z. dof rx rz with the same values: M = Rz(-90) * Rx(90);
        // Rx(90) leaves x alone and Rz(-90) carries it to -y.
        let m_rzrx = dof_rotation(
            &[Dof::Rotation(Axis::Z), Dof::Rotation(Axis::X)],
            &[FRAC_PI_2, -FRAC_PI_2],
        );
        assert!((m_rzrx * Vector3::x() + Vector3::z()).norm() < 1e-12);
        let m_rxrz = dof_rotation(
            &[Dof::Rotation(Axis::X), Dof::Rotation(Axis::Z)],
            &[FRAC_PI_2, -FRAC_PI_2],
        );
        assert!((m_rxrz * Vector3::x() + Vector3::y()).norm() < 1e-12);
        // And through the files: swapping the dof order of shin changes its rotation.
        let swapped = asf_deg().replace("dof rz rx", "dof rx rz");
        let asf = parse_asf(&swapped, &opts()).unwrap();
        let m = parse_amc(AMC_DEG, &asf, &opts()).unwrap();
        let d = |a: f64| a.to_radians();
        let shin =
            Axis::Z.rotation(d(-20.0)) * Axis::Z.rotation(d(-90.0)) * Axis::X.rotation(d(90.0));
        assert!(close(&m.rotations[0][3], &shin));
        assert!(m.rotations[0][3].angle_to(&deg_motion().rotations[0][3]) > 0.5);
    }

    #[test]
    fn amc_errors_name_line_frame_and_bone() {
        let asf = parse_asf(&asf_deg(), &opts()).unwrap();
        let amc = |t: String| parse_amc(&t, &asf, &opts()).unwrap_err();
        let e = amc(AMC_DEG.replace("shin 0 0", "shin 0"));
        assert!(matches!(
            e,
            AsfError::WrongValueCount { line: 9, frame: 1, number: 2, ref bone, expected: 2, got: 1 }
                if bone == "shin"
        ));
        assert_eq!(
            e.to_string(),
            "AMC line 9: frame index 1 (frame 2): bone \"shin\": expected 2 values, got 1"
        );
        let e = amc(AMC_DEG.replace("thigh 10 20 30", "thigh 10 x 30"));
        assert!(
            matches!(
                e,
                AsfError::BadValue {
                    line: 5,
                    frame: 0,
                    index: 1,
                    ..
                }
            ),
            "{e}"
        );
        let e = amc(AMC_DEG.replace("thigh 10 20 30", "thigh 10 nan 30"));
        assert!(
            matches!(
                e,
                AsfError::BadValue {
                    line: 5,
                    frame: 0,
                    index: 1,
                    ..
                }
            ),
            "{e}"
        );
        let e = amc(AMC_DEG.replace("shin 0 0", "calf 0 0"));
        assert!(
            matches!(e, AsfError::UnknownBone { line: 9, frame: 1, ref bone, .. } if bone == "calf")
        );
        let e = amc(AMC_DEG.replace("\n2\n", "\n3\n"));
        assert!(
            matches!(
                e,
                AsfError::FrameNumber {
                    line: 7,
                    frame: 1,
                    expected: 2,
                    got: 3
                }
            ),
            "{e}"
        );
        let e = amc(AMC_DEG.replace("thigh 0 0 0\n", ""));
        assert!(
            matches!(e, AsfError::MissingBone { line: 7, frame: 1, ref bone, .. } if bone == "thigh"),
            "{e}"
        );
        let e = amc(AMC_DEG.replace("shin 0 0", "thigh 0 0 0"));
        assert!(
            matches!(
                e,
                AsfError::DuplicateBoneInFrame {
                    line: 10,
                    first_line: 9,
                    ..
                }
            ),
            "{e}"
        );
        let e = amc(AMC_DEG.replace("1\nroot", "root"));
        assert!(matches!(e, AsfError::AmcSyntax { line: 3, .. }), "{e}");
    }

    #[test]
    fn asf_errors_name_the_line() {
        let asf = |t: String| parse_asf(&t, &opts()).unwrap_err();
        let e = asf(asf_deg().replace("thigh shin", "thigh calf"));
        assert!(
            matches!(e, AsfError::UndefinedBone { line: 48, ref name } if name == "calf"),
            "{e}"
        );
        let e = asf(asf_deg().replace("    hip thigh\n", ""));
        assert!(matches!(e, AsfError::Hierarchy { .. }), "{e}");
        let e = asf(asf_deg().replace("name shin", "name thigh"));
        assert!(
            matches!(
                e,
                AsfError::DuplicateBone {
                    line: 36,
                    first_line: 25,
                    ..
                }
            ),
            "{e}"
        );
        let e = asf(asf_deg().replace("length 8", "length eight"));
        assert!(matches!(e, AsfError::AsfNumber { line: 38, .. }), "{e}");
        let e = asf(asf_deg().replace("dof rz rx", "dof rz rw"));
        assert!(matches!(e, AsfError::AsfSyntax { line: 40, .. }), "{e}");
        let e = asf(asf_deg().replace("length 0.5", "length 0"));
        assert!(matches!(e, AsfError::AsfNumber { line: 6, .. }), "{e}");
        let e = asf(asf_deg().replace("    thigh shin\n  end\n", "    thigh shin\n"));
        assert!(matches!(e, AsfError::AsfMissing { .. }), "{e}");
    }

    #[test]
    fn crlf_and_tabs_give_the_same_motion() {
        let crlf = |t: &str| t.replace('\n', "\r\n").replace("  ", "\t");
        let asf = parse_asf(&crlf(&asf_deg()), &opts()).unwrap();
        assert_eq!(asf, parse_asf(&asf_deg(), &opts()).unwrap());
        assert_eq!(
            parse_amc(&crlf(AMC_DEG), &asf, &opts()).unwrap(),
            deg_motion()
        );
    }

    #[test]
    fn translation_dofs_are_consumed_and_ignored() {
        let text = asf_deg().replace("dof rz rx", "dof tx rz l rx");
        let asf = parse_asf(&text, &opts()).unwrap();
        let amc = AMC_DEG
            .replace("shin 90 -90", "shin 5 90 7 -90")
            .replace("shin 0 0", "shin 1 0 2 0");
        let m = parse_amc(&amc, &asf, &opts()).unwrap();
        assert_eq!(m.rotations, deg_motion().rotations);
    }
}
