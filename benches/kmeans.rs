//! k-means on the very latent points training clusters, for the side-by-side comparison with
//! scikit-learn (`scripts/kmeans-vs-sklearn`, figures in BENCHMARKS.md). Not a criterion bench:
//! one timed fit per call, its figures printed as one JSON line.
//!
//! ```text
//! cargo bench --bench kmeans -- export OUT.npy [--tile T] [--jitter S] [--k K]
//! cargo bench --bench kmeans -- run POINTS.npy K classic|scalable [--restarts R] [--max-iter M] [--threads N]
//! ```
//!
//! `export` writes the PCA-projected posture differences of the protocol-L training set (the 48
//! S16 locomotion trials, `mems` preset, seed 0, Euler features, d = 3; `$POSETRACK_DATA`,
//! default `../shared/data`) as a float64 `.npy`, and prints `n`, `d` and k (2 % of n as training
//! asks for, or `--k`). The set has 3,383 points; `--tile T` writes T copies, every copy after
//! the first moved by seeded Gaussian jitter of S (default 0.02) times each dimension's standard
//! deviation: 30 copies are the issue's 100 k points (101,490, k = 2,029), 296 the 1 M points
//! (1,001,368; k = 20,000 by `--k`). `run` times one `kmeans` call (all restarts) on such a file.

use posetrack::core::kmeans::{KMeansAlgorithm, KMeansParams, kmeans};
use posetrack::core::model::{TrainParams, latent_points};
use posetrack::core::rng::Rng;
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::CaptureSession;
use posetrack::protocols::{self, LoadOptions, Protocol};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn data_dir() -> PathBuf {
    std::env::var_os("POSETRACK_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

fn write_npy(path: &Path, pts: &[f64], d: usize) -> std::io::Result<()> {
    let n = pts.len() / d;
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({n}, {d}), }}");
    // Magic (6) + version (2) + length (2) + header + '\n' padded to a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    f.write_all(b"\x93NUMPY\x01\x00")?;
    f.write_all(&(header.len() as u16).to_le_bytes())?;
    f.write_all(header.as_bytes())?;
    for v in pts {
        f.write_all(&v.to_le_bytes())?;
    }
    f.flush()
}

fn read_npy(path: &Path) -> (Vec<f64>, usize) {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00", "a version 1.0 .npy");
    let hl = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + hl]).expect("ASCII header");
    assert!(header.contains("'<f8'") && header.contains("'fortran_order': False"));
    let shape = header.split("'shape': (").nth(1).expect("shape");
    let dims: Vec<usize> = shape
        .split(')')
        .next()
        .unwrap()
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let d = dims[1];
    let pts: Vec<f64> = bytes[10 + hl..]
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(pts.len(), dims[0] * d);
    (pts, d)
}

fn flag<T: std::str::FromStr>(args: &[String], name: &str) -> Option<T> {
    args.iter()
        .position(|a| a == name)
        .map(|i| args[i + 1].parse().unwrap_or_else(|_| panic!("bad {name}")))
}

fn export(args: &[String]) {
    let out = PathBuf::from(&args[0]);
    let tile: usize = flag(args, "--tile").unwrap_or(1);
    let jitter: f64 = flag(args, "--jitter").unwrap_or(0.02);
    let split = &Protocol::L.splits(&data_dir())[0];
    let opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    let sessions: Vec<CaptureSession> = split
        .train
        .iter()
        .map(|p| protocols::load_session(p, &opts).expect("S16 trial"))
        .collect();
    let refs: Vec<&CaptureSession> = sessions.iter().collect();
    let params = TrainParams::default();
    let (pts, d, _) = latent_points(&refs, &params).expect("latent points");
    let n0 = pts.len() / d;
    let sd: Vec<f64> = (0..d)
        .map(|j| {
            let m = pts.iter().skip(j).step_by(d).sum::<f64>() / n0 as f64;
            (pts.iter()
                .skip(j)
                .step_by(d)
                .map(|v| (v - m) * (v - m))
                .sum::<f64>()
                / n0 as f64)
                .sqrt()
        })
        .collect();
    let mut all = pts.clone();
    let mut rng = Rng::new(20_26);
    for _ in 1..tile {
        for p in pts.chunks_exact(d) {
            for (v, s) in p.iter().zip(&sd) {
                all.push(v + rng.gauss(jitter * s));
            }
        }
    }
    write_npy(&out, &all, d).expect("write the points");
    let n = all.len() / d;
    let k = flag(args, "--k").unwrap_or_else(|| params.clusters.resolve(n));
    println!("{{\"n\": {n}, \"d\": {d}, \"k\": {k}}}");
}

fn run(args: &[String]) {
    let (pts, d) = read_npy(Path::new(&args[0]));
    let k: usize = args[1].parse().expect("k");
    let algorithm: KMeansAlgorithm = args[2].parse().expect("algorithm");
    let p = KMeansParams {
        k,
        restarts: flag(args, "--restarts").unwrap_or(TrainParams::default().kmeans_restarts),
        max_iter: flag(args, "--max-iter").unwrap_or(TrainParams::default().kmeans_max_iter),
        tol: algorithm.default_tol(),
        seed: 0,
        algorithm,
        threads: flag(args, "--threads").unwrap_or(0),
    };
    let t = Instant::now();
    let fit = kmeans(&pts, d, &p).expect("k-means");
    let secs = t.elapsed().as_secs_f64();
    println!(
        "{{\"impl\": \"posetrack {algorithm}\", \"n\": {}, \"k\": {k}, \"restarts\": {}, \"seconds\": {secs:.3}, \"inertia\": {:.6}, \"iterations\": {}, \"empty\": {}}}",
        pts.len() / d,
        p.restarts,
        fit.inertia,
        fit.iterations,
        fit.sizes.iter().filter(|&&s| s == 0).count()
    );
}

fn main() {
    // `cargo bench` appends `--bench`; ignore it.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    match args.first().map(String::as_str) {
        Some("export") => export(&args[1..]),
        Some("run") => run(&args[1..]),
        _ => {
            eprintln!(
                "usage: kmeans export OUT.npy [--tile T] [--jitter S] [--k K] | run POINTS.npy K classic|scalable [--restarts R] [--max-iter M] [--threads N]"
            );
            std::process::exit(2);
        }
    }
}
