//! The mocap importers on the real data (CMU subject 16, SNU long walks) and on small files with
//! unusual content.

mod common;

use nalgebra::{UnitQuaternion, Vector3};
use posetrack::formats::asf_amc::{AsfError, AsfOptions, parse_amc, parse_asf, read_asf_amc};
use posetrack::formats::bvh::{BvhError, BvhOptions, parse_bvh, read_bvh};
use std::collections::HashMap;
use std::path::Path;

/// Splits one CSV line into fields, honouring double quotes (commas inside quotes, `""` escapes).
fn split_csv_line(line: &str) -> Vec<String> {
    let mut fields = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => fields.push(std::mem::take(&mut field)),
            _ => field.push(c),
        }
    }
    fields.push(field);
    fields
}

/// `path -> frames_or_rows` of every MANIFEST.csv row that has a frame count.
fn manifest_frames() -> HashMap<String, usize> {
    let text = std::fs::read_to_string(common::data_file("MANIFEST.csv")).unwrap();
    let mut lines = text.lines();
    let header = split_csv_line(lines.next().unwrap());
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (path, frames) = (col("path"), col("frames_or_rows"));
    lines
        .filter(|l| !l.trim().is_empty())
        .filter_map(|l| {
            let f = split_csv_line(l);
            assert_eq!(f.len(), header.len(), "manifest row {l:?}");
            Some((f[path].clone(), f[frames].parse().ok()?))
        })
        .collect()
}

#[test]
fn the_manifest_splitter_keeps_quoted_commas_and_quotes() {
    assert_eq!(
        split_csv_line(r#"a,"b, c",,"say ""hi""",5"#),
        ["a", "b, c", "", "say \"hi\"", "5"]
    );
}

/// Parses every `.bvh` of a data folder and checks frame count and frame time.
fn check_bvh_folder(folder: &str, expected_files: usize) {
    let manifest = manifest_frames();
    let dir = common::data_file(folder);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "bvh"))
        .collect();
    files.sort();
    assert_eq!(
        files.len(),
        expected_files,
        "BVH files in {}",
        dir.display()
    );
    for p in files {
        let rel = format!("{folder}/{}", p.file_name().unwrap().to_str().unwrap());
        let m = read_bvh(&p, &BvhOptions::default()).unwrap_or_else(|e| panic!("{rel}: {e}"));
        let want = manifest[&rel];
        assert_eq!(m.len(), want, "{rel}: frames");
        assert_eq!(m.rotations.len(), want);
        assert!(
            (m.frame_time - 1.0 / 30.0).abs() < 1e-6,
            "{rel}: {}",
            m.frame_time
        );
        let n = m.skeleton.joints.len();
        assert!(m.rotations.iter().all(|r| r.len() == n));
    }
}

#[test]
fn all_58_snu_retargeted_subject16_bvh_files_parse_with_the_manifest_frame_counts() {
    check_bvh_folder("cmu/subject16_snu_retargeted_30fps", 58);
}

#[test]
fn all_8_snu_long_walks_parse_with_the_manifest_frame_counts() {
    check_bvh_folder("snu_long_walks_30fps", 8);
}

#[test]
fn the_subject35_asf_amc_parses_with_the_manifest_frame_count() {
    let dir = "cmu/subject35_original";
    let m = read_asf_amc(
        &common::data_file(&format!("{dir}/35.asf")),
        &common::data_file(&format!("{dir}/35_01.amc")),
        &AsfOptions::default(),
    )
    .unwrap();
    assert_eq!(m.len(), manifest_frames()[&format!("{dir}/35_01.amc")]);
    assert_eq!(m.skeleton.joints.len(), 31);
}

const LOWER_BODY: [&str; 7] = [
    "root", "lfemur", "ltibia", "lfoot", "rfemur", "rtibia", "rfoot",
];

/// Trial 16_15 from the original CMU ASF/AMC and from its BVH conversion.
fn trial_16_15() -> (
    posetrack::core::skeleton::Motion,
    posetrack::core::skeleton::Motion,
) {
    let dir = "cmu/subject16_original";
    let amc = read_asf_amc(
        &common::data_file(&format!("{dir}/16.asf")),
        &common::data_file(&format!("{dir}/16_15.amc")),
        &AsfOptions::default(),
    )
    .unwrap();
    let bvh = read_bvh(
        &common::data_file(&format!("{dir}/16_15.bvh")),
        &BvhOptions::default(),
    )
    .unwrap();
    // Both are 471 frames at 120 fps and start on the same sample, so frames align one to one.
    assert_eq!(amc.len(), 471);
    assert_eq!(bvh.len(), amc.len());
    assert!((bvh.frame_time - amc.frame_time).abs() < 1e-6);
    (amc, bvh)
}

#[test]
fn asf_amc_and_bvh_copies_of_trial_16_15_have_the_same_root_trajectory() {
    let (amc, bvh) = trial_16_15();
    let mut max = 0.0f64;
    for f in 0..amc.len() {
        let a = amc.forward_kinematics(f).positions[0];
        let b = bvh.forward_kinematics(f).positions[0];
        max = max.max((a - b).norm());
    }
    eprintln!("16_15 ASF/AMC vs BVH: max root distance {:.6} m", max);
    assert!(max < 0.01, "max root distance {max} m");
}

#[test]
fn asf_amc_and_bvh_copies_of_trial_16_15_put_the_leg_joints_in_the_same_places() {
    // Exercises the offsets: the BVH folds the hip joints into the femur offsets, the AMC
    // conversion keeps them as dof-less bones; the joint positions must agree anyway.
    let (amc, bvh) = trial_16_15();
    let names = [
        "lfemur", "ltibia", "lfoot", "ltoes", "rfemur", "rtibia", "rfoot", "rtoes",
    ];
    let (mut max, mut max_on_exact) = (0.0f64, 0.0f64);
    for f in 0..amc.len() {
        let pa = amc.forward_kinematics(f);
        let pb = bvh.forward_kinematics(f);
        for n in names {
            let a = pa.positions[amc.skeleton.index_of(n).unwrap()];
            let b = pb.positions[bvh.skeleton.index_of(n).unwrap()];
            max = max.max((a - b).norm());
            if f % 4 == 0 {
                max_on_exact = max_on_exact.max((a - b).norm());
            }
        }
    }
    eprintln!(
        "16_15 ASF/AMC vs BVH: max leg joint distance {max:.6} m, on frames 0, 4, 8, ...: \
         {max_on_exact:.6} m"
    );
    assert!(max < 0.02, "max leg joint distance {max} m");
    assert!(max_on_exact < 0.001, "{max_on_exact} m on the exact frames");
}

#[test]
fn asf_amc_and_bvh_copies_of_trial_16_15_have_the_same_lower_body_orientations() {
    let (amc, bvh) = trial_16_15();
    let idx = |m: &posetrack::core::skeleton::Motion, name: &str| {
        m.skeleton
            .index_of(name)
            .unwrap_or_else(|| panic!("no joint {name}"))
    };
    let mut sums = [0.0f64; LOWER_BODY.len()];
    let mut maxes = [0.0f64; LOWER_BODY.len()];
    // The BVH conversion matches the AMC exactly on every 4th frame (0, 4, 8, ...) and is
    // interpolated by the converter in between; the exact frames check the conventions tightly.
    let mut max_on_exact = 0.0f64;
    for f in 0..amc.len() {
        let pa = amc.forward_kinematics(f);
        let pb = bvh.forward_kinematics(f);
        for (k, name) in LOWER_BODY.iter().enumerate() {
            let qa: UnitQuaternion<f64> = pa.rotations[idx(&amc, name)];
            let qb = pb.rotations[idx(&bvh, name)];
            let a = qa.angle_to(&qb).to_degrees();
            sums[k] += a * a;
            maxes[k] = maxes[k].max(a);
            if f % 4 == 0 {
                max_on_exact = max_on_exact.max(a);
            }
        }
    }
    let mut failures = Vec::new();
    for (k, name) in LOWER_BODY.iter().enumerate() {
        let rms = (sums[k] / amc.len() as f64).sqrt();
        eprintln!(
            "16_15 ASF/AMC vs BVH: {name:7} RMS {rms:.4} deg, max {:.4} deg",
            maxes[k]
        );
        if rms >= 5.0 {
            failures.push(format!("{name}: {rms} deg RMS"));
        }
    }
    eprintln!("16_15 ASF/AMC vs BVH: max angle on frames 0, 4, 8, ...: {max_on_exact:.6} deg");
    assert!(failures.is_empty(), "{failures:?}");
    assert!(
        max_on_exact < 0.01,
        "{max_on_exact} deg on the exact frames"
    );
}

#[test]
fn a_bvh_joint_with_zero_channels_keeps_identity_rotation() {
    // "wrist" has `CHANNELS 0`, "palm" no CHANNELS line at all.
    let text = "HIERARCHY\nROOT hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n \
                JOINT wrist\n {\n  OFFSET 0 -10 0\n  CHANNELS 0\n  JOINT palm\n  {\n   OFFSET 0 -5 0\n  \
                 JOINT finger\n   {\n    OFFSET 0 -2 0\n    CHANNELS 1 Zrotation\n    End Site\n    {\n     \
                OFFSET 0 -1 0\n    }\n   }\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n\
                1 2 3 90\n4 5 6 -90\n";
    let m = parse_bvh(text, &BvhOptions::default()).unwrap();
    let names: Vec<&str> = m.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["hips", "wrist", "palm", "finger"]);
    assert_eq!(m.len(), 2);
    for f in 0..2 {
        assert_eq!(m.rotations[f][0], UnitQuaternion::identity());
        assert_eq!(m.rotations[f][1], UnitQuaternion::identity());
        assert_eq!(m.rotations[f][2], UnitQuaternion::identity());
    }
    let z90 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 90f64.to_radians());
    assert!(m.rotations[0][3].angle_to(&z90) < 1e-12);
    assert!((m.root_positions[1] - Vector3::new(0.04, 0.05, 0.06)).norm() < 1e-15);
    assert!(
        (m.skeleton.joints[3].end_site.unwrap() - Vector3::new(0.0, -0.01, 0.0)).norm() < 1e-15
    );
    assert_eq!(m.skeleton.joints[2].end_site, None);
}

#[test]
fn a_bvh_root_with_only_an_end_site_and_no_channels_parses() {
    let text = "HIERARCHY\r\nROOT marker\r\n{\r\n\tOFFSET 10 20 30\r\n\tEnd Site\r\n\t{\r\n\t\t\
                OFFSET 0 1 0\r\n\t}\r\n}\r\nMOTION\r\nFrames:\t3\r\nFrame Time:\t0.5\r\n\r\n\r\n\r\n";
    let m = parse_bvh(text, &BvhOptions::default()).unwrap();
    assert_eq!(m.skeleton.joints.len(), 1);
    assert_eq!(
        m.len(),
        3,
        "three empty frame lines are three frames of zero values"
    );
    for p in &m.root_positions {
        assert!(
            (p - Vector3::new(0.1, 0.2, 0.3)).norm() < 1e-15,
            "root stays at its OFFSET"
        );
    }
    assert!((m.skeleton.joints[0].end_site.unwrap() - Vector3::new(0.0, 0.01, 0.0)).norm() < 1e-15);
}

#[test]
fn an_asf_bone_without_dof_gets_the_constant_axis_rotation_and_needs_no_amc_line() {
    // "neck" has no dof and a tilted axis; "head" has dof rx. The AMC never mentions neck.
    let asf = ":units\n  length 1\n  angle deg\n:root\n  order TX TY TZ RX RY RZ\n  axis XYZ\n  \
               position 0 0 0\n  orientation 0 0 0\n:bonedata\n  begin\n    name neck\n    \
               direction 0 1 0\n    length 4\n    axis 30 0 0 XYZ\n  end\n  begin\n    name head\n    \
               direction 0 1 0\n    length 2\n    axis 0 0 0 XYZ\n    dof rx\n    limits (-90 90)\n  \
               end\n:hierarchy\n  begin\n    root neck\n    neck head\n  end\n";
    let amc = "1\nroot 0 10 0 0 0 0\nhead 45\n2\nroot 0 10 0 0 0 0\nhead 0\n";
    let opts = AsfOptions {
        base_unit_m: 0.01,
        frame_time: 0.25,
    };
    let skel = parse_asf(asf, &opts).unwrap();
    let m = parse_amc(amc, &skel, &opts).unwrap();
    assert_eq!(m.frame_time, 0.25);
    let d = |a: f64| a.to_radians();
    let rx = |a: f64| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), d(a));
    // neck: C_root^-1 * C_neck * I = Rx(30), every frame.
    for f in 0..2 {
        assert!(m.rotations[f][1].angle_to(&rx(30.0)) < 1e-12);
    }
    // head: C_neck^-1 * C_head * Rx(45) = Rx(-30) * Rx(45) = Rx(15).
    assert!(m.rotations[0][2].angle_to(&rx(15.0)) < 1e-12);
    // FK: in world (Z up) the head joint is 4 cm above the root whatever the neck axis.
    let pose = m.forward_kinematics(1);
    assert!((pose.positions[2] - Vector3::new(0.0, 0.0, 0.14)).norm() < 1e-12);
    // Missing dof-less bones are fine, but a missing bone with dof is not.
    let e = parse_amc("1\nroot 0 0 0 0 0 0\n", &skel, &opts).unwrap_err();
    assert!(
        matches!(e, AsfError::MissingBone { ref bone, .. } if bone == "head"),
        "{e}"
    );
}

#[test]
fn read_errors_name_the_missing_path() {
    let p = Path::new("/nonexistent/trial.bvh");
    let e = read_bvh(p, &BvhOptions::default()).unwrap_err();
    assert!(matches!(e, BvhError::Io { .. }));
    assert!(e.to_string().contains("/nonexistent/trial.bvh"), "{e}");
    let asf = common::data_file("cmu/subject16_original/16.asf");
    let e = read_asf_amc(
        &asf,
        Path::new("/nonexistent/x.amc"),
        &AsfOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(e, AsfError::Io { kind: "AMC", .. }));
    assert!(e.to_string().contains("/nonexistent/x.amc"), "{e}");
}

// --- Hardening: header counts and header arithmetic ----------------------------------------------

/// A two-joint BVH with two frames; `{frames}` is the `Frames:` value.
fn small_bvh(frames: &str) -> String {
    format!(
        "HIERARCHY\nROOT hips\n{{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition \
         Zrotation Xrotation Yrotation\n JOINT knee\n {{\n  OFFSET 0 -40 0\n  CHANNELS 1 Xrotation\n  \
         End Site\n  {{\n   OFFSET 0 -40 0\n  }}\n }}\n}}\nMOTION\nFrames: {frames}\n\
         Frame Time: 0.01\n0 90 0 0 0 0 10\n1 90 0 0 0 0 20\n"
    )
}

/// `Frames: 1000000000000` used to reserve memory for a trillion frames before reading one
/// (`memory allocation of 24000000000000 bytes failed`, an abort); now it is the usual mismatch.
#[test]
fn a_bvh_declaring_a_trillion_frames_is_a_count_mismatch_not_an_allocation() {
    let e = parse_bvh(&small_bvh("1000000000000"), &BvhOptions::default()).unwrap_err();
    assert!(
        matches!(
            e,
            BvhError::FrameCountMismatch {
                line: 17,
                declared: 1_000_000_000_000,
                found: 2
            }
        ),
        "{e}"
    );
    assert!(e.to_string().starts_with("line 17: Frames:"), "{e}");
    assert!(parse_bvh(&small_bvh("2"), &BvhOptions::default()).is_ok());
}

/// `Frames: 18446744073709551615` (u64::MAX) used to panic with "capacity overflow".
#[test]
fn a_bvh_declaring_u64_max_frames_is_a_count_mismatch_not_a_panic() {
    let e = parse_bvh(&small_bvh("18446744073709551615"), &BvhOptions::default()).unwrap_err();
    assert!(
        matches!(e, BvhError::FrameCountMismatch { line: 17, declared, found: 2 } if declared == usize::MAX),
        "{e}"
    );
    // One more does not fit a count at all.
    let e = parse_bvh(&small_bvh("18446744073709551616"), &BvhOptions::default()).unwrap_err();
    assert!(matches!(e, BvhError::BadNumber { line: 17, .. }), "{e}");
}

/// Without channels, frame lines may be missing, but a huge count has nothing to back it: it
/// used to build a trillion identity frames one by one.
#[test]
fn a_bvh_without_channels_cannot_declare_frames_it_does_not_have() {
    let text = |frames: &str| {
        format!(
            "HIERARCHY\nROOT marker\n{{\n OFFSET 10 20 30\n End Site\n {{\n  OFFSET 0 1 0\n }}\n}}\n\
             MOTION\nFrames: {frames}\nFrame Time: 0.5\n"
        )
    };
    for huge in ["1000000000000", "18446744073709551615"] {
        let e = parse_bvh(&text(huge), &BvhOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                BvhError::FrameCountMismatch {
                    line: 11,
                    found: 0,
                    ..
                }
            ),
            "{huge}: {e}"
        );
    }
    assert_eq!(
        parse_bvh(&text("3"), &BvhOptions::default()).unwrap().len(),
        3
    );
}

/// A huge `CHANNELS` count is checked against the names on the line before anything is sized.
#[test]
fn a_bvh_with_a_huge_channel_count_names_the_line() {
    let text = small_bvh("2").replace(
        "CHANNELS 1 Xrotation",
        "CHANNELS 18446744073709551615 Xrotation",
    );
    let e = parse_bvh(&text, &BvhOptions::default()).unwrap_err();
    assert!(matches!(e, BvhError::Syntax { line: 9, .. }), "{e}");
    let text = small_bvh("2").replace(
        "CHANNELS 1 Xrotation",
        "CHANNELS 99999999999999999999 Xrotation",
    );
    let e = parse_bvh(&text, &BvhOptions::default()).unwrap_err();
    assert!(matches!(e, BvhError::BadNumber { line: 9, .. }), "{e}");
}

/// Joints nested thousands deep used to overflow the stack of the recursive hierarchy parser
/// (an abort, not an error) on a thread with a 2 MiB stack, as the service's are.
#[test]
fn a_bvh_nested_too_deep_is_refused_without_overflowing_the_stack() {
    let depth = 20_000;
    let mut text = String::from("HIERARCHY\nROOT j0\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n");
    for i in 1..depth {
        text.push_str(&format!("JOINT j{i}\n{{\nOFFSET 0 1 0\n"));
    }
    text.push_str(&"}\n".repeat(depth));
    text.push_str("MOTION\nFrames: 1\nFrame Time: 0.1\n0\n");
    let e = std::thread::Builder::new()
        .stack_size(2 << 20)
        .spawn(move || parse_bvh(&text, &BvhOptions::default()).map(|_| ()))
        .unwrap()
        .join()
        .expect("no stack overflow")
        .unwrap_err();
    assert!(matches!(e, BvhError::TooLarge { .. }), "{e}");
    assert!(e.to_string().contains("nested more than 256"), "{e}");
}

/// Joints without channels cost a rotation in every frame but no bytes in the frame lines: a few
/// kilobytes of them and one-value frames asked for memory thousands of times the file's size.
#[test]
fn a_bvh_with_many_more_joints_than_channels_is_refused() {
    let mut text = String::from("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n");
    for i in 0..100 {
        text.push_str(&format!("JOINT j{i}\n{{\nOFFSET 0 1 0\n}}\n"));
    }
    text.push_str("}\nMOTION\nFrames: 2\nFrame Time: 0.1\n0\n1\n");
    let e = parse_bvh(&text, &BvhOptions::default()).unwrap_err();
    assert!(matches!(e, BvhError::TooLarge { line: 408, .. }), "{e}");
    assert!(
        e.to_string().contains("101 joints but only 1 channels"),
        "{e}"
    );
}

const ONE_BONE_ASF: &str = ":version 1.10\n:name t\n:units\n  length 1\n  angle deg\n:root\n  \
    order TX TY TZ RX RY RZ\n  axis XYZ\n  position 0 0 0\n  orientation 0 0 0\n:bonedata\n  begin\n    \
    id 1\n    name lfemur\n    direction 0 -1 0\n    length 10\n    axis 0 0 0 XYZ\n    dof rx\n  \
    end\n:hierarchy\n  begin\n    root lfemur\n  end\n";

/// Frame number 9223372036854775807 (i64::MAX) followed by another frame: computing the
/// expected next number overflowed (a panic with overflow checks, a wrap without).
#[test]
fn an_amc_frame_number_at_i64_max_cannot_be_followed_and_does_not_overflow() {
    let asf = parse_asf(ONE_BONE_ASF, &AsfOptions::default()).unwrap();
    let frame = |n: &str| format!("{n}\nroot 0 0 0 0 0 0\nlfemur 5\n");
    let amc = format!(
        ":FULLY-SPECIFIED\n:DEGREES\n{}{}",
        frame("9223372036854775807"),
        frame("-9223372036854775808")
    );
    let e = parse_amc(&amc, &asf, &AsfOptions::default()).unwrap_err();
    assert!(matches!(e, AsfError::AmcSyntax { line: 6, .. }), "{e}");
    assert!(e.to_string().contains("9223372036854775807"), "{e}");
    // Alone it is a valid one-frame motion.
    let one = format!(":FULLY-SPECIFIED\n{}", frame("9223372036854775807"));
    assert_eq!(
        parse_amc(&one, &asf, &AsfOptions::default()).unwrap().len(),
        1
    );
}

/// A huge frame number is just a number: nothing is sized by it.
#[test]
fn an_amc_starting_at_a_huge_frame_number_reads_its_frames() {
    let asf = parse_asf(ONE_BONE_ASF, &AsfOptions::default()).unwrap();
    let amc =
        "1000000000000\nroot 0 0 0 0 0 0\nlfemur 5\n1000000000001\nroot 1 0 0 0 0 0\nlfemur 6\n";
    assert_eq!(
        parse_amc(amc, &asf, &AsfOptions::default()).unwrap().len(),
        2
    );
    let e = parse_amc(
        "1000000000000\nroot 0 0 0 0 0 0\nlfemur 5\n3\n",
        &asf,
        &AsfOptions::default(),
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            AsfError::FrameNumber {
                line: 4,
                expected: 1_000_000_000_001,
                got: 3,
                ..
            }
        ),
        "{e}"
    );
}

/// `:units length` scales every length; a tiny unit with a large length overflowed to an
/// infinite bone (and NaN positions downstream). Now the length's line is named.
#[test]
fn asf_lengths_that_overflow_in_metres_name_their_line() {
    let text = ONE_BONE_ASF
        .replace("length 1\n", "length 1e-300\n")
        .replace("length 10\n", "length 1e300\n");
    let e = parse_asf(&text, &AsfOptions::default()).unwrap_err();
    assert!(matches!(e, AsfError::AsfNumber { line: 16, .. }), "{e}");
    assert!(e.to_string().contains("length of bone \"lfemur\""), "{e}");
    let text = ONE_BONE_ASF
        .replace("length 1\n", "length 1e-300\n")
        .replace("position 0 0 0", "position 0 1e300 0");
    let e = parse_asf(&text, &AsfOptions::default()).unwrap_err();
    assert!(matches!(e, AsfError::AsfNumber { line: 9, .. }), "{e}");
}

/// A direction whose squared norm overflows is still normalised (it used to become zero).
#[test]
fn an_asf_direction_near_f64_max_is_normalised() {
    let text = ONE_BONE_ASF.replace("direction 0 -1 0", "direction 0 -1e308 1e308");
    let asf = parse_asf(&text, &AsfOptions::default()).unwrap();
    let d = asf.bones()[0].direction;
    let h = std::f64::consts::FRAC_1_SQRT_2;
    assert!((d - Vector3::new(0.0, -h, h)).norm() < 1e-15, "{d}");
}

/// A skeleton of many dof-less bones would make every frame-number line of an AMC ask for a
/// rotation per bone.
#[test]
fn an_amc_against_a_skeleton_of_many_dofless_bones_is_refused() {
    let mut text = String::from(":units\n  length 1\n:root\n  order\n  axis XYZ\n:bonedata\n");
    for i in 0..100 {
        text.push_str(&format!(
            "  begin\n    name b{i}\n    direction 0 1 0\n    length 1\n  end\n"
        ));
    }
    text.push_str(":hierarchy\n  begin\n    root");
    for i in 0..100 {
        text.push_str(&format!(" b{i}"));
    }
    text.push_str("\n  end\n");
    let asf = parse_asf(&text, &AsfOptions::default()).unwrap();
    let e = parse_amc("1\n2\n3\n", &asf, &AsfOptions::default()).unwrap_err();
    assert!(matches!(e, AsfError::TooLarge { line: 1, .. }), "{e}");
    assert!(
        e.to_string().contains("101 joints but only 0 values"),
        "{e}"
    );
}

/// A BVH root at 1e308 cm is a finite motion, but the virtual sensors' session is out of range
/// (1e306 m; its accelerations overflow): validation names the field instead of letting the
/// distance and training overflow.
#[test]
fn a_bvh_root_far_out_of_range_gives_a_session_that_validation_refuses() {
    use posetrack::core::sensors::{VirtualSensorSpec, synthesize};
    let text = small_bvh("2").replace("0 90 0 0 0 0 10", "1e308 90 0 0 0 0 10");
    let m = parse_bvh(&text, &BvhOptions::default()).unwrap();
    let spec = VirtualSensorSpec {
        devices: vec!["pelvis".into(), "knee".into()],
        ..Default::default()
    };
    let s = synthesize(&m, &spec, "far").unwrap();
    let e = s.validate().unwrap_err();
    assert_eq!(e.frame_index(), Some(0), "{e}");
    assert!(e.field().starts_with("frames[0].position["), "{e}");
}
