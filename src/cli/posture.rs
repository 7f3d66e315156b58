//! `posetrack posture`: the posture classifier ([`crate::core::posture`]) on labelled intervals
//! of the real recordings, as a confusion matrix (the README's).
//!
//! The recordings and their labels:
//! - CMU subject 16 (`cmu/subject16_snu_retargeted_30fps`), every trial the CMU index describes
//!   as a walk or a run/jog (the jumps are left out): the described class where the optical root
//!   moves at that class's speed, standing where it stays still for a second;
//! - the 8 long walks (`snu_long_walks_30fps`): walking, and standing in their rests;
//! - CMU subject 35's walk `35_01` from the original ASF/AMC at 120 fps (another person, another
//!   rate);
//!
//! each through the virtual sensors with `--noise` (default `mems`) and `--seed`. Only
//! standing, walking and running occur in them: no recording here crouches, crawls or lies, so
//! those classes are tested on constructed postures (the unit tests and the service tests), not
//! measured here.

use crate::core::contact::leg_devices;
use crate::core::posture::{Confusion, Posture, classify_session, label_frames};
use crate::core::sensors::NoisePreset;
use crate::protocols::{LoadOptions, load_session};
use clap::Args;
use std::error::Error;
use std::path::{Path, PathBuf};

/// Arguments of `posetrack posture`.
#[derive(Debug, Args)]
pub struct PostureArgs {
    /// The data directory.
    #[arg(long, env = "POSETRACK_DATA", default_value = "../shared/data")]
    data: PathBuf,
    /// Sensor error preset of the virtual sensors: ideal or mems.
    #[arg(long, default_value = "mems")]
    noise: NoisePreset,
    /// Seed of the sensor errors.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the matrix as JSON instead of Markdown.
    #[arg(long)]
    json: bool,
}

/// The described class of a CMU index line's description, if it is a walk or a run.
fn described(desc: &str) -> Option<Posture> {
    let d = desc.to_ascii_lowercase();
    if d.contains("jump") {
        None
    } else if d.contains("run") || d.contains("jog") {
        Some(Posture::Running)
    } else if d.contains("walk") {
        Some(Posture::Walking)
    } else {
        None
    }
}

/// (file, described class) of every recording evaluated.
fn recordings(data: &Path) -> Result<Vec<(PathBuf, Posture)>, Box<dyn Error>> {
    let index = data.join("cmu/cmu-mocap-index-text.EXCERPT-subjects-16-35.txt");
    let text = std::fs::read_to_string(&index).map_err(|e| format!("{}: {e}", index.display()))?;
    let mut out = Vec::new();
    for line in text.lines() {
        let Some((trial, desc)) = line.split_once('\t') else {
            continue;
        };
        let Some(class) = described(desc) else {
            continue;
        };
        let p = if trial.starts_with("16_") {
            data.join(format!("cmu/subject16_snu_retargeted_30fps/{trial}.bvh"))
        } else {
            data.join(format!("cmu/subject35_original/{trial}.amc"))
        };
        if p.exists() {
            out.push((p, class));
        }
    }
    let walks = data.join("snu_long_walks_30fps");
    let mut long: Vec<PathBuf> = std::fs::read_dir(&walks)
        .map_err(|e| format!("{}: {e}", walks.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "bvh"))
        .collect();
    long.sort();
    out.extend(long.into_iter().map(|p| (p, Posture::Walking)));
    if out.is_empty() {
        return Err(format!("no recordings found under {}", data.display()).into());
    }
    Ok(out)
}

/// Runs `posetrack posture`.
pub fn run(a: PostureArgs) -> Result<(), Box<dyn Error>> {
    if a.noise == NoisePreset::Field {
        return Err(
            "--noise: ideal or mems (the field preset has no optical truth per frame)".into(),
        );
    }
    let opts = LoadOptions::with_noise(a.noise, a.seed);
    let mut total = Confusion::default();
    let mut files = 0usize;
    for (path, class) in recordings(&a.data)? {
        let s = load_session(&path, &opts)?;
        let legs = leg_devices(&s.devices).map_err(|e| format!("{}: {e}", path.display()))?;
        let labels = label_frames(&s, class);
        let states = classify_session(&s, &legs);
        total.add_session(&labels, &states);
        files += 1;
    }
    if a.json {
        let j = serde_json::json!({
            "recordings": files, "noise": a.noise, "seed": a.seed,
            "classes": Posture::ALL.map(Posture::name), "counts": total.counts,
            "accuracy": total.accuracy(),
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    print!("{}", markdown(&total, files));
    Ok(())
}

/// The matrix: a row per label that occurs, a column per class, then each row's recall.
fn markdown(c: &Confusion, files: usize) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{files} recordings; frames labelled by the optical truth (rows) against the classifier (columns)\n"
    );
    let _ = write!(s, "| label \\ class |");
    for p in Posture::ALL {
        let _ = write!(s, " {} |", p.name());
    }
    let _ = writeln!(s, " recall |");
    let _ = writeln!(s, "|---|{}---|", "---|".repeat(Posture::ALL.len()));
    for l in Posture::ALL {
        let n = c.labelled(l);
        if n == 0 {
            continue;
        }
        let _ = write!(s, "| {} |", l.name());
        for p in Posture::ALL {
            let _ = write!(s, " {} |", c.get(l, p));
        }
        let _ = writeln!(s, " {:.1} % |", 100.0 * c.get(l, l) as f64 / n as f64);
    }
    let _ = writeln!(s, "\naccuracy {:.1} %", 100.0 * c.accuracy());
    s
}
