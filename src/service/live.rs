//! Live tracking state: the streams (one tracker each), the latest position per subject, the
//! fan-out to operators, and the batched writer of estimates.
//!
//! A gateway's estimate goes (1) back to the gateway, (2) into the latest-position map, (3) onto a
//! broadcast channel that operators read (a slow operator lags and skips ahead; the sender never
//! waits), and (4) onto the writer's queue, which stores estimates in batched transactions.

use super::metrics::Metrics;
use crate::core::model::TranslationModel;
use crate::core::session::Orientation;
use crate::core::tracker::TrackerState;
use crate::core::tracker::{Estimate, Tracker};
use crate::storage::{BlockCutter, BlockWrite, CheckpointRow, EstimateRow, Packed, Store};
use serde::Serialize;
use std::collections::HashMap;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;
use tokio::sync::{broadcast, mpsc, oneshot};
use utoipa::ToSchema;

/// Capacity of the operators' broadcast channel, in estimates.
pub const LIVE_CAPACITY: usize = 4096;
/// Capacity of the operators' alert channel, in changes (an operator that falls this far behind
/// gets the open alerts again).
pub const ALERT_CAPACITY: usize = 1024;
/// Gateway messages queued for the writer at most: with single samples 65,536 estimates, about
/// 0.65 s of 1000 gateways at 100 Hz. A message that finds the queue full is shed (the gateway
/// is told), never waits.
pub const WRITER_QUEUE: usize = 1 << 16;
/// How long the writer gathers estimates before it stores them: each stream's estimates of
/// that time become one block (25 at 100 Hz), one row instead of 25, and `durable_seq` lags the
/// newest answer by about this much plus the commit.
pub const FLUSH_EVERY: Duration = Duration::from_millis(250);
/// Pending estimates that make the writer store at once (a burst, e.g. resumed gateways
/// replaying what they kept).
const FLUSH_AT: usize = 1 << 16;
/// How often the writer takes what is queued.
const DRAIN_EVERY: Duration = Duration::from_millis(10);
/// How long [`LiveHub::flush`] waits for the writer at most.
pub const FLUSH_WAIT: Duration = Duration::from_secs(10);

/// A subject's position as the service reports it.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize, ToSchema)]
pub struct Position {
    pub subject_id: i64,
    // Shared with the stream (a reference count per estimate, not a copy of the id).
    #[schema(value_type = String)]
    pub stream_id: Arc<str>,
    /// Index of the estimate in its stream (0 for the first sample).
    pub seq: i64,
    pub model_version: i64,
    /// Sample time, seconds (the gateway's clock).
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// Radians in `[-pi, pi]`.
    pub heading: f64,
    /// The cluster chosen for the interval ending here; `null` on a stream's first sample or a gap.
    pub cluster: Option<u32>,
    /// True when the interval ending here was a gap (not integrated).
    pub gap: bool,
    /// The radial RMS horizontal error the model expects, metres: `sqrt(cov[0] + cov[2])`
    /// (0 for a model without an error model, and for estimates stored before it existed).
    #[schema(minimum = 0.0)]
    pub sigma_m: f64,
    /// Horizontal position covariance `[xx, xy, yy]`, m^2, in the map frame.
    #[schema(min_items = 3, max_items = 3)]
    pub cov: [f64; 3],
    /// How unlike training the posture change is: its distance to the nearest cluster centre
    /// over that cluster's RMS member distance (0 on a stream's first sample and on gaps).
    #[schema(minimum = 0.0)]
    pub novelty: f64,
    /// `novelty` above the model's threshold: the posture change is unlike anything trained on,
    /// so the estimate is less trustworthy than `sigma_m` says.
    pub novel: bool,
    /// The subject's posture at this sample, live only (absent from history, and for models
    /// whose devices do not cover the pelvis and legs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posture: Option<super::safety::PostureView>,
}

impl Position {
    pub fn from_row(r: &EstimateRow, model_version: i64) -> Position {
        Position {
            subject_id: r.subject_id,
            stream_id: Arc::from(r.stream_id.as_str()),
            seq: r.seq,
            model_version,
            t: r.t,
            x: r.x,
            y: r.y,
            z: r.z,
            heading: r.heading,
            cluster: r.cluster.map(|c| c as u32),
            gap: r.gap,
            sigma_m: r.sigma_m,
            cov: r.cov,
            novelty: r.novelty,
            novel: r.novel,
            posture: None,
        }
    }
    /// The values a block stores.
    pub fn packed(&self) -> Packed {
        Packed {
            t: self.t,
            x: self.x,
            y: self.y,
            z: self.z,
            heading: self.heading,
            cluster: self.cluster,
            gap: self.gap,
            cov: self.cov,
            sigma_m: self.sigma_m,
            novelty: self.novelty,
            novel: self.novel,
        }
    }
}

/// One stream's tracker and counters. A gateway connection owns it while attached; `owner` is
/// the connection's generation, so a reconnecting gateway takes a stream over and the stale
/// connection notices. [`DETACHED`] while no connection has it (the gateway went away and may
/// resume, here or on another replica).
pub struct StreamCore {
    pub id: Arc<str>,
    /// The stream's integer key in storage.
    pub num: i64,
    pub subject_id: i64,
    pub model_version: i64,
    pub model: Arc<TranslationModel>,
    pub tracker: Tracker,
    /// Sequence number of the next estimate.
    pub next_seq: i64,
    pub last: Option<Position>,
    pub owner: u64,
    /// The newest seq of this stream that is stored (with its checkpoint); -1 when none is.
    /// Written by the writer after each commit, read for every reply to the gateway.
    pub durable: Arc<AtomicI64>,
    /// Lateness reference: the smallest `arrival - t` seen (seconds, arrival on the hub's
    /// clock), allowed to creep up by [`CLOCK_DRIFT`] so a gateway clock running slow is not
    /// taken for lateness. `None` before the first sample of this attachment.
    pub clock: Option<(f64, f64)>,
    /// Protocol 2's state (device map, alignment, AHRS, calibration); `None` for protocol 1.
    pub v2: Option<Box<super::gateway_v2::V2Stream>>,
    /// Posture and alerts.
    pub safety: super::safety::Safety,
}

/// [`StreamCore::owner`] of a stream no connection is attached to (generations start at 1).
pub const DETACHED: u64 = 0;

/// Gateway clock drift the lateness reference follows: 1,000 ppm, ten times a typical crystal's
/// tolerance, so a real backlog (seconds within seconds) is never mistaken for drift.
pub const CLOCK_DRIFT: f64 = 1e-3;

impl StreamCore {
    /// How late a sample of time `t` arriving at `now` (hub clock, s) is, against the stream's
    /// earliest arrivals; updates the reference.
    pub fn lateness(&mut self, now: f64, t: f64) -> f64 {
        let offset = now - t;
        let reference = match self.clock {
            None => offset,
            Some((at, min)) => (min + CLOCK_DRIFT * (now - at).max(0.0)).min(offset),
        };
        self.clock = Some((now, reference));
        offset - reference
    }

    /// Turns a tracker estimate of a sample with `orientations`, arrived at hub time
    /// `arrived`, into the next position of the stream, and feeds it to the safety state.
    pub fn position(
        &mut self,
        e: &Estimate,
        orientations: &[Orientation],
        arrived: f64,
    ) -> Position {
        let posture = self.safety.observe(
            &self.model.features.devices,
            orientations,
            e.t,
            e.position,
            e.novel,
            arrived,
        );
        let p = Position {
            subject_id: self.subject_id,
            stream_id: self.id.clone(),
            seq: self.next_seq,
            model_version: self.model_version,
            t: e.t,
            x: e.position[0],
            y: e.position[1],
            z: e.position[2],
            heading: e.heading,
            cluster: e.cluster,
            gap: e.gap,
            sigma_m: e.sigma_m,
            cov: e.cov,
            novelty: e.novelty,
            novel: e.novel,
            posture,
        };
        self.next_seq += 1;
        self.last = Some(p.clone());
        p
    }
}

/// One gateway message's estimates for the writer, with the tracker's state after the last.
pub struct Unit {
    /// The stream's `num`.
    pub stream: i64,
    pub subject_id: i64,
    pub first_seq: i64,
    pub estimates: Vec<Packed>,
    pub state: TrackerState,
    pub durable: Arc<AtomicI64>,
}

pub enum WriterMsg {
    Unit(Unit),
    Flush(oneshot::Sender<()>),
}

/// A reserved place in the writer's queue: taken before a message is stepped, so a message is
/// either refused whole (shed) or stepped, answered and stored.
pub struct WriterPermit<'a>(mpsc::Permit<'a, WriterMsg>);

impl WriterPermit<'_> {
    /// Queues a unit for the writer in the reserved place (never waits). Called under the
    /// stream's lock, so a stream's units reach the writer in seq order even when a resumed
    /// connection takes the stream over from a stale one.
    pub fn send(self, unit: Unit) {
        self.0.send(WriterMsg::Unit(unit));
    }
}

/// What a replica sends the others ([`super::bus`]).
#[derive(Clone, Debug)]
pub enum Outbound {
    Position(Arc<Position>),
    Control(super::bus::Control),
}

/// The live hub.
pub struct LiveHub {
    live: broadcast::Sender<Arc<Position>>,
    /// Alert changes, to the operators (rare: a full channel means an operator stalled).
    alerts: broadcast::Sender<Arc<super::alerts::AlertNotice>>,
    /// Wakes [`super::sites::reload`]: a site or zone changed (here or on another replica).
    sites: Arc<tokio::sync::Notify>,
    /// To the other replicas, when there are any (`--nats`).
    outbox: std::sync::OnceLock<mpsc::Sender<Outbound>>,
    /// Positions the outbox could not take (NATS behind): `posetrack_nats_outbox_dropped`.
    outbox_dropped: prometheus_client::metrics::counter::Counter,
    latest: RwLock<HashMap<i64, Position>>,
    streams: Mutex<HashMap<String, Arc<Mutex<StreamCore>>>>,
    writer: mpsc::Sender<WriterMsg>,
    /// Wakes the writer for a flush request.
    wake: Arc<tokio::sync::Notify>,
    generation: std::sync::atomic::AtomicU64,
    /// The hub's clock (lateness, shedding).
    epoch: std::time::Instant,
    /// Hub-clock milliseconds of the last shed sample (0: none yet).
    last_shed_ms: std::sync::atomic::AtomicU64,
    load: LoadWindow,
}

/// Whether the service is behind: more than [`BEHIND_SHARE`] of the gateway messages of the last
/// full second were late. A late message is shed only then, so one gateway's network stall
/// (its samples arrive late in a burst) never loses that gateway's samples: only the service's
/// own backlog, which makes every stream late, does.
struct LoadWindow {
    start_ms: std::sync::atomic::AtomicU64,
    msgs: std::sync::atomic::AtomicU64,
    late: std::sync::atomic::AtomicU64,
    behind: std::sync::atomic::AtomicBool,
}

/// See [`LoadWindow`]: a tenth of the messages.
pub const BEHIND_SHARE: f64 = 0.1;
/// Messages a second must have before it can count as behind.
const BEHIND_MIN_MESSAGES: u64 = 100;

impl LiveHub {
    /// Starts the hub and its writer task; `latest` seeds the latest positions (from storage).
    pub fn start(
        store: Store,
        latest: Vec<Position>,
        metrics: Arc<Metrics>,
    ) -> (Arc<LiveHub>, tokio::task::JoinHandle<()>) {
        let (live, _) = broadcast::channel(LIVE_CAPACITY);
        let (writer, rx) = mpsc::channel(WRITER_QUEUE);
        // The writer runs on a thread of its own ("pt-writer", with its own single-threaded
        // runtime): as one task among a thousand busy connection tasks it would get a turn only
        // once per round of the workers' run queues, which under load is longer than its queue
        // lasts. Not a blocking-pool thread: its lowered priority must not pass to other work.
        // The returned handle (a blocking task joining it) ends when the writer does.
        let wake = Arc::new(tokio::sync::Notify::new());
        let writer_wake = wake.clone();
        let outbox_dropped = metrics.nats_outbox_dropped.clone();
        let run = move || match tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            Ok(rt) => {
                lower_priority(WRITER_NICE);
                rt.block_on(run_writer(store, rx, writer_wake, metrics))
            }
            Err(e) => tracing::error!(error = %e, "the estimate writer could not start"),
        };
        let handle = tokio::task::spawn_blocking(move || {
            match std::thread::Builder::new()
                .name("pt-writer".into())
                .spawn(run)
            {
                Ok(t) => {
                    if t.join().is_err() {
                        tracing::error!("the estimate writer panicked");
                    }
                }
                Err(e) => tracing::error!(error = %e, "the estimate writer could not start"),
            }
        });
        let hub = LiveHub {
            live,
            alerts: broadcast::channel(ALERT_CAPACITY).0,
            sites: Arc::new(tokio::sync::Notify::new()),
            outbox: std::sync::OnceLock::new(),
            outbox_dropped,
            latest: RwLock::new(latest.into_iter().map(|p| (p.subject_id, p)).collect()),
            streams: Mutex::new(HashMap::new()),
            writer,
            wake,
            generation: std::sync::atomic::AtomicU64::new(1),
            epoch: std::time::Instant::now(),
            last_shed_ms: std::sync::atomic::AtomicU64::new(0),
            load: LoadWindow {
                start_ms: Default::default(),
                msgs: Default::default(),
                late: Default::default(),
                behind: Default::default(),
            },
        };
        (Arc::new(hub), handle)
    }

    /// A fresh connection generation.
    pub fn next_generation(&self) -> u64 {
        self.generation
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    }

    /// Registers a stream.
    pub fn insert_stream(&self, core: StreamCore) -> Arc<Mutex<StreamCore>> {
        let id = core.id.to_string();
        let arc = Arc::new(Mutex::new(core));
        self.streams
            .lock()
            .expect("streams lock")
            .insert(id, arc.clone());
        arc
    }

    /// A stream held in memory.
    pub fn stream(&self, id: &str) -> Option<Arc<Mutex<StreamCore>>> {
        self.streams.lock().expect("streams lock").get(id).cloned()
    }

    /// Forgets a closed stream.
    pub fn remove_stream(&self, id: &str) {
        self.streams.lock().expect("streams lock").remove(id);
    }

    /// An instant on the hub's clock, seconds (no clock read).
    pub fn secs_at(&self, at: std::time::Instant) -> f64 {
        at.saturating_duration_since(self.epoch).as_secs_f64()
    }

    /// A place in the writer's queue, or `None` when it is full (the message is then shed).
    pub fn reserve(&self) -> Option<WriterPermit<'_>> {
        self.writer.try_reserve().ok().map(WriterPermit)
    }

    /// Counts a gateway message (and whether it was late); returns whether the service is
    /// behind (see [`LoadWindow`]).
    /// `now` is the message's arrival on the hub's clock, seconds.
    pub fn note_message(&self, now: f64, late: bool) -> bool {
        let w = &self.load;
        let now = (now * 1e3) as u64;
        let start = w.start_ms.load(Ordering::Relaxed);
        if now >= start + 1000
            && w.start_ms
                .compare_exchange(start, now, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            let m = w.msgs.swap(0, Ordering::Relaxed);
            let l = w.late.swap(0, Ordering::Relaxed);
            let behind = m >= BEHIND_MIN_MESSAGES && l as f64 > BEHIND_SHARE * m as f64;
            w.behind.store(behind, Ordering::Relaxed);
        }
        w.msgs.fetch_add(1, Ordering::Relaxed);
        if late {
            w.late.fetch_add(1, Ordering::Relaxed);
        }
        w.behind.load(Ordering::Relaxed)
    }

    /// Records that samples were shed now.
    pub fn note_shed(&self) {
        let ms = (self.epoch.elapsed().as_millis() as u64).max(1);
        self.last_shed_ms.fetch_max(ms, Ordering::Relaxed);
    }

    /// Whether samples were shed within `window`.
    pub fn shed_within(&self, window: Duration) -> bool {
        let last = self.last_shed_ms.load(Ordering::Relaxed);
        last > 0 && (self.epoch.elapsed().as_millis() as u64) < last + window.as_millis() as u64
    }

    /// Publishes one gateway message's positions: latest map and operators (the writer got them
    /// with [`WriterPermit::send`]). Never waits.
    pub fn publish(&self, positions: Vec<Position>) {
        let Some(last) = positions.last() else { return };
        self.latest
            .write()
            .expect("latest lock")
            .insert(last.subject_id, last.clone());
        let outbox = self.outbox.get();
        // Without an operator listening nor other replicas there is nothing to send (nor to
        // allocate).
        if self.live.receiver_count() == 0 && outbox.is_none() {
            return;
        }
        for p in positions {
            let p = Arc::new(p);
            if let Some(o) = outbox
                && o.try_send(Outbound::Position(p.clone())).is_err()
            {
                self.outbox_dropped.inc();
            }
            if self.live.receiver_count() > 0 {
                let _ = self.live.send(p);
            }
        }
    }

    /// Sends what this hub publishes to the other replicas too: the receiver gets every
    /// position (and control event) from now on. Once per hub; later calls get `None`.
    pub fn outbox(&self, capacity: usize) -> Option<mpsc::Receiver<Outbound>> {
        let (tx, rx) = mpsc::channel(capacity);
        self.outbox.set(tx).ok().map(|_| rx)
    }

    /// A position another replica published: into the latest view and to this replica's
    /// operators (never back to the others).
    pub fn publish_remote(&self, p: Position) {
        self.publish_remote_all(vec![p]);
    }

    /// [`LiveHub::publish_remote`] of a batch (one subject's positions in seq order), taking
    /// the latest view's lock once.
    ///
    /// A position of a stream a gateway is attached to *here* is dropped: this replica feeds
    /// that stream now, so another replica's copy is stale. That happens at a handover, when
    /// the dead replica's last publications reach this replica's bus (a thread of lower
    /// priority) after the resumed stream's first local positions: delivered, they would show
    /// the operators the stream going back and forth.
    pub fn publish_remote_all(&self, mut ps: Vec<Position>) {
        self.drop_fed_here(&mut ps);
        if ps.is_empty() {
            return;
        }
        {
            let mut latest = self.latest.write().expect("latest lock");
            // The last of each run of one subject is its latest.
            for (i, p) in ps.iter().enumerate() {
                if ps.get(i + 1).is_none_or(|n| n.subject_id != p.subject_id) {
                    latest.insert(p.subject_id, p.clone());
                }
            }
        }
        if self.live.receiver_count() > 0 {
            for p in ps {
                let _ = self.live.send(Arc::new(p));
            }
        }
    }

    /// Removes the positions of streams attached to a connection of this replica.
    fn drop_fed_here(&self, ps: &mut Vec<Position>) {
        let streams = self.streams.lock().expect("streams lock");
        if streams.is_empty() {
            return;
        }
        retain_not_fed(ps, |id| {
            streams
                .get(id)
                .is_some_and(|s| s.lock().map(|c| c.owner != DETACHED).unwrap_or(false))
        });
    }

    /// Waits until every estimate published before this call is stored.
    /// Gives up after [`FLUSH_WAIT`] (the database failing), logging it.
    pub async fn flush(&self) {
        let (tx, rx) = oneshot::channel();
        let wait = async {
            if self.writer.send(WriterMsg::Flush(tx)).await.is_ok() {
                self.wake.notify_one();
                let _ = rx.await;
            }
        };
        if tokio::time::timeout(FLUSH_WAIT, wait).await.is_err() {
            tracing::warn!("the estimate writer did not flush within {FLUSH_WAIT:?}");
        }
    }

    /// The latest position of a subject.
    pub fn latest(&self, subject_id: i64) -> Option<Position> {
        self.latest
            .read()
            .expect("latest lock")
            .get(&subject_id)
            .cloned()
    }

    /// The latest position of every subject, by subject id.
    pub fn latest_all(&self) -> Vec<Position> {
        let map = self.latest.read().expect("latest lock");
        let mut v: Vec<Position> = map.values().cloned().collect();
        v.sort_by_key(|p| p.subject_id);
        v
    }

    /// Gateway messages waiting for the writer.
    pub fn writer_queue_depth(&self) -> usize {
        self.writer.max_capacity() - self.writer.capacity()
    }

    /// Forgets a deleted subject, here and on the other replicas.
    pub fn forget_subject(&self, subject_id: i64) {
        self.forget_subject_here(subject_id);
        if let Some(o) = self.outbox.get() {
            let _ = o.try_send(Outbound::Control(super::bus::Control::SubjectDeleted {
                subject_id,
            }));
        }
    }

    /// Forgets a deleted subject on this replica only.
    pub fn forget_subject_here(&self, subject_id: i64) {
        self.latest
            .write()
            .expect("latest lock")
            .remove(&subject_id);
        self.streams.lock().expect("streams lock").retain(|_, s| {
            s.lock()
                .map(|s| s.subject_id != subject_id)
                .unwrap_or(false)
        });
    }

    /// Announces an alert change to the operators, here and on the other replicas.
    pub fn publish_alert(&self, notice: super::alerts::AlertNotice) {
        if let Some(o) = self.outbox.get()
            && o.try_send(Outbound::Control(super::bus::Control::Alert(Box::new(
                notice.clone(),
            ))))
            .is_err()
        {
            self.outbox_dropped.inc();
        }
        self.publish_alert_here(notice);
    }

    /// Announces an alert change to this replica's operators.
    pub fn publish_alert_here(&self, notice: super::alerts::AlertNotice) {
        let _ = self.alerts.send(Arc::new(notice));
    }

    /// Tells the other replicas that sites or zones changed (this one reloaded them).
    pub fn sites_changed(&self) {
        if let Some(o) = self.outbox.get() {
            let _ = o.try_send(Outbound::Control(super::bus::Control::SitesChanged));
        }
    }

    /// What [`super::sites::reload`] waits on.
    pub fn sites_notify(&self) -> Arc<tokio::sync::Notify> {
        self.sites.clone()
    }

    /// A receiver of every alert change.
    pub fn subscribe_alerts(&self) -> broadcast::Receiver<Arc<super::alerts::AlertNotice>> {
        self.alerts.subscribe()
    }

    /// Every stream held here (attached or waiting for a resume).
    pub fn streams(&self) -> Vec<Arc<Mutex<StreamCore>>> {
        self.streams
            .lock()
            .expect("streams lock")
            .values()
            .cloned()
            .collect()
    }

    /// A receiver of every new position.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Position>> {
        self.live.subscribe()
    }
}

/// Keeps the positions whose stream `fed` says is not fed here. A batch is one subject's run of
/// positions, so each stream is looked up once per run.
fn retain_not_fed(ps: &mut Vec<Position>, fed: impl Fn(&str) -> bool) {
    let mut last: Option<(Arc<str>, bool)> = None;
    ps.retain(|p| {
        if let Some((id, f)) = &last
            && *id == p.stream_id
        {
            return !*f;
        }
        let f = fed(&p.stream_id);
        last = Some((p.stream_id.clone(), f));
        !f
    });
}

/// Nice value of the writer's two threads (its own and its SQLite connection's). Storing is
/// background work with 250 ms of slack and a 65,536-message queue; the connection threads
/// answer gateways within milliseconds. When the cores are saturated the scheduler then runs the
/// connections first: at nice 5 a thread weighs 335 against 1024 (the kernel's table), enough
/// for the writer's ~20 % of a core beside two busy connection threads and a load generator,
/// while its bursts (a transaction every 250 ms, a WAL checkpoint every few MB) no longer delay
/// answers. Linux only; elsewhere the priorities stay as they are.
pub const WRITER_NICE: i32 = 5;

/// Lowers the calling thread, and the live writer's SQLite thread
/// ([`crate::storage::WRITER_THREAD`]), to `nice` (a thread may always lower its own
/// priority). Failures are logged, never fatal.
fn lower_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid has no arguments and cannot fail.
        let mut tids = vec![unsafe { libc::gettid() } as u32];
        if let Ok(dir) = std::fs::read_dir("/proc/self/task") {
            for e in dir.flatten() {
                let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
                if comm.trim_end() == crate::storage::WRITER_THREAD
                    && let Some(t) = e.file_name().to_str().and_then(|s| s.parse().ok())
                {
                    tids.push(t);
                }
            }
        }
        for tid in tids {
            set_nice(tid, nice);
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// Lowers the calling thread to `nice` (Linux; elsewhere nothing). Failures are logged.
pub(crate) fn lower_own_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid has no arguments and cannot fail.
    set_nice(unsafe { libc::gettid() } as u32, nice);
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

#[cfg(target_os = "linux")]
fn set_nice(tid: u32, nice: i32) {
    // SAFETY: setpriority only reads its integer arguments.
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) };
    if r != 0 {
        tracing::warn!(tid, nice, error = %std::io::Error::last_os_error(), "could not lower a thread's priority");
    }
}

/// Estimates received but not yet stored, per stream.
struct Pending {
    cut: BlockCutter,
    last_seq: i64,
    state: TrackerState,
    durable: Arc<AtomicI64>,
}

/// What one store call writes; kept for a retry when it fails.
#[derive(Default)]
struct Batch {
    blocks: Vec<BlockWrite>,
    /// Per stream: the newest seq, its checkpoint JSON and the stream's durable counter.
    checkpoints: HashMap<i64, (i64, String, Arc<AtomicI64>)>,
}

impl Batch {
    fn estimates(&self) -> usize {
        self.blocks.iter().map(|b| b.estimates.len()).sum()
    }
}

/// The writer: gathers units per stream for [`FLUSH_EVERY`] (or until [`FLUSH_AT`] estimates
/// are pending, or someone asks for a flush), then stores each stream's estimates as blocks
/// with the stream's checkpoint in one transaction, and only then advances the streams'
/// `durable` counters. A failed store is kept and retried with the next one (its estimates
/// are never reported durable before they are stored, and nothing after them either).
async fn run_writer(
    store: Store,
    mut rx: mpsc::Receiver<WriterMsg>,
    wake: Arc<tokio::sync::Notify>,
    metrics: Arc<Metrics>,
) {
    let mut pending: HashMap<i64, Pending> = HashMap::new();
    let mut n_pending = 0usize;
    // The queue is drained on a short tick, never awaited: a receiver parked on the queue would
    // be woken (a futex call and a context switch) by every one of 100,000 sends a second.
    // Flush requests wake it at once.
    let mut tick = tokio::time::interval(DRAIN_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut stored_at = tokio::time::Instant::now();
    let mut closed = false;
    while !closed {
        tokio::select! {
            _ = tick.tick() => {}
            _ = wake.notified() => {}
        }
        let mut waiting: Vec<oneshot::Sender<()>> = Vec::new();
        loop {
            match rx.try_recv() {
                Ok(WriterMsg::Unit(u)) => n_pending += add(&mut pending, u),
                Ok(WriterMsg::Flush(tx)) => waiting.push(tx),
                Err(mpsc::error::TryRecvError::Empty) => break,
                Err(mpsc::error::TryRecvError::Disconnected) => {
                    closed = true;
                    break;
                }
            }
        }
        let due = closed
            || !waiting.is_empty()
            || n_pending >= FLUSH_AT
            || (!pending.is_empty() && stored_at.elapsed() >= FLUSH_EVERY);
        if !due {
            continue;
        }
        stored_at = tokio::time::Instant::now();
        let batch = take_batch(&mut pending);
        n_pending = 0;
        // A failed store is retried (every second, alone) until it succeeds: its estimates are
        // never reported durable before they are stored, nor anything after them. Meanwhile the
        // queue fills and gateways are told their samples are shed, so memory stays bounded.
        let mut attempt = 0u32;
        while let Err(e) = store_batch(&store, &batch, &metrics).await {
            attempt += 1;
            tracing::error!(error = %e, n = batch.estimates(), attempt, "storing estimates failed; retrying");
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
        for w in waiting.drain(..) {
            let _ = w.send(());
        }
    }
    store.close().await;
    tracing::debug!("estimate writer stopped");
}

/// Everything pending, as blocks and one checkpoint per stream.
fn take_batch(pending: &mut HashMap<i64, Pending>) -> Batch {
    let mut batch = Batch::default();
    for (stream, p) in pending.drain() {
        match serde_json::to_string(&p.state) {
            Ok(state) => {
                batch.blocks.extend(p.cut.finish());
                batch
                    .checkpoints
                    .insert(stream, (p.last_seq, state, p.durable));
            }
            // Cannot happen for finite states (the tracker refuses non-finite input); if it
            // did, the stream's estimates stay undurable and its gateway keeps the samples.
            Err(e) => tracing::error!(error = %e, stream, "a tracker checkpoint did not serialise"),
        }
    }
    batch
}

async fn store_batch(
    store: &Store,
    batch: &Batch,
    metrics: &Metrics,
) -> Result<(), crate::storage::StoreError> {
    let rows: Vec<CheckpointRow> = batch
        .checkpoints
        .iter()
        .map(|(s, (seq, state, _))| CheckpointRow {
            stream: *s,
            seq: *seq,
            state: state.clone(),
        })
        .collect();
    store.insert_estimates(&batch.blocks, &rows).await?;
    metrics.estimates_stored.inc_by(batch.estimates() as u64);
    for (seq, _, durable) in batch.checkpoints.values() {
        durable.fetch_max(*seq, Ordering::Release);
    }
    Ok(())
}

/// Adds a unit to its stream's pending estimates; returns how many it added.
fn add(pending: &mut HashMap<i64, Pending>, u: Unit) -> usize {
    let n = u.estimates.len();
    let p = pending.entry(u.stream).or_insert_with(|| Pending {
        cut: BlockCutter::new(u.stream, u.subject_id),
        last_seq: -1,
        state: u.state.clone(),
        durable: u.durable.clone(),
    });
    for (i, e) in u.estimates.into_iter().enumerate() {
        p.cut.push(u.first_seq + i as i64, e);
    }
    p.last_seq = u.first_seq + n as i64 - 1;
    p.state = u.state;
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    fn position(stream: &str, seq: i64) -> Position {
        Position {
            subject_id: 1,
            stream_id: Arc::from(stream),
            seq,
            model_version: 1,
            t: seq as f64 / 100.0,
            x: 0.0,
            y: 0.0,
            z: 1.0,
            heading: 0.0,
            cluster: None,
            gap: false,
            sigma_m: 0.0,
            cov: [0.0; 3],
            novelty: 0.0,
            novel: false,
            posture: None,
        }
    }

    #[test]
    fn remote_positions_of_a_stream_fed_here_are_dropped() {
        // Runs of a fed stream "a" around a stream "b" fed elsewhere.
        let mut ps = vec![
            position("a", 7),
            position("a", 8),
            position("b", 3),
            position("a", 9),
            position("b", 4),
        ];
        let looked_up = std::cell::Cell::new(0);
        retain_not_fed(&mut ps, |id| {
            looked_up.set(looked_up.get() + 1);
            id == "a"
        });
        let kept: Vec<(String, i64)> = ps
            .iter()
            .map(|p| (p.stream_id.to_string(), p.seq))
            .collect();
        assert_eq!(kept, [("b".to_string(), 3), ("b".to_string(), 4)]);
        // One lookup per run: a, b, a, b.
        assert_eq!(looked_up.get(), 4);
    }
}
