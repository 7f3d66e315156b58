//! The session's CSV and JSON forms: exact round trips, the documented example, and errors that
//! name the line, frame and column or field.

use posetrack::core::session::{
    AccelerationFrame, CaptureSession, Device, Frame, Orientation, SESSION_FORMAT_VERSION,
    SegmentLengths, SessionError,
};
use posetrack::formats::csv::{
    read_session_csv, session_from_csv, session_to_csv, write_session_csv,
};
use posetrack::formats::json::{
    FormatError, read_session_json, session_from_json, session_to_json, write_session_json,
};
use std::path::PathBuf;

// --- Sessions -----------------------------------------------------------------------------------

fn device(name: &str, euler: &str) -> Device {
    Device {
        name: name.into(),
        segment: name.into(),
        euler: euler.parse().unwrap(),
    }
}

/// Quaternions, positions, headings, accelerations and segment lengths; awkward values on frame 1.
fn full_session() -> CaptureSession {
    let frames = (0..6)
        .map(|i| {
            let a = 0.05 * i as f64;
            let (s, c) = (a / 2.0).sin_cos();
            Frame {
                t: 0.1 * i as f64,
                position: Some([0.1 * i as f64, -0.0, 1.0 + 1e-300]),
                orientations: vec![
                    Orientation::Quat([c, 0.0, 0.0, s]),
                    Orientation::Quat([c, s, 0.0, 0.0]),
                    Orientation::Quat([c, 0.0, -s, 0.0]),
                ],
                heading: Some(a),
                acceleration: Some([9876.543210987654, 1e-300, -0.0]),
            }
        })
        .collect();
    CaptureSession {
        initial_heading: Some(0.25),
        format_version: SESSION_FORMAT_VERSION,
        name: "walk 01, take 2".into(),
        devices: vec![
            device("pelvis", "ZYX"),
            device("lfemur", "XYZ"),
            device("l.tibia", "YXZ"),
        ],
        heading_device: "pelvis".into(),
        acceleration_frame: AccelerationFrame::Sensor,
        segment_lengths: Some(SegmentLengths {
            hip_width: 0.2,
            thigh: 0.45,
            shank: 0.1 + 0.2 + 0.12,
            foot: 0.15,
        }),
        frames,
    }
}

/// Euler orientations only: no positions, headings or accelerations.
fn euler_session() -> CaptureSession {
    CaptureSession {
        initial_heading: None,
        format_version: SESSION_FORMAT_VERSION,
        name: String::new(),
        devices: vec![device("rfemur", "ZXY"), device("rtibia", "ZYX")],
        heading_device: "rtibia".into(),
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: None,
        frames: (0..4)
            .map(|i| Frame {
                t: 1e-7 * i as f64 - 0.5,
                position: None,
                orientations: vec![
                    Orientation::Euler([0.1 * i as f64, -1.2345678901234567, 3.0]),
                    Orientation::Euler([-0.0, 1e-300, 123456.789]),
                ],
                heading: None,
                acceleration: None,
            })
            .collect(),
    }
}

/// Values on the edges of formatting: shortest forms, subnormals, tiny magnitudes, the largest
/// a session accepts, negative zero, and 17-digit decimals. (Magnitudes beyond the session's
/// bounds, such as `1e21` and `f64::MAX`, cannot be in a valid session; the CSV number writer's
/// unit test covers them.)
const AWKWARD: [f64; 12] = [
    0.1,
    1e-300,
    -0.0,
    123456.789,
    5e-324,
    999999.9999999999,
    -f64::MIN_POSITIVE,
    1e-6,
    1e-7,
    f64::from_bits(1e-7_f64.to_bits() - 1),
    0.9008966719419211,
    -1.81996730402717e-179,
];

/// One Euler device whose angles and heading run through [`AWKWARD`], plus positions.
fn awkward_session() -> CaptureSession {
    CaptureSession {
        initial_heading: None,
        format_version: SESSION_FORMAT_VERSION,
        name: "awkward".into(),
        devices: vec![device("d", "ZYX")],
        heading_device: "d".into(),
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: None,
        frames: AWKWARD
            .iter()
            .enumerate()
            .map(|(i, &x)| Frame {
                t: i as f64 + 0.1,
                position: Some([x, -x, AWKWARD[(i + 1) % AWKWARD.len()]]),
                orientations: vec![Orientation::Euler([x, x / 3.0, -x])],
                heading: Some(x),
                acceleration: None,
            })
            .collect(),
    }
}

/// Every number of a session, in order, as bits (so that `-0.0` differs from `0.0`).
fn bits(s: &CaptureSession) -> Vec<u64> {
    let mut out = Vec::new();
    if let Some(l) = &s.segment_lengths {
        out.extend([l.hip_width, l.thigh, l.shank, l.foot]);
    }
    for f in &s.frames {
        out.push(f.t);
        out.extend(f.position.iter().flatten());
        for o in &f.orientations {
            match o {
                Orientation::Quat(q) => out.extend(q),
                Orientation::Euler(e) => out.extend(e),
            }
        }
        out.extend(f.heading);
        out.extend(f.acceleration.iter().flatten());
    }
    out.into_iter().map(f64::to_bits).collect()
}

fn assert_csv_round_trip(s: &CaptureSession) {
    s.validate().unwrap();
    let text = session_to_csv(s).unwrap();
    let back = session_from_csv(&text).unwrap();
    assert_eq!(&back, s);
    assert_eq!(bits(&back), bits(s));
    assert_eq!(session_to_csv(&back).unwrap(), text);
}

fn assert_json_round_trip(s: &CaptureSession) {
    s.validate().unwrap();
    let text = session_to_json(s);
    let back = session_from_json(&text).unwrap();
    assert_eq!(&back, s);
    assert_eq!(bits(&back), bits(s));
    assert_eq!(session_to_json(&back), text);
    // The layout is only whitespace: serde_json reads the same document.
    // (Both through serde_json's own parser, which rounds the same strings the same way.)
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&text).unwrap(),
        serde_json::from_str::<serde_json::Value>(&serde_json::to_string(s).unwrap()).unwrap()
    );
}

/// A fresh path in the temporary directory.
fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "posetrack-formats-session-{}-{name}",
        std::process::id()
    ))
}

// --- Round trips --------------------------------------------------------------------------------

#[test]
fn csv_round_trips_a_session_with_quaternions_positions_headings_accelerations_and_lengths() {
    assert_csv_round_trip(&full_session());
}

#[test]
fn csv_round_trips_a_session_with_euler_orientations_and_no_positions_or_headings() {
    let s = euler_session();
    assert_csv_round_trip(&s);
    let text = session_to_csv(&s).unwrap();
    let header = text.lines().find(|l| !l.starts_with('#')).unwrap();
    assert_eq!(
        header,
        "t,rfemur.e1,rfemur.e2,rfemur.e3,rtibia.e1,rtibia.e2,rtibia.e3"
    );
    assert!(text.contains("# name:\n"));
}

#[test]
fn csv_round_trips_awkward_numbers_bit_for_bit() {
    let s = awkward_session();
    assert_csv_round_trip(&s);
    let text = session_to_csv(&s).unwrap();
    // Shortest forms, and no cell hundreds of digits long.
    for cell in [
        "0.1",
        "1e-300",
        "-0",
        "123456.789",
        "5e-324",
        "0.000001",
        "1e-7",
    ] {
        assert!(
            text.lines().any(|l| l.split(',').any(|c| c == cell)),
            "{cell} not written"
        );
    }
    let data = text.lines().filter(|l| !l.starts_with('#')).skip(1);
    let longest = data.flat_map(|l| l.split(',')).map(str::len).max().unwrap();
    assert!(longest <= 24, "a cell of {longest} characters");
}

#[test]
fn json_round_trips_a_session_with_quaternions_positions_headings_accelerations_and_lengths() {
    assert_json_round_trip(&full_session());
}

#[test]
fn json_round_trips_a_session_with_euler_orientations_and_no_positions_or_headings() {
    assert_json_round_trip(&euler_session());
}

#[test]
fn json_round_trips_awkward_numbers_bit_for_bit() {
    assert_json_round_trip(&awkward_session());
}

/// serde_json's default float parser reads about one decimal in five one unit off in the last
/// place (`0.9008966719419211`); the session reader must not. The crate enables serde_json's
/// `float_roundtrip` feature, which the service's WebSocket messages rely on: checked here too.
#[test]
fn json_round_trips_decimals_that_serde_json_alone_reads_inexactly() {
    let x = 0.9008966719419211_f64;
    let plain: f64 = serde_json::from_str(&serde_json::to_string(&x).unwrap()).unwrap();
    assert_eq!(
        plain.to_bits(),
        x.to_bits(),
        "serde_json must be built with float_roundtrip (Cargo.toml)"
    );

    let mut s = euler_session();
    let mut state = 0x9E37_79B9_7F4A_7C15_u64;
    for f in &mut s.frames {
        for o in &mut f.orientations {
            *o = Orientation::Euler([0.0; 3].map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64 * 6.0 - 3.0
            }));
        }
    }
    assert_json_round_trip(&s);
    assert_csv_round_trip(&s);
}

#[test]
fn json_is_one_field_per_line_and_one_frame_per_line() {
    let text = session_to_json(&euler_session());
    assert!(text.starts_with("{\n  \"format_version\": 1,\n  \"name\": \"\",\n  \"devices\": [\n"));
    assert!(
        text.contains("\n    {\"name\":\"rfemur\",\"segment\":\"rfemur\",\"euler\":\"ZXY\"},\n")
    );
    assert!(text.contains(
        "\n    {\"t\":-0.5,\"orientations\":[{\"euler\":[0.0,-1.2345678901234567,3.0]},\
         {\"euler\":[-0.0,1e-300,123456.789]}]},\n"
    ));
    assert!(text.ends_with("\n  ]\n}\n"));
}

#[test]
fn files_round_trip_through_both_writers_and_readers() {
    let s = full_session();
    let csv = temp_path("full.csv");
    let json = temp_path("full.json");
    write_session_csv(&csv, &s).unwrap();
    write_session_json(&json, &s).unwrap();
    assert_eq!(read_session_csv(&csv).unwrap(), s);
    assert_eq!(read_session_json(&json).unwrap(), s);
    std::fs::remove_file(&csv).unwrap();
    std::fs::remove_file(&json).unwrap();
    let e = read_session_csv(&csv).unwrap_err();
    assert!(matches!(e, FormatError::Io { .. }));
    assert!(e.to_string().contains("full.csv"), "{e}");
}

// --- The documented example ---------------------------------------------------------------------

const DOC_EXAMPLE: &str = "\
# posetrack-session v1
# name: walk-01
# heading_device: pelvis
# acceleration_frame: world
# segment_lengths: hip_width=0.2,thigh=0.45,shank=0.42,foot=0.15
# device: pelvis,pelvis,ZYX
# device: lfemur,lfemur,ZYX
t,x,y,z,pelvis.qw,pelvis.qx,pelvis.qy,pelvis.qz,lfemur.e1,lfemur.e2,lfemur.e3,heading,ax,ay,az
0,0,0,1,1,0,0,0,0,0,0,0,0,0,0
0.01,0.012,-0.001,1.002,0.9999875,0,0,0.005,0.1,-0.25,0,0.01,1.5,0,-0.2
0.02,0.025,-0.002,1.001,0.99995,0,0,0.01,0.2,-0.5,0,0.02,1.25,0.1,-0.1
";

/// The `text` blocks of the csv module's documentation, in order.
fn doc_blocks() -> Vec<String> {
    let source = include_str!("../src/formats/csv.rs");
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in source.lines().filter_map(|l| l.strip_prefix("//!")) {
        let line = line.strip_prefix(' ').unwrap_or(line);
        match (&mut current, line) {
            (None, "```text") => current = Some(String::new()),
            (Some(_), "```") => blocks.push(current.take().unwrap()),
            (Some(b), l) => {
                b.push_str(l);
                b.push('\n');
            }
            (None, _) => {}
        }
    }
    blocks
}

#[test]
fn the_documented_csv_example_parses_to_the_expected_session() {
    assert_eq!(
        doc_blocks()[0],
        DOC_EXAMPLE,
        "the module documentation and this test differ"
    );
    let frame = |t: f64, x: [f64; 3], q: [f64; 4], e: [f64; 3], h: f64, a: [f64; 3]| Frame {
        t,
        position: Some(x),
        orientations: vec![Orientation::Quat(q), Orientation::Euler(e)],
        heading: Some(h),
        acceleration: Some(a),
    };
    let expected = CaptureSession {
        initial_heading: None,
        format_version: SESSION_FORMAT_VERSION,
        name: "walk-01".into(),
        devices: vec![device("pelvis", "ZYX"), device("lfemur", "ZYX")],
        heading_device: "pelvis".into(),
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: Some(SegmentLengths {
            hip_width: 0.2,
            thigh: 0.45,
            shank: 0.42,
            foot: 0.15,
        }),
        frames: vec![
            frame(
                0.0,
                [0.0, 0.0, 1.0],
                [1.0, 0.0, 0.0, 0.0],
                [0.0; 3],
                0.0,
                [0.0; 3],
            ),
            frame(
                0.01,
                [0.012, -0.001, 1.002],
                [0.9999875, 0.0, 0.0, 0.005],
                [0.1, -0.25, 0.0],
                0.01,
                [1.5, 0.0, -0.2],
            ),
            frame(
                0.02,
                [0.025, -0.002, 1.001],
                [0.99995, 0.0, 0.0, 0.01],
                [0.2, -0.5, 0.0],
                0.02,
                [1.25, 0.1, -0.1],
            ),
        ],
    };
    assert_eq!(session_from_csv(DOC_EXAMPLE).unwrap(), expected);
    assert_eq!(session_to_csv(&expected).unwrap(), DOC_EXAMPLE);
}

#[test]
fn a_csv_without_metadata_takes_its_devices_from_the_header() {
    let text = &doc_blocks()[1];
    let s = session_from_csv(text).unwrap();
    assert_eq!(s.devices, vec![device("pelvis", "ZYX")]);
    assert_eq!(s.heading_device, "pelvis");
    assert_eq!(s.name, "");
    assert_eq!(s.frames.len(), 2);
    assert_eq!(s.frames[1].t, 0.01);

    let s = session_from_csv(
        "lb.e3,t,rb.qw,lb.e1,rb.qx,rb.qy,rb.qz,lb.e2\n1,0,1,2,0,0,0,3\n1,1,1,2,0,0,0,3\n",
    )
    .unwrap();
    assert_eq!(s.devices, vec![device("lb", "ZYX"), device("rb", "ZYX")]);
    assert_eq!(
        s.frames[0].orientations[0],
        Orientation::Euler([2.0, 3.0, 1.0])
    );
    assert_eq!(s.heading_device, "lb");
}

#[test]
fn csv_columns_may_come_in_any_order_with_crlf_spaces_and_blank_lines() {
    let text = "# posetrack-session v1\r\n#device: a , a\r\n\r\n a.qx , t,a.qy,a.qz,a.qw\r\n0,0,0,0,1\r\n\r\n0, 0.5 ,0,0,1\r\n";
    let s = session_from_csv(text).unwrap();
    assert_eq!(s.devices, vec![device("a", "ZYX")]);
    assert_eq!(s.frames[1].t, 0.5);
    assert_eq!(
        s.frames[1].orientations[0],
        Orientation::Quat([1.0, 0.0, 0.0, 0.0])
    );
}

// --- CSV errors ---------------------------------------------------------------------------------

/// The documented example with 20 frames, for errors deep in the data.
fn longer_example() -> String {
    let mut text = DOC_EXAMPLE.to_string();
    for i in 3..20 {
        text.push_str(&format!(
            "{},0,0,1,1,0,0,0,0,0,0,0,0,0,0\n",
            i as f64 * 0.01
        ));
    }
    text
}

/// `text` with line `n` (1-based) replaced.
fn replace_line(text: &str, n: usize, with: &str) -> String {
    let mut lines: Vec<&str> = text.lines().collect();
    lines[n - 1] = with;
    lines.join("\n") + "\n"
}

/// Line of frame `i` in the documented example: 8 lines of metadata and header come first.
fn frame_line(i: usize) -> usize {
    9 + i
}

fn csv_error(text: &str) -> (usize, Option<usize>, Option<String>, String) {
    match session_from_csv(text).unwrap_err() {
        FormatError::Csv {
            line,
            frame,
            column,
            message,
        } => (line, frame, column, message),
        e => panic!("expected a CSV error, got {e}"),
    }
}

#[test]
fn a_bad_number_in_frame_3_names_the_line_frame_and_column() {
    let text = replace_line(
        &longer_example(),
        frame_line(3),
        "0.03,0,0,1,1,0,zero,0,0,0,0,0,0,0,0",
    );
    let (line, frame, column, message) = csv_error(&text);
    assert_eq!(line, 12);
    assert_eq!(frame, Some(3));
    assert_eq!(column.as_deref(), Some("pelvis.qy"));
    let e = session_from_csv(&text).unwrap_err();
    assert_eq!(
        e.to_string(),
        "CSV line 12: frame 3, column pelvis.qy: \"zero\" is not a number"
    );
    assert_eq!((e.line(), e.frame_index()), (Some(12), Some(3)));
    assert!(message.contains("frame 3"));

    let text = replace_line(
        &longer_example(),
        frame_line(3),
        "0.03,0,0,1,1,0,0,0,0,0,0,,0,0,0",
    );
    let (_, frame, column, message) = csv_error(&text);
    assert_eq!((frame, column.as_deref()), (Some(3), Some("heading")));
    assert!(message.contains("empty cell"), "{message}");
}

#[test]
fn a_row_with_the_wrong_number_of_cells_names_the_line_and_frame() {
    let text = replace_line(
        &longer_example(),
        frame_line(5),
        "0.05,0,0,1,1,0,0,0,0,0,0,0,0,0",
    );
    let (line, frame, column, message) = csv_error(&text);
    assert_eq!((line, frame, column), (14, Some(5), None));
    assert_eq!(
        message,
        "frame 5: 14 cells, but the header (line 8) has 15 columns"
    );
}

#[test]
fn an_unknown_column_is_named() {
    let header = "t,x,y,z,pelvis.qw,pelvis.qx,pelvis.qy,pelvis.qz,lfemur.e1,lfemur.e2,lfemur.e3,heading,ax,ay,speed";
    let (line, frame, column, message) = csv_error(&replace_line(DOC_EXAMPLE, 8, header));
    assert_eq!((line, frame, column.as_deref()), (8, None, Some("speed")));
    assert!(message.contains("unknown column \"speed\""), "{message}");

    let header = header.replace("speed", "pelvis.qq");
    let (_, _, column, _) = csv_error(&replace_line(DOC_EXAMPLE, 8, &header));
    assert_eq!(column.as_deref(), Some("pelvis.qq"));
}

#[test]
fn a_repeated_or_missing_column_is_named() {
    let header = "t,x,y,z,pelvis.qw,pelvis.qx,pelvis.qy,pelvis.qz,lfemur.e1,lfemur.e2,lfemur.e3,heading,ax,ay,ax";
    let (_, _, column, message) = csv_error(&replace_line(DOC_EXAMPLE, 8, header));
    assert_eq!(column.as_deref(), Some("ax"));
    assert!(message.contains("repeated column"), "{message}");

    let text = "# posetrack-session v1\n# device: a,a\nt,x,y,a.qw,a.qx,a.qy,a.qz\n";
    let (line, _, column, message) = csv_error(text);
    assert_eq!((line, column.as_deref()), (3, Some("z")));
    assert!(message.contains("position"), "{message}");

    let text = "# posetrack-session v1\n# device: a,a\nt,a.qw,a.qx,a.qz\n";
    assert_eq!(csv_error(text).2.as_deref(), Some("a.qy"));
}

#[test]
fn a_header_column_without_a_device_line_names_the_column_and_device() {
    let text = DOC_EXAMPLE.replace("# device: lfemur,lfemur,ZYX\n", "");
    let (line, frame, column, message) = csv_error(&text);
    assert_eq!(
        (line, frame, column.as_deref()),
        (7, None, Some("lfemur.e1"))
    );
    assert!(
        message.contains("device \"lfemur\", which has no `# device:` line"),
        "{message}"
    );
}

#[test]
fn a_declared_device_without_columns_is_named() {
    let text = DOC_EXAMPLE.replace(
        "# device: lfemur",
        "# device: rfemur,rfemur,ZYX\n# device: lfemur",
    );
    let (_, _, _, message) = csv_error(&text);
    assert!(
        message.contains("device \"rfemur\" has no orientation columns"),
        "{message}"
    );
}

#[test]
fn bad_metadata_names_the_line() {
    for (line, bad, needle) in [
        (
            1,
            "# posetrack-session v2",
            "unsupported format version \"v2\"",
        ),
        (1, "# name: walk", "first metadata line must be"),
        (
            3,
            "# heading-device: pelvis",
            "unknown metadata `heading-device`",
        ),
        (
            4,
            "# acceleration_frame: body",
            "expected `world` or `sensor`",
        ),
        (
            5,
            "# segment_lengths: hip_width=0.2,thigh=x,shank=0.42,foot=0.15",
            "segment_lengths.thigh",
        ),
        (
            5,
            "# segment_lengths: hip_width=0.2,shank=0.42,foot=0.15",
            "missing thigh",
        ),
        (6, "# device: pelvis,pelvis,ZZY", "invalid Euler convention"),
        (7, "# device: pelvis,pelvis,ZYX", "declared twice"),
        (2, "# just a comment", "not `# key: value`"),
    ] {
        let (l, _, _, message) = csv_error(&replace_line(DOC_EXAMPLE, line, bad));
        assert_eq!(l, line, "{bad}: {message}");
        assert!(message.contains(needle), "{bad}: {message}");
    }
    let (l, frame, _, message) = csv_error(&(DOC_EXAMPLE.to_string() + "# name: late\n"));
    assert_eq!((l, frame), (12, Some(3)));
    assert!(message.contains("come before the header"), "{message}");
}

#[test]
fn times_that_do_not_increase_are_a_validation_error_with_the_frame_index() {
    let text = replace_line(
        &longer_example(),
        frame_line(7),
        "0.05,0,0,1,1,0,0,0,0,0,0,0,0,0,0",
    );
    match session_from_csv(&text).unwrap_err() {
        FormatError::Invalid(e) => {
            assert_eq!(e.frame_index(), Some(7));
            assert_eq!(e.field(), "frames[7].t");
        }
        e => panic!("expected a validation error, got {e}"),
    }
}

#[test]
fn a_quaternion_far_from_unit_is_a_validation_error_naming_frame_and_device() {
    let text = replace_line(
        &longer_example(),
        frame_line(4),
        "0.04,0,0,1,0.5,0,0,0,0,0,0,0,0,0,0",
    );
    let e = session_from_csv(&text).unwrap_err();
    assert_eq!(e.frame_index(), Some(4));
    match &e {
        FormatError::Invalid(s @ SessionError::Frame { .. }) => {
            assert_eq!(s.field(), "frames[4].orientations[0]");
        }
        e => panic!("expected a validation error, got {e}"),
    }
    assert!(
        e.to_string().contains("device \"pelvis\" has norm 0.5"),
        "{e}"
    );
}

#[test]
fn sessions_the_csv_cannot_hold_are_refused_naming_the_field() {
    let mut s = full_session();
    s.frames[3].orientations[1] = Orientation::Euler([0.0, 0.1, 0.2]);
    match session_to_csv(&s).unwrap_err() {
        e @ FormatError::Unwritable { .. } => {
            assert_eq!(e.frame_index(), Some(3));
            let m = e.to_string();
            assert!(
                m.contains("frames[3].orientations[1]") && m.contains("\"lfemur\""),
                "{m}"
            );
        }
        e => panic!("{e}"),
    }
    let mut s = full_session();
    s.devices[1].name = "l,femur".into();
    assert!(
        session_to_csv(&s)
            .unwrap_err()
            .to_string()
            .contains("devices[1].name")
    );
    let mut s = full_session();
    s.devices[2].segment = " shin".into();
    assert!(
        session_to_csv(&s)
            .unwrap_err()
            .to_string()
            .contains("devices[2].segment")
    );
    let mut s = full_session();
    s.name = "two\nlines".into();
    assert!(session_to_csv(&s).unwrap_err().to_string().contains("name"));
    let mut s = full_session();
    s.frames[2].t = f64::NAN;
    assert!(matches!(session_to_csv(&s), Err(FormatError::Invalid(_))));
}

// --- JSON errors --------------------------------------------------------------------------------

#[test]
fn json_with_a_non_number_t_in_frame_2_names_frame_2_and_its_line() {
    let mut s = euler_session();
    s.frames[2].t = 12345.0;
    let text = session_to_json(&s).replace("12345.0", "\"soon\"");
    let e = session_from_json(&text).unwrap_err();
    assert_eq!(e.frame_index(), Some(2));
    match &e {
        FormatError::Json {
            field,
            line,
            column,
            message,
        } => {
            assert_eq!(field, "frames[2].t");
            let expected_line = text.lines().position(|l| l.contains("soon")).unwrap() + 1;
            assert_eq!(*line, expected_line);
            assert_eq!(*column, 10);
            assert!(message.contains("expected f64"), "{message}");
        }
        e => panic!("{e}"),
    }
    assert!(e.to_string().contains("frames[2].t: invalid type"), "{e}");
}

#[test]
fn json_type_and_shape_errors_name_their_path() {
    let good = session_to_json(&full_session());
    for (from, to, path) in [
        (
            "\"format_version\": 1",
            "\"format_version\": -1",
            "format_version",
        ),
        ("\"euler\":\"XYZ\"", "\"euler\":\"XXZ\"", "devices[1].euler"),
        (
            "\"acceleration_frame\": \"sensor\"",
            "\"acceleration_frame\": 3",
            "acceleration_frame",
        ),
        (
            "\"thigh\": 0.45",
            "\"thigh\": \"long\"",
            "segment_lengths.thigh",
        ),
        (
            "\"heading\":0.1,",
            "\"heading\":[0.1],",
            "frames[2].heading",
        ),
    ] {
        assert!(good.contains(from), "{from}");
        let e = session_from_json(&good.replacen(from, to, 1)).unwrap_err();
        assert!(
            matches!(&e, FormatError::Json { field, .. } if field == path),
            "{to}: {e}"
        );
    }
    // Inside a frame: orientations, their arrays, and a missing field.
    let s = euler_session();
    let text = session_to_json(&s);
    let frame1 = text.lines().nth(11).unwrap();
    assert!(frame1.starts_with("    {\"t\":"), "{frame1}");
    let t_member = &frame1[5..=frame1.find(',').unwrap()];
    for (to, path) in [
        (
            frame1.replacen("{\"euler\"", "{\"quaternion\"", 1),
            "frames[1].orientations[0]",
        ),
        (
            frame1.replacen("[0.1,", "[0.1,0.5,", 1),
            "frames[1].orientations[0].euler",
        ),
        (
            frame1.replacen("-1.2345678901234567", "true", 1),
            "frames[1].orientations[0].euler[1]",
        ),
        (frame1.replacen(t_member, "", 1), "frames[1]"),
    ] {
        let e = session_from_json(&text.replacen(frame1, &to, 1)).unwrap_err();
        match &e {
            FormatError::Json { field, line, .. } => {
                assert_eq!(field, path, "{e}");
                assert_eq!(*line, 12, "{e}");
            }
            e => panic!("{e}"),
        }
    }
}

#[test]
fn json_syntax_errors_give_line_column_and_path() {
    let text = session_to_json(&euler_session()).replacen("\"t\":-0.5,", "\"t\":-0.5,,", 1);
    match session_from_json(&text).unwrap_err() {
        FormatError::Json {
            field,
            line,
            column,
            ..
        } => {
            assert_eq!(field, "frames[0]");
            assert_eq!((line, column), (11, 15));
        }
        e => panic!("{e}"),
    }
    assert!(matches!(
        session_from_json(""),
        Err(FormatError::Json { line: 1, .. })
    ));
}

#[test]
fn json_validation_errors_keep_the_session_error() {
    let mut s = euler_session();
    s.frames[3].t = s.frames[1].t;
    let e = session_from_json(&session_to_json(&s)).unwrap_err();
    match e {
        FormatError::Invalid(e) => assert_eq!(e.field(), "frames[3].t"),
        e => panic!("{e}"),
    }
    let mut s = euler_session();
    s.format_version = 2;
    assert!(matches!(
        session_from_json(&session_to_json(&s)),
        Err(FormatError::Invalid(SessionError::Field { .. }))
    ));
    s.format_version = 1;
    s.frames[0].t = f64::INFINITY;
    assert!(matches!(
        write_session_json(temp_path("never.json"), &s),
        Err(FormatError::Invalid(_))
    ));
    assert!(!temp_path("never.json").exists());
}

// --- Hardening: numbers out of range ------------------------------------------------------------

/// The error of a text that parses but fails validation: the session error's field path and
/// frame index.
fn invalid(e: FormatError) -> (String, Option<usize>, String) {
    match e {
        FormatError::Invalid(s) => (s.field(), s.frame_index(), s.to_string()),
        e => panic!("expected a validation error, got {e}"),
    }
}

/// `frames[0].position[0] = 1e308` was accepted, and `distance_travelled()` then overflowed to
/// infinity (stored as null) and training produced a model with non-finite numbers.
#[test]
fn json_with_a_1e308_position_is_refused_naming_the_field_and_frame() {
    let mut s = full_session();
    s.frames[0].position = Some([1e308, 0.0, 1.0]);
    assert!(
        s.distance_travelled().is_infinite(),
        "what used to be stored"
    );
    let (field, frame, message) = invalid(session_from_json(&session_to_json(&s)).unwrap_err());
    assert_eq!(field, "frames[0].position[0]");
    assert_eq!(frame, Some(0));
    assert!(message.contains("at most 1e6 m"), "{message}");
    // The bound itself is accepted.
    s.frames[0].position = Some([1e6, -1e6, 1.0]);
    assert_json_round_trip(&s);
}

#[test]
fn csv_with_a_1e308_position_is_refused_naming_the_field_and_frame() {
    let text = replace_line(
        &longer_example(),
        frame_line(5),
        "0.05,1e308,0,1,1,0,0,0,0,0,0,0,0,0,0",
    );
    let (field, frame, _) = invalid(session_from_csv(&text).unwrap_err());
    assert_eq!((field.as_str(), frame), ("frames[5].position[0]", Some(5)));
    let text = replace_line(
        &longer_example(),
        frame_line(5),
        "0.05,0,0,-1e7,1,0,0,0,0,0,0,0,0,0,0",
    );
    let (field, _, _) = invalid(session_from_csv(&text).unwrap_err());
    assert_eq!(field, "frames[5].position[2]");
}

/// Every bounded field, out of range, named with its path.
#[test]
fn out_of_range_times_angles_accelerations_and_lengths_are_refused_by_name() {
    type Edit = fn(&mut CaptureSession);
    let cases: [(Edit, &str); 9] = [
        (|s| s.frames[2].t = 1e300, "frames[2].t"),
        (|s| s.frames[0].t = -2e12, "frames[0].t"),
        (|s| s.frames[3].t = s.frames[2].t + 1e-12, "frames[3].t"),
        (|s| s.frames[1].heading = Some(1e300), "frames[1].heading"),
        (
            |s| s.frames[4].acceleration = Some([0.0, 0.0, -1e308]),
            "frames[4].acceleration[2]",
        ),
        (
            |s| s.frames[4].acceleration = Some([2e4, 0.0, 0.0]),
            "frames[4].acceleration[0]",
        ),
        (
            |s| s.frames[2].orientations[1] = Orientation::Euler([0.0, 1e308, 0.0]),
            "frames[2].orientations[1][1]",
        ),
        (
            |s| s.segment_lengths.as_mut().unwrap().thigh = 1e308,
            "segment_lengths.thigh",
        ),
        (|s| s.initial_heading = Some(-1e300), "initial_heading"),
    ];
    for (edit, field) in cases {
        let mut s = full_session();
        edit(&mut s);
        let e = s.validate().unwrap_err();
        assert_eq!(e.field(), field, "{e}");
        let (json_field, frame, _) = invalid(session_from_json(&session_to_json(&s)).unwrap_err());
        assert_eq!(json_field, field);
        assert_eq!(frame, e.frame_index());
    }
}

/// JSON has no counts to trust, but its numbers can be out of every range: a `format_version`
/// beyond u32 and a number beyond f64 are errors at their path and line, not wraps or panics.
#[test]
fn json_numbers_beyond_their_types_name_their_path() {
    let text = session_to_json(&euler_session());
    let e = session_from_json(&text.replace(
        "\"format_version\": 1",
        "\"format_version\": 18446744073709551615",
    ))
    .unwrap_err();
    match e {
        FormatError::Json { field, line, .. } => {
            assert_eq!((field.as_str(), line), ("format_version", 2))
        }
        e => panic!("{e}"),
    }
    let mut s = euler_session();
    s.frames[1].t = 12345.0;
    let e = session_from_json(&session_to_json(&s).replace("12345.0", "1e400")).unwrap_err();
    assert_eq!(e.frame_index(), Some(1));
    assert!(e.to_string().contains("frames[1].t"), "{e}");
}

/// Column and device lookups are by set and map, not by scanning: a header of 50,001 columns
/// (12,500 devices) used to take about n^2 = 2.5e9 comparisons. Checked for the result here; the
/// time is what the fuzzers' 10 s timeout watches.
#[test]
fn a_csv_with_fifty_thousand_columns_is_read() {
    let n = 12_500;
    let mut text = String::from("t");
    for d in 0..n {
        text.push_str(&format!(",d{d}.qw,d{d}.qx,d{d}.qy,d{d}.qz"));
    }
    text.push('\n');
    for t in 0..2 {
        text.push_str(&t.to_string());
        text.push_str(&",1,0,0,0".repeat(n));
        text.push('\n');
    }
    let start = std::time::Instant::now();
    let s = session_from_csv(&text).unwrap();
    assert_eq!((s.devices.len(), s.frames.len()), (n, 2));
    assert_eq!(s.devices[n - 1].name, format!("d{}", n - 1));
    assert!(start.elapsed().as_secs() < 30, "{:?}", start.elapsed());
}
