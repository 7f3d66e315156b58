//! What the bench binaries `soak` and `live` share: a latency histogram, /proc readings (CPU,
//! RSS, load), the server as a child process (found or built, started on a fresh database,
//! stopped with SIGTERM), the setup of N subjects with trained models through the API, and the
//! posture trial whose samples the gateways send (per-frame JSON built once).
//!
//! Included by each bench with `mod support;`; not every bench uses every item.
#![allow(dead_code)]

use futures_util::StreamExt;
use posetrack::core::sensors::NoisePreset;
use posetrack::core::session::CaptureSession;
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant, SystemTime};
use tokio::time::sleep;

// ---------------------------------------------------------------------------------------------
// Small tools

/// A latency histogram: 1 µs buckets below 100 µs, then buckets 1 % wide (percentiles are the
/// bucket's upper edge, so within 1 %).
#[derive(Clone)]
pub struct Hist {
    pub counts: Vec<u64>,
    pub n: u64,
    pub max_us: u64,
    pub sum_us: f64,
}

pub const LN_STEP: f64 = 0.009_950_330_853_168_083; // ln(1.01)

impl Hist {
    pub fn new() -> Hist {
        Hist {
            counts: vec![0; 2200],
            n: 0,
            max_us: 0,
            sum_us: 0.0,
        }
    }
    pub fn bucket(us: u64) -> usize {
        if us < 100 {
            us as usize
        } else {
            (100.0 + ((us as f64) / 100.0).ln() / LN_STEP) as usize
        }
    }
    pub fn upper_us(b: usize) -> f64 {
        if b < 100 {
            (b + 1) as f64
        } else {
            100.0 * ((b + 1 - 100) as f64 * LN_STEP).exp()
        }
    }
    pub fn record(&mut self, d: Duration) {
        let us = d.as_micros().min(u64::MAX as u128) as u64;
        let b = Hist::bucket(us).min(self.counts.len() - 1);
        self.counts[b] += 1;
        self.n += 1;
        self.max_us = self.max_us.max(us);
        self.sum_us += us as f64;
    }
    pub fn merge(&mut self, o: &Hist) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.n += o.n;
        self.max_us = self.max_us.max(o.max_us);
        self.sum_us += o.sum_us;
    }
    /// Percentile in milliseconds.
    pub fn pct_ms(&self, p: f64) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        let rank = ((p / 100.0) * self.n as f64).ceil().max(1.0) as u64;
        let mut acc = 0;
        for (b, c) in self.counts.iter().enumerate() {
            acc += c;
            if acc >= rank {
                return Hist::upper_us(b).min(self.max_us as f64) / 1000.0;
            }
        }
        self.max_us as f64 / 1000.0
    }
    pub fn json(&self) -> Value {
        json!({
            "n": self.n,
            "mean_ms": if self.n > 0 { self.sum_us / self.n as f64 / 1000.0 } else { f64::NAN },
            "p50_ms": self.pct_ms(50.0), "p95_ms": self.pct_ms(95.0), "p99_ms": self.pct_ms(99.0),
            "p999_ms": self.pct_ms(99.9), "max_ms": self.max_us as f64 / 1000.0,
        })
    }
    pub fn line(&self) -> String {
        if self.n == 0 {
            return "no samples".into();
        }
        format!(
            "n {:>10}  p50 {:>8.2}  p95 {:>8.2}  p99 {:>8.2}  p99.9 {:>8.2}  max {:>9.2} ms",
            self.n,
            self.pct_ms(50.0),
            self.pct_ms(95.0),
            self.pct_ms(99.0),
            self.pct_ms(99.9),
            self.max_us as f64 / 1000.0
        )
    }
}

pub fn raise_nofile() -> (u64, u64) {
    // SAFETY: plain libc calls on a local struct.
    unsafe {
        let mut r = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut r);
        let want = libc::rlimit {
            rlim_cur: r.rlim_max,
            rlim_max: r.rlim_max,
        };
        libc::setrlimit(libc::RLIMIT_NOFILE, &want);
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut r);
        // rlim_t is u64 on Linux x86_64, not everywhere.
        #[allow(clippy::unnecessary_cast)]
        (r.rlim_cur as u64, r.rlim_max as u64)
    }
}

/// (VmRSS in KiB, utime + stime in clock ticks) of a process.
pub fn proc_stats(pid: &str) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // Fields 14 and 15 of stat(5); `rest` starts at field 3.
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some((rss, ticks))
}

/// utime + stime in clock ticks of every process named one of `names` (`/proc/PID/comm`), by
/// pid: the CPU of the services a run leans on (PostgreSQL's backends, `nats-server`).
pub fn ticks_of_named(names: &[&str]) -> std::collections::BTreeMap<u32, u64> {
    let mut out = std::collections::BTreeMap::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
        if names.contains(&comm.trim())
            && let Some((_, t)) = proc_stats(&pid.to_string())
        {
            out.insert(pid, t);
        }
    }
    out
}

/// Ticks spent between two [`ticks_of_named`] readings (a process new in the second counts
/// whole; one gone by then counts nothing).
pub fn ticks_between(
    a: &std::collections::BTreeMap<u32, u64>,
    b: &std::collections::BTreeMap<u32, u64>,
) -> u64 {
    b.iter()
        .map(|(pid, t)| t.saturating_sub(a.get(pid).copied().unwrap_or(0)))
        .sum()
}

/// (busy, total) jiffies of the whole machine (all CPUs), from /proc/stat.
pub fn machine_cpu() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let f: Vec<u64> = stat
        .lines()
        .next()?
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    let total: u64 = f.iter().take(8).sum();
    let idle = f.get(3)? + f.get(4).copied().unwrap_or(0);
    Some((total - idle, total))
}

pub fn loadavg1() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

pub fn clk_tck() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as f64 } else { 100.0 }
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port on 127.0.0.1")
}

pub fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

// ---------------------------------------------------------------------------------------------
// The server process

pub struct ServerProc {
    pub child: Child,
    pub addr: String,
    pub token: Option<String>,
}

impl Drop for ServerProc {
    /// A server left behind by an error is killed (after a normal stop this does nothing).
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

pub fn newest_mtime(dir: &Path) -> Option<SystemTime> {
    let mut newest = None;
    for e in std::fs::read_dir(dir).ok()?.flatten() {
        let p = e.path();
        let m = if p.is_dir() {
            newest_mtime(&p)
        } else {
            e.metadata().and_then(|m| m.modified()).ok()
        };
        if m > newest {
            newest = m;
        }
    }
    newest
}

/// The server binary: `POSETRACK_BIN`, else `target/release/posetrack` beside this bench (built
/// with `cargo build --release --bin posetrack` when missing or older than the sources).
pub fn server_binary() -> Result<PathBuf, String> {
    if let Some(b) = std::env::var_os("POSETRACK_BIN") {
        return Ok(PathBuf::from(b));
    }
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    // target/release/deps/soak-HASH -> target/release/posetrack
    let release = exe
        .parent()
        .and_then(Path::parent)
        .ok_or("where is target/release?")?;
    let bin = release.join("posetrack");
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let src_time =
        newest_mtime(&manifest.join("src")).max(newest_mtime(&manifest.join("migrations")));
    let bin_time = std::fs::metadata(&bin).and_then(|m| m.modified()).ok();
    if bin_time.is_none() || bin_time < src_time {
        println!(
            "building the server: cargo build --release --bin posetrack (binary {})",
            if bin_time.is_none() {
                "missing"
            } else {
                "older than the sources"
            }
        );
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let target_dir = release.parent().ok_or("target dir")?;
        let st = Command::new(cargo)
            .args(["build", "--release", "--bin", "posetrack"])
            .arg("--target-dir")
            .arg(target_dir)
            .current_dir(&manifest)
            .status()
            .map_err(|e| format!("cargo build: {e}"))?;
        if !st.success() {
            return Err(format!("cargo build --release failed: {st}"));
        }
    }
    Ok(bin)
}

/// Starts `posetrack serve` and waits (at most 120 s) for its "listening" line.
pub fn start_server(bin: &Path, db: &Path, bind: &str, log: &Path) -> Result<ServerProc, String> {
    start_server_with(bin, db.as_os_str(), bind, log, &[])
}

/// [`start_server`] on any `--db` (a file or a URL) with more arguments (`--nats URL`).
pub fn start_server_with(
    bin: &Path,
    db: &std::ffi::OsStr,
    bind: &str,
    log: &Path,
    extra: &[String],
) -> Result<ServerProc, String> {
    let mut cmd = Command::new(bin);
    cmd.arg("serve")
        .arg("--db")
        .arg(db)
        .args(["--bind", bind])
        .args(extra)
        .env(
            "POSETRACK_STATIC",
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("static"),
        );
    start_process(cmd, log)
}

/// Starts a child process (stderr appended to `log`) and waits (at most 120 s) for the line
/// `<name> listening on http://ADDR` on its stdout (`posetrack serve` prints it; so does the
/// live bench's peer). A first admin token printed before it is kept.
pub fn start_process(mut cmd: Command, log: &Path) -> Result<ServerProc, String> {
    let log_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .map_err(|e| format!("{}: {e}", log.display()))?;
    let prog = cmd.get_program().to_string_lossy().into_owned();
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(log_file)
        .spawn()
        .map_err(|e| format!("{prog}: {e}"))?;
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    // Reads stdout to its end so the pipe never fills; ends when the process does.
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines() {
            match line {
                Ok(l) => {
                    let _ = tx.send(l);
                }
                Err(_) => break,
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut token = None;
    let mut token_next = false;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left.min(Duration::from_millis(200))) {
            Ok(l) => {
                if token_next {
                    token = Some(l.trim().to_string());
                    token_next = false;
                } else if l.starts_with("Created the first admin token") {
                    token_next = true;
                } else if let Some((_, a)) = l.split_once(" listening on http://") {
                    return Ok(ServerProc {
                        child,
                        addr: a.trim().to_string(),
                        token,
                    });
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                if let Ok(Some(st)) = child.try_wait() {
                    return Err(format!("the server exited before listening: {st}"));
                }
                if left.is_zero() {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err("the server did not print 'listening' within 120 s".into());
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                let st = child.wait().map_err(|e| e.to_string())?;
                return Err(format!("the server exited before listening: {st}"));
            }
        }
    }
}

/// SIGTERM, then waits up to 60 s (SIGKILL after that). Returns (exit status, seconds taken).
pub fn stop_server(mut s: ServerProc) -> (String, f64) {
    let t = Instant::now();
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(s.child.id() as i32, libc::SIGTERM);
    }
    loop {
        match s.child.try_wait() {
            Ok(Some(st)) => return (st.to_string(), t.elapsed().as_secs_f64()),
            Ok(None) if t.elapsed() < Duration::from_secs(60) => {
                std::thread::sleep(Duration::from_millis(50))
            }
            _ => {
                let _ = s.child.kill();
                let st = s.child.wait().map(|s| s.to_string()).unwrap_or_default();
                return (
                    format!("did not stop within 60 s after SIGTERM; killed ({st})"),
                    t.elapsed().as_secs_f64(),
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Setup through the API

pub async fn call(rb: reqwest::RequestBuilder) -> Result<Value, String> {
    let r = rb.send().await.map_err(|e| e.to_string())?;
    let st = r.status();
    let text = r.text().await.map_err(|e| e.to_string())?;
    let v: Value = serde_json::from_str(&text).unwrap_or(Value::String(text));
    if !st.is_success() {
        return Err(format!("{st}: {v}"));
    }
    Ok(v)
}

pub struct SetupOut {
    pub subjects: Vec<i64>,
    pub gateway_token: String,
    pub operator_token: String,
    pub upload_s: f64,
    pub train_s: f64,
    pub total_s: f64,
}

/// What [`setup`] creates: `subjects` subjects named `"{label} {i}"`, each with the `train`
/// trials (S16 BVH files under `data`) uploaded with `noise=mems seed=0` and a model trained on
/// them, `concurrency` subjects at a time; then a gateway token for all of them and an operator
/// token, labelled `"{label} gateways"` and `"{label} operators"`.
pub struct SetupParams<'a> {
    pub subjects: usize,
    pub data: &'a Path,
    pub train: &'a [String],
    pub clusters: Option<usize>,
    pub restarts: Option<usize>,
    pub concurrency: usize,
    pub label: &'a str,
}

pub async fn setup(cfg: &SetupParams<'_>, base: &str, admin: &str) -> Result<SetupOut, String> {
    let t = Instant::now();
    let http = reqwest::Client::new();
    let dir = cfg.data.join("cmu/subject16_snu_retargeted_30fps");
    let files: Vec<(String, Vec<u8>)> = cfg
        .train
        .iter()
        .map(|n| {
            let p = dir.join(format!("{n}.bvh"));
            std::fs::read(&p)
                .map(|b| (format!("{n}.bvh"), b))
                .map_err(|e| format!("{}: {e} (set POSETRACK_DATA)", p.display()))
        })
        .collect::<Result<_, _>>()?;
    let mut train = json!({"seed": 0});
    if let Some(k) = cfg.clusters {
        train["clusters"] = k.into();
    }
    if let Some(r) = cfg.restarts {
        train["kmeans_restarts"] = r.into();
    }
    let one = |i: usize| {
        let http = http.clone();
        let files = files.clone();
        let mut train = train.clone();
        async move {
            let subj = call(
                http.post(format!("{base}/api/v1/subjects"))
                    .bearer_auth(admin)
                    .json(&json!({"name": format!("{} {i}", cfg.label)})),
            )
            .await?;
            let sid = subj["id"].as_i64().ok_or("subject id")?;
            let mut form = reqwest::multipart::Form::new()
                .text("noise", "mems")
                .text("seed", "0");
            for (name, bytes) in files {
                form = form.part(
                    "file",
                    reqwest::multipart::Part::bytes(bytes).file_name(name),
                );
            }
            let up = call(
                http.post(format!("{base}/api/v1/subjects/{sid}/sessions"))
                    .bearer_auth(admin)
                    .multipart(form),
            )
            .await?;
            let ids: Vec<i64> = up["sessions"]
                .as_array()
                .ok_or("sessions")?
                .iter()
                .filter_map(|s| s["id"].as_i64())
                .collect();
            train["session_ids"] = json!(ids);
            let job = call(
                http.post(format!("{base}/api/v1/subjects/{sid}/models"))
                    .bearer_auth(admin)
                    .json(&train),
            )
            .await?;
            Ok::<(i64, i64), String>((sid, job["id"].as_i64().ok_or("job id")?))
        }
    };
    let made: Vec<Result<(i64, i64), String>> = futures_util::stream::iter(0..cfg.subjects)
        .map(one)
        .buffered(cfg.concurrency.max(1))
        .collect()
        .await;
    let made: Vec<(i64, i64)> = made.into_iter().collect::<Result<_, _>>()?;
    let upload_s = t.elapsed().as_secs_f64();
    println!(
        "setup: {} subjects created, sessions uploaded and training queued in {upload_s:.1} s",
        made.len()
    );
    // Jobs run one at a time on the service; wait for the last, then check all.
    let deadline = Instant::now() + Duration::from_secs(3600);
    for (i, (_, job)) in made.iter().enumerate().rev() {
        loop {
            let j = call(
                http.get(format!("{base}/api/v1/jobs/{job}"))
                    .bearer_auth(admin),
            )
            .await?;
            match j["status"].as_str() {
                Some("done") => break,
                Some("failed") => return Err(format!("training job {job} failed: {j}")),
                _ if Instant::now() > deadline => return Err("training took over an hour".into()),
                _ => sleep(Duration::from_millis(200)).await,
            }
        }
        if i + 1 == made.len() {
            println!(
                "setup: the last training job finished at {:.1} s",
                t.elapsed().as_secs_f64()
            );
        }
    }
    let train_s = t.elapsed().as_secs_f64() - upload_s;
    let subjects: Vec<i64> = made.iter().map(|m| m.0).collect();
    let gw = call(
        http.post(format!("{base}/api/v1/tokens"))
            .bearer_auth(admin)
            .json(&json!({"role": "gateway", "subjects": subjects, "label": format!("{} gateways", cfg.label)})),
    )
    .await?;
    let op = call(
        http.post(format!("{base}/api/v1/tokens"))
            .bearer_auth(admin)
            .json(&json!({"role": "operator", "label": format!("{} operators", cfg.label)})),
    )
    .await?;
    Ok(SetupOut {
        subjects,
        gateway_token: gw["token"].as_str().ok_or("gateway token")?.to_string(),
        operator_token: op["token"].as_str().ok_or("operator token")?.to_string(),
        upload_s,
        train_s,
        total_s: t.elapsed().as_secs_f64(),
    })
}

// ---------------------------------------------------------------------------------------------
// The trial the gateways replay

/// The posture trial every gateway replays (looping, each from its own frame offset), with the
/// per-frame JSON built once for the device order the service gives. `Sync`, so the threads of a
/// load generator can share it.
pub struct Trial {
    session: CaptureSession,
    /// Frame times relative to the first frame.
    rel_t: Vec<f64>,
    /// Duration of one pass: last - first + one frame.
    dur: f64,
    /// Per frame: `"orientations":[...],"heading":h}`, in the order `opened.devices` gave; built
    /// on the first `opened`.
    suffix: OnceLock<(Vec<String>, Vec<String>)>,
}

impl Trial {
    /// Loads S16 trial `replay` (e.g. `16_12`) from `data` with MEMS noise, seed 0.
    pub fn load(data: &Path, replay: &str) -> Result<Trial, String> {
        let p = data
            .join("cmu/subject16_snu_retargeted_30fps")
            .join(format!("{replay}.bvh"));
        let s = load_session(&p, &LoadOptions::with_noise(NoisePreset::Mems, 0))
            .map_err(|e| format!("{}: {e}", p.display()))?;
        let t0 = s.frames[0].t;
        let rel_t: Vec<f64> = s.frames.iter().map(|f| f.t - t0).collect();
        let step = if rel_t.len() > 1 {
            rel_t[rel_t.len() - 1] / (rel_t.len() - 1) as f64
        } else {
            1.0 / 30.0
        };
        let dur = rel_t[rel_t.len() - 1] + step;
        Ok(Trial {
            session: s,
            rel_t,
            dur,
            suffix: OnceLock::new(),
        })
    }

    /// The same trial with no device order fixed yet.
    pub fn fresh(&self) -> Trial {
        Trial {
            session: self.session.clone(),
            rel_t: self.rel_t.clone(),
            dur: self.dur,
            suffix: OnceLock::new(),
        }
    }

    /// The trial's device names in its own order.
    pub fn device_names(&self) -> Vec<String> {
        self.session
            .devices
            .iter()
            .map(|d| d.name.clone())
            .collect()
    }

    /// Builds the per-frame JSON for this device order, or checks that it is the order already
    /// used.
    pub fn devices(&self, devices: &[String]) -> Result<(), String> {
        let same = |d: &Vec<String>| {
            if d == devices {
                Ok(())
            } else {
                Err(format!("device order differs: {d:?} vs {devices:?}"))
            }
        };
        if let Some((d, _)) = self.suffix.get() {
            return same(d);
        }
        let idx: Vec<usize> = devices
            .iter()
            .map(|n| {
                self.session
                    .devices
                    .iter()
                    .position(|d| &d.name == n)
                    .ok_or(format!("the trial has no device {n}"))
            })
            .collect::<Result<_, _>>()?;
        let mut out = Vec::with_capacity(self.session.frames.len());
        for f in &self.session.frames {
            let mut j = String::from("\"orientations\":[");
            for (k, &i) in idx.iter().enumerate() {
                let q = f.orientations[i]
                    .to_quaternion(&self.session.devices[i].euler)
                    .ok_or("an invalid orientation in the trial")?;
                let _ = write!(
                    j,
                    "{}{{\"quat\":[{},{},{},{}]}}",
                    if k > 0 { "," } else { "" },
                    q.w,
                    q.i,
                    q.j,
                    q.k
                );
            }
            j.push(']');
            if let Some(h) = f.heading {
                let _ = write!(j, ",\"heading\":{h}");
            }
            j.push('}');
            out.push(j);
        }
        // Another thread may have set it meanwhile: then its order must be this one.
        match self.suffix.set((devices.to_vec(), out)) {
            Ok(()) => Ok(()),
            Err(_) => same(&self.suffix.get().expect("set").0),
        }
    }

    pub fn nframes(&self) -> u64 {
        self.rel_t.len() as u64
    }

    /// Sample time of seq `seq` of a gateway whose samples start at frame `off`.
    pub fn t(&self, off: u64, seq: u64) -> f64 {
        let k = seq + off;
        let n = self.nframes();
        self.rel_t[(k % n) as usize] + (k / n) as f64 * self.dur
    }

    /// The message for samples `from..to`.
    pub fn message(&self, off: u64, from: u64, to: u64, batch: bool) -> String {
        let (_, sfx) = self.suffix.get().expect("devices known");
        let n = self.nframes();
        let mut m = String::with_capacity(64 + (to - from) as usize * (sfx[0].len() + 32));
        if batch {
            m.push_str("{\"type\":\"samples\",\"samples\":[");
        }
        for seq in from..to {
            if batch {
                if seq > from {
                    m.push(',');
                }
                let _ = write!(m, "{{\"t\":{},", self.t(off, seq));
            } else {
                let _ = write!(m, "{{\"type\":\"sample\",\"t\":{},", self.t(off, seq));
            }
            m.push_str(&sfx[((seq + off) % n) as usize]);
        }
        if batch {
            m.push_str("]}");
        }
        m
    }
}
