//! `posetrack calibrate`: the sensor-to-segment calibration of a recording (a session file, or a
//! real recording's vendor files as `posetrack import` reads them), written as the calibration's
//! JSON. Every check's finding is printed; a calibration with a refusal (left and right swapped,
//! a device not moving, a standing interval that is not still) is not written unless `--force`.

use super::import::{VendorArgs, import_vendor, is_vendor};
use crate::core::calibration::{CalibrationOptions, Interval, Severity, calibrate};
use crate::protocols::{LoadOptions, load_session};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `posetrack calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// A session file (.json/.csv) or a real recording's files (see `posetrack import`).
    #[arg(required = true, num_args = 1..)]
    files: Vec<PathBuf>,
    /// Output calibration file (.json).
    #[arg(long)]
    to: PathBuf,
    /// The standing interval, `START,END` seconds on the session's frame times (default: the
    /// first still stretch of at least 1 s).
    #[arg(long, value_parser = parse_interval)]
    standing: Option<Interval>,
    /// The walk after it, `START,END` seconds (default: from the first motion after standing,
    /// at most 10 s).
    #[arg(long, value_parser = parse_interval)]
    walk: Option<Interval>,
    /// Write the calibration even when a check refuses it.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    vendor: VendorArgs,
}

fn parse_interval(s: &str) -> Result<Interval, String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("{s:?}: expected START,END in seconds"))?;
    let p = |x: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|e| format!("{s:?}: {x:?}: {e}"))
    };
    Ok(Interval {
        start_s: p(a)?,
        end_s: p(b)?,
    })
}

/// Runs `posetrack calibrate`.
pub fn run(a: CalibrateArgs) -> Result<(), Box<dyn std::error::Error>> {
    let session = if is_vendor(&a.files) {
        import_vendor(&a.files, &a.vendor)?
    } else {
        load_session(&a.files[0], &LoadOptions::default())?
    };
    let opts = CalibrationOptions {
        standing: a.standing,
        walk: a.walk,
        ..CalibrationOptions::default()
    };
    let c = calibrate(&session, &opts)?;
    eprintln!(
        "standing {:.2}-{:.2} s; walk {}; heading {:.1} deg from {:?}",
        c.standing.start_s,
        c.standing.end_s,
        c.walk
            .map(|w| format!("{:.2}-{:.2} s", w.start_s, w.end_s))
            .unwrap_or_else(|| "none".into()),
        c.heading_rad.to_degrees(),
        c.heading_from
    );
    for d in &c.devices {
        eprintln!(
            "  {:<8} on {:<7} standing spread {:4.1} deg, walk tilt {}",
            d.device,
            d.segment,
            d.standing_spread_deg,
            d.walk_tilt_deg
                .map(|x| format!("{x:.0} deg"))
                .unwrap_or_else(|| "-".into())
        );
    }
    for f in &c.findings {
        let tag = match f.severity {
            Severity::Warning => "warning",
            Severity::Error => "refused",
        };
        eprintln!("{tag}: {}", f.message);
    }
    if !a.force {
        c.check()?;
    }
    std::fs::write(&a.to, c.to_json()).map_err(|e| format!("--to {}: {e}", a.to.display()))?;
    eprintln!("wrote {}", a.to.display());
    Ok(())
}
