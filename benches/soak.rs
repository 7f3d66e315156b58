//! Soak and fault test of `posetrack serve`, as a bench binary (not a timed test).
//!
//! It starts the release binary as a child process on a fresh database, creates N subjects each
//! with a trained model through the API, opens one gateway WebSocket per subject and streams
//! posture samples at a fixed rate (open loop, on a schedule), with M operator sockets watching.
//! At `--kill-at-s` it kills the server with SIGKILL, restarts it on the same database, and every
//! gateway reconnects and resumes its stream, resending the samples the service may not have
//! stored. At the end every gateway closes its stream, the server is stopped with SIGTERM, and the
//! SQLite file is opened read-only to check every stream's stored estimates against what the
//! gateways received. Figures in BENCHMARKS.md ("Soak and fault").
//!
//! ```sh
//! # cargo bench builds target/release/posetrack too; the bench also runs
//! # `cargo build --release --bin posetrack` itself if that binary is missing or older than src/.
//! cargo bench --bench soak -- --gateways 20 --duration-s 30 --kill-at-s 15     # a quick look
//! cargo bench --bench soak -- [--gateways 1000] [--rate-hz 100] [--duration-s 600] \
//!     [--operators 4] [--kill-at-s 300 | --kill-at-s none] [--batch 1]
//! ```
//!
//! Other options: `--window-s 1` (in-flight window per gateway, seconds of samples), `--drain-s 120`
//! (how long after the end gateways may take to get their held samples answered), `--train
//! 16_11,16_13` and `--replay 16_12` (S16 trials of `$POSETRACK_DATA/cmu/subject16_snu_retargeted_30fps`,
//! default `../shared/data`), `--clusters K` and `--restarts R` (training parameters; default the
//! service's), `--setup-concurrency 8`, `--out FILE` (default `target/soak/soak-<unix time>.json`).
//! Environment: `POSETRACK_BIN` (the server binary; default `target/release/posetrack` beside this
//! bench's binary), `POSETRACK_DATA`, `TMPDIR` (where the fresh database goes; removed at the end
//! unless `--keep-db`).
//!
//! It raises its open-files limit (RLIMIT_NOFILE) to the hard limit (the server inherits it); 1000
//! gateways need more than the usual 1024. Where the hard limit is low, `ulimit -n 8192` first.
//!
//! What the gateways do (the resume protocol): `opened` carries `next_seq` and, once the service
//! has it, `durable_seq` (every estimate with seq <= durable_seq is stored); every `estimate(s)`
//! reply carries `durable_seq` too. A gateway keeps every sample it sent with seq > the last
//! durable_seq it was told (here samples are a function of their seq, so keeping them is keeping
//! the range), and after a resume resends, in order, every kept sample with seq >= `next_seq`. A
//! missing `durable_seq` is "unknown": everything is kept and `next_seq` alone decides. A replayed
//! sample's estimate is compared bit for bit with the one received before the crash.
//!
//! Everything is bounded: the run ends `--duration-s` plus at most `--drain-s` (plus the setup and
//! the verification) after it starts, and only 127.0.0.1 is used. The load generator is one
//! thread (a current-thread tokio runtime); its CPU share is reported next to the server's.

mod support;

use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use serde_json::{Value, json};
use std::cell::{Cell, RefCell};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::{Duration, Instant};
use support::{
    Hist, SetupOut, SetupParams, Trial, clk_tck, free_port, loadavg1, machine_cpu, proc_stats,
    raise_nofile, server_binary, setup, start_server, stop_server, unix_now,
};
use tokio::time::sleep;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;
type Tx = SplitSink<Ws, Message>;
type Rx = SplitStream<Ws>;

const WINDOW_S: u64 = 10;

// ---------------------------------------------------------------------------------------------
// Configuration

#[derive(Clone, Debug)]
struct Config {
    gateways: usize,
    rate_hz: f64,
    duration_s: f64,
    operators: usize,
    kill_at_s: Option<f64>,
    batch: usize,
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
}

fn parse_args() -> Result<Config, String> {
    let mut c = Config {
        gateways: 1000,
        rate_hz: 100.0,
        duration_s: 600.0,
        operators: 4,
        kill_at_s: None,
        batch: 1,
        window_s: 1.0,
        drain_s: 120.0,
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
    };
    let mut kill: Option<Option<f64>> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = |name: &str| args.next().ok_or(format!("{name} needs a value"));
        fn num<T: std::str::FromStr>(name: &str, s: String) -> Result<T, String> {
            s.parse().map_err(|_| format!("{name}: bad value {s:?}"))
        }
        match a.as_str() {
            "--bench" => {} // cargo passes it to harness = false benches
            "--gateways" => c.gateways = num(&a, val(&a)?)?,
            "--rate-hz" => c.rate_hz = num(&a, val(&a)?)?,
            "--duration-s" => c.duration_s = num(&a, val(&a)?)?,
            "--operators" => c.operators = num(&a, val(&a)?)?,
            "--kill-at-s" => {
                let v = val(&a)?;
                kill = Some(if v == "none" { None } else { Some(num(&a, v)?) });
            }
            "--batch" => c.batch = num(&a, val(&a)?)?,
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
            "-h" | "--help" => {
                return Err("usage: cargo bench --bench soak -- [--gateways N] [--rate-hz R] \
                    [--duration-s S] [--operators M] [--kill-at-s T|none] [--batch B] [--window-s W] \
                    [--drain-s D] [--train 16_11,16_13] [--replay 16_12] [--clusters K] [--restarts R] \
                    [--setup-concurrency C] [--data DIR] [--out FILE] [--keep-db]"
                    .into());
            }
            other if other.starts_with("--") => return Err(format!("unknown option {other}")),
            _ => {} // a filter cargo may pass
        }
    }
    c.kill_at_s = kill.unwrap_or(Some(c.duration_s / 2.0));
    let positive = |v: f64| v > 0.0; // false for NaN too
    if c.gateways == 0 || c.batch == 0 || !positive(c.rate_hz) || !positive(c.duration_s) {
        return Err("--gateways, --batch, --rate-hz and --duration-s must be positive".into());
    }
    if let Some(k) = c.kill_at_s
        && !(k > 0.0 && k < c.duration_s)
    {
        return Err("--kill-at-s must lie inside the run (or be none)".into());
    }
    Ok(c)
}

// ---------------------------------------------------------------------------------------------
// Shared state of the load generator (one thread); the histogram, /proc readings, the server
// process, the setup and the trial are in `support` (shared with the `live` bench).

#[derive(Clone, Copy, PartialEq)]
enum Phase {
    Before = 0,
    After = 1,
}

struct Shared {
    cfg: Config,
    trial: Trial,
    ws_base: RefCell<String>,
    gateway_token: String,
    operator_token: String,
    /// Start of the schedule (set once every gateway has opened its stream).
    t0: Cell<Instant>,
    started: Cell<bool>,
    /// Gateways whose first open is over (opened or failed).
    opened: Cell<usize>,
    open_s: Cell<f64>,
    killed_at: Cell<Option<Instant>>,
    server_pid: Cell<u32>,
    /// Estimates answered (first receipt of a seq, and replays) per 10 s window since t0.
    answered: RefCell<Vec<u64>>,
    /// Samples first sent per 10 s window.
    sent: RefCell<Vec<u64>>,
    /// Latency from send to estimate: before the kill, after it, after the gateway recovered.
    lat_send: RefCell<[Hist; 3]>,
    /// Latency from the sample's scheduled time to its estimate (includes holding).
    lat_sched: RefCell<[Hist; 3]>,
    stop: Cell<bool>,
    gateways_done: Cell<usize>,
}

impl Shared {
    fn phase(&self) -> Phase {
        if self.killed_at.get().is_some() {
            Phase::After
        } else {
            Phase::Before
        }
    }
    fn bump(v: &RefCell<Vec<u64>>, t0: Instant, now: Instant, n: u64) {
        let w = (now.saturating_duration_since(t0).as_secs() / WINDOW_S) as usize;
        let mut v = v.borrow_mut();
        if v.len() <= w {
            v.resize(w + 1, 0);
        }
        v[w] += n;
    }
}

async fn connect(sh: &Shared, path: &str, token: &str) -> Result<Ws, String> {
    let mut req = format!("{}{path}", sh.ws_base.borrow())
        .into_client_request()
        .map_err(|e| e.to_string())?;
    req.headers_mut().insert(
        "Authorization",
        format!("Bearer {token}").parse().map_err(|_| "header")?,
    );
    match tokio::time::timeout(
        Duration::from_secs(10),
        tokio_tungstenite::connect_async_with_config(req, None, true),
    )
    .await
    {
        Ok(Ok((ws, _))) => Ok(ws),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("connect timed out".into()),
    }
}

// ---------------------------------------------------------------------------------------------
// Gateways

#[derive(Deserialize)]
struct Est {
    seq: u64,
    t: f64,
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum EstimatesField {
    List(Vec<Est>),
    Count(i64),
}

#[derive(Deserialize)]
struct Reply<'a> {
    #[serde(rename = "type", borrow)]
    ty: &'a str,
    seq: Option<u64>,
    t: Option<f64>,
    x: Option<f64>,
    y: Option<f64>,
    z: Option<f64>,
    durable_seq: Option<i64>,
    estimates: Option<EstimatesField>,
    stream_id: Option<String>,
    next_seq: Option<u64>,
    resumed: Option<bool>,
    devices: Option<Vec<String>>,
    code: Option<String>,
    message: Option<String>,
}

#[derive(Default)]
struct Gw {
    g: usize,
    subject: i64,
    off: u64,
    stream_id: String,
    /// Next seq to send (after a resume: the service's next_seq).
    sent_next: u64,
    /// Next seq expected back.
    recv_next: u64,
    /// 1 + the highest seq ever sent.
    max_sent: u64,
    /// 1 + the highest seq ever answered: the samples answered.
    hwm: u64,
    /// Samples with seq >= kept_from are kept for a resend (seq > the last durable_seq told).
    kept_from: u64,
    /// Whether the service sends durable_seq (None before the first message that could carry it).
    durable_seen: Option<bool>,
    last_durable: i64,
    durable_lag_max: u64,
    durable_lag_sum: f64,
    durable_lag_n: u64,
    /// Send instants of seqs recv_next..sent_next.
    inflight: VecDeque<Instant>,
    /// First-received estimate of every seq (t is checked against the sent t on receipt).
    xyz: Vec<[f64; 3]>,
    msgs_sent: u64,
    samples_first_sent: u64,
    samples_resent: u64,
    delayed: u64,
    max_delay: Duration,
    replay_identical: u64,
    replay_differing: u64,
    t_mismatch: u64,
    out_of_order: u64,
    errors: BTreeMap<String, u64>,
    first_error: Option<String>,
    disconnects: BTreeMap<String, u64>,
    reconnects: u64,
    connect_failures: u64,
    resume_ahead: u64,
    resume_behind_kept: u64,
    kept_at_crash: Option<u64>,
    /// Samples unanswered when the connection dropped.
    inflight_at_crash: Option<u64>,
    crash_max_sent: Option<u64>,
    hwm_at_crash: Option<u64>,
    disconnected_at: Option<Instant>,
    resumed_at: Option<Instant>,
    first_est_after_resume: Option<Instant>,
    recovered_at: Option<Instant>,
    resume_next_seq: Option<u64>,
    resume_durable: Option<i64>,
    closed_estimates: Option<i64>,
    final_close: Option<String>,
    undelivered: u64,
    fatal: Option<String>,
}

enum Hs {
    Retry(String),
    Fatal(String),
}

impl Gw {
    fn note_durable(&mut self, d: Option<i64>, now_seq: u64) {
        match d {
            Some(d) => {
                self.durable_seen = Some(true);
                self.last_durable = self.last_durable.max(d);
                self.kept_from = self.kept_from.max((d + 1).max(0) as u64);
                let lag = (now_seq as i64 - d).max(0) as u64;
                self.durable_lag_max = self.durable_lag_max.max(lag);
                self.durable_lag_sum += lag as f64;
                self.durable_lag_n += 1;
            }
            None => {
                if self.durable_seen.is_none() {
                    self.durable_seen = Some(false);
                }
            }
        }
    }

    fn error(&mut self, what: String) {
        *self.errors.entry(what.clone()).or_default() += 1;
        if self.first_error.is_none() {
            self.first_error = Some(what);
        }
    }
}

/// Connects and opens (first time) or resumes the stream; on success the stream is ready and the
/// counters are set to resend from the service's next_seq.
async fn handshake(sh: &Shared, st: &mut Gw) -> Result<(Tx, Rx), Hs> {
    let ws = connect(sh, "/api/v1/ws/gateway", &sh.gateway_token)
        .await
        .map_err(Hs::Retry)?;
    let (mut tx, mut rx) = ws.split();
    let first = st.stream_id.is_empty();
    let msg = if first {
        json!({"type": "open", "subject_id": st.subject, "initial_position": [0.0, 0.0, 1.0], "initial_heading": 0.0})
    } else {
        json!({"type": "resume", "stream_id": st.stream_id})
    };
    tx.send(Message::Text(msg.to_string().into()))
        .await
        .map_err(|e| Hs::Retry(e.to_string()))?;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let m = tokio::time::timeout_at(deadline.into(), rx.next())
            .await
            .map_err(|_| Hs::Retry("no opened within 30 s".into()))?;
        match m {
            Some(Ok(Message::Text(t))) => {
                let r: Reply = serde_json::from_str(t.as_str())
                    .map_err(|e| Hs::Fatal(format!("opened: {e}: {t}")))?;
                if r.ty != "opened" {
                    return Err(Hs::Fatal(format!("expected opened, got {t}")));
                }
                let next = r
                    .next_seq
                    .ok_or(Hs::Fatal("opened without next_seq".into()))?;
                let devices = r.devices.unwrap_or_default();
                sh.trial.devices(&devices).map_err(Hs::Fatal)?;
                st.note_durable(r.durable_seq, next);
                if first {
                    st.stream_id = r.stream_id.unwrap_or_default();
                    if next != 0 {
                        return Err(Hs::Fatal(format!("a new stream with next_seq {next}")));
                    }
                } else {
                    if r.resumed != Some(true) {
                        st.error("opened.resumed false on resume".into());
                    }
                    if next > st.max_sent {
                        st.resume_ahead += 1;
                    }
                    if next < st.kept_from {
                        st.resume_behind_kept += 1;
                    }
                    st.reconnects += 1;
                    st.resumed_at = Some(Instant::now());
                    st.resume_next_seq = Some(next);
                    st.resume_durable = r.durable_seq;
                    st.first_est_after_resume = None;
                    st.recovered_at = None;
                }
                st.sent_next = next;
                st.recv_next = next;
                st.inflight.clear();
                return Ok((tx, rx));
            }
            Some(Ok(Message::Close(c))) => {
                let (code, why) = c
                    .map(|f| (u16::from(f.code), f.reason.to_string()))
                    .unwrap_or((1005, String::new()));
                let e = format!(
                    "closed {code} on {}: {why}",
                    if first { "open" } else { "resume" }
                );
                // 1001/1011/1013: the service is stopping or unwell; try again. Else it is final.
                return Err(if matches!(code, 1001 | 1011 | 1012 | 1013) {
                    Hs::Retry(e)
                } else {
                    Hs::Fatal(e)
                });
            }
            Some(Ok(_)) => continue,
            Some(Err(e)) => return Err(Hs::Retry(e.to_string())),
            None => return Err(Hs::Retry("eof before opened".into())),
        }
    }
}

/// Sends what is due (window permitting). Returns false when the socket failed.
async fn send_due(sh: &Shared, st: &mut Gw, tx: &mut Tx, start: Instant, total: u64) -> bool {
    let cfg = &sh.cfg;
    let now = Instant::now();
    let period = Duration::from_secs_f64(cfg.batch as f64 / cfg.rate_hz);
    let window = ((cfg.rate_hz * cfg.window_s).round() as u64).max(cfg.batch as u64);
    let due = if now < start {
        0
    } else {
        (((now - start).as_secs_f64() * cfg.rate_hz) as u64 + 1).min(total)
    };
    let mut any = false;
    while st.sent_next < due && st.sent_next - st.recv_next < window {
        let n = (cfg.batch as u64)
            .min(due - st.sent_next)
            .min(window - (st.sent_next - st.recv_next));
        let from = st.sent_next;
        let msg = sh.trial.message(st.off, from, from + n, cfg.batch > 1);
        let mut first = 0;
        for seq in from..from + n {
            if seq >= st.max_sent {
                let due_at = start + Duration::from_secs_f64(seq as f64 / cfg.rate_hz);
                let late = now.saturating_duration_since(due_at);
                if late > period {
                    st.delayed += 1;
                }
                st.max_delay = st.max_delay.max(late);
                st.max_sent = seq + 1;
                first += 1;
            } else {
                st.samples_resent += 1;
            }
            st.inflight.push_back(now);
        }
        st.samples_first_sent += first;
        Shared::bump(&sh.sent, sh.t0.get(), now, first);
        st.sent_next += n;
        st.msgs_sent += 1;
        if tx.feed(Message::Text(msg.into())).await.is_err() {
            return false;
        }
        any = true;
    }
    if any && tx.flush().await.is_err() {
        return false;
    }
    // Recovered after a resume: everything unanswered at the crash answered, nothing held.
    if st.resumed_at.is_some()
        && st.recovered_at.is_none()
        && st.recv_next >= st.crash_max_sent.unwrap_or(0)
        && st.sent_next >= due
    {
        st.recovered_at = Some(now);
    }
    true
}

/// Handles one text message from the service.
fn on_reply(sh: &Shared, st: &mut Gw, text: &str, start: Instant) {
    let now = Instant::now();
    let r: Reply = match serde_json::from_str(text) {
        Ok(r) => r,
        Err(e) => {
            st.error(format!("unparsable reply: {e}"));
            return;
        }
    };
    let one = |st: &mut Gw, e: &Est| {
        if e.seq != st.recv_next {
            st.out_of_order += 1;
        }
        let sent_at = st.inflight.pop_front();
        st.recv_next = e.seq + 1;
        let seq = e.seq as usize;
        let expect_t = sh.trial.t(st.off, e.seq);
        if e.t.to_bits() != expect_t.to_bits() {
            st.t_mismatch += 1;
        }
        let v = [e.x, e.y, e.z];
        if seq < st.xyz.len() {
            let old = st.xyz[seq];
            if old.iter().zip(&v).all(|(a, b)| a.to_bits() == b.to_bits()) {
                st.replay_identical += 1;
            } else {
                st.replay_differing += 1;
            }
        } else {
            // Unanswered seqs below (never expected) stay NaN.
            st.xyz.resize(seq, [f64::NAN; 3]);
            st.xyz.push(v);
        }
        st.hwm = st.hwm.max(e.seq + 1);
        let mut k = sh.phase() as usize;
        if k == 1 && st.recovered_at.is_some() {
            k = 2;
        }
        if let Some(s) = sent_at {
            sh.lat_send.borrow_mut()[k].record(now - s);
        }
        let due_at = start + Duration::from_secs_f64(e.seq as f64 / sh.cfg.rate_hz);
        sh.lat_sched.borrow_mut()[k].record(now.saturating_duration_since(due_at));
        if st.resumed_at.is_some() && st.first_est_after_resume.is_none() {
            st.first_est_after_resume = Some(now);
        }
    };
    match r.ty {
        "estimate" => {
            if let (Some(seq), Some(t), Some(x), Some(y), Some(z)) = (r.seq, r.t, r.x, r.y, r.z) {
                one(st, &Est { seq, t, x, y, z });
                st.note_durable(r.durable_seq, seq);
                Shared::bump(&sh.answered, sh.t0.get(), now, 1);
            } else {
                st.error("estimate without its fields".into());
            }
        }
        "estimates" => match r.estimates {
            Some(EstimatesField::List(l)) => {
                for e in &l {
                    one(st, e);
                }
                if let Some(e) = l.last() {
                    st.note_durable(r.durable_seq, e.seq);
                }
                Shared::bump(&sh.answered, sh.t0.get(), now, l.len() as u64);
            }
            _ => st.error("estimates without a list".into()),
        },
        "error" => {
            // The sample got no seq: the seq <-> sample mapping of this bench no longer holds.
            st.inflight.pop_front();
            st.error(format!(
                "error {}: {}",
                r.code.unwrap_or_default(),
                r.message.unwrap_or_default()
            ));
        }
        "closed" => {
            st.closed_estimates = match r.estimates {
                Some(EstimatesField::Count(n)) => Some(n),
                _ => None,
            };
        }
        other => st.error(format!("unexpected message type {other}")),
    }
}

fn close_label(c: &Option<tokio_tungstenite::tungstenite::protocol::CloseFrame>) -> String {
    match c {
        Some(f) => format!("{}", u16::from(f.code)),
        None => "1005 (no code)".into(),
    }
}

async fn gateway(sh: Rc<Shared>, g: usize, subject: i64) -> Gw {
    let cfg = &sh.cfg;
    let n = cfg.gateways as f64;
    let total = (cfg.rate_hz * cfg.duration_s).round() as u64;
    let period = Duration::from_secs_f64(cfg.batch as f64 / cfg.rate_hz);
    let mut st = Gw {
        g,
        subject,
        off: (g as u64 * 7) % sh.trial.nframes(),
        last_durable: -1,
        ..Gw::default()
    };
    st.xyz.reserve(total as usize);
    // Open the stream (retrying for up to 60 s), then wait for the common start.
    let open_by = Instant::now() + Duration::from_secs(60);
    let mut conn = loop {
        match handshake(&sh, &mut st).await {
            Ok(p) => break Some(p),
            Err(Hs::Retry(e)) if Instant::now() < open_by => {
                st.connect_failures += 1;
                let _ = e;
                sleep(Duration::from_millis(200 + (g % 50) as u64 * 4)).await;
            }
            Err(Hs::Retry(e) | Hs::Fatal(e)) => {
                st.fatal = Some(format!("open: {e}"));
                break None;
            }
        }
    };
    sh.opened.set(sh.opened.get() + 1);
    while !sh.started.get() {
        sleep(Duration::from_millis(20)).await;
    }
    let t0 = sh.t0.get();
    let start = t0 + period.mul_f64(g as f64 / n);
    let end = t0 + Duration::from_secs_f64(cfg.duration_s);
    let give_up = end + Duration::from_secs_f64(cfg.drain_s);
    'conn: loop {
        if st.fatal.is_some() {
            break;
        }
        // Connect and resume, retrying until the end of the drain period.
        let (mut tx, mut rx) = if let Some(p) = conn.take() {
            p
        } else {
            loop {
                match handshake(&sh, &mut st).await {
                    Ok(p) => break p,
                    Err(Hs::Fatal(e)) => {
                        st.fatal = Some(e);
                        break 'conn;
                    }
                    Err(Hs::Retry(e)) => {
                        st.connect_failures += 1;
                        if Instant::now() > give_up {
                            st.fatal = Some(format!("could not reconnect before the end: {e}"));
                            break 'conn;
                        }
                        sleep(Duration::from_millis(200 + (g % 50) as u64 * 4)).await;
                    }
                }
            }
        };
        // Ticks on the gateway's own phase (start + k periods), also after a reconnect.
        let now = Instant::now();
        let first_tick = if now <= start {
            start
        } else {
            let k = ((now - start).as_secs_f64() / period.as_secs_f64()).ceil();
            start + period.mul_f64(k)
        };
        let mut tick = tokio::time::interval_at(first_tick.into(), period);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    let now = Instant::now();
                    let done = now >= end && st.sent_next >= total && st.recv_next >= total;
                    if done || now > give_up {
                        // Close the stream; what is still in flight is answered before `closed`.
                        let _ = tx.send(Message::Text(r#"{"type":"close"}"#.into())).await;
                        let deadline = Instant::now() + Duration::from_secs(30);
                        let mut how = loop {
                            match tokio::time::timeout_at(deadline.into(), rx.next()).await {
                                Ok(Some(Ok(Message::Text(t)))) => on_reply(&sh, &mut st, t.as_str(), start),
                                Ok(Some(Ok(Message::Close(c)))) => break close_label(&c),
                                Ok(Some(Ok(_))) => {}
                                Ok(Some(Err(e))) => break format!("error: {e}"),
                                Ok(None) => break "eof".into(),
                                Err(_) => break "no close within 30 s".into(),
                            }
                        };
                        if !done {
                            st.undelivered = total - st.recv_next.min(total);
                            how = format!("{how} (gave up at the end of the drain period)");
                        }
                        st.final_close = Some(how);
                        break 'conn;
                    }
                    if !send_due(&sh, &mut st, &mut tx, start, total).await {
                        *st.disconnects.entry("send failed".into()).or_default() += 1;
                        break;
                    }
                }
                m = rx.next() => {
                    match m {
                        Some(Ok(Message::Text(t))) => {
                            on_reply(&sh, &mut st, t.as_str(), start);
                            // Samples held by a full window go out as soon as it opens.
                            if !send_due(&sh, &mut st, &mut tx, start, total).await {
                                *st.disconnects.entry("send failed".into()).or_default() += 1;
                                break;
                            }
                        }
                        Some(Ok(Message::Close(c))) => {
                            *st.disconnects.entry(format!("close {}", close_label(&c))).or_default() += 1;
                            break;
                        }
                        Some(Ok(_)) => {}
                        Some(Err(e)) => {
                            let k = match e {
                                tokio_tungstenite::tungstenite::Error::Protocol(_) => "reset without close (protocol)".to_string(),
                                tokio_tungstenite::tungstenite::Error::Io(ref io) => format!("io {:?}", io.kind()),
                                ref other => format!("error {other}"),
                            };
                            *st.disconnects.entry(k).or_default() += 1;
                            break;
                        }
                        None => {
                            *st.disconnects.entry("eof".into()).or_default() += 1;
                            break;
                        }
                    }
                }
            }
        }
        // The connection dropped: remember what was outstanding, then reconnect and resume.
        st.disconnected_at = Some(Instant::now());
        st.crash_max_sent = Some(st.max_sent);
        st.hwm_at_crash = Some(st.hwm);
        st.inflight_at_crash = Some(st.sent_next - st.recv_next);
        st.kept_at_crash = Some(st.max_sent.saturating_sub(st.kept_from));
    }
    if st.fatal.is_some() {
        st.undelivered = total - st.hwm.min(total);
    }
    sh.gateways_done.set(sh.gateways_done.get() + 1);
    st
}

// ---------------------------------------------------------------------------------------------
// Operators

#[derive(Default)]
struct Op {
    estimates: [u64; 2],
    lagged_msgs: [u64; 2],
    missed: [u64; 2],
    snapshots: u64,
    other: u64,
    connects: u64,
    disconnects: BTreeMap<String, u64>,
}

async fn operator(sh: Rc<Shared>) -> Op {
    let mut op = Op::default();
    while !sh.stop.get() {
        let ws = match connect(&sh, "/api/v1/ws/live", &sh.operator_token).await {
            Ok(w) => w,
            Err(_) => {
                sleep(Duration::from_millis(250)).await;
                continue;
            }
        };
        op.connects += 1;
        let (_tx, mut rx) = ws.split();
        while !sh.stop.get() {
            let m = match tokio::time::timeout(Duration::from_millis(500), rx.next()).await {
                Err(_) => continue,
                Ok(m) => m,
            };
            let k = sh.phase() as usize;
            match m {
                Some(Ok(Message::Text(t))) => {
                    let t = t.as_str();
                    if t.contains("\"type\":\"estimate\"") {
                        op.estimates[k] += 1;
                    } else if t.contains("\"type\":\"lagged\"") {
                        op.lagged_msgs[k] += 1;
                        let v: Value = serde_json::from_str(t).unwrap_or(Value::Null);
                        op.missed[k] += v["missed"].as_u64().unwrap_or(0);
                    } else if t.contains("\"type\":\"snapshot\"") {
                        op.snapshots += 1;
                    } else {
                        op.other += 1;
                    }
                }
                Some(Ok(Message::Close(c))) => {
                    *op.disconnects
                        .entry(format!("close {}", close_label(&c)))
                        .or_default() += 1;
                    break;
                }
                Some(Ok(_)) => {}
                Some(Err(e)) => {
                    *op.disconnects.entry(format!("error {e}")).or_default() += 1;
                    break;
                }
                None => {
                    *op.disconnects.entry("eof".into()).or_default() += 1;
                    break;
                }
            }
        }
    }
    op
}

// ---------------------------------------------------------------------------------------------
// Resource monitor

#[derive(Clone)]
struct ResSample {
    t_s: f64,
    server_rss_mb: Option<f64>,
    server_cpu_pct: Option<f64>,
    gen_rss_mb: f64,
    gen_cpu_pct: f64,
    /// Every process of the machine, in % of one CPU (200 = both of 2 CPUs busy).
    machine_cpu_pct: Option<f64>,
    loadavg_1m: Option<f64>,
}

async fn monitor(sh: Rc<Shared>) -> Vec<ResSample> {
    let tck = clk_tck();
    let mut out = Vec::new();
    let mut last_t = Instant::now();
    let mut last_srv: Option<(u32, u64)> = None;
    let mut last_gen = proc_stats("self").map(|s| s.1).unwrap_or(0);
    let ncpu = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1) as f64;
    let mut last_machine = machine_cpu();
    while !sh.stop.get() {
        // Sleep 5 s in short steps so the end is noticed.
        for _ in 0..50 {
            if sh.stop.get() {
                break;
            }
            sleep(Duration::from_millis(100)).await;
        }
        let now = Instant::now();
        let dt = (now - last_t).as_secs_f64();
        last_t = now;
        let pid = sh.server_pid.get();
        let srv = (pid != 0).then(|| proc_stats(&pid.to_string())).flatten();
        let srv_cpu = match (srv, last_srv) {
            (Some((_, ticks)), Some((lp, lt))) if lp == pid => {
                Some((ticks.saturating_sub(lt)) as f64 / tck / dt * 100.0)
            }
            _ => None,
        };
        last_srv = srv.map(|s| (pid, s.1));
        let gen_s = proc_stats("self").unwrap_or((0, last_gen));
        let gen_cpu = (gen_s.1.saturating_sub(last_gen)) as f64 / tck / dt * 100.0;
        last_gen = gen_s.1;
        let m = machine_cpu();
        let machine_cpu_pct = match (m, last_machine) {
            (Some((b, t)), Some((lb, lt))) if t > lt => {
                Some((b - lb) as f64 / (t - lt) as f64 * ncpu * 100.0)
            }
            _ => None,
        };
        last_machine = m;
        out.push(ResSample {
            t_s: now.saturating_duration_since(sh.t0.get()).as_secs_f64(),
            server_rss_mb: srv.map(|s| s.0 as f64 / 1024.0),
            server_cpu_pct: srv_cpu,
            gen_rss_mb: gen_s.0 as f64 / 1024.0,
            gen_cpu_pct: gen_cpu,
            machine_cpu_pct,
            loadavg_1m: loadavg1(),
        });
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Verification against the database

#[derive(Default)]
struct Verify {
    streams_checked: usize,
    streams_in_db: i64,
    streams_closed_in_db: i64,
    rows_in_db: i64,
    expected_rows: u64,
    missing: u64,
    duplicated: u64,
    extra: u64,
    differing: u64,
    stored_not_received: u64,
    t_differing: u64,
    streams_bad: usize,
    closed_count_mismatch: usize,
    examples: Vec<String>,
}

async fn verify(db: &Path, gws: &[Gw], trial: &Trial) -> Result<Verify, String> {
    use sqlx::Connection;
    let opts = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .read_only(true);
    let mut conn = sqlx::sqlite::SqliteConnection::connect_with(&opts)
        .await
        .map_err(|e| format!("{}: {e}", db.display()))?;
    let mut v = Verify {
        rows_in_db: sqlx::query_scalar("SELECT COALESCE(SUM(n), 0) FROM estimate_blocks")
            .fetch_one(&mut conn)
            .await
            .map_err(|e| e.to_string())?,
        ..Verify::default()
    };
    v.streams_in_db = sqlx::query_scalar("SELECT COUNT(*) FROM streams")
        .fetch_one(&mut conn)
        .await
        .map_err(|e| e.to_string())?;
    v.streams_closed_in_db = sqlx::query_scalar("SELECT COUNT(*) FROM streams WHERE closed = 1")
        .fetch_one(&mut conn)
        .await
        .map_err(|e| e.to_string())?;
    for g in gws {
        if g.stream_id.is_empty() {
            continue;
        }
        v.streams_checked += 1;
        // Blocks of consecutive seqs, packed (schema 3); unpacked with the service's own decoder.
        let blocks: Vec<(i64, i64, Vec<u8>)> = sqlx::query_as(
            "SELECT b.first_seq, b.n, b.data FROM estimate_blocks b \
             JOIN streams s ON s.num = b.stream WHERE s.id = ? ORDER BY b.first_seq",
        )
        .bind(&g.stream_id)
        .fetch_all(&mut conn)
        .await
        .map_err(|e| e.to_string())?;
        let mut rows: Vec<(i64, f64, f64, f64, f64)> = Vec::new();
        for (first, n, data) in &blocks {
            let est =
                posetrack::storage::decode_block(data, *n as usize).map_err(|e| e.to_string())?;
            rows.extend(
                est.iter()
                    .enumerate()
                    .map(|(i, e)| (first + i as i64, e.t, e.x, e.y, e.z)),
            );
        }
        let n = g.hwm;
        v.expected_rows += n;
        let mut seen = vec![0u32; n as usize];
        let (m0, d0, x0, f0) = (v.missing, v.duplicated, v.extra, v.differing);
        for &(seq, t, x, y, z) in &rows {
            if seq < 0 || seq as u64 >= n {
                v.extra += 1;
                if v.examples.len() < 10 {
                    v.examples
                        .push(format!("gateway {}: stored seq {seq} >= answered {n}", g.g));
                }
                continue;
            }
            let s = seq as usize;
            seen[s] += 1;
            if seen[s] > 1 {
                v.duplicated += 1;
                continue;
            }
            if t.to_bits() != trial.t(g.off, seq as u64).to_bits() {
                v.t_differing += 1;
            }
            let got = g.xyz[s];
            if got[0].is_nan() {
                // Stored but never received (computed before a crash, not delivered).
                v.stored_not_received += 1;
                continue;
            }
            let same = [x, y, z]
                .iter()
                .zip(&got)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            if !same {
                v.differing += 1;
                if v.examples.len() < 10 {
                    v.examples.push(format!(
                        "gateway {} seq {seq}: received ({}, {}, {}), stored ({x}, {y}, {z})",
                        g.g, got[0], got[1], got[2]
                    ));
                }
            }
        }
        let missing_here = seen.iter().filter(|&&c| c == 0).count() as u64;
        v.missing += missing_here;
        if missing_here > 0 && v.examples.len() < 10 {
            let first = seen.iter().position(|&c| c == 0).unwrap_or(0);
            v.examples.push(format!(
                "gateway {}: {missing_here} of {n} answered seqs not stored (first {first})",
                g.g
            ));
        }
        if (v.missing, v.duplicated, v.extra, v.differing) != (m0, d0, x0, f0) {
            v.streams_bad += 1;
        }
        if g.closed_estimates != Some(n as i64) {
            v.closed_count_mismatch += 1;
        }
    }
    let _ = conn.close().await;
    Ok(v)
}

// ---------------------------------------------------------------------------------------------
// The run

fn stats_of(v: &[f64]) -> Value {
    if v.is_empty() {
        return Value::Null;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| s[((p * (s.len() - 1) as f64).round()) as usize];
    json!({"n": s.len(), "min": s[0], "p50": q(0.5), "p95": q(0.95), "max": s[s.len() - 1]})
}

fn sum_maps<'a>(it: impl Iterator<Item = &'a BTreeMap<String, u64>>) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for m in it {
        for (k, v) in m {
            *out.entry(k.clone()).or_default() += v;
        }
    }
    out
}

async fn run(cfg: Config) -> Result<(), String> {
    let (nofile, nofile_max) = raise_nofile();
    println!("open-files limit: {nofile} (hard {nofile_max})");
    if (nofile as usize) < cfg.gateways + cfg.operators + 64 {
        println!("warning: the open-files limit is low for this many sockets; try ulimit -n 8192");
    }
    let bin = server_binary()?;
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let out_dir = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest.join("target"))
        .join("soak");
    std::fs::create_dir_all(&out_dir).map_err(|e| e.to_string())?;
    let stamp = unix_now();
    let dir = std::env::temp_dir().join(format!("posetrack-soak-{}-{stamp}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let db = dir.join("posetrack.db");
    let log = out_dir.join(format!("server-{stamp}.log"));
    let bind = format!("127.0.0.1:{}", free_port());
    println!(
        "server: {} serve --db {} --bind {bind} (log {})",
        bin.display(),
        db.display(),
        log.display()
    );
    let trial = Trial::load(&cfg.data, &cfg.replay)?;
    let (b2, d2, bind2, l2) = (bin.clone(), db.clone(), bind.clone(), log.clone());
    let server = tokio::task::spawn_blocking(move || start_server(&b2, &d2, &bind2, &l2))
        .await
        .map_err(|e| e.to_string())??;
    let admin = server
        .token
        .clone()
        .ok_or("the fresh database printed no admin token")?;
    let mut addr = server.addr.clone();
    let base = format!("http://{addr}");
    println!("server listening on {base} (pid {})", server.child.id());
    let params = SetupParams {
        subjects: cfg.gateways,
        data: &cfg.data,
        train: &cfg.train,
        clusters: cfg.clusters,
        restarts: cfg.restarts,
        concurrency: cfg.setup_concurrency,
        label: "soak",
    };
    let su = setup(&params, &base, &admin).await?;
    println!(
        "setup: {} subjects with a model each in {:.1} s (uploads {:.1} s, then training {:.1} s more)",
        su.subjects.len(),
        su.total_s,
        su.upload_s,
        su.train_s
    );

    let t0 = Instant::now() + Duration::from_secs(3600);
    let sh = Rc::new(Shared {
        cfg: cfg.clone(),
        trial,
        ws_base: RefCell::new(format!("ws://{addr}")),
        gateway_token: su.gateway_token.clone(),
        operator_token: su.operator_token.clone(),
        t0: Cell::new(t0),
        started: Cell::new(false),
        opened: Cell::new(0),
        open_s: Cell::new(0.0),
        killed_at: Cell::new(None),
        server_pid: Cell::new(server.child.id()),
        answered: RefCell::new(Vec::new()),
        sent: RefCell::new(Vec::new()),
        lat_send: RefCell::new([Hist::new(), Hist::new(), Hist::new()]),
        lat_sched: RefCell::new([Hist::new(), Hist::new(), Hist::new()]),
        stop: Cell::new(false),
        gateways_done: Cell::new(0),
    });
    println!(
        "streaming: {} gateways x {} Hz (batches of {}) for {} s, {} operators, kill {}",
        cfg.gateways,
        cfg.rate_hz,
        cfg.batch,
        cfg.duration_s,
        cfg.operators,
        cfg.kill_at_s
            .map(|k| format!("at {k} s"))
            .unwrap_or("none".into())
    );
    let mon = tokio::task::spawn_local(monitor(sh.clone()));
    let ops: Vec<_> = (0..cfg.operators)
        .map(|_| tokio::task::spawn_local(operator(sh.clone())))
        .collect();
    let gws: Vec<_> = su
        .subjects
        .iter()
        .enumerate()
        .map(|(g, &s)| tokio::task::spawn_local(gateway(sh.clone(), g, s)))
        .collect();

    // Wait for every gateway's open (each gives up after 60 s), then start the schedule.
    let ot = Instant::now();
    while sh.opened.get() < cfg.gateways && ot.elapsed() < Duration::from_secs(90) {
        sleep(Duration::from_millis(20)).await;
    }
    let open_s = ot.elapsed().as_secs_f64();
    sh.open_s.set(open_s);
    let t0 = Instant::now() + Duration::from_millis(500);
    sh.t0.set(t0);
    sh.started.set(true);
    println!(
        "{} of {} gateway streams opened in {open_s:.2} s; schedule starts",
        sh.opened.get(),
        cfg.gateways
    );
    // Progress every 10 s, and the kill.
    let mut server = Some(server);
    let mut restart: Option<Value> = None;
    let mut next_report = t0 + Duration::from_secs(WINDOW_S);
    let mut kill_at = cfg.kill_at_s.map(|k| t0 + Duration::from_secs_f64(k));
    while sh.gateways_done.get() < cfg.gateways {
        let wake = kill_at.map_or(next_report, |k| k.min(next_report));
        tokio::time::sleep_until(wake.min(Instant::now() + Duration::from_millis(500)).into())
            .await;
        let now = Instant::now();
        if now >= next_report {
            let w = ((next_report - t0).as_secs() / WINDOW_S) as usize - 1;
            let a = sh.answered.borrow().get(w).copied().unwrap_or(0);
            let s = sh.sent.borrow().get(w).copied().unwrap_or(0);
            println!(
                "  t = {:>4} s: {:>8.0} estimates/s answered, {:>8.0} samples/s first sent, gateways done {}",
                (next_report - t0).as_secs(),
                a as f64 / WINDOW_S as f64,
                s as f64 / WINDOW_S as f64,
                sh.gateways_done.get()
            );
            next_report += Duration::from_secs(WINDOW_S);
        }
        if let Some(k) = kill_at
            && now >= k
        {
            kill_at = None;
            let mut s = server.take().expect("the server runs");
            let killed = Instant::now();
            sh.killed_at.set(Some(killed));
            sh.server_pid.set(0);
            let (bin2, db2, log2, bind2) = (bin.clone(), db.clone(), log.clone(), bind.clone());
            let res = tokio::task::spawn_blocking(move || {
                let _ = s.child.kill(); // SIGKILL
                let st = s.child.wait().map(|s| s.to_string()).unwrap_or_default();
                let dead = Instant::now();
                let mut r = start_server(&bin2, &db2, &bind2, &log2);
                let mut same_port = true;
                if r.is_err() {
                    // The port may be unavailable a moment; try once more, then another port.
                    std::thread::sleep(Duration::from_secs(1));
                    r = start_server(&bin2, &db2, &bind2, &log2);
                    if r.is_err() {
                        same_port = false;
                        let b = format!("127.0.0.1:{}", free_port());
                        r = start_server(&bin2, &db2, &b, &log2);
                    }
                }
                (st, dead, Instant::now(), same_port, r)
            })
            .await
            .map_err(|e| e.to_string())?;
            let (status, dead, up, same_port, r) = res;
            let s2 = r.map_err(|e| format!("restart failed: {e}"))?;
            if s2.token.is_some() {
                println!("warning: the restarted server printed an admin token");
            }
            addr = s2.addr.clone();
            *sh.ws_base.borrow_mut() = format!("ws://{addr}");
            sh.server_pid.set(s2.child.id());
            println!(
                "  KILL at t = {:.1} s ({status}); restarted on {addr} in {:.2} s (pid {})",
                (killed - t0).as_secs_f64(),
                (up - killed).as_secs_f64(),
                s2.child.id()
            );
            restart = Some(json!({
                "killed_at_s": (killed - t0).as_secs_f64(),
                "exit_status": status,
                "dead_after_s": (dead - killed).as_secs_f64(),
                "listening_after_s": (up - killed).as_secs_f64(),
                "same_port": same_port,
            }));
            server = Some(s2);
        }
    }
    let mut gws_out = Vec::new();
    for h in gws {
        gws_out.push(h.await.map_err(|e| e.to_string())?);
    }
    let streaming_s = t0.elapsed().as_secs_f64();
    sh.stop.set(true);
    let mut ops_out = Vec::new();
    for h in ops {
        ops_out.push(h.await.map_err(|e| e.to_string())?);
    }
    let res = mon.await.map_err(|e| e.to_string())?;
    let srv = server.take().expect("the server runs");
    let (stop_status, stop_s) = tokio::task::spawn_blocking(move || stop_server(srv))
        .await
        .map_err(|e| e.to_string())?;
    println!("server stopped with SIGTERM in {stop_s:.2} s ({stop_status})");
    let vt = Instant::now();
    let ver = verify(&db, &gws_out, &sh.trial).await;
    let verify_s = vt.elapsed().as_secs_f64();
    if !cfg.keep_db {
        let _ = std::fs::remove_dir_all(&dir);
    }
    report(
        &cfg,
        &sh,
        &su,
        &gws_out,
        &ops_out,
        &res,
        restart,
        ver,
        verify_s,
        streaming_s,
        stop_status,
        stop_s,
        &out_dir,
        stamp,
        &db,
    )
}

#[allow(clippy::too_many_arguments)]
fn report(
    cfg: &Config,
    sh: &Shared,
    su: &SetupOut,
    gws: &[Gw],
    ops: &[Op],
    res: &[ResSample],
    restart: Option<Value>,
    ver: Result<Verify, String>,
    verify_s: f64,
    streaming_s: f64,
    stop_status: String,
    stop_s: f64,
    out_dir: &Path,
    stamp: u64,
    db: &Path,
) -> Result<(), String> {
    let total = (cfg.rate_hz * cfg.duration_s).round() as u64;
    let sum = |f: &dyn Fn(&Gw) -> u64| gws.iter().map(f).sum::<u64>();
    let answered = sum(&|g| g.hwm);
    let windows: Vec<f64> = sh
        .answered
        .borrow()
        .iter()
        .map(|&a| a as f64 / WINDOW_S as f64)
        .collect();
    let sent_w: Vec<f64> = sh
        .sent
        .borrow()
        .iter()
        .map(|&a| a as f64 / WINDOW_S as f64)
        .collect();
    let lat_send = sh.lat_send.borrow();
    let lat_sched = sh.lat_sched.borrow();
    let mut all_send = lat_send[0].clone();
    all_send.merge(&lat_send[1]);
    all_send.merge(&lat_send[2]);
    let mut all_sched = lat_sched[0].clone();
    all_sched.merge(&lat_sched[1]);
    all_sched.merge(&lat_sched[2]);
    let mut after_send = lat_send[1].clone();
    after_send.merge(&lat_send[2]);
    let mut after_sched = lat_sched[1].clone();
    after_sched.merge(&lat_sched[2]);
    let killed = sh.killed_at.get();
    let since_kill = |i: Option<Instant>| -> Option<f64> {
        Some(i?.saturating_duration_since(killed?).as_secs_f64())
    };
    let resumed: Vec<f64> = gws
        .iter()
        .filter_map(|g| since_kill(g.resumed_at))
        .collect();
    let first_est: Vec<f64> = gws
        .iter()
        .filter_map(|g| since_kill(g.first_est_after_resume))
        .collect();
    let recovered: Vec<f64> = gws
        .iter()
        .filter_map(|g| since_kill(g.recovered_at))
        .collect();
    let resumed_gws: Vec<&Gw> = gws.iter().filter(|g| g.resumed_at.is_some()).collect();
    let durable_support = {
        let yes = gws.iter().filter(|g| g.durable_seen == Some(true)).count();
        let no = gws.iter().filter(|g| g.durable_seen == Some(false)).count();
        json!({"gateways_told_durable_seq": yes, "gateways_never_told": no})
    };
    let lag_n: u64 = sum(&|g| g.durable_lag_n);
    let lag_mean = if lag_n > 0 {
        gws.iter().map(|g| g.durable_lag_sum).sum::<f64>() / lag_n as f64
    } else {
        f64::NAN
    };
    let errors = sum_maps(gws.iter().map(|g| &g.errors));
    let disconnects = sum_maps(gws.iter().map(|g| &g.disconnects));
    let mut final_closes = BTreeMap::<String, u64>::new();
    for g in gws {
        *final_closes
            .entry(g.final_close.clone().unwrap_or("none".into()))
            .or_default() += 1;
    }
    let fatal: Vec<String> = gws
        .iter()
        .filter_map(|g| g.fatal.as_ref().map(|f| format!("gateway {}: {f}", g.g)))
        .collect();
    let op_sum = |f: &dyn Fn(&Op) -> u64| ops.iter().map(f).sum::<u64>();
    let res_json: Vec<Value> = res
        .iter()
        .map(|r| {
            json!({"t_s": r.t_s, "server_rss_mb": r.server_rss_mb, "server_cpu_pct": r.server_cpu_pct,
                   "generator_rss_mb": r.gen_rss_mb, "generator_cpu_pct": r.gen_cpu_pct,
                   "machine_cpu_pct": r.machine_cpu_pct, "loadavg_1m": r.loadavg_1m})
        })
        .collect();
    let rss: Vec<f64> = res.iter().filter_map(|r| r.server_rss_mb).collect();
    let cpu: Vec<f64> = res.iter().filter_map(|r| r.server_cpu_pct).collect();
    let gcpu: Vec<f64> = res.iter().map(|r| r.gen_cpu_pct).collect();
    let mcpu: Vec<f64> = res.iter().filter_map(|r| r.machine_cpu_pct).collect();
    // What other processes used: the machine minus the server and the generator.
    let others: Vec<f64> = res
        .iter()
        .filter_map(|r| Some(r.machine_cpu_pct? - r.server_cpu_pct? - r.gen_cpu_pct))
        .collect();
    let load: Vec<f64> = res.iter().filter_map(|r| r.loadavg_1m).collect();
    let ver_json = match &ver {
        Ok(v) => json!({
            "streams_checked": v.streams_checked, "streams_in_db": v.streams_in_db,
            "streams_closed_in_db": v.streams_closed_in_db, "rows_in_db": v.rows_in_db,
            "expected_rows": v.expected_rows, "missing": v.missing, "duplicated": v.duplicated,
            "extra_beyond_answered": v.extra, "differing_from_received": v.differing,
            "stored_not_received": v.stored_not_received,
            "t_differing_from_sent": v.t_differing, "streams_with_problems": v.streams_bad,
            "closed_count_mismatch": v.closed_count_mismatch, "examples": v.examples,
            "seconds": verify_s,
        }),
        Err(e) => json!({"error": e}),
    };
    let j = json!({
        "config": {
            "gateways": cfg.gateways, "rate_hz": cfg.rate_hz, "duration_s": cfg.duration_s,
            "operators": cfg.operators, "kill_at_s": cfg.kill_at_s, "batch": cfg.batch,
            "window_s": cfg.window_s, "drain_s": cfg.drain_s, "train": cfg.train,
            "replay": cfg.replay, "replay_frames": sh.trial.nframes(),
            "clusters": cfg.clusters, "kmeans_restarts": cfg.restarts,
            "samples_per_gateway": total,
        },
        "machine": {
            "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
            "model": std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|c| c.lines()
                .find_map(|l| l.strip_prefix("model name").map(|m| m.trim_start_matches([' ', '\t', ':']).to_string()))),
        },
        "setup": {"seconds": su.total_s, "uploads_and_queueing_s": su.upload_s, "training_after_s": su.train_s},
        "streams_opened_in_s": sh.open_s.get(),
        "streaming_s": streaming_s,
        "throughput": {
            "answered_estimates": answered,
            "expected_estimates": total * cfg.gateways as u64,
            "answered_per_s_10s_windows": windows,
            "first_sent_per_s_10s_windows": sent_w,
            "messages_sent": sum(&|g| g.msgs_sent),
            "samples_first_sent": sum(&|g| g.samples_first_sent),
            "samples_resent": sum(&|g| g.samples_resent),
            "samples_delayed": sum(&|g| g.delayed),
            "max_delay_ms": gws.iter().map(|g| g.max_delay).max().unwrap_or_default().as_secs_f64() * 1000.0,
            "undelivered": sum(&|g| g.undelivered),
        },
        "latency_send_to_estimate": {
            "all": all_send.json(), "before_kill": lat_send[0].json(), "after_kill": after_send.json(),
            "after_kill_recovered": lat_send[2].json(),
        },
        "latency_schedule_to_estimate": {
            "all": all_sched.json(), "before_kill": lat_sched[0].json(), "after_kill": after_sched.json(),
            "after_kill_recovered": lat_sched[2].json(),
        },
        "errors": errors,
        "out_of_order": sum(&|g| g.out_of_order),
        "t_mismatch_on_receipt": sum(&|g| g.t_mismatch),
        "disconnects": disconnects,
        "final_close": final_closes,
        "fatal": fatal,
        "fault": {
            "restart": restart,
            "durable_seq": durable_support,
            "durable_lag_samples": {"mean": lag_mean, "max": gws.iter().map(|g| g.durable_lag_max).max().unwrap_or(0)},
            "gateways_resumed": resumed_gws.len(),
            "reconnect_attempts_failed": sum(&|g| g.connect_failures),
            "resume_ahead_of_sent": sum(&|g| g.resume_ahead),
            "resume_behind_kept": sum(&|g| g.resume_behind_kept),
            "inflight_at_crash": stats_of(&resumed_gws.iter().filter_map(|g| g.inflight_at_crash.map(|x| x as f64)).collect::<Vec<_>>()),
            "kept_at_crash": stats_of(&resumed_gws.iter().filter_map(|g| g.kept_at_crash.map(|x| x as f64)).collect::<Vec<_>>()),
            "resent_per_gateway": stats_of(&resumed_gws.iter().map(|g| g.samples_resent as f64).collect::<Vec<_>>()),
            "answered_before_crash_not_stored": stats_of(&resumed_gws.iter().filter_map(|g| Some(g.hwm_at_crash? as f64 - g.resume_next_seq? as f64)).collect::<Vec<_>>()),
            "replayed_identical": sum(&|g| g.replay_identical),
            "replayed_differing": sum(&|g| g.replay_differing),
            "seconds_from_kill_to_resumed": stats_of(&resumed),
            "seconds_from_kill_to_first_estimate": stats_of(&first_est),
            "seconds_from_kill_to_recovered": stats_of(&recovered),
        },
        "operators": {
            "sockets": cfg.operators,
            "estimates_before_kill": op_sum(&|o| o.estimates[0]),
            "estimates_after_kill": op_sum(&|o| o.estimates[1]),
            "lagged_messages": op_sum(&|o| o.lagged_msgs[0] + o.lagged_msgs[1]),
            "missed_in_lagged": op_sum(&|o| o.missed[0] + o.missed[1]),
            "snapshots": op_sum(&|o| o.snapshots),
            "connects": op_sum(&|o| o.connects),
            "disconnects": sum_maps(ops.iter().map(|o| &o.disconnects)),
        },
        "resources": {
            "server_rss_mb": stats_of(&rss), "server_cpu_pct": stats_of(&cpu),
            "generator_cpu_pct": stats_of(&gcpu), "machine_cpu_pct": stats_of(&mcpu),
            "other_processes_cpu_pct": stats_of(&others), "loadavg_1m": stats_of(&load),
            "cpu_note": "percent of one CPU; the machine has `machine.cpus` of them",
            "samples": res_json,
        },
        "shutdown": {"status": stop_status, "seconds": stop_s},
        "verification": ver_json,
        "database": db.display().to_string(),
    });
    let out = cfg
        .out
        .clone()
        .unwrap_or_else(|| out_dir.join(format!("soak-{stamp}.json")));
    std::fs::write(
        &out,
        serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?,
    )
    .map_err(|e| format!("{}: {e}", out.display()))?;

    // The human-readable report.
    let p = |v: &Value| serde_json::to_string(v).unwrap_or_default();
    println!("\n==== soak report ====");
    println!(
        "config: {} gateways x {} Hz, batch {}, {} s, {} operators, kill {:?}, window {} s, trial {} ({} frames)",
        cfg.gateways,
        cfg.rate_hz,
        cfg.batch,
        cfg.duration_s,
        cfg.operators,
        cfg.kill_at_s,
        cfg.window_s,
        cfg.replay,
        sh.trial.nframes()
    );
    println!("setup: {:.1} s; streaming {:.1} s", su.total_s, streaming_s);
    println!(
        "answered {} of {} samples ({} undelivered); {} resent, {} delayed (held > 1 period), max delay {:.1} ms",
        answered,
        total * cfg.gateways as u64,
        j["throughput"]["undelivered"],
        j["throughput"]["samples_resent"],
        j["throughput"]["samples_delayed"],
        j["throughput"]["max_delay_ms"].as_f64().unwrap_or(0.0)
    );
    println!(
        "answered/s per 10 s window: {}",
        windows
            .iter()
            .map(|w| format!("{w:.0}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!("latency send -> estimate:");
    println!("  all          {}", all_send.line());
    println!("  before kill  {}", lat_send[0].line());
    println!("  after kill   {}", after_send.line());
    println!("  recovered    {}", lat_send[2].line());
    println!("latency schedule -> estimate (includes holding):");
    println!("  all          {}", all_sched.line());
    println!("  before kill  {}", lat_sched[0].line());
    println!("  after kill   {}", after_sched.line());
    println!(
        "errors {}; out of order {}; t mismatches {}",
        p(&j["errors"]),
        j["out_of_order"],
        j["t_mismatch_on_receipt"]
    );
    println!(
        "disconnects {}; final close {}",
        p(&j["disconnects"]),
        p(&j["final_close"])
    );
    if !fatal.is_empty() {
        println!("gave up: {} gateways, e.g. {}", fatal.len(), fatal[0]);
    }
    println!("fault: {}", p(&j["fault"]));
    println!("operators: {}", p(&j["operators"]));
    println!(
        "server RSS MB {}; server CPU % {}; generator CPU % {}",
        p(&j["resources"]["server_rss_mb"]),
        p(&j["resources"]["server_cpu_pct"]),
        p(&j["resources"]["generator_cpu_pct"])
    );
    println!(
        "machine CPU % {}; other processes CPU % {}; load average {}",
        p(&j["resources"]["machine_cpu_pct"]),
        p(&j["resources"]["other_processes_cpu_pct"]),
        p(&j["resources"]["loadavg_1m"])
    );
    println!(
        "server RSS over time (MB, every 5 s): {}",
        res.iter()
            .map(|r| r
                .server_rss_mb
                .map(|m| format!("{m:.0}"))
                .unwrap_or("-".into()))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!("shutdown: {} in {:.2} s", j["shutdown"]["status"], stop_s);
    println!("verification: {}", p(&j["verification"]));
    println!("summary written to {}", out.display());
    Ok(())
}

fn main() {
    let cfg = match parse_args() {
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
    let local = tokio::task::LocalSet::new();
    if let Err(e) = local.block_on(&rt, run(cfg)) {
        eprintln!("soak: {e}");
        std::process::exit(1);
    }
}
