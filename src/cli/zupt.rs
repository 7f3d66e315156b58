//! `posetrack zupt`: a foot unit's trajectory from its raw gyroscope and accelerometer samples,
//! by the zero-velocity-aided inertial navigation filter of [`crate::core::zupt`]. Reads x-io
//! Gait-Tracking CSVs and x-IMU3 unit folders (a folder of unit folders: its units named with
//! "foot"); prints per recording its duration, samples, distance walked, final displacement,
//! stance fraction and standing periods of the forward filter's track, then the same of the
//! smoothed track (the RTS smoother of [`track_foot_smoothed`], offline), and optionally writes
//! both tracks as one CSV. It is not the translation-manifold tracker (`posetrack track`).

use crate::core::zupt::{FootTrack, ImuSample, ZuptParams, track_foot_smoothed};
use crate::formats::recording::ImuRecording;
use crate::formats::xio::{
    XioKind, detect, read_gait_tracking_csv, read_ximu3_recording, read_ximu3_unit,
};
use clap::Args;
use std::error::Error;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Standing periods are reported from this long into each stance phase (see
/// [`FootTrack::standing`]).
const STANDING_SETTLE_S: f64 = 0.5;

/// Arguments of `posetrack zupt`.
#[derive(Debug, Args)]
pub struct ZuptArgs {
    /// Gait-Tracking CSVs, x-IMU3 unit folders, or x-IMU3 recording folders (their foot units).
    #[arg(required = true, num_args = 1..)]
    paths: Vec<PathBuf>,
    /// Sample rate in Hz of CSVs without a time column (`Packet number`, the first x-IMU's
    /// GUI); files with time keep their own.
    #[arg(long)]
    rate: Option<f64>,
    /// Write every track to this CSV: `recording,t_s,x_m,y_m,z_m,stance,sigma_h_m` (the forward
    /// filter's), then `xs_m,ys_m,zs_m,sigma_hs_m` (the smoothed track's).
    #[arg(long)]
    to: Option<PathBuf>,
}

/// Runs `posetrack zupt`.
pub fn run(a: ZuptArgs) -> Result<(), Box<dyn Error>> {
    let mut recordings = Vec::new();
    for p in &a.paths {
        recordings.extend(read_foot_units(p, a.rate)?);
    }
    let mut csv =
        String::from("recording,t_s,x_m,y_m,z_m,stance,sigma_h_m,xs_m,ys_m,zs_m,sigma_hs_m\n");
    for (label, rec) in &recordings {
        let samples = rec
            .inertial_samples()
            .map_err(|e| format!("{label}: {e}"))?;
        let rate = median_rate(&samples);
        let params = ZuptParams::for_rate(rate);
        let tracks = track_foot_smoothed(&samples, &params).map_err(|e| format!("{label}: {e}"))?;
        print_summary(label, rate, &tracks.filtered);
        print_smoothed(&tracks.smoothed, &tracks.filtered);
        if a.to.is_some() {
            append_csv(&mut csv, label, &tracks.filtered, &tracks.smoothed);
        }
    }
    if let Some(to) = &a.to {
        std::fs::write(to, csv).map_err(|e| format!("{}: {e}", to.display()))?;
        eprintln!("wrote {}", to.display());
    }
    Ok(())
}

/// The recordings at `path`, each with the label it is reported under.
fn read_foot_units(
    path: &Path,
    rate: Option<f64>,
) -> Result<Vec<(String, ImuRecording)>, Box<dyn Error>> {
    let label = |r: &ImuRecording| format!("{} ({})", r.name, path.display());
    match detect(path) {
        Some(XioKind::GaitTrackingCsv | XioKind::PacketNumberCsv) => {
            let r = read_gait_tracking_csv(path, rate)?;
            Ok(vec![(label(&r), r)])
        }
        Some(XioKind::Ximu3Unit) => {
            let r = read_ximu3_unit(path)?;
            Ok(vec![(label(&r), r)])
        }
        Some(XioKind::Ximu3Recording) => {
            let feet: Vec<_> = read_ximu3_recording(path)?
                .into_iter()
                .filter(|r| r.name.to_ascii_lowercase().contains("foot"))
                .map(|r| (format!("{} ({})", r.name, path.display()), r))
                .collect();
            if feet.is_empty() {
                return Err(format!(
                    "{}: no unit named with \"foot\" (give the unit folder itself)",
                    path.display()
                )
                .into());
            }
            Ok(feet)
        }
        None => Err(format!(
            "{}: not a Gait-Tracking CSV or an x-IMU3 unit or recording folder",
            path.display()
        )
        .into()),
    }
}

/// The median sample rate (Hz), from the median interval; 0 with fewer than two samples.
fn median_rate(samples: &[ImuSample]) -> f64 {
    let mut dt: Vec<f64> = samples.windows(2).map(|w| w[1].t - w[0].t).collect();
    if dt.is_empty() {
        return 0.0;
    }
    dt.sort_by(f64::total_cmp);
    1.0 / dt[dt.len() / 2]
}

fn print_summary(label: &str, rate: f64, track: &FootTrack) {
    let d = track.final_displacement();
    println!("{label}");
    println!(
        "  duration {:.2} s, {} samples ({:.0} Hz median)",
        track.duration(),
        track.len(),
        rate
    );
    println!(
        "  distance walked {:.2} m in {} strides; stance {:.1} % of samples",
        track.distance_walked(),
        track.strides(),
        100.0 * track.stance_fraction()
    );
    println!(
        "  final displacement {:.1} mm horizontal, {:.1} mm 3-D (x {:+.3}, y {:+.3}, z {:+.3} m); \
         sigma_h at the end {:.1} mm",
        1e3 * track.final_displacement_horizontal(),
        1e3 * d.norm(),
        d.x,
        d.y,
        d.z,
        1e3 * track.sigma_horizontal.last().copied().unwrap_or(0.0)
    );
    for s in track.standing(1.0, STANDING_SETTLE_S) {
        println!(
            "  standing {:.2}-{:.2} s ({:.2} s, from 0.5 s into the stance): drift {:.2} mm, \
             heading change {:+.3} deg",
            s.start_t,
            s.end_t,
            s.end_t - s.start_t,
            1e3 * s.drift_horizontal,
            s.heading_change.to_degrees()
        );
    }
    let b = track.final_gyro_bias.map(f64::to_degrees);
    println!(
        "  gyroscope bias at the end ({:+.3}, {:+.3}, {:+.3}) deg/s",
        b.x, b.y, b.z
    );
}

/// The smoothed track's line: its distance walked and height range (the filter's beside them),
/// which is what the smoother changes; its final displacement is the filter's by construction
/// (the last sample has no later data), printed to say so.
fn print_smoothed(track: &FootTrack, filtered: &FootTrack) {
    let d = track.final_displacement();
    let (lo, hi) = height_range(track);
    let (flo, fhi) = height_range(filtered);
    println!(
        "  smoothed (RTS, offline): distance walked {:.2} m; height {:+.3} to {:+.3} m (filter \
         {:+.3} to {:+.3} m); final displacement {:.1} mm horizontal, {:.1} mm 3-D (the \
         filter's: the last sample has no later data)",
        track.distance_walked(),
        lo,
        hi,
        flo,
        fhi,
        1e3 * track.final_displacement_horizontal(),
        1e3 * d.norm()
    );
}

/// Lowest and highest z of a track (m).
fn height_range(track: &FootTrack) -> (f64, f64) {
    track
        .position
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.z), hi.max(p.z))
        })
}

fn append_csv(out: &mut String, label: &str, track: &FootTrack, smoothed: &FootTrack) {
    let name = label.replace('"', "\"\"");
    for i in 0..track.len() {
        let p = track.position[i];
        let s = smoothed.position[i];
        // Writing to a String cannot fail.
        let _ = writeln!(
            out,
            "\"{name}\",{},{},{},{},{},{},{},{},{},{}",
            track.t[i],
            p.x,
            p.y,
            p.z,
            u8::from(track.stance[i]),
            track.sigma_horizontal[i],
            s.x,
            s.y,
            s.z,
            smoothed.sigma_horizontal[i]
        );
    }
}
