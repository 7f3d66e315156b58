//! A real recording uploaded as files: the parts of a multipart upload named `recording`, each
//! with its path inside the recording as its file name (`Left Foot 64F0EBCE (UDP)/Quaternion.csv`,
//! `MT_012005D6_009-001_00B421E6.txt`, `Qualisys.c3d`), become one capture session through
//! [`crate::formats::import`], exactly as `posetrack import` reads the same files from disk.
//!
//! The readers take paths (an x-IMU3 unit is a folder of files), so the parts are written into a
//! fresh private directory first, under their relative paths after checking them (no absolute
//! paths, no `..`, at most [`MAX_DEPTH`] levels), and the directory is removed when the import
//! is done, whatever its outcome. Error messages name the file by its path in the upload.

use super::error::{Location, ServiceError, ServiceResult};
use crate::formats::import::{ImportOptions, Vertical, import};
use std::path::{Component, Path, PathBuf};

/// Deepest path inside an uploaded recording: a recording folder, a unit folder, a file.
pub const MAX_DEPTH: usize = 3;

/// Longest name of one folder or file in a recording part's path, bytes (file systems allow
/// 255; vendor names are under 60).
pub const MAX_NAME_BYTES: usize = 128;

/// The options of a recording upload (the multipart text parts beside the `recording` parts).
#[derive(Clone, Debug, Default)]
pub struct RecordingOptions {
    /// `UNIT=SEGMENT` pairs (unit name or serial; `ignore` leaves one out).
    pub segments: Vec<(String, String)>,
    pub rate_hz: Option<f64>,
    pub max_gap_s: Option<f64>,
    pub raw_rate_hz: Option<f64>,
    pub pelvis_markers: Option<Vec<String>>,
    pub vertical: Option<Vertical>,
    pub optical_offset_s: Option<f64>,
    /// Session name (default: the first part's top folder or file stem).
    pub name: Option<String>,
}

fn invalid(field: &str, file: Option<&str>, message: String) -> ServiceError {
    ServiceError::invalid_at(
        Location {
            field: field.to_string(),
            file: file.map(str::to_string),
            ..Location::default()
        },
        message,
    )
}

/// The relative path of a part, checked.
pub fn part_path(name: &str) -> ServiceResult<PathBuf> {
    let p = Path::new(name);
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::Normal(s)
                if s.len() > MAX_NAME_BYTES || s.to_string_lossy().contains('\0') =>
            {
                return Err(invalid(
                    "recording",
                    Some(name),
                    format!(
                        "{name:?}: each folder or file name in a recording part's path is at most \
                         {MAX_NAME_BYTES} bytes, without NUL"
                    ),
                ));
            }
            Component::Normal(s) => out.push(s),
            Component::CurDir => {}
            _ => {
                return Err(invalid(
                    "recording",
                    Some(name),
                    format!(
                        "{name:?}: a recording part's file name must be a relative path inside \
                         the recording (no root, no \"..\")"
                    ),
                ));
            }
        }
    }
    let depth = out.components().count();
    if depth == 0 || depth > MAX_DEPTH {
        return Err(invalid(
            "recording",
            Some(name),
            format!("{name:?}: a recording part's path has 1 to {MAX_DEPTH} levels, not {depth}"),
        ));
    }
    Ok(out)
}

/// A directory removed on drop.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn scratch() -> ServiceResult<Scratch> {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!(
        "posetrack-recording-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir(&dir)
        .map_err(|e| ServiceError::internal(format!("scratch directory {}: {e}", dir.display())))?;
    Ok(Scratch(dir))
}

impl RecordingOptions {
    fn import_options(&self, name: String) -> ImportOptions {
        let mut o = ImportOptions::default();
        o.assemble.name = name;
        for (u, s) in &self.segments {
            o.assemble.segments.insert(u.clone(), s.clone());
        }
        o.assemble.rate_hz = self.rate_hz;
        if let Some(g) = self.max_gap_s {
            o.assemble.max_gap_s = g;
        }
        o.raw_rate_hz = self.raw_rate_hz;
        o.pelvis_markers = self.pelvis_markers.clone();
        o.vertical = self.vertical;
        o.optical_offset_s = self.optical_offset_s;
        o
    }
}

/// What to import from the scratch directory: the directory itself where it is a recording (a
/// folder of x-IMU3 unit folders, or of Xsens files), so that other files beside them (a licence,
/// a README) are passed over as they are when `posetrack import` is given the folder, plus the
/// optical files at its top; else every top-level entry, each of which must be a recording.
fn inputs(dir: &Path, tops: Vec<PathBuf>) -> Vec<PathBuf> {
    let is_optical = |p: &PathBuf| {
        matches!(
            p.extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase())
                .as_deref(),
            Some("c3d" | "trc")
        )
    };
    let xio =
        crate::formats::xio::detect(dir) == Some(crate::formats::xio::XioKind::Ximu3Recording);
    let xsens = tops
        .iter()
        .any(|p| p.is_file() && crate::formats::xsens::detect(p).is_some());
    if xio || xsens {
        let mut v = vec![dir.to_path_buf()];
        v.extend(tops.into_iter().filter(is_optical));
        v
    } else {
        tops
    }
}

/// The session of one uploaded recording (CPU- and file-bound: call off the async runtime).
pub fn session_of(
    parts: Vec<(String, bytes::Bytes)>,
    opts: &RecordingOptions,
) -> ServiceResult<crate::core::session::CaptureSession> {
    let dir = scratch()?;
    let mut tops: Vec<PathBuf> = Vec::new();
    for (name, bytes) in &parts {
        let rel = part_path(name)?;
        let path = dir.0.join(&rel);
        if path.exists() {
            return Err(invalid(
                "recording",
                Some(name),
                format!("{name:?}: two parts with the same path"),
            ));
        }
        // A path clashing with another part's (a file where a folder must be) is the upload's
        // fault; the scratch directory itself was made above.
        let placed = path
            .parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .and_then(|_| std::fs::write(&path, bytes));
        if let Err(e) = placed {
            return Err(invalid(
                "recording",
                Some(name),
                format!("{name:?}: cannot be placed beside the other parts ({e})"),
            ));
        }
        let top = dir.0.join(
            rel.components()
                .next()
                .expect("a checked path has a component"),
        );
        if !tops.contains(&top) {
            tops.push(top);
        }
    }
    drop(parts);
    let name = match &opts.name {
        Some(n) => n.clone(),
        None => tops
            .first()
            .and_then(|t| t.file_stem())
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
    };
    let prefix = format!("{}/", dir.0.display());
    let inputs = inputs(&dir.0, tops);
    let imported = import(&inputs, &opts.import_options(name)).map_err(|e| {
        let message = e.to_string().replace(&prefix, "");
        invalid("recording", None, message)
    })?;
    Ok(imported.session)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn part_paths_stay_inside_the_recording() {
        assert_eq!(
            part_path("Left Foot (UDP)/Quaternion.csv").unwrap(),
            PathBuf::from("Left Foot (UDP)/Quaternion.csv")
        );
        assert_eq!(part_path("./a.txt").unwrap(), PathBuf::from("a.txt"));
        let long = "x".repeat(MAX_NAME_BYTES + 1);
        for bad in [
            "../etc/passwd",
            "/etc/passwd",
            "a/../../b",
            "",
            "a/b/c/d",
            &long,
            "a\0b",
        ] {
            let e = part_path(bad).unwrap_err().to_string();
            assert!(e.contains("recording part"), "{bad}: {e}");
        }
    }
}
