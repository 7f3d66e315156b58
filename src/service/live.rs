//! Live tracking state: the streams (one tracker each), the latest position per subject, the
//! fan-out to operators, and the batched writer of estimates.
//!
//! A gateway's estimate goes (1) back to the gateway, (2) into the latest-position map, (3) onto a
//! broadcast channel that operators read (a slow operator lags and skips ahead; the sender never
//! waits), and (4) onto the writer's queue, which stores estimates in batched transactions.

use super::metrics::Metrics;
use crate::core::model::TranslationModel;
use crate::core::tracker::{Estimate, Tracker};
use crate::storage::{CheckpointRow, EstimateRow, Store};
use serde::Serialize;
use std::collections::HashMap;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;
use tokio::sync::{broadcast, mpsc, oneshot};
use utoipa::ToSchema;

/// Capacity of the operators' broadcast channel, in estimates.
pub const LIVE_CAPACITY: usize = 4096;
/// Estimates the writer gathers for one transaction (a unit is never split, so a batch may end
/// one message's worth above this).
const WRITE_BATCH: usize = 2048;
/// Gateway messages queued for the writer at most: with single samples 65,536 estimates, about
/// half a second of 1000 gateways at 100 Hz, before gateways wait for the database.
const WRITER_QUEUE: usize = 1 << 16;

/// A subject's position as the service reports it.
#[derive(Clone, Debug, PartialEq, Serialize, ToSchema)]
pub struct Position {
    pub subject_id: i64,
    pub stream_id: String,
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
}

impl Position {
    pub fn from_row(r: &EstimateRow, model_version: i64) -> Position {
        Position {
            subject_id: r.subject_id,
            stream_id: r.stream_id.clone(),
            seq: r.seq,
            model_version,
            t: r.t,
            x: r.x,
            y: r.y,
            z: r.z,
            heading: r.heading,
            cluster: r.cluster.map(|c| c as u32),
            gap: r.gap,
        }
    }
    fn row(&self) -> EstimateRow {
        EstimateRow {
            stream_id: self.stream_id.clone(),
            seq: self.seq,
            subject_id: self.subject_id,
            t: self.t,
            x: self.x,
            y: self.y,
            z: self.z,
            heading: self.heading,
            cluster: self.cluster.map(i64::from),
            gap: self.gap,
        }
    }
}

/// One stream's tracker and counters. A gateway connection owns it while attached; `owner` is
/// the connection's generation, so a reconnecting gateway takes a stream over and the stale
/// connection notices.
pub struct StreamCore {
    pub id: String,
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
}

impl StreamCore {
    /// Turns a tracker estimate into the next position of the stream.
    pub fn position(&mut self, e: &Estimate) -> Position {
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
        };
        self.next_seq += 1;
        self.last = Some(p.clone());
        p
    }
}

/// A checkpoint to write with a unit of estimates.
pub struct Checkpoint {
    pub stream_id: String,
    pub seq: i64,
    /// JSON of the tracker's state after `seq`.
    pub state: String,
    pub durable: Arc<AtomicI64>,
}

enum WriterMsg {
    /// One gateway message's estimates and the stream's checkpoint after them; a unit is never
    /// split across transactions, so a stored checkpoint always matches the newest stored seq.
    Unit(Vec<EstimateRow>, Checkpoint),
    Flush(oneshot::Sender<()>),
}

/// The live hub.
pub struct LiveHub {
    live: broadcast::Sender<Arc<Position>>,
    latest: RwLock<HashMap<i64, Position>>,
    streams: Mutex<HashMap<String, Arc<Mutex<StreamCore>>>>,
    writer: mpsc::Sender<WriterMsg>,
    generation: std::sync::atomic::AtomicU64,
}

impl LiveHub {
    /// Starts the hub and its writer task; `latest` seeds the latest positions (from storage).
    pub fn start(
        store: Store,
        latest: Vec<Position>,
        metrics: Arc<Metrics>,
    ) -> (Arc<LiveHub>, tokio::task::JoinHandle<()>) {
        let (live, _) = broadcast::channel(LIVE_CAPACITY);
        let (writer, rx) = mpsc::channel(WRITER_QUEUE);
        let handle = tokio::spawn(run_writer(store, rx, metrics));
        let hub = LiveHub {
            live,
            latest: RwLock::new(latest.into_iter().map(|p| (p.subject_id, p)).collect()),
            streams: Mutex::new(HashMap::new()),
            writer,
            generation: std::sync::atomic::AtomicU64::new(1),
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
        let id = core.id.clone();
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

    /// Publishes one gateway message's positions: latest map, operators, and the writer with the
    /// stream's checkpoint after the last of them. Waits only if the writer's queue (WRITER_QUEUE
    /// units) is full, never for an operator.
    pub async fn publish(&self, positions: Vec<Position>, checkpoint: Checkpoint) {
        let Some(last) = positions.last() else { return };
        self.latest
            .write()
            .expect("latest lock")
            .insert(last.subject_id, last.clone());
        let rows: Vec<EstimateRow> = positions.iter().map(Position::row).collect();
        for p in positions {
            let _ = self.live.send(Arc::new(p));
        }
        if self
            .writer
            .send(WriterMsg::Unit(rows, checkpoint))
            .await
            .is_err()
        {
            tracing::error!("estimate writer has stopped; estimates not stored");
        }
    }

    /// Waits until every estimate published before this call is stored.
    pub async fn flush(&self) {
        let (tx, rx) = oneshot::channel();
        if self.writer.send(WriterMsg::Flush(tx)).await.is_ok() {
            let _ = rx.await;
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

    /// Forgets a deleted subject.
    pub fn forget_subject(&self, subject_id: i64) {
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

    /// A receiver of every new position.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Position>> {
        self.live.subscribe()
    }
}

async fn run_writer(store: Store, mut rx: mpsc::Receiver<WriterMsg>, metrics: Arc<Metrics>) {
    let mut batch: Vec<EstimateRow> = Vec::with_capacity(WRITE_BATCH);
    // The newest checkpoint per stream in the batch.
    let mut checkpoints: HashMap<String, Checkpoint> = HashMap::new();
    let mut waiting: Vec<oneshot::Sender<()>> = Vec::new();
    while let Some(first) = rx.recv().await {
        let mut next = Some(first);
        // Take what is queued, up to a batch; give a burst a moment to fill the batch.
        loop {
            match next.take() {
                Some(WriterMsg::Unit(rows, c)) => {
                    batch.extend(rows);
                    checkpoints.insert(c.stream_id.clone(), c);
                }
                Some(WriterMsg::Flush(tx)) => waiting.push(tx),
                None => {}
            }
            if batch.len() >= WRITE_BATCH {
                break;
            }
            match rx.try_recv() {
                Ok(m) => next = Some(m),
                Err(_) if waiting.is_empty() && batch.len() < 64 => {
                    match tokio::time::timeout(Duration::from_millis(20), rx.recv()).await {
                        Ok(Some(m)) => next = Some(m),
                        _ => break,
                    }
                }
                Err(_) => break,
            }
        }
        if !batch.is_empty() || !checkpoints.is_empty() {
            let rows: Vec<CheckpointRow> = checkpoints
                .values()
                .map(|c| CheckpointRow {
                    stream_id: c.stream_id.clone(),
                    seq: c.seq,
                    state: c.state.clone(),
                })
                .collect();
            match store.insert_estimates(&batch, &rows).await {
                Ok(()) => {
                    metrics.estimates_stored.inc_by(batch.len() as u64);
                    for c in checkpoints.values() {
                        c.durable.fetch_max(c.seq, Ordering::Release);
                    }
                }
                // The gateways are never told these are durable, so they keep the samples and
                // replay them after a reconnect.
                Err(e) => tracing::error!(error = %e, n = batch.len(), "storing estimates failed"),
            }
            batch.clear();
            checkpoints.clear();
        }
        for w in waiting.drain(..) {
            let _ = w.send(());
        }
    }
    tracing::debug!("estimate writer stopped");
}
