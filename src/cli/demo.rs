//! `posetrack demo`: the service on a fresh database, brought to life through its own API.
//!
//! It creates a subject, uploads the protocol-L training trials (BVH through virtual sensors,
//! `mems`), trains a model, uploads and evaluates the long walks, and then replays the walks
//! through the gateway WebSocket at real time (or `--speed` times faster), over and over, until
//! Ctrl-C. A directory of CMU originals (`16.asf`, `16_NN.amc`) works too: the locomotion trials
//! there are trained on and protocol A's test trials among them replayed. Everything goes over HTTP and WebSocket exactly as a gateway and an analyst would.

use crate::core::sensors::NoisePreset;
use crate::core::session::CaptureSession;
use crate::http::{Server, ServerConfig, default_static_dir};
use crate::protocols::{self, LoadOptions, Protocol};
use clap::Args;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Options of `posetrack demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// The data directory (the layout of `../shared/data`).
    #[arg(long, env = "POSETRACK_DATA", default_value = "../shared/data")]
    pub data: PathBuf,
    /// Replay speed: 1 is real time.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Database file (default: a fresh one in a new temporary directory).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Directory of the web pages.
    #[arg(long, env = "POSETRACK_STATIC")]
    pub static_dir: Option<PathBuf>,
    /// Stop after one pass over the replayed trials instead of looping.
    #[arg(long)]
    pub once: bool,
    /// After every N-th walk the subject falls (onto its front, within half a second) and lies
    /// still for `--lie-s`, so the dashboard shows the safety alerts; 0: never.
    #[arg(long, default_value_t = 2)]
    pub fall_every: usize,
    /// Seconds the fallen subject lies still before getting up (45: a fall, then the motionless
    /// pre-alert at 30 s and the alarm at 40 s with the default thresholds).
    #[arg(long, default_value_t = 45.0)]
    pub lie_s: f64,
    #[command(flatten)]
    pub alerts: super::serve::AlertArgs,
}

const WHERE_TO_GET_DATA: &str = "\
posetrack demo needs motion capture of one person to train on and to replay. Either
  - the project's shared data directory (../shared/data beside this repository):
      DIR/cmu/subject16_snu_retargeted_30fps/16_11.bvh ... 16_58.bvh   (CMU subject 16, retargeted)
      DIR/snu_long_walks_30fps/walk_*.bvh                              (the eight long walks)
  - or subject 16 of the CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu, free for
    research): download 16.asf and the 16_NN.amc trials into one directory; the ASF/AMC importer
    reads them, the locomotion trials 16_11 to 16_58 are trained on and protocol A's test trials
    among them replayed.
Point --data (or POSETRACK_DATA) at that directory.";

/// The demo's data: what to train on and what to replay (with ground truth, for the evaluation).
struct DemoData {
    /// The ASF skeleton when the files are CMU ASF/AMC originals.
    asf: Option<PathBuf>,
    train: Vec<PathBuf>,
    replay: Vec<PathBuf>,
}

/// The shared data layout (protocol L: S16 BVH and the long walks), else a directory of CMU
/// originals (`16.asf` with `16_NN.amc`: the locomotion trials 16_11 to 16_58 that are there,
/// protocol A's test trials held out for the replay).
fn find_data(dir: &Path) -> Result<DemoData, String> {
    let split = Protocol::L.splits(dir).remove(0);
    if split.train.iter().chain(&split.test).all(|p| p.is_file()) {
        return Ok(DemoData {
            asf: None,
            train: split.train,
            replay: split.test,
        });
    }
    for asf_dir in [dir.to_path_buf(), dir.join("cmu/subject16_original")] {
        let asf = asf_dir.join("16.asf");
        if !asf.is_file() {
            continue;
        }
        let amcs: Vec<(String, PathBuf)> = protocols::s16_locomotion()
            .into_iter()
            .map(|n| (n.clone(), asf_dir.join(format!("{n}.amc"))))
            .filter(|(_, p)| p.is_file())
            .collect();
        if amcs.is_empty() {
            continue;
        }
        let held: Vec<PathBuf> = amcs
            .iter()
            .filter(|(n, _)| protocols::PROTOCOL_A_TEST.contains(&n.as_str()))
            .map(|(_, p)| p.clone())
            .collect();
        let train: Vec<PathBuf> = amcs
            .iter()
            .map(|(_, p)| p.clone())
            .filter(|p| !held.contains(p))
            .collect();
        // With too few files to hold any out, train and replay on the same ones.
        let (train, replay) = match (train.is_empty(), held.is_empty()) {
            (false, false) => (train, held),
            (false, true) => (train.clone(), train),
            (true, _) => (held.clone(), held),
        };
        return Ok(DemoData {
            asf: Some(asf),
            train,
            replay,
        });
    }
    Err(format!(
        "no demo data in {} (e.g. {} is missing, and there is no 16.asf with 16_NN.amc files)\n\n{WHERE_TO_GET_DATA}",
        dir.display(),
        split.train[0].display()
    ))
}

struct Client {
    http: reqwest::Client,
    base: String,
    token: String,
}

impl Client {
    async fn call(&self, rb: reqwest::RequestBuilder) -> Result<Value, String> {
        let r = rb
            .bearer_auth(&self.token)
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let status = r.status();
        let v: Value = r.json().await.map_err(|e| e.to_string())?;
        if !status.is_success() {
            return Err(format!("{status}: {}", v["error"]["message"]));
        }
        Ok(v)
    }
    async fn post(&self, path: &str, body: Value) -> Result<Value, String> {
        self.call(self.http.post(format!("{}{path}", self.base)).json(&body))
            .await
    }
    async fn get(&self, path: &str) -> Result<Value, String> {
        self.call(self.http.get(format!("{}{path}", self.base)))
            .await
    }
    async fn upload(
        &self,
        subject: i64,
        asf: Option<&Path>,
        files: &[PathBuf],
    ) -> Result<Vec<i64>, String> {
        let mut form = reqwest::multipart::Form::new()
            .text("noise", "mems")
            .text("seed", "0");
        let part = if asf.is_some() { "amc" } else { "file" };
        if let Some(a) = asf {
            let bytes = std::fs::read(a).map_err(|e| format!("{}: {e}", a.display()))?;
            form = form.part(
                "asf",
                reqwest::multipart::Part::bytes(bytes).file_name("16.asf"),
            );
        }
        for f in files {
            let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            form = form.part(part, reqwest::multipart::Part::bytes(bytes).file_name(name));
        }
        let v = self
            .call(
                self.http
                    .post(format!("{}/api/v1/subjects/{subject}/sessions", self.base))
                    .multipart(form),
            )
            .await?;
        Ok(v["sessions"]
            .as_array()
            .map(|a| a.iter().filter_map(|s| s["id"].as_i64()).collect())
            .unwrap_or_default())
    }
}

/// Runs `posetrack demo`.
pub fn run(a: DemoArgs) -> Result<(), Box<dyn std::error::Error>> {
    if !(a.speed.is_finite() && a.speed > 0.0) {
        return Err("--speed must be a positive number".into());
    }
    let data = find_data(&a.data)?;
    super::serve::init_tracing();
    let db = match &a.db {
        Some(p) => p.clone(),
        None => {
            let dir = std::env::temp_dir().join(format!("posetrack-demo-{}", std::process::id()));
            std::fs::create_dir_all(&dir)?;
            dir.join("posetrack.db")
        }
    };
    if db.exists() {
        return Err(format!(
            "{} exists; the demo starts on a fresh database",
            db.display()
        )
        .into());
    }
    let cfg = ServerConfig {
        db: db.to_string_lossy().into_owned(),
        bind: a.bind.clone(),
        static_dir: a.static_dir.clone().unwrap_or_else(default_static_dir),
        metrics_token: None,
        shed_after_ms: crate::service::DEFAULT_SHED_AFTER_MS,
        retention_days: None,
        nats: None,
        safety: a.alerts.config(),
    };
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(demo(cfg, data, a))
}

/// Replays the walks through the gateway socket, every `fall_every`-th ending in a fall, over
/// and over (once with `--once`).
async fn replay_walks(ws_url: &str, sid: i64, sessions: &[CaptureSession], a: &DemoArgs) {
    let speed = a.speed;
    let mut walks = 0usize;
    loop {
        for s in sessions {
            walks += 1;
            let mut frames = s.frames.clone();
            if a.fall_every > 0 && walks.is_multiple_of(a.fall_every) {
                frames.extend(crate::client::fall_frames(s, a.lie_s));
                println!(
                    "  walking {} ({:.0} s), then falling and lying still for {:.0} s",
                    s.name,
                    s.duration() / speed,
                    a.lie_s / speed
                );
            } else {
                println!("  walking {} ({:.0} s)", s.name, s.duration() / speed);
            }
            if let Err(e) = crate::client::replay_frames(ws_url, sid, s, &frames, speed).await {
                eprintln!("replay of {}: {e}", s.name);
            }
        }
        if a.once {
            break;
        }
    }
}

/// The demo's plan: an SVG floor plan, 1000 x 700 px.
const PLAN_SVG: &[u8] = include_bytes!("demo-plan.svg");
const PLAN_PX: [f64; 2] = [1000.0, 700.0];

/// A site for the dashboard: the demo plan stretched over where the replayed walks go (their
/// optical paths with 2 m around), two floors, and a 3 m square zone where the first walk that
/// ends in a fall ends, so the dashboard shows a zone entry and a fall in it.
async fn demo_site(
    c: &Client,
    sessions: &[CaptureSession],
    fall_every: usize,
) -> Result<String, String> {
    let points: Vec<[f64; 3]> = sessions
        .iter()
        .flat_map(|s| s.frames.iter().filter_map(|f| f.position))
        .collect();
    if points.is_empty() {
        return Err("the replayed trials have no optical positions".into());
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &points {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k] - 2.0);
            hi[k] = hi[k].max(p[k] + 2.0);
        }
    }
    // Metres per pixel so that both extents fit; the plan's top-left corner at (lo.x, hi.y).
    let scale = ((hi[0] - lo[0]) / PLAN_PX[0]).max((hi[1] - lo[1]) / PLAN_PX[1]);
    let site = c
        .post(
            "/api/v1/sites",
            json!({"name": "Demo building", "scale_m": scale, "origin_px": [-lo[0] / scale, hi[1] / scale],
                   "floors": [{"name": "Ground", "base_m": -5.0, "height_m": 8.0},
                              {"name": "First", "base_m": 3.0, "height_m": 3.0}]}),
        )
        .await?;
    let id = site["id"].as_i64().ok_or("site id")?;
    c.call(
        c.http
            .put(format!("{}/api/v1/sites/{id}/plan", c.base))
            .header("content-type", "image/svg+xml")
            .body(PLAN_SVG),
    )
    .await?;
    let falls = &sessions[fall_every.saturating_sub(1) % sessions.len()];
    let m = falls
        .frames
        .iter()
        .rev()
        .find_map(|f| f.position)
        .unwrap_or(points[0]);
    c.post(
        &format!("/api/v1/sites/{id}/zones"),
        json!({"name": "Stairwell B", "floor": 0,
               "polygon": [[m[0] - 1.5, m[1] - 1.5], [m[0] + 1.5, m[1] - 1.5],
                           [m[0] + 1.5, m[1] + 1.5], [m[0] - 1.5, m[1] + 1.5]]}),
    )
    .await?;
    Ok(format!(
        "site {id} \"Demo building\": plan at {scale:.3} m per pixel, floors Ground and First, zone \"Stairwell B\""
    ))
}

async fn demo(
    cfg: ServerConfig,
    data: DemoData,
    a: DemoArgs,
) -> Result<(), Box<dyn std::error::Error>> {
    let speed = a.speed;
    let stop = crate::http::StopSignal::install()?;
    let server = Server::start(cfg.clone()).await?;
    let admin = server
        .admin_token
        .clone()
        .ok_or("fresh database has an admin token")?;
    let addr = server.addr;
    let c = Client {
        http: reqwest::Client::new(),
        base: format!("http://{addr}"),
        token: admin.clone(),
    };
    println!(
        "posetrack demo: service on http://{addr} (database {})",
        cfg.db
    );
    let subject = c
        .post(
            "/api/v1/subjects",
            json!({"name": "S16", "metadata": {"source": "CMU subject 16 (demo)"}}),
        )
        .await?;
    let sid = subject["id"].as_i64().ok_or("subject id")?;
    let kind = if data.asf.is_some() { "ASF/AMC" } else { "BVH" };
    println!(
        "uploading {} training trials ({kind}, virtual sensors, mems) ...",
        data.train.len()
    );
    let train_ids = c.upload(sid, data.asf.as_deref(), &data.train).await?;
    println!("uploading the {} trials to replay ...", data.replay.len());
    let walk_ids = c.upload(sid, data.asf.as_deref(), &data.replay).await?;
    let job = c
        .post(
            &format!("/api/v1/subjects/{sid}/models"),
            json!({"session_ids": train_ids, "seed": 0}),
        )
        .await?;
    let job_id = job["id"].as_i64().ok_or("job id")?;
    loop {
        let j = c.get(&format!("/api/v1/jobs/{job_id}")).await?;
        match j["status"].as_str() {
            Some("done") => break,
            Some("failed") => return Err(format!("training failed: {}", j["error"]).into()),
            _ => {
                print!(
                    "\rtraining: {:>3.0} % ({})   ",
                    100.0 * j["progress"].as_f64().unwrap_or(0.0),
                    j["stage"].as_str().unwrap_or("queued")
                );
                use std::io::Write;
                let _ = std::io::stdout().flush();
                tokio::time::sleep(Duration::from_millis(300)).await;
            }
        }
    }
    println!("\rtraining: done, model version 1          ");
    let ev = c
        .post(
            "/api/v1/evaluations",
            json!({"subject_id": sid, "session_ids": walk_ids, "max_points": 1000}),
        )
        .await?;
    let s = &ev["result"]["summary"];
    println!(
        "evaluation {} on the replayed trials: PDE median {:.1} % (double integration {:.1} %), manifold wins {} of {} on final error",
        ev["id"],
        s["manifold"]["median_pde_percent"]
            .as_f64()
            .unwrap_or(f64::NAN),
        s["double_integration"]["median_pde_percent"]
            .as_f64()
            .unwrap_or(f64::NAN),
        s["manifold_wins_final_error"],
        s["trials"]
    );
    let operator = c
        .post(
            "/api/v1/tokens",
            json!({"role": "operator", "label": "demo operator"}),
        )
        .await?;
    let gateway = c
        .post(
            "/api/v1/tokens",
            json!({"role": "gateway", "subjects": [sid], "label": "demo gateway"}),
        )
        .await?;
    let operator = operator["token"].as_str().unwrap_or_default().to_string();
    let gateway = gateway["token"].as_str().unwrap_or_default().to_string();
    println!();
    println!("Dashboard:       http://{addr}/#/live");
    println!("Evaluation:      http://{addr}/#/evaluations/{}", ev["id"]);
    println!("Operator token:  {operator}");
    println!("Admin token:     {admin}");
    println!("Replaying them through the gateway socket at {speed}x; Ctrl-C stops.");
    let mut opts = LoadOptions::with_noise(NoisePreset::Mems, 0);
    opts.asf = data.asf.clone();
    let sessions: Vec<CaptureSession> = data
        .replay
        .iter()
        .map(|p| protocols::load_session(p, &opts))
        .collect::<Result<_, _>>()?;
    match demo_site(&c, &sessions, a.fall_every).await {
        Ok(line) => println!("{line}"),
        Err(e) => eprintln!("the demo site was not created: {e}"),
    }
    let ws_url = format!("ws://{addr}/api/v1/ws/gateway?token={gateway}");
    let replay = replay_walks(&ws_url, sid, &sessions, &a);
    tokio::select! {
        _ = replay => {},
        _ = stop.wait() => {},
    }
    println!("stopping");
    server.shutdown().await;
    Ok(())
}
