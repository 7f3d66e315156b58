//! `posetrack eval`: train on files and evaluate on others, or run a named protocol.

use crate::core::eval::TrialEvaluation;
use crate::core::features::FeatureEncoding;
use crate::core::kmeans::KMeansAlgorithm;
use crate::core::model::{ClusterCount, Method, TrainParams};
use crate::core::sensors::NoisePreset;
use crate::field::{ClockCorrection, FieldPipeline};
use crate::protocols::{self, LoadOptions, Protocol, Report, Split};
use clap::Args;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Arguments of `posetrack eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Training files (.bvh, .amc, session .json or .csv).
    #[arg(long, num_args = 1.., required_unless_present = "protocol", conflicts_with = "protocol")]
    train: Vec<PathBuf>,
    /// Test files, each evaluated on its own.
    #[arg(long, num_args = 1.., required_unless_present = "protocol", conflicts_with = "protocol")]
    test: Vec<PathBuf>,
    /// Run a protocol of BENCHMARK.md by name instead of --train/--test.
    #[arg(long, value_parser = clap::value_parser!(Protocol))]
    protocol: Option<Protocol>,
    /// Data directory for --protocol.
    #[arg(long, env = "POSETRACK_DATA", default_value = "../shared/data")]
    data: PathBuf,
    /// How translation is produced: manifold (the paper), contact (contact odometry) or hybrid
    /// (contact odometry and the manifold, blended per cluster as training learned).
    #[arg(long, default_value = "manifold")]
    method: Method,
    /// Posture encoding.
    #[arg(long, default_value = "euler")]
    features: FeatureEncoding,
    /// Latent dimension d (default: 3 for euler, the paper's; 6 for kinematic).
    #[arg(long)]
    latent_dim: Option<usize>,
    /// Number of clusters (default: --cluster-fraction of the training points).
    #[arg(long, conflicts_with = "cluster_fraction")]
    clusters: Option<usize>,
    /// Clusters as a fraction of the training points.
    #[arg(long, default_value_t = 0.02)]
    cluster_fraction: f64,
    /// k-means restarts.
    #[arg(long, default_value_t = TrainParams::default().kmeans_restarts)]
    restarts: usize,
    /// k-means algorithm: scalable (k-means||, Hamerly, relative tolerance) or classic
    /// (k-means++, absolute tolerance: the fits before issue 9).
    #[arg(long, default_value_t = TrainParams::default().kmeans_algorithm)]
    kmeans_algorithm: KMeansAlgorithm,
    /// Centre posture differences before projecting (beyond the paper).
    #[arg(long)]
    centre: bool,
    /// Fit an intercept per cluster (beyond the paper).
    #[arg(long)]
    intercept: bool,
    /// Ridge regularisation strength (beyond the paper).
    #[arg(long, default_value_t = 0.0)]
    ridge: f64,
    /// Sensor error preset of the virtual sensors (mocap inputs only): ideal, mems, or field (mems
    /// plus mounting misalignment, own clocks and rates, bursty packet loss, heading drift and a
    /// standing prefix; the streams are synced and calibrated unless --no-sync-calibration).
    #[arg(long, default_value = "ideal")]
    noise: NoisePreset,
    /// With --noise field: pair the devices' samples by position and keep the raw sensor
    /// orientations, as a user without sync and calibration would.
    #[arg(long)]
    no_sync_calibration: bool,
    /// With --noise field: remove the simulated clock offsets before resampling (`known`; a
    /// receiver does not have them, this measures what they cost) or not (`ignore`).
    #[arg(long, default_value = "ignore")]
    field_clock: ClockCorrection,
    /// With --noise field: let the calibration take the subject's heading from the optical
    /// positions instead of the knees (every session, training and test).
    #[arg(long)]
    field_optical_heading: bool,
    /// Seed of the sensor errors and of k-means.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON document and nothing else on stdout.
    #[arg(long)]
    json: bool,
    /// Write per-trial cumulative-error curves and trajectories as CSV into this directory.
    #[arg(long)]
    curves: Option<PathBuf>,
    /// Also save the trained model (JSON); with protocol B, the model of the last fold.
    #[arg(long)]
    save_model: Option<PathBuf>,
}

impl EvalArgs {
    fn params(&self) -> TrainParams {
        TrainParams {
            method: self.method,
            features: self.features,
            latent_dim: self
                .latent_dim
                .unwrap_or(self.features.default_latent_dim()),
            clusters: match self.clusters {
                Some(k) => ClusterCount::Fixed(k),
                None => ClusterCount::Fraction(self.cluster_fraction),
            },
            kmeans_restarts: self.restarts,
            kmeans_algorithm: self.kmeans_algorithm,
            seed: self.seed,
            centre: self.centre,
            intercept: self.intercept,
            ridge: self.ridge,
            ..TrainParams::default()
        }
    }
}

/// Runs `posetrack eval`.
pub fn run(args: EvalArgs) -> Result<(), Box<dyn std::error::Error>> {
    let params = args.params();
    params.check()?;
    let mut opts = LoadOptions::with_noise(args.noise, args.seed);
    if args.noise != NoisePreset::Field
        && (args.no_sync_calibration
            || args.field_optical_heading
            || args.field_clock != ClockCorrection::Ignore)
    {
        return Err(
            "--no-sync-calibration, --field-clock and --field-optical-heading apply to --noise \
             field only"
                .into(),
        );
    }
    opts.field.optical_heading = args.field_optical_heading;
    if args.no_sync_calibration {
        opts.field.pipeline = FieldPipeline::Off;
    }
    opts.field.clock = args.field_clock;
    let splits = match args.protocol {
        Some(p) => p.splits(&args.data),
        None => vec![Split {
            train: args.train.clone(),
            test: args.test.clone(),
        }],
    };
    let run = protocols::run_splits(&splits, &opts, &params)?;
    let evals = run.evaluations;
    if let Some(path) = &args.save_model {
        std::fs::write(path, run.last_model.to_json())?;
    }
    if let Some(dir) = &args.curves {
        write_curves(dir, &evals)?;
    }
    let report = protocols::report(params.method, &evals);
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        write!(out, "{}", table(&report))?;
    }
    Ok(())
}

/// The human-readable table.
fn table(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<24} {:>7} {:>8} | {:>10} {:>9} {:>7} | {:>10} {:>9} {:>8}",
        "trial", "dur s", "dist m", "manif C m", "F m", "PDE %", "d.int C m", "F m", "PDE %"
    );
    for t in &r.trials {
        let _ = writeln!(
            s,
            "{:<24} {:>7.2} {:>8.2} | {:>10.3} {:>9.3} {:>7.2} | {:>10.3} {:>9.3} {:>8.2}",
            t.trial,
            t.duration_s,
            t.distance_m,
            t.manifold.cumulative_error_m,
            t.manifold.final_error_m,
            t.manifold.pde_percent,
            t.double_integration.cumulative_error_m,
            t.double_integration.final_error_m,
            t.double_integration.pde_percent
        );
    }
    let m = &r.summary.manifold;
    let b = &r.summary.double_integration;
    let u = &r.uncertainty;
    let _ = writeln!(s, "\nsummary over {} trials", r.summary.trials);
    let _ = writeln!(
        s,
        "  {:<20}PDE median {:.2} % max {:.2} %, final error median {:.3} m max {:.3} m, ATE median {:.3} m",
        format!("{}:", r.method),
        m.median_pde_percent,
        m.max_pde_percent,
        m.median_final_error_m,
        m.max_final_error_m,
        m.median_ate_m
    );
    let _ = writeln!(
        s,
        "  double integration: PDE median {:.2} % max {:.2} %, final error median {:.3} m max {:.3} m, ATE median {:.3} m",
        b.median_pde_percent,
        b.max_pde_percent,
        b.median_final_error_m,
        b.max_final_error_m,
        b.median_ate_m
    );
    let _ = writeln!(
        s,
        "  uncertainty ({}): within 1 sigma {:.1} %, within 2 sigma {:.1} % of {} frames; novelty vs step error r = {:.2}, novel {:.1} % of steps",
        r.method,
        100.0 * u.within_1_sigma,
        100.0 * u.within_2_sigma,
        u.frames,
        u.novelty_step_error_correlation,
        100.0 * u.novel_fraction
    );
    let _ = writeln!(
        s,
        "  manifold beats double integration: final error {} of {}, cumulative error {} of {}",
        r.summary.manifold_wins_final_error,
        r.summary.trials,
        r.summary.manifold_wins_cumulative_error,
        r.summary.trials
    );
    s
}

/// Writes `<trial>_error.csv` (cumulative error over time) and `<trial>_trajectory.csv` (true,
/// manifold and baseline positions) for every trial.
fn write_curves(dir: &Path, evals: &[TrialEvaluation]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for e in evals {
        let mut err =
            String::from("t,manifold_cumulative_error_m,double_integration_cumulative_error_m\n");
        for i in 0..e.times.len() {
            let _ = writeln!(
                err,
                "{},{},{}",
                e.times[i], e.manifold_curve[i], e.baseline_curve[i]
            );
        }
        std::fs::write(dir.join(format!("{}_error.csv", e.trial)), err)?;
        let mut tr = String::from(
            "t,true_x,true_y,true_z,manifold_x,manifold_y,manifold_z,double_integration_x,double_integration_y,double_integration_z,sigma_m\n",
        );
        for i in 0..e.times.len() {
            let (p, q, b) = (e.truth[i], e.manifold[i], e.double_integration[i]);
            let _ = writeln!(
                tr,
                "{},{},{},{},{},{},{},{},{},{},{}",
                e.times[i], p[0], p[1], p[2], q[0], q[1], q[2], b[0], b[1], b[2], e.sigma[i]
            );
        }
        std::fs::write(dir.join(format!("{}_trajectory.csv", e.trial)), tr)?;
    }
    Ok(())
}
