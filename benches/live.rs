//! The live path at scale, as a bench binary (not a timed test): N gateways streaming posture
//! samples at a fixed rate to `posetrack serve`, side by side with a bare WebSocket peer that
//! speaks the same protocol and parses the same JSON (issue 9, target 1). Figures in
//! BENCHMARKS.md ("Live path at 1000 gateways").
//!
//! ```sh
//! # cargo bench builds target/release/posetrack too; the bench also runs
//! # `cargo build --release --bin posetrack` itself if that binary is missing or older than src/.
//! cargo bench --bench live -- --gateways 50 --rate-hz 100 --duration-s 10 --rounds 1   # a quick look
//! cargo bench --bench live -- --gateways 1000 --rate-hz 100 --batch 1 --duration-s 60 --rounds 3 \
//!     [--target both|posetrack|peer] [--threads 2] [--warmup-s 5] [--window-s 1] [--out FILE]
//! ```
//!
//! Options (defaults in brackets):
//! - `--gateways N` [1000]: gateway sockets, one subject (and stream) each.
//! - `--rate-hz R` [100]: samples per second per gateway.
//! - `--batch B` [1]: samples per message: `sample` messages for 1, `samples` batches above
//!   (a message every B/R seconds).
//! - `--duration-s S` [60]: how long the gateways send, from the common start.
//! - `--warmup-s W` [5]: the first W seconds are not measured (the figures cover W..S).
//! - `--rounds K` [3]: rounds; each round runs the peer first, then posetrack (`--target both`).
//! - `--target both|posetrack|peer` [both].
//! - `--threads T` [2]: load generator threads, each a current-thread tokio runtime driving N/T
//!   gateways (gateway g on thread g mod T).
//! - `--window-s X` [1]: at most X seconds of samples (R*X, at least B) in flight per gateway; a
//!   message due while the window is full is not sent, its samples are counted as `held` (the
//!   schedule goes on: held samples are never sent later, and never silently left out of the
//!   figures).
//! - `--drain-s D` [30]: after the end every gateway sends `close` and waits at most D seconds
//!   (from the end) for `closed`.
//! - `--out FILE` [target/live/live-<unix time>.json]: every figure as JSON.
//! - `--replicas K` [1], `--pg URL`, `--nats URL` (issue 12): posetrack as K replicas sharing one
//!   PostgreSQL and one NATS. `--pg` is a server URL without a database
//!   (`postgres://postgres@127.0.0.1:5432`): each round creates a fresh database on it (dropped
//!   after, unless `--keep-db`). More than one replica needs both. Gateway g connects to replica
//!   g mod K (what a load balancer's round robin does); the setup goes through replica 0. The
//!   server CPU is the replicas' sum, and PostgreSQL's and NATS's own CPU (every process named
//!   `postgres` or `nats-server`) is reported beside it as "backing CPU".
//! - `--train 16_11,16_13`, `--replay 16_12` (S16 trials of
//!   `$POSETRACK_DATA/cmu/subject16_snu_retargeted_30fps`, default `../shared/data`; `--data DIR`
//!   overrides), `--clusters K`, `--restarts R` (training parameters, default the service's),
//!   `--setup-concurrency C` [8], `--keep-db` (keep the round's database directory).
//!
//! Environment: `POSETRACK_BIN` (the server binary; default `target/release/posetrack` beside this
//! bench's binary), `POSETRACK_DATA`, `TMPDIR` (where each round's fresh database goes). The bench
//! raises its open-files limit to the hard limit (children inherit it); with a low hard limit,
//! `ulimit -n 8192` first.
//!
//! **The targets.** *posetrack*: every round starts the release server as a child process on a
//! fresh database and a free port of 127.0.0.1, creates N subjects with a trained model each
//! through the API (as the soak bench does: two S16 trials uploaded as BVH with MEMS noise,
//! default training), then streams. *peer*: the bench binary re-executes itself as a child
//! process (`--serve-peer --bind 127.0.0.1:PORT --devices a,b,...`): a tokio multi-thread runtime
//! (worker threads = available cores, as the server has), `tokio_tungstenite::accept_async` with
//! TCP_NODELAY on every accepted socket; per connection it answers `open` with `opened` (next_seq
//! 0, durable_seq -1, the devices it was given), passes every later text frame through
//! `posetrack::service::messages::parse_gateway` (the service's own parser) and answers each
//! `sample`/`samples` with `estimate`/`estimates` built from `EstimateMsg` and serialised with
//! `to_text` (position zero, cluster 0, `durable_seq` = the last seq), and `close` with `closed`
//! and a close frame. So the peer pays the socket layer and the same parse and serialisation, and
//! nothing else. Both are separate processes, so their CPU is read the same way.
//!
//! **The load generator.** Every gateway connects (TCP_NODELAY), sends `open` (initial_position
//! [0,0,1], heading 0) and waits for `opened`; once all have (at most 90 s), the schedule starts
//! at t0: gateway g sends message m at t0 + period * (g/N + m), open loop, pre-built strings (the
//! per-frame JSON of the trial built once; no serde on the send path). The client sockets have
//! TCP_NODELAY and a 16 KiB tungstenite read buffer instead of 128 KiB (`client_config`: every read
//! zero-fills that buffer). Every reply answers exactly one sent message, in order: each gateway keeps a FIFO of (send instant, samples); an
//! `estimate`/`estimates` reply pops one entry and its latency is now - send instant; a `shed`
//! reply (`{"type":"shed","samples":n,"reason":...,"retry_after_ms":m}`: the service refused the
//! message under overload; its samples got no seq) pops one entry and counts its samples as shed
//! (not resent); `error` replies pop one and count as errors. Estimate replies are read with a
//! scan for `"seq":` and `"durable_seq":` (other replies with serde_json); the answered seqs of
//! each stream must be 0, 1, 2, ... in order, and the newest `durable_seq` is kept.
//!
//! **What is measured** (between t0 + warm-up and t0 + duration, "the window"): offered/s
//! (samples scheduled in the window, sent or held), answered/s and shed/s (samples whose reply
//! arrived in the window), held (samples scheduled in the window and not sent), latency from send
//! to reply (p50/p95/p99/max, one value per reply message, of the replies arriving in the window;
//! 1 % buckets), how late the generator sent (against the schedule), the CPU of the server or
//! peer process (/proc/PID/stat utime + stime over the window) in % of one core and in µs per
//! answered sample, the generator's own CPU (/proc/self/stat), and the machine's idle share
//! (/proc/stat, all cores). At the end every gateway sends `close` and waits for `closed`
//! (replies arriving after the window count as `late`). For posetrack the bench then scrapes
//! `/metrics` (the `posetrack_gateway_shed*` and `posetrack_samples*` lines, if any), stops the
//! server with SIGTERM and opens the SQLite file read-only: for every stream the stored seqs must
//! be exactly 0..n-1 once each, n = the estimates its gateway was answered (missing, duplicated,
//! extra are counted), and the database size (main file + `-wal`) per stored estimate is reported
//! as MB per million estimates (whole file, growth since the setup, and the estimates table with
//! its indexes from `dbstat` where available).
//!
//! **Output**: a Markdown table on stdout, one line per round and target (posetrack's lines carry
//! answered(posetrack) / answered(peer) and p99(posetrack) / p99(peer) of the same round), a
//! durability table, and the same as JSON in `--out`. Everything is bounded: a target's run ends
//! at most `--duration-s` + `--drain-s` after its start (plus the setup, the opens and the
//! verification); only 127.0.0.1 is used.

mod support;

use futures_util::{SinkExt, StreamExt};
use posetrack::service::messages::{
    EstimateMsg, GatewayIn, GatewayOut, Incoming, SampleItem, parse_gateway, to_text,
};
use serde_json::{Value, json};
use std::cell::RefCell;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use support::{
    Hist, ServerProc, SetupParams, Trial, clk_tck, free_port, loadavg1, machine_cpu, proc_stats,
    raise_nofile, server_binary, setup, start_process, start_server_with, stop_server,
    ticks_between, ticks_of_named, unix_now,
};
use tokio::sync::watch;
use tokio::time::sleep;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

// ---------------------------------------------------------------------------------------------
// Configuration

#[derive(Clone, Copy, Debug, PartialEq)]
enum Target {
    Peer,
    Posetrack,
}

impl Target {
    fn name(self) -> &'static str {
        match self {
            Target::Peer => "peer",
            Target::Posetrack => "posetrack",
        }
    }
}

#[derive(Clone, Debug)]
struct Config {
    gateways: usize,
    rate_hz: f64,
    batch: usize,
    duration_s: f64,
    warmup_s: f64,
    rounds: usize,
    targets: Vec<Target>,
    threads: usize,
    window_s: f64,
    drain_s: f64,
    train: Vec<String>,
    replay: String,
    clusters: Option<usize>,
    restarts: Option<usize>,
    setup_concurrency: usize,
    data: PathBuf,
    out: Option<PathBuf>,
    keep_db: bool,
    replicas: usize,
    pg: Option<String>,
    nats: Option<String>,
}

const USAGE: &str = "usage: cargo bench --bench live -- [--gateways N] [--rate-hz R] [--batch B] \
    [--duration-s S] [--warmup-s W] [--rounds K] [--target both|posetrack|peer] [--threads T] \
    [--window-s X] [--drain-s D] [--train 16_11,16_13] [--replay 16_12] [--clusters K] \
    [--restarts R] [--setup-concurrency C] [--data DIR] [--out FILE] [--keep-db] \
    [--replicas K --pg postgres://HOST:PORT --nats nats://HOST:PORT]";

fn num<T: std::str::FromStr>(name: &str, s: String) -> Result<T, String> {
    s.parse().map_err(|_| format!("{name}: bad value {s:?}"))
}

fn parse_args(args: Vec<String>) -> Result<Config, String> {
    let mut c = Config {
        gateways: 1000,
        rate_hz: 100.0,
        batch: 1,
        duration_s: 60.0,
        warmup_s: 5.0,
        rounds: 3,
        targets: vec![Target::Peer, Target::Posetrack],
        threads: 2,
        window_s: 1.0,
        drain_s: 30.0,
        train: vec!["16_11".into(), "16_13".into()],
        replay: "16_12".into(),
        clusters: None,
        restarts: None,
        setup_concurrency: 8,
        data: std::env::var_os("POSETRACK_DATA")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data")),
        out: None,
        keep_db: false,
        replicas: 1,
        pg: None,
        nats: None,
    };
    let mut args = args.into_iter();
    while let Some(a) = args.next() {
        let mut val = |name: &str| args.next().ok_or(format!("{name} needs a value"));
        match a.as_str() {
            "--bench" => {} // cargo passes it to harness = false benches
            "--gateways" => c.gateways = num(&a, val(&a)?)?,
            "--rate-hz" => c.rate_hz = num(&a, val(&a)?)?,
            "--batch" => c.batch = num(&a, val(&a)?)?,
            "--duration-s" => c.duration_s = num(&a, val(&a)?)?,
            "--warmup-s" => c.warmup_s = num(&a, val(&a)?)?,
            "--rounds" => c.rounds = num(&a, val(&a)?)?,
            "--target" => {
                c.targets = match val(&a)?.as_str() {
                    "both" => vec![Target::Peer, Target::Posetrack],
                    "posetrack" => vec![Target::Posetrack],
                    "peer" => vec![Target::Peer],
                    o => return Err(format!("--target: both, posetrack or peer, not {o:?}")),
                }
            }
            "--threads" => c.threads = num(&a, val(&a)?)?,
            "--window-s" => c.window_s = num(&a, val(&a)?)?,
            "--drain-s" => c.drain_s = num(&a, val(&a)?)?,
            "--train" => c.train = val(&a)?.split(',').map(str::to_string).collect(),
            "--replay" => c.replay = val(&a)?,
            "--clusters" => c.clusters = Some(num(&a, val(&a)?)?),
            "--restarts" => c.restarts = Some(num(&a, val(&a)?)?),
            "--setup-concurrency" => c.setup_concurrency = num(&a, val(&a)?)?,
            "--data" => c.data = PathBuf::from(val(&a)?),
            "--out" => c.out = Some(PathBuf::from(val(&a)?)),
            "--keep-db" => c.keep_db = true,
            "--replicas" => c.replicas = num(&a, val(&a)?)?,
            "--pg" => c.pg = Some(val(&a)?.trim_end_matches('/').to_string()),
            "--nats" => c.nats = Some(val(&a)?),
            "-h" | "--help" => return Err(USAGE.into()),
            other if other.starts_with("--") => return Err(format!("unknown option {other}")),
            _ => {} // a filter cargo may pass
        }
    }
    let positive = |v: f64| v > 0.0; // false for NaN too
    if c.gateways == 0
        || c.batch == 0
        || c.rounds == 0
        || c.threads == 0
        || !positive(c.rate_hz)
        || !positive(c.duration_s)
        || !positive(c.window_s)
        || c.drain_s.is_nan()
        || c.drain_s < 0.0
    {
        return Err(
            "--gateways, --batch, --rounds, --threads, --rate-hz, --duration-s and --window-s \
             must be positive"
                .into(),
        );
    }
    if c.replicas == 0 {
        return Err("--replicas must be positive".into());
    }
    if c.replicas > 1 && (c.pg.is_none() || c.nats.is_none()) {
        return Err("--replicas above 1 needs --pg and --nats (replicas share both)".into());
    }
    if !(0.0..c.duration_s).contains(&c.warmup_s) {
        return Err("--warmup-s must lie in [0, --duration-s)".into());
    }
    Ok(c)
}

// ---------------------------------------------------------------------------------------------
// The peer: a bare tokio-tungstenite server speaking the gateway protocol

fn serve_peer(args: Vec<String>) -> Result<(), String> {
    let mut bind = "127.0.0.1:0".to_string();
    let mut devices: Vec<String> = Vec::new();
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--bind" => bind = it.next().ok_or("--bind needs a value")?,
            "--devices" => {
                devices = it
                    .next()
                    .ok_or("--devices needs a value")?
                    .split(',')
                    .filter(|s| !s.is_empty())
                    .map(str::to_string)
                    .collect()
            }
            _ => {}
        }
    }
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(cores)
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(async move {
        let l = tokio::net::TcpListener::bind(&bind)
            .await
            .map_err(|e| format!("{bind}: {e}"))?;
        let addr = l.local_addr().map_err(|e| e.to_string())?;
        {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "peer listening on http://{addr}");
            let _ = out.flush();
        }
        let devices = Arc::new(devices);
        let salt = unix_now() ^ (u64::from(std::process::id()) << 20);
        let mut n: u64 = 0;
        loop {
            let (sock, _) = match l.accept().await {
                Ok(s) => s,
                Err(e) => {
                    eprintln!("peer: accept: {e}");
                    sleep(Duration::from_millis(10)).await;
                    continue;
                }
            };
            let _ = sock.set_nodelay(true);
            n += 1;
            let id = format!(
                "peer-{:012x}-{n}",
                salt.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 16
            );
            tokio::spawn(peer_conn(sock, devices.clone(), id));
        }
    })
}

fn peer_estimate(seq: i64, t: f64) -> EstimateMsg {
    EstimateMsg {
        seq,
        t,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        heading: 0.0,
        cluster: Some(0),
        gap: false,
        sigma_m: 0.0,
        cov: [0.0; 3],
        novelty: 0.0,
        novel: false,
    }
}

async fn peer_conn(sock: tokio::net::TcpStream, devices: Arc<Vec<String>>, stream_id: String) {
    let Ok(mut ws) = tokio_tungstenite::accept_async(sock).await else {
        return;
    };
    let mut opened = false;
    let mut closing = false;
    let mut seq: i64 = 0;
    let protocol = |why: &str| CloseFrame {
        code: CloseCode::from(4400),
        reason: why.to_string().into(),
    };
    while let Some(m) = ws.next().await {
        let text = match m {
            Ok(Message::Text(t)) => t,
            Ok(Message::Close(_)) | Err(_) => break,
            Ok(_) => continue,
        };
        if closing {
            continue;
        }
        let reply = match (opened, parse_gateway(text.as_str())) {
            (false, Incoming::Msg(GatewayIn::Open { subject_id, .. })) => {
                opened = true;
                to_text(&GatewayOut::Opened {
                    stream_id: stream_id.clone(),
                    subject_id,
                    model_version: 1,
                    resumed: false,
                    next_seq: 0,
                    durable_seq: -1,
                    devices: devices.to_vec(),
                    last: None,
                })
            }
            (false, _) => {
                let _ = ws
                    .close(Some(protocol("the first message must be open")))
                    .await;
                closing = true;
                continue;
            }
            (true, Incoming::Msg(GatewayIn::Sample(s))) => {
                let estimate = peer_estimate(seq, s.t);
                seq += 1;
                to_text(&GatewayOut::Estimate {
                    estimate,
                    durable_seq: seq - 1,
                })
            }
            (true, Incoming::Msg(GatewayIn::Samples { samples })) => {
                let mut estimates = Vec::with_capacity(samples.len());
                for it in samples {
                    if let SampleItem::Ok(s) = it {
                        estimates.push(peer_estimate(seq, s.t));
                        seq += 1;
                    }
                }
                to_text(&GatewayOut::Estimates {
                    estimates,
                    durable_seq: seq - 1,
                })
            }
            (true, Incoming::Msg(GatewayIn::Close {})) => {
                let closed = to_text(&GatewayOut::Closed {
                    stream_id: stream_id.clone(),
                    estimates: seq,
                });
                let _ = ws.send(Message::Text(closed.into())).await;
                let _ = ws
                    .close(Some(CloseFrame {
                        code: CloseCode::Normal,
                        reason: "".into(),
                    }))
                    .await;
                closing = true;
                continue;
            }
            (true, Incoming::Msg(_)) => {
                let _ = ws.close(Some(protocol("open or resume twice"))).await;
                closing = true;
                continue;
            }
            (true, Incoming::Bad(e)) => to_text(&GatewayOut::Error(e)),
            (true, Incoming::Unknown(why)) => {
                let _ = ws.close(Some(protocol(&why))).await;
                closing = true;
                continue;
            }
        };
        if ws.send(Message::Text(reply.into())).await.is_err() {
            break;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The load generator: T threads, each a current-thread runtime with N/T gateways

/// What every generator thread shares (read-only but for `opened`).
struct Common {
    cfg: Config,
    trial: Trial,
    /// One per replica (the peer: one); gateway g uses `ws_urls[g % len]`.
    ws_urls: Vec<String>,
    token: Option<String>,
    subjects: Vec<i64>,
    /// Gateways whose open is over (opened or failed).
    opened: AtomicUsize,
    /// Gateways that got `opened`.
    opened_ok: AtomicUsize,
    /// The common start t0, set once every gateway has opened.
    start: watch::Receiver<Option<Instant>>,
}

impl Common {
    fn period(&self) -> Duration {
        Duration::from_secs_f64(self.cfg.batch as f64 / self.cfg.rate_hz)
    }
    fn window_samples(&self) -> u64 {
        ((self.cfg.rate_hz * self.cfg.window_s).round() as u64).max(self.cfg.batch as u64)
    }
}

/// Per thread: the latency of replies in the window, and how late the generator sent.
struct Stats {
    lat: RefCell<Hist>,
    send_lag: RefCell<Hist>,
}

/// One gateway's figures.
#[derive(Default)]
struct Gw {
    g: usize,
    stream_id: String,
    open_error: Option<String>,
    /// (send instant, samples) of every unanswered message, oldest first.
    inflight: VecDeque<(Instant, u32)>,
    inflight_samples: u64,
    next_msg: u64,
    msgs_sent: u64,
    samples_sent: u64,
    /// Estimates received (the stream's n for the durability check), whenever they came.
    answered: u64,
    shed: u64,
    errors: u64,
    held: u64,
    /// In the window.
    w_offered: u64,
    w_held: u64,
    w_answered: u64,
    w_shed: u64,
    w_errors: u64,
    /// Estimates (and shed samples) whose reply came after the window.
    late: u64,
    late_shed: u64,
    /// Replies whose sample count differs from the message's.
    count_mismatch: u64,
    /// Replies with nothing in flight, or of an unexpected type.
    unexpected: u64,
    /// Seqs not 0, 1, 2, ... in order.
    out_of_order: u64,
    next_seq: i64,
    newest_durable: i64,
    closed: Option<i64>,
    end: String,
    disconnect: Option<String>,
    unanswered_at_end: u64,
    first_error: Option<String>,
    shed_reasons: BTreeMap<String, u64>,
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// The generator's socket settings: tungstenite's defaults but a 16 KiB read buffer. Every
/// read zero-fills the buffer's free capacity up to `read_buffer_size` (128 KiB by default), and
/// with one small reply per read that memset was the generator's top symbol in `perf` (about 8 %
/// of the process). Only the generator's side: the peer (and the service) keep the defaults.
fn client_config() -> tokio_tungstenite::tungstenite::protocol::WebSocketConfig {
    tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default().read_buffer_size(16 * 1024)
}

async fn connect(c: &Common, g: usize) -> Result<Ws, String> {
    let mut req = c.ws_urls[g % c.ws_urls.len()]
        .as_str()
        .into_client_request()
        .map_err(|e| e.to_string())?;
    if let Some(t) = &c.token {
        req.headers_mut().insert(
            "Authorization",
            format!("Bearer {t}").parse().map_err(|_| "header")?,
        );
    }
    match tokio::time::timeout(
        Duration::from_secs(10),
        tokio_tungstenite::connect_async_with_config(req, Some(client_config()), true),
    )
    .await
    {
        Ok(Ok((ws, _))) => Ok(ws),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("connect timed out".into()),
    }
}

/// Connects, sends `open`, waits for `opened` (30 s). Err(retry?, why).
async fn open(c: &Common, st: &mut Gw, subject: i64) -> Result<Ws, (bool, String)> {
    let mut ws = connect(c, st.g).await.map_err(|e| (true, e))?;
    let msg = format!(
        r#"{{"type":"open","subject_id":{subject},"initial_position":[0.0,0.0,1.0],"initial_heading":0.0}}"#
    );
    ws.send(Message::Text(msg.into()))
        .await
        .map_err(|e| (true, e.to_string()))?;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let m = tokio::time::timeout_at(deadline.into(), ws.next())
            .await
            .map_err(|_| (true, "no opened within 30 s".to_string()))?;
        match m {
            Some(Ok(Message::Text(t))) => {
                let v: Value =
                    serde_json::from_str(t.as_str()).map_err(|e| (false, format!("{e}: {t}")))?;
                if v["type"] != "opened" {
                    return Err((false, format!("expected opened, got {t}")));
                }
                if v["next_seq"].as_i64() != Some(0) {
                    return Err((
                        false,
                        format!("a new stream with next_seq {}", v["next_seq"]),
                    ));
                }
                let devices: Vec<String> = v["devices"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .filter_map(|d| d.as_str().map(str::to_string))
                            .collect()
                    })
                    .unwrap_or_default();
                c.trial.devices(&devices).map_err(|e| (false, e))?;
                st.stream_id = v["stream_id"].as_str().unwrap_or_default().to_string();
                st.newest_durable = v["durable_seq"].as_i64().unwrap_or(-1);
                return Ok(ws);
            }
            Some(Ok(Message::Close(f))) => {
                let code = f.as_ref().map(|f| u16::from(f.code)).unwrap_or(1005);
                return Err((
                    matches!(code, 1001 | 1011 | 1012 | 1013),
                    format!("closed {code} on open"),
                ));
            }
            Some(Ok(_)) => continue,
            Some(Err(e)) => return Err((true, e.to_string())),
            None => return Err((true, "eof before opened".into())),
        }
    }
}

/// The integer after `key` at byte `at` (no allocation).
fn int_at(s: &[u8], mut i: usize) -> Option<i64> {
    while i < s.len() && s[i] == b' ' {
        i += 1;
    }
    let neg = i < s.len() && s[i] == b'-';
    if neg {
        i += 1;
    }
    let start = i;
    let mut v: i64 = 0;
    while i < s.len() && s[i].is_ascii_digit() {
        v = v.checked_mul(10)?.checked_add(i64::from(s[i] - b'0'))?;
        i += 1;
    }
    if i == start {
        return None;
    }
    Some(if neg { -v } else { v })
}

/// Seqs and durable_seq of an estimate(s) reply, by a scan (`"seq":` never matches
/// `"durable_seq":`, whose key has `_` before `seq`).
fn scan_estimates(text: &str, seqs: &mut Vec<i64>) -> Option<i64> {
    seqs.clear();
    let b = text.as_bytes();
    for (i, _) in text.match_indices("\"seq\":") {
        if let Some(v) = int_at(b, i + 6) {
            seqs.push(v);
        }
    }
    let d = text.rfind("\"durable_seq\":")?;
    int_at(b, d + 14)
}

/// Handles one reply: pops the message it answers.
fn on_reply(sx: &Stats, st: &mut Gw, text: &str, w: (Instant, Instant), seqs: &mut Vec<i64>) {
    let now = Instant::now();
    let in_window = now >= w.0 && now < w.1;
    let after = now >= w.1;
    const EST1: &str = r#"{"type":"estimate","#;
    const ESTN: &str = r#"{"type":"estimates","#;
    let durable;
    let kind: String;
    if text.starts_with(EST1) || text.starts_with(ESTN) {
        durable = scan_estimates(text, seqs);
        kind = "estimate".into();
    } else {
        let v: Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => {
                st.unexpected += 1;
                st.first_error
                    .get_or_insert(format!("unparsable reply: {e}"));
                return;
            }
        };
        kind = v["type"].as_str().unwrap_or("").to_string();
        match kind.as_str() {
            "estimate" | "estimates" => {
                seqs.clear();
                if let Some(s) = v["seq"].as_i64() {
                    seqs.push(s);
                }
                if let Some(a) = v["estimates"].as_array() {
                    seqs.extend(a.iter().filter_map(|e| e["seq"].as_i64()));
                }
                durable = v["durable_seq"].as_i64();
            }
            "shed" => {
                let Some((_, n)) = st.inflight.pop_front() else {
                    st.unexpected += 1;
                    return;
                };
                st.inflight_samples -= u64::from(n);
                let k = v["samples"].as_u64().unwrap_or(u64::from(n));
                if k != u64::from(n) {
                    st.count_mismatch += 1;
                }
                st.shed += k;
                if in_window {
                    st.w_shed += k;
                } else if after {
                    st.late_shed += k;
                }
                *st.shed_reasons
                    .entry(v["reason"].as_str().unwrap_or("").to_string())
                    .or_default() += 1;
                return;
            }
            "error" => {
                if let Some((_, n)) = st.inflight.pop_front() {
                    st.inflight_samples -= u64::from(n);
                }
                st.errors += 1;
                if in_window {
                    st.w_errors += 1;
                }
                st.first_error
                    .get_or_insert(text.chars().take(300).collect());
                return;
            }
            "closed" => {
                st.closed = v["estimates"].as_i64();
                return;
            }
            _ => {
                st.unexpected += 1;
                st.first_error
                    .get_or_insert(text.chars().take(300).collect());
                return;
            }
        }
    }
    debug_assert!(kind.starts_with("estimate"));
    let Some((sent, n)) = st.inflight.pop_front() else {
        st.unexpected += 1;
        return;
    };
    st.inflight_samples -= u64::from(n);
    let k = seqs.len() as u64;
    if k != u64::from(n) {
        st.count_mismatch += 1;
    }
    for &s in seqs.iter() {
        if s != st.next_seq {
            st.out_of_order += 1;
        }
        st.next_seq = s + 1;
    }
    st.answered += k;
    if let Some(d) = durable {
        st.newest_durable = st.newest_durable.max(d);
    }
    if in_window {
        st.w_answered += k;
        sx.lat.borrow_mut().record(now - sent);
    } else if after {
        st.late += k;
    }
}

fn disconnect_label(m: Option<Result<Message, tokio_tungstenite::tungstenite::Error>>) -> String {
    match m {
        Some(Ok(Message::Close(f))) => {
            format!("close {}", f.map(|f| u16::from(f.code)).unwrap_or(1005))
        }
        Some(Err(tokio_tungstenite::tungstenite::Error::Io(e))) => format!("io {:?}", e.kind()),
        Some(Err(e)) => format!("error {e}"),
        None => "eof".into(),
        Some(Ok(_)) => "other".into(),
    }
}

/// Sends every message due by now (window permitting); false when the socket failed.
async fn send_due(
    c: &Common,
    sx: &Stats,
    st: &mut Gw,
    ws: &mut Ws,
    start: Instant,
    w: (Instant, Instant),
) -> bool {
    let now = Instant::now();
    if now < start {
        return true;
    }
    let period = c.period().as_secs_f64();
    let b = c.cfg.batch as u64;
    // Messages scheduled before the end: start + m * period < w.1.
    let last = if w.1 > start {
        ((w.1 - start).as_secs_f64() / period).ceil() as u64
    } else {
        0
    };
    let due = (((now - start).as_secs_f64() / period) as u64 + 1).min(last);
    let window = c.window_samples();
    let mut any = false;
    while st.next_msg < due {
        let m = st.next_msg;
        st.next_msg += 1;
        let sched = start + Duration::from_secs_f64(m as f64 * period);
        let in_window = sched >= w.0 && sched < w.1;
        if in_window {
            st.w_offered += b;
        }
        if st.inflight_samples + b > window {
            st.held += b;
            if in_window {
                st.w_held += b;
            }
            continue;
        }
        let off = (st.g as u64 * 7) % c.trial.nframes();
        let msg = c.trial.message(off, m * b, (m + 1) * b, b > 1);
        if ws.feed(Message::Text(msg.into())).await.is_err() {
            return false;
        }
        st.inflight.push_back((now, b as u32));
        st.inflight_samples += b;
        st.msgs_sent += 1;
        st.samples_sent += b;
        if in_window {
            sx.send_lag
                .borrow_mut()
                .record(now.saturating_duration_since(sched));
        }
        any = true;
    }
    !(any && ws.flush().await.is_err())
}

async fn gateway(c: Arc<Common>, sx: Rc<Stats>, g: usize) -> Gw {
    let mut st = Gw {
        g,
        newest_durable: -1,
        ..Gw::default()
    };
    let subject = c.subjects[g];
    let open_by = Instant::now() + Duration::from_secs(60);
    let mut ws = loop {
        match open(&c, &mut st, subject).await {
            Ok(ws) => {
                c.opened_ok.fetch_add(1, Ordering::SeqCst);
                break Some(ws);
            }
            Err((true, _)) if Instant::now() < open_by => {
                sleep(Duration::from_millis(200 + (g % 50) as u64 * 4)).await;
            }
            Err((_, e)) => {
                st.open_error = Some(e);
                break None;
            }
        }
    };
    c.opened.fetch_add(1, Ordering::SeqCst);
    let mut start_rx = c.start.clone();
    let t0 = match start_rx.wait_for(|s| s.is_some()).await {
        Ok(t) => t.expect("set"),
        Err(_) => {
            st.end = "no start".into();
            return st;
        }
    };
    let Some(ws) = ws.as_mut() else {
        st.end = "not opened".into();
        return st;
    };
    let period = c.period();
    let n = c.cfg.gateways as f64;
    let start = t0 + period.mul_f64(g as f64 / n);
    let w = (
        t0 + Duration::from_secs_f64(c.cfg.warmup_s),
        t0 + Duration::from_secs_f64(c.cfg.duration_s),
    );
    let deadline = w.1 + Duration::from_secs_f64(c.cfg.drain_s);
    let mut seqs = Vec::with_capacity(c.cfg.batch);
    let mut tick = tokio::time::interval_at(start.into(), period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = tick.tick() => {
                if !send_due(&c, &sx, &mut st, ws, start, w).await {
                    st.disconnect = Some("send failed".into());
                    break;
                }
                if Instant::now() >= w.1 {
                    break;
                }
            }
            m = ws.next() => match m {
                Some(Ok(Message::Text(t))) => on_reply(&sx, &mut st, t.as_str(), w, &mut seqs),
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => {
                    st.disconnect = Some(disconnect_label(m));
                    break;
                }
                Some(Ok(_)) => {}
            }
        }
    }
    if st.disconnect.is_none() {
        // Close; what is in flight is answered before `closed`.
        let sent = ws
            .send(Message::Text(r#"{"type":"close"}"#.into()))
            .await
            .is_ok();
        st.end = loop {
            if !sent {
                break "close not sent".into();
            }
            match tokio::time::timeout_at(deadline.into(), ws.next()).await {
                Ok(Some(Ok(Message::Text(t)))) => on_reply(&sx, &mut st, t.as_str(), w, &mut seqs),
                Ok(Some(Ok(Message::Close(f)))) => {
                    let code = f.map(|f| u16::from(f.code)).unwrap_or(1005);
                    break if st.closed.is_some() {
                        format!("closed, close {code}")
                    } else {
                        format!("close {code} without closed")
                    };
                }
                Ok(Some(Ok(_))) => {}
                Ok(m @ (Some(Err(_)) | None)) => {
                    break format!(
                        "{} ({})",
                        disconnect_label(m),
                        if st.closed.is_some() {
                            "after closed"
                        } else {
                            "before closed"
                        }
                    );
                }
                Err(_) => {
                    break if st.closed.is_some() {
                        "closed, no close frame by the deadline".into()
                    } else {
                        "no closed by the deadline".into()
                    };
                }
            }
        };
    } else {
        st.end = "disconnected".into();
    }
    st.unanswered_at_end = st.inflight_samples;
    st
}

struct ThreadOut {
    gws: Vec<Gw>,
    lat: Hist,
    send_lag: Hist,
}

fn generator_thread(c: Arc<Common>, k: usize) -> ThreadOut {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let local = tokio::task::LocalSet::new();
    local.block_on(&rt, async move {
        let sx = Rc::new(Stats {
            lat: RefCell::new(Hist::new()),
            send_lag: RefCell::new(Hist::new()),
        });
        let hs: Vec<_> = (k..c.cfg.gateways)
            .step_by(c.cfg.threads)
            .map(|g| tokio::task::spawn_local(gateway(c.clone(), sx.clone(), g)))
            .collect();
        let mut gws = Vec::with_capacity(hs.len());
        for h in hs {
            if let Ok(g) = h.await {
                gws.push(g);
            }
        }
        ThreadOut {
            gws,
            lat: sx.lat.borrow().clone(),
            send_lag: sx.send_lag.borrow().clone(),
        }
    })
}

// ---------------------------------------------------------------------------------------------
// Durability: the only SQL that knows the estimates table's schema

/// Where a round's database lives: a SQLite file in a fresh directory, or a fresh database on
/// a PostgreSQL server (`--pg`).
enum DbTarget {
    Sqlite { dir: PathBuf, file: PathBuf },
    Pg { server: String, name: String },
}

impl DbTarget {
    /// The `--db` argument of the replicas.
    fn arg(&self) -> std::ffi::OsString {
        match self {
            DbTarget::Sqlite { file, .. } => file.clone().into_os_string(),
            DbTarget::Pg { server, name } => format!("{server}/{name}").into(),
        }
    }

    async fn create(cfg: &Config, stamp: u64, tag: &str) -> Result<DbTarget, String> {
        match &cfg.pg {
            None => {
                let dir = std::env::temp_dir().join(format!(
                    "posetrack-live-{}-{stamp}-{tag}",
                    std::process::id()
                ));
                let _ = std::fs::remove_dir_all(&dir);
                std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
                let file = dir.join("posetrack.db");
                Ok(DbTarget::Sqlite { dir, file })
            }
            Some(server) => {
                let name = format!(
                    "pt_live_{}_{stamp}_{}",
                    std::process::id(),
                    tag.replace('-', "_")
                );
                pg_admin(server, &format!("CREATE DATABASE {name}")).await?;
                Ok(DbTarget::Pg {
                    server: server.clone(),
                    name,
                })
            }
        }
    }

    /// Bytes on disk: main file + `-wal`, or `pg_database_size`.
    async fn bytes(&self) -> u64 {
        match self {
            DbTarget::Sqlite { file, .. } => {
                let size = |p: &Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
                let mut wal = file.as_os_str().to_owned();
                wal.push("-wal");
                size(file) + size(Path::new(&wal))
            }
            DbTarget::Pg { server, name } => {
                use sqlx::Connection;
                let Ok(mut c) = sqlx::PgConnection::connect(&format!("{server}/{name}")).await
                else {
                    return 0;
                };
                let b: Option<i64> =
                    sqlx::query_scalar("SELECT pg_database_size(current_database())")
                        .fetch_one(&mut c)
                        .await
                        .ok();
                let _ = c.close().await;
                b.unwrap_or(0).max(0) as u64
            }
        }
    }

    async fn remove(&self) {
        match self {
            DbTarget::Sqlite { dir, .. } => {
                let _ = std::fs::remove_dir_all(dir);
            }
            DbTarget::Pg { server, name } => {
                if let Err(e) = pg_admin(
                    server,
                    &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"),
                )
                .await
                {
                    println!("could not drop {name}: {e}");
                }
            }
        }
    }
}

/// One statement on the server's `postgres` database (CREATE/DROP DATABASE).
async fn pg_admin(server: &str, sql: &str) -> Result<(), String> {
    use sqlx::Connection;
    let mut c = sqlx::PgConnection::connect(&format!("{server}/postgres"))
        .await
        .map_err(|e| format!("{server}: {e}"))?;
    // The statement names a database the bench made up (digits and underscores).
    sqlx::query(sqlx::AssertSqlSafe(sql.to_string()))
        .execute(&mut c)
        .await
        .map_err(|e| format!("{sql}: {e}"))?;
    let _ = c.close().await;
    Ok(())
}

/// Every stored block, (stream id, first_seq, n), and the bytes of the estimates table with
/// its indexes (SQLite's `dbstat` where compiled in; PostgreSQL's partitions with their TOAST
/// and indexes). The only SQL that knows the estimates table's schema.
async fn stored_blocks(
    db: &DbTarget,
) -> Result<(Vec<(String, i64, i64)>, Result<i64, String>), String> {
    use sqlx::Connection;
    const BLOCKS: &str =
        "SELECT s.id, b.first_seq, b.n FROM estimate_blocks b JOIN streams s ON s.num = b.stream";
    let err = |e: sqlx::Error| e.to_string();
    match db {
        DbTarget::Sqlite { file, .. } => {
            let opts = sqlx::sqlite::SqliteConnectOptions::new()
                .filename(file)
                .read_only(true);
            let mut c = sqlx::SqliteConnection::connect_with(&opts)
                .await
                .map_err(|e| format!("{}: {e}", file.display()))?;
            let blocks = sqlx::query_as(BLOCKS)
                .fetch_all(&mut c)
                .await
                .map_err(err)?;
            let bytes = sqlx::query_scalar(
                "SELECT COALESCE(SUM(pgsize), 0) FROM dbstat WHERE name IN \
                 (SELECT name FROM sqlite_master WHERE tbl_name = 'estimate_blocks')",
            )
            .fetch_one(&mut c)
            .await
            .map_err(err);
            let _ = c.close().await;
            Ok((blocks, bytes))
        }
        DbTarget::Pg { server, name } => {
            let mut c = sqlx::PgConnection::connect(&format!("{server}/{name}"))
                .await
                .map_err(err)?;
            let blocks = sqlx::query_as(BLOCKS)
                .fetch_all(&mut c)
                .await
                .map_err(err)?;
            let bytes = sqlx::query_scalar(
                "SELECT CAST(COALESCE(SUM(pg_total_relation_size(inhrelid)), 0) AS BIGINT) \
                 FROM pg_inherits WHERE inhparent = 'estimate_blocks'::regclass",
            )
            .fetch_one(&mut c)
            .await
            .map_err(err);
            let _ = c.close().await;
            Ok((blocks, bytes))
        }
    }
}

#[derive(Default)]
struct Durability {
    streams_checked: u64,
    rows: i64,
    expected: u64,
    missing: u64,
    duplicated: u64,
    extra: u64,
    streams_bad: u64,
    examples: Vec<String>,
    estimates_table_bytes: Option<i64>,
    estimates_table_error: Option<String>,
}

async fn verify(db: &DbTarget, gws: &[Gw]) -> Result<Durability, String> {
    let (blocks, table_bytes) = stored_blocks(db).await?;
    let mut d = Durability {
        rows: blocks.iter().map(|b| b.2).sum(),
        ..Durability::default()
    };
    match table_bytes {
        Ok(b) => d.estimates_table_bytes = Some(b),
        Err(e) => d.estimates_table_error = Some(e),
    }
    let mut by_stream: std::collections::HashMap<&str, Vec<(i64, i64)>> = Default::default();
    for (id, f, n) in &blocks {
        by_stream.entry(id.as_str()).or_default().push((*f, *n));
    }
    for g in gws {
        if g.stream_id.is_empty() {
            continue;
        }
        d.streams_checked += 1;
        let n = g.answered;
        d.expected += n;
        let mut seen = vec![0u32; n as usize];
        let before = (d.missing, d.duplicated, d.extra);
        let stored = by_stream
            .get(g.stream_id.as_str())
            .map(Vec::as_slice)
            .unwrap_or(&[]);
        for s in stored.iter().flat_map(|&(f, n)| f..f + n) {
            if s < 0 || s as u64 >= n {
                d.extra += 1;
                continue;
            }
            seen[s as usize] += 1;
            if seen[s as usize] > 1 {
                d.duplicated += 1;
            }
        }
        let missing = seen.iter().filter(|&&c| c == 0).count() as u64;
        d.missing += missing;
        if (d.missing, d.duplicated, d.extra) != before {
            d.streams_bad += 1;
            if d.examples.len() < 5 {
                d.examples.push(format!(
                    "gateway {} stream {}: answered {n}, missing {missing}, extra/duplicated {}",
                    g.g,
                    g.stream_id,
                    (d.duplicated + d.extra) - (before.1 + before.2)
                ));
            }
        }
    }
    Ok(d)
}

// ---------------------------------------------------------------------------------------------
// One run of one target

/// (the server processes' ticks (summed), generator ticks, machine (busy, total), instant,
/// ticks of PostgreSQL's and NATS's processes by pid)
type Snap = (
    Option<u64>,
    u64,
    Option<(u64, u64)>,
    Instant,
    BTreeMap<u32, u64>,
);

/// The processes a run leans on besides the server: their CPU is the "backing CPU".
const BACKING: [&str; 2] = ["postgres", "nats-server"];

fn snap(pids: &[u32]) -> Snap {
    (
        pids.iter()
            .map(|p| proc_stats(&p.to_string()).map(|s| s.1))
            .sum(),
        proc_stats("self").map(|s| s.1).unwrap_or(0),
        machine_cpu(),
        Instant::now(),
        ticks_of_named(&BACKING),
    )
}

/// Starts the round's replicas on `db`: the first alone (it migrates the fresh database and
/// prints the admin token), then the others.
async fn start_replicas(
    cfg: &Config,
    bin: &Path,
    db: &DbTarget,
    log: &Path,
) -> Result<Vec<ServerProc>, String> {
    let mut extra = Vec::new();
    if let Some(n) = &cfg.nats {
        extra.extend(["--nats".to_string(), n.clone()]);
    }
    let mut procs = Vec::new();
    for _ in 0..cfg.replicas {
        let (b, d, l, x) = (
            bin.to_path_buf(),
            db.arg(),
            log.to_path_buf(),
            extra.clone(),
        );
        let bind = format!("127.0.0.1:{}", free_port());
        let p = tokio::task::spawn_blocking(move || start_server_with(&b, &d, &bind, &l, &x))
            .await
            .map_err(|e| e.to_string())??;
        procs.push(p);
    }
    Ok(procs)
}

/// The shed, sample and NATS counters of every replica's `/metrics` (prefixed `[replica i]`
/// when there are several).
async fn scrape(procs: &[ServerProc], admin: &str) -> (Vec<String>, Option<String>) {
    let mut lines = Vec::new();
    let mut error = None;
    for (i, p) in procs.iter().enumerate() {
        let r = reqwest::Client::new()
            .get(format!("http://{}/metrics", p.addr))
            .bearer_auth(admin)
            .timeout(Duration::from_secs(10))
            .send()
            .await;
        match r.map(|r| r.text()) {
            Ok(t) => match t.await {
                Ok(t) => lines.extend(
                    t.lines()
                        .filter(|l| {
                            l.starts_with("posetrack_gateway_shed")
                                || l.starts_with("posetrack_samples")
                                || l.starts_with("posetrack_nats")
                        })
                        .map(|l| {
                            if procs.len() > 1 {
                                format!("[replica {i}] {l}")
                            } else {
                                l.to_string()
                            }
                        }),
                ),
                Err(e) => error = Some(e.to_string()),
            },
            Err(e) => error = Some(e.to_string()),
        }
    }
    (lines, error)
}

/// The table's name of a target: `posetrack`, or with its backend and replicas
/// (`posetrack pg x3`).
fn label(cfg: &Config, target: Target) -> String {
    match (target, &cfg.pg) {
        (Target::Posetrack, Some(_)) => format!("posetrack pg x{}", cfg.replicas),
        _ => target.name().to_string(),
    }
}

struct RunOut {
    target: Target,
    round: usize,
    json: Value,
    answered_s: f64,
    p99_ms: f64,
    row: Vec<String>,
    durability_row: Option<Vec<String>>,
}

struct Paths {
    bin: PathBuf,
    out_dir: PathBuf,
    stamp: u64,
}

fn f(v: f64, d: usize) -> String {
    if v.is_finite() {
        format!("{v:.d$}")
    } else {
        "-".into()
    }
}

async fn run_target(
    cfg: &Config,
    target: Target,
    round: usize,
    base_trial: &Trial,
    paths: &Paths,
) -> Result<RunOut, String> {
    let tag = format!("r{round}-{}", target.name());
    let log = paths.out_dir.join(format!("{}-{}.log", paths.stamp, tag));
    println!(
        "\n== round {round}, {} ({} gateways x {} Hz, batch {}, {} s; log {})",
        target.name(),
        cfg.gateways,
        cfg.rate_hz,
        cfg.batch,
        cfg.duration_s,
        log.display()
    );
    let trial = base_trial.fresh();
    let mut db_target = None;
    let mut setup_json = Value::Null;
    let mut admin = None;
    let mut size_after_setup = None;
    let (procs, token, subjects) = match target {
        Target::Peer => {
            let exe = std::env::current_exe().map_err(|e| e.to_string())?;
            let mut cmd = Command::new(exe);
            cmd.arg("--serve-peer")
                .args(["--bind", &format!("127.0.0.1:{}", free_port())])
                .args(["--devices", &trial.device_names().join(",")]);
            let p = tokio::task::spawn_blocking(move || start_process(cmd, &log))
                .await
                .map_err(|e| e.to_string())??;
            (vec![p], None, (1..=cfg.gateways as i64).collect::<Vec<_>>())
        }
        Target::Posetrack => {
            let db = DbTarget::create(cfg, paths.stamp, &tag).await?;
            let procs = start_replicas(cfg, &paths.bin, &db, &log).await?;
            let a = procs[0]
                .token
                .clone()
                .ok_or("the fresh database printed no admin token")?;
            let base = format!("http://{}", procs[0].addr);
            let params = SetupParams {
                subjects: cfg.gateways,
                data: &cfg.data,
                train: &cfg.train,
                clusters: cfg.clusters,
                restarts: cfg.restarts,
                concurrency: cfg.setup_concurrency,
                label: "live",
            };
            let su = setup(&params, &base, &a).await?;
            println!(
                "setup: {} subjects with a model each in {:.1} s (uploads {:.1} s, training {:.1} s more)",
                su.subjects.len(),
                su.total_s,
                su.upload_s,
                su.train_s
            );
            setup_json = json!({"seconds": su.total_s, "uploads_s": su.upload_s, "training_after_s": su.train_s});
            size_after_setup = Some(db.bytes().await);
            admin = Some(a);
            db_target = Some(db);
            (procs, Some(su.gateway_token), su.subjects)
        }
    };
    let pids: Vec<u32> = procs.iter().map(|p| p.child.id()).collect();
    for p in &procs {
        println!(
            "{} listening on {} (pid {})",
            target.name(),
            p.addr,
            p.child.id()
        );
    }
    let (start_tx, start_rx) = watch::channel(None);
    let c = Arc::new(Common {
        cfg: cfg.clone(),
        trial,
        ws_urls: procs
            .iter()
            .map(|p| format!("ws://{}/api/v1/ws/gateway", p.addr))
            .collect(),
        token,
        subjects,
        opened: AtomicUsize::new(0),
        opened_ok: AtomicUsize::new(0),
        start: start_rx,
    });
    let threads: Vec<_> = (0..cfg.threads)
        .map(|k| {
            let c = c.clone();
            std::thread::spawn(move || generator_thread(c, k))
        })
        .collect();
    let ot = Instant::now();
    while c.opened.load(Ordering::SeqCst) < cfg.gateways && ot.elapsed() < Duration::from_secs(90) {
        sleep(Duration::from_millis(20)).await;
    }
    let open_s = ot.elapsed().as_secs_f64();
    let t0 = Instant::now() + Duration::from_millis(500);
    let _ = start_tx.send(Some(t0));
    println!(
        "{} of {} streams opened in {open_s:.2} s; schedule starts",
        c.opened_ok.load(Ordering::SeqCst),
        cfg.gateways
    );
    let w0 = t0 + Duration::from_secs_f64(cfg.warmup_s);
    let w1 = t0 + Duration::from_secs_f64(cfg.duration_s);
    tokio::time::sleep_until(w0.into()).await;
    let s0 = snap(&pids);
    tokio::time::sleep_until(w1.into()).await;
    let s1 = snap(&pids);
    let load1 = loadavg1();
    let outs = tokio::task::spawn_blocking(move || {
        threads
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| "a generator thread panicked".to_string())
            })
            .collect::<Result<Vec<ThreadOut>, String>>()
    })
    .await
    .map_err(|e| e.to_string())??;
    let drain_s = (Instant::now() - w1).as_secs_f64();
    let mut gws: Vec<Gw> = Vec::with_capacity(cfg.gateways);
    let mut lat = Hist::new();
    let mut send_lag = Hist::new();
    for o in outs {
        lat.merge(&o.lat);
        send_lag.merge(&o.send_lag);
        gws.extend(o.gws);
    }
    gws.sort_by_key(|g| g.g);

    // The servers' counters, then stop them.
    let (metrics_lines, metrics_error) = match &admin {
        Some(a) => scrape(&procs, a).await,
        None => (Vec::new(), None),
    };
    let mut stops = Vec::new();
    for p in procs {
        let (stop_status, stop_s) = tokio::task::spawn_blocking(move || stop_server(p))
            .await
            .map_err(|e| e.to_string())?;
        println!(
            "{} stopped with SIGTERM in {stop_s:.2} s ({stop_status})",
            target.name()
        );
        stops.push(json!({"status": stop_status, "seconds": stop_s}));
    }

    // Figures of the window.
    let win_s = (s1.3 - s0.3).as_secs_f64();
    let tck = clk_tck();
    let sum = |f: &dyn Fn(&Gw) -> u64| gws.iter().map(f).sum::<u64>();
    let offered = sum(&|g| g.w_offered);
    let answered = sum(&|g| g.w_answered);
    let shed = sum(&|g| g.w_shed);
    let held = sum(&|g| g.w_held);
    let answered_s = answered as f64 / win_s;
    let srv_cpu_s = match (s0.0, s1.0) {
        (Some(a), Some(b)) => Some(b.saturating_sub(a) as f64 / tck),
        _ => None,
    };
    let srv_pct = srv_cpu_s.map(|s| s / win_s * 100.0).unwrap_or(f64::NAN);
    let us_per_sample = match srv_cpu_s {
        Some(s) if answered > 0 => s * 1e6 / answered as f64,
        _ => f64::NAN,
    };
    let gen_pct = s1.1.saturating_sub(s0.1) as f64 / tck / win_s * 100.0;
    let backing_pct = ticks_between(&s0.4, &s1.4) as f64 / tck / win_s * 100.0;
    let backing_us = if answered > 0 {
        ticks_between(&s0.4, &s1.4) as f64 / tck * 1e6 / answered as f64
    } else {
        f64::NAN
    };
    let idle_pct = match (s0.2, s1.2) {
        (Some((b0, t0)), Some((b1, t1))) if t1 > t0 => {
            100.0 - (b1 - b0) as f64 / (t1 - t0) as f64 * 100.0
        }
        _ => f64::NAN,
    };
    let mut ends = BTreeMap::<String, u64>::new();
    let mut disconnects = BTreeMap::<String, u64>::new();
    let mut shed_reasons = BTreeMap::<String, u64>::new();
    for g in &gws {
        *ends.entry(g.end.clone()).or_default() += 1;
        if let Some(d) = &g.disconnect {
            *disconnects.entry(d.clone()).or_default() += 1;
        }
        for (k, v) in &g.shed_reasons {
            *shed_reasons.entry(k.clone()).or_default() += v;
        }
    }
    let open_errors: Vec<String> = gws
        .iter()
        .filter_map(|g| {
            g.open_error
                .as_ref()
                .map(|e| format!("gateway {}: {e}", g.g))
        })
        .take(5)
        .collect();
    let first_errors: Vec<String> = gws
        .iter()
        .filter_map(|g| g.first_error.clone())
        .take(5)
        .collect();
    let durable_caught_up = gws
        .iter()
        .filter(|g| !g.stream_id.is_empty() && g.newest_durable + 1 == g.answered as i64)
        .count();

    // Durability.
    let mut dur_json = Value::Null;
    let mut durability_row = None;
    if let Some(db) = &db_target {
        let bytes = db.bytes().await;
        let vt = Instant::now();
        let v = verify(db, &gws).await;
        let verify_s = vt.elapsed().as_secs_f64();
        dur_json = match &v {
            Ok(d) => {
                let per = |b: f64| {
                    if d.rows > 0 {
                        b / d.rows as f64
                    } else {
                        f64::NAN
                    }
                };
                let mb_total = per(bytes as f64);
                let mb_growth = per(bytes.saturating_sub(size_after_setup.unwrap_or(0)) as f64);
                let mb_table = d.estimates_table_bytes.map(|b| per(b as f64));
                durability_row = Some(vec![
                    round.to_string(),
                    d.streams_checked.to_string(),
                    d.rows.to_string(),
                    d.expected.to_string(),
                    d.missing.to_string(),
                    d.duplicated.to_string(),
                    d.extra.to_string(),
                    f(mb_total, 1),
                    f(mb_growth, 1),
                    mb_table.map(|m| f(m, 1)).unwrap_or("-".into()),
                ]);
                json!({
                    "streams_checked": d.streams_checked, "rows_in_db": d.rows,
                    "expected_rows": d.expected, "missing": d.missing, "duplicated": d.duplicated,
                    "extra_beyond_answered": d.extra, "streams_with_problems": d.streams_bad,
                    "examples": d.examples, "seconds": verify_s,
                    "db_bytes_main_plus_wal_or_database": bytes, "db_bytes_after_setup": size_after_setup,
                    "mb_per_million_estimates_whole_file": mb_total,
                    "mb_per_million_estimates_growth_since_setup": mb_growth,
                    "mb_per_million_estimates_table_and_indexes": mb_table,
                    "estimates_table_bytes": d.estimates_table_bytes,
                    "dbstat_error": d.estimates_table_error,
                })
            }
            Err(e) => json!({"error": e}),
        };
        if !cfg.keep_db {
            db.remove().await;
        }
    }

    let p = |q: f64| lat.pct_ms(q);
    let json = json!({
        "round": round, "target": target.name(),
        "gateways": cfg.gateways, "rate_hz": cfg.rate_hz, "batch": cfg.batch,
        "setup": setup_json,
        "streams_opened": c.opened_ok.load(Ordering::SeqCst), "open_s": open_s,
        "open_errors": open_errors,
        "window_s": win_s,
        "offered_per_s": offered as f64 / win_s,
        "answered_per_s": answered_s,
        "shed_per_s": shed as f64 / win_s,
        "held_in_window": held,
        "errors_in_window": sum(&|g| g.w_errors),
        "latency_send_to_reply_ms": lat.json(),
        "generator_send_lag_ms": send_lag.json(),
        "server_cpu_pct": srv_pct,
        "server_cpu_us_per_answered_sample": us_per_sample,
        "generator_cpu_pct": gen_pct,
        "machine_idle_pct": idle_pct,
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "loadavg_1m_at_end": load1,
        "totals": {
            "messages_sent": sum(&|g| g.msgs_sent), "samples_sent": sum(&|g| g.samples_sent),
            "answered": sum(&|g| g.answered), "shed": sum(&|g| g.shed), "held": sum(&|g| g.held),
            "errors": sum(&|g| g.errors), "late_answered": sum(&|g| g.late),
            "late_shed": sum(&|g| g.late_shed),
            "unanswered_at_end": sum(&|g| g.unanswered_at_end),
            "count_mismatch": sum(&|g| g.count_mismatch), "unexpected": sum(&|g| g.unexpected),
            "out_of_order": sum(&|g| g.out_of_order),
            "streams_durable_seq_caught_up": durable_caught_up,
        },
        "first_errors": first_errors,
        "shed_reasons": shed_reasons,
        "drain_s": drain_s,
        "ends": ends,
        "disconnects": disconnects,
        "stop": stops,
        "metrics": metrics_lines, "metrics_error": metrics_error,
        "durability": dur_json,
    });
    let mut json = json;
    json["backing_cpu_pct"] = json!(backing_pct);
    json["backing_cpu_us_per_answered_sample"] = json!(backing_us);
    json["replicas"] = json!(if target == Target::Posetrack {
        cfg.replicas
    } else {
        1
    });
    json["backend"] = json!(match (target, &cfg.pg) {
        (Target::Peer, _) => "none",
        (Target::Posetrack, None) => "sqlite",
        (Target::Posetrack, Some(_)) => "postgres",
    });
    json["nats"] = json!(target == Target::Posetrack && cfg.nats.is_some());
    println!(
        "window {win_s:.1} s: offered {:.0}/s, answered {answered_s:.0}/s, shed {:.0}/s, held {held}; latency {}",
        offered as f64 / win_s,
        shed as f64 / win_s,
        lat.line()
    );
    println!(
        "generator send lag {}; late {}, unanswered at end {}; ends {}",
        send_lag.line(),
        json["totals"]["late_answered"],
        json["totals"]["unanswered_at_end"],
        serde_json::to_string(&json["ends"]).unwrap_or_default()
    );
    if !metrics_lines.is_empty() {
        println!("metrics: {}", metrics_lines.join("; "));
    }
    if !dur_json.is_null() {
        println!(
            "durability: {}",
            serde_json::to_string(&dur_json).unwrap_or_default()
        );
    }
    let row = vec![
        round.to_string(),
        label(cfg, target),
        cfg.gateways.to_string(),
        f(cfg.rate_hz, 0),
        cfg.batch.to_string(),
        f(offered as f64 / win_s, 0),
        f(answered_s, 0),
        f(shed as f64 / win_s, 0),
        held.to_string(),
        f(p(50.0), 2),
        f(p(95.0), 2),
        f(p(99.0), 2),
        f(lat.max_us as f64 / 1000.0, 1),
        f(srv_pct, 0),
        f(us_per_sample, 1),
        f(gen_pct, 0),
        f(backing_pct, 0),
        f(backing_us, 1),
        f(idle_pct, 0),
    ];
    Ok(RunOut {
        target,
        round,
        json,
        answered_s,
        p99_ms: p(99.0),
        row,
        durability_row,
    })
}

// ---------------------------------------------------------------------------------------------
// The rounds and the report

fn table(head: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = format!(
        "| {} |\n|{}|\n",
        head.join(" | "),
        vec!["---"; head.len()].join("|")
    );
    for r in rows {
        s.push_str(&format!("| {} |\n", r.join(" | ")));
    }
    s
}

async fn run(cfg: Config) -> Result<(), String> {
    let (nofile, nofile_max) = raise_nofile();
    println!("open-files limit: {nofile} (hard {nofile_max})");
    if (nofile as usize) < 2 * cfg.gateways + 64 {
        println!("warning: the open-files limit is low for this many sockets; try ulimit -n 8192");
    }
    let bin = if cfg.targets.contains(&Target::Posetrack) {
        server_binary()?
    } else {
        PathBuf::new()
    };
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let out_dir = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest.join("target"))
        .join("live");
    std::fs::create_dir_all(&out_dir).map_err(|e| e.to_string())?;
    let stamp = unix_now();
    let trial = Trial::load(&cfg.data, &cfg.replay)?;
    let paths = Paths {
        bin,
        out_dir: out_dir.clone(),
        stamp,
    };
    let mut runs: Vec<RunOut> = Vec::new();
    let mut failures: Vec<Value> = Vec::new();
    for round in 1..=cfg.rounds {
        for &t in &cfg.targets {
            match run_target(&cfg, t, round, &trial, &paths).await {
                Ok(r) => runs.push(r),
                Err(e) => {
                    println!("round {round}, {}: FAILED: {e}", t.name());
                    failures.push(json!({"round": round, "target": t.name(), "error": e}));
                }
            }
        }
    }
    // Ratios against the peer of the same round.
    let mut ratios: BTreeMap<usize, (f64, f64)> = BTreeMap::new();
    for r in runs.iter().filter(|r| r.target == Target::Peer) {
        ratios.insert(r.round, (r.answered_s, r.p99_ms));
    }
    let mut rows = Vec::new();
    let mut drows = Vec::new();
    let mut jruns = Vec::new();
    for r in &mut runs {
        let (ra, rp) = match (r.target, ratios.get(&r.round)) {
            (Target::Posetrack, Some(&(a, p))) => (r.answered_s / a, r.p99_ms / p),
            _ => (f64::NAN, f64::NAN),
        };
        r.row.push(f(ra, 3));
        r.row.push(f(rp, 2));
        r.json["answered_vs_peer"] = json!(ra);
        r.json["p99_vs_peer"] = json!(rp);
        rows.push(r.row.clone());
        if let Some(d) = &r.durability_row {
            drows.push(d.clone());
        }
        jruns.push(r.json.clone());
    }
    let t1 = table(
        &[
            "round",
            "target",
            "N",
            "rate Hz",
            "batch",
            "offered/s",
            "answered/s",
            "shed/s",
            "held",
            "p50 ms",
            "p95 ms",
            "p99 ms",
            "max ms",
            "server CPU %",
            "µs/sample",
            "generator CPU %",
            "backing CPU %",
            "backing µs/sample",
            "machine idle %",
            "answered vs peer",
            "p99 vs peer",
        ],
        &rows,
    );
    let t2 = table(
        &[
            "round",
            "streams checked",
            "rows",
            "answered",
            "missing",
            "duplicated",
            "extra",
            "MB/M (file)",
            "MB/M (growth)",
            "MB/M (estimates + indexes)",
        ],
        &drows,
    );
    let out = cfg
        .out
        .clone()
        .unwrap_or_else(|| out_dir.join(format!("live-{stamp}.json")));
    let j = json!({
        "config": {
            "gateways": cfg.gateways, "rate_hz": cfg.rate_hz, "batch": cfg.batch,
            "duration_s": cfg.duration_s, "warmup_s": cfg.warmup_s, "rounds": cfg.rounds,
            "targets": cfg.targets.iter().map(|t| t.name()).collect::<Vec<_>>(),
            "threads": cfg.threads, "window_s": cfg.window_s, "drain_s": cfg.drain_s,
            "train": cfg.train, "replay": cfg.replay, "clusters": cfg.clusters,
            "kmeans_restarts": cfg.restarts,
            "replicas": cfg.replicas, "pg": cfg.pg, "nats": cfg.nats,
        },
        "machine": {
            "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
            "model": std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|c| c.lines()
                .find_map(|l| l.strip_prefix("model name").map(|m| m.trim_start_matches([' ', '\t', ':']).to_string()))),
        },
        "runs": jruns,
        "failures": failures,
        "table_markdown": t1,
        "durability_markdown": t2,
    });
    if let Some(d) = out.parent() {
        let _ = std::fs::create_dir_all(d);
    }
    std::fs::write(
        &out,
        serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?,
    )
    .map_err(|e| format!("{}: {e}", out.display()))?;
    println!("\n==== live report ====\n");
    print!("{t1}");
    if !drows.is_empty() {
        println!(
            "\nDurability (posetrack; MB per million estimates: whole file main + -wal, its growth since the setup, the estimates table with its indexes):\n"
        );
        print!("{t2}");
    }
    println!("\nsummary written to {}", out.display());
    if failures.is_empty() {
        Ok(())
    } else {
        Err(format!("{} run(s) failed", failures.len()))
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--serve-peer") {
        if let Err(e) = serve_peer(args) {
            eprintln!("peer: {e}");
            std::process::exit(1);
        }
        return;
    }
    let cfg = match parse_args(args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    if let Err(e) = rt.block_on(run(cfg)) {
        eprintln!("live: {e}");
        std::process::exit(1);
    }
}
