//! The gateway's use cases: open a stream, resume one (from memory, or after a restart from its
//! durable checkpoint), step samples through its tracker, publish the estimates, close it. The
//! socket handler (`http::ws_gateway`) only authenticates, parses and serialises.
//!
//! Durability: every estimate a gateway receives carries `durable_seq`, the newest seq of its
//! stream that is stored together with a checkpoint of the tracker after it. A gateway keeps the
//! samples above `durable_seq`; after a restart of the service, `resume` rebuilds the tracker from
//! the checkpoint and answers `next_seq = durable_seq + 1`, so the replayed samples get exactly the
//! estimates (bit for bit) that the gateway may already have received: a seq never names two
//! different estimates.

use super::AppState;
use super::live::{Position, StreamCore, Unit};
use super::messages::{
    ErrorMsg, EstimateMsg, GatewayOut, SampleItem, SampleMsg, ShedReason, close,
};
use crate::core::model::TranslationModel;
use crate::core::tracker::{Sample, Tracker, TrackerConfig, TrackerState};
use crate::storage::{Role, TokenInfo};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};

/// Why a stream cannot be opened, resumed or continued; each maps to a close code.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error("{0}")]
    Protocol(String),
    #[error("{0}")]
    Forbidden(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Gone(String),
    /// The service is shedding load; try again later (or elsewhere).
    #[error("{0}")]
    Overloaded(String),
    /// Logged; the gateway is told only that the service failed.
    #[error("{0}")]
    Internal(String),
}

impl StreamError {
    /// The WebSocket close code.
    pub fn close_code(&self) -> u16 {
        match self {
            StreamError::Protocol(_) => close::PROTOCOL,
            StreamError::Forbidden(_) => close::FORBIDDEN,
            StreamError::NotFound(_) => close::NOT_FOUND,
            StreamError::Conflict(_) => close::CONFLICT,
            StreamError::Gone(_) => close::GONE,
            StreamError::Overloaded(_) => close::TRY_AGAIN_LATER,
            StreamError::Internal(_) => close::INTERNAL,
        }
    }
    /// The close reason the gateway sees (internal causes stay in the log).
    pub fn reason(&self) -> String {
        match self {
            StreamError::Internal(m) => {
                tracing::error!(cause = %m, "gateway stream failed");
                "internal error; the cause is in the service log".into()
            }
            other => other.to_string(),
        }
    }
}

fn internal(e: impl std::fmt::Display) -> StreamError {
    StreamError::Internal(e.to_string())
}

/// A model that cannot be loaded: a conflict (no usable model, 4409) or internal.
fn model_error(e: super::error::ServiceError) -> StreamError {
    match e {
        super::error::ServiceError::Conflict(m) => StreamError::Conflict(m),
        other => internal(other),
    }
}

/// What `open` asked for, stored with the stream.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenParams {
    pub initial_position: Option<[f64; 3]>,
    pub initial_heading: Option<f64>,
}

/// A stream attached to one connection.
pub struct Attached {
    pub stream: Arc<Mutex<StreamCore>>,
    pub generation: u64,
    pub opened: GatewayOut,
}

fn may_stream(info: &TokenInfo, subject_id: i64) -> bool {
    info.role == Role::Admin || info.subjects.contains(&subject_id)
}

fn tracker_for(
    model: &TranslationModel,
    open: &OpenParams,
    state: Option<&TrackerState>,
) -> Result<Tracker, StreamError> {
    let mut t = Tracker::new(
        model,
        TrackerConfig {
            initial_position: open.initial_position.unwrap_or([0.0; 3]),
            initial_heading: open.initial_heading,
            max_gap_s: model.params.max_gap_s,
        },
    )
    .map_err(|e| StreamError::Protocol(format!("open: {e}")))?;
    if let Some(s) = state {
        t.restore(s).map_err(internal)?;
    }
    Ok(t)
}

fn opened(core: &StreamCore, resumed: bool) -> GatewayOut {
    GatewayOut::Opened {
        stream_id: core.id.to_string(),
        subject_id: core.subject_id,
        model_version: core.model_version,
        resumed,
        next_seq: core.next_seq,
        durable_seq: core.durable.load(Ordering::Acquire),
        devices: core
            .model
            .features
            .devices
            .iter()
            .map(|d| d.name.clone())
            .collect(),
        last: core.last.as_ref().map(EstimateMsg::from),
    }
}

/// Opens a new stream for a subject with its active model.
pub async fn open(
    state: &AppState,
    info: &TokenInfo,
    generation: u64,
    subject_id: i64,
    params: OpenParams,
) -> Result<Attached, StreamError> {
    // The permission first: a gateway token must not learn which subjects exist.
    if !may_stream(info, subject_id) {
        return Err(StreamError::Forbidden(format!(
            "this token may not stream for subject {subject_id}"
        )));
    }
    if let Some(p) = params.initial_position
        && p.iter()
            .any(|v| !v.is_finite() || v.abs() > super::limits::MAX_COORDINATE_M)
    {
        return Err(StreamError::Protocol(format!(
            "open: initial_position must be finite metres within {} m",
            super::limits::MAX_COORDINATE_M
        )));
    }
    if params.initial_heading.is_some_and(|h| !h.is_finite()) {
        return Err(StreamError::Protocol(
            "open: initial_heading must be finite".into(),
        ));
    }
    // New streams wait while existing ones are being shed: they keep what capacity there is.
    if state.hub.shed_within(REFUSE_OPENS_AFTER_SHED) {
        state.metrics.opens_refused.inc();
        return Err(StreamError::Overloaded(
            "the service is at capacity (samples were shed in the last seconds); try again later"
                .into(),
        ));
    }
    let subject = match state.store.subject(subject_id).await {
        Ok(s) => s,
        Err(crate::storage::StoreError::NotFound { .. }) => {
            return Err(StreamError::NotFound(format!(
                "subject {subject_id} not found"
            )));
        }
        Err(e) => return Err(internal(e)),
    };
    let Some(version) = subject.active_version else {
        return Err(StreamError::Conflict(format!(
            "subject {subject_id} has no model to track with"
        )));
    };
    let model = state
        .model(subject_id, version)
        .await
        .map_err(model_error)?;
    let tracker = tracker_for(&model, &params, None)?;
    let id = super::new_stream_id();
    let initial = serde_json::to_string(&params).map_err(internal)?;
    let num = state
        .store
        .insert_stream(&id, subject_id, version, &initial)
        .await
        .map_err(internal)?;
    let core = StreamCore {
        id: Arc::from(id),
        num,
        subject_id,
        model_version: version,
        model,
        tracker,
        next_seq: 0,
        last: None,
        owner: generation,
        durable: Arc::new(AtomicI64::new(-1)),
        clock: None,
    };
    let msg = opened(&core, false);
    Ok(Attached {
        stream: state.hub.insert_stream(core),
        generation,
        opened: msg,
    })
}

/// Resumes a stream: from memory while the service has it, else from its durable checkpoint.
pub async fn resume(
    state: &AppState,
    info: &TokenInfo,
    generation: u64,
    stream_id: &str,
) -> Result<Attached, StreamError> {
    if let Some(s) = state.hub.stream(stream_id) {
        let msg = {
            let mut core = s.lock().expect("stream lock");
            if !may_stream(info, core.subject_id) {
                return Err(StreamError::Forbidden(
                    "this token may not stream for that subject".into(),
                ));
            }
            core.owner = generation;
            // A new connection has its own path and buffers: lateness starts afresh.
            core.clock = None;
            opened(&core, true)
        };
        return Ok(Attached {
            stream: s,
            generation,
            opened: msg,
        });
    }
    let row = state
        .store
        .stream(stream_id)
        .await
        .map_err(internal)?
        .ok_or_else(|| StreamError::NotFound(format!("stream {stream_id} not found")))?;
    if !may_stream(info, row.subject_id) {
        return Err(StreamError::Forbidden(
            "this token may not stream for that subject".into(),
        ));
    }
    if row.closed {
        return Err(StreamError::Gone(format!("stream {stream_id} was closed")));
    }
    let model = state
        .model(row.subject_id, row.model_version)
        .await
        .map_err(model_error)?;
    let last = state
        .store
        .last_estimate_of_stream(&row.id)
        .await
        .map_err(internal)?;
    let open: OpenParams = match &row.initial {
        Some(j) => serde_json::from_str(j).map_err(internal)?,
        None => OpenParams {
            initial_position: None,
            initial_heading: None,
        },
    };
    let (tracker, durable_seq) = match (&row.checkpoint, &last) {
        (Some(c), _) => {
            let st: TrackerState = serde_json::from_str(c).map_err(internal)?;
            (tracker_for(&model, &open, Some(&st))?, row.durable_seq)
        }
        (None, None) => (tracker_for(&model, &open, None)?, -1),
        // A stream from before checkpoints (schema version 1): continue from its last stored
        // position and heading; the next sample only sets the posture reference.
        (None, Some(l)) => {
            let legacy = OpenParams {
                initial_position: Some([l.x, l.y, l.z]),
                initial_heading: Some(l.heading),
            };
            (tracker_for(&model, &legacy, None)?, l.seq)
        }
    };
    let core = StreamCore {
        id: Arc::from(row.id.as_str()),
        num: row.num,
        subject_id: row.subject_id,
        model_version: row.model_version,
        model,
        tracker,
        next_seq: durable_seq + 1,
        last: last
            .as_ref()
            .filter(|l| l.seq == durable_seq)
            .map(|l| Position::from_row(l, row.model_version)),
        owner: generation,
        durable: Arc::new(AtomicI64::new(durable_seq)),
        clock: None,
    };
    let msg = opened(&core, true);
    Ok(Attached {
        stream: state.hub.insert_stream(core),
        generation,
        opened: msg,
    })
}

/// How long new streams are refused after a sample was shed.
pub const REFUSE_OPENS_AFTER_SHED: std::time::Duration = std::time::Duration::from_secs(5);

/// The outcome of one gateway message's samples.
pub enum Outcome {
    Stepped(Stepped),
    /// Refused whole: none of its samples got a seq.
    Shed {
        samples: usize,
        reason: ShedReason,
    },
}

/// Stepped samples, to publish (their estimates are already queued for the writer).
pub struct Stepped {
    pub positions: Vec<Position>,
    pub errors: Vec<ErrorMsg>,
}

impl Attached {
    /// Steps one message's samples through the tracker (`batch`: they came in a `samples`
    /// message, so errors name the sample index), unless the message is shed: while the service
    /// is behind (many streams' messages late), a message whose oldest sample arrived more than
    /// `state.shed_after_s` later than the stream's samples usually do; or when the writer's
    /// queue is full. `arrived` is
    /// the hub clock when the message was read. A newer connection owning the stream is a
    /// conflict.
    pub fn step(
        &self,
        state: &AppState,
        samples: Vec<SampleItem>,
        batch: bool,
        arrived: f64,
    ) -> Result<Outcome, StreamError> {
        let mut core = self.stream.lock().expect("stream lock");
        if core.owner != self.generation {
            return Err(StreamError::Conflict(
                "a newer connection resumed this stream".into(),
            ));
        }
        let oldest = samples.iter().find_map(|s| match s {
            SampleItem::Ok(s) if s.t.is_finite() => Some(s.t),
            _ => None,
        });
        let late = oldest.is_some_and(|t| core.lateness(arrived, t) > state.shed_after_s);
        if state.hub.note_message(arrived, late) && late {
            return Ok(Outcome::Shed {
                samples: samples.len(),
                reason: ShedReason::Late,
            });
        }
        // A place in the writer's queue, unless there is nothing to step (all samples bad).
        let permit = match oldest {
            None => None,
            Some(_) => match state.hub.reserve() {
                Some(p) => Some(p),
                None => {
                    return Ok(Outcome::Shed {
                        samples: samples.len(),
                        reason: ShedReason::Storage,
                    });
                }
            },
        };
        let mut positions = Vec::with_capacity(samples.len());
        let mut errors = Vec::new();
        for (i, item) in samples.into_iter().enumerate() {
            let sample_index = batch.then_some(i);
            let s: SampleMsg = match item {
                SampleItem::Ok(s) => s,
                SampleItem::Bad { field, message } => {
                    errors.push(ErrorMsg {
                        code: "bad_sample",
                        message: format!("sample: {message}"),
                        field,
                        sample_index,
                    });
                    continue;
                }
            };
            match core.tracker.step(&Sample {
                t: s.t,
                orientations: &s.orientations,
                heading: s.heading,
            }) {
                Ok(e) => positions.push(core.position(&e)),
                Err(e) => errors.push(ErrorMsg {
                    code: "bad_sample",
                    message: format!("sample: {e}"),
                    field: e.field(),
                    sample_index,
                }),
            }
        }
        // Queued under the stream's lock: the writer gets each stream's units in seq order.
        if let (Some(permit), Some(first)) = (permit, positions.first()) {
            permit.send(Unit {
                stream: core.num,
                subject_id: core.subject_id,
                first_seq: first.seq,
                estimates: positions.iter().map(Position::packed).collect(),
                state: core.tracker.state(),
                durable: core.durable.clone(),
            });
        }
        Ok(Outcome::Stepped(Stepped { positions, errors }))
    }

    /// The newest durable seq of the stream.
    pub fn durable_seq(&self) -> i64 {
        self.stream
            .lock()
            .expect("stream lock")
            .durable
            .load(Ordering::Acquire)
    }

    /// The stream's id.
    pub fn id(&self) -> String {
        self.stream.lock().expect("stream lock").id.to_string()
    }

    /// Closes the stream for good: everything stored, no resume. Returns the estimate count.
    pub async fn close(&self, state: &AppState) -> Result<i64, StreamError> {
        let id = self.id();
        state.hub.flush().await;
        state.store.close_stream(&id).await.map_err(internal)?;
        state.hub.remove_stream(&id);
        Ok(self.stream.lock().expect("stream lock").next_seq)
    }
}

impl Stepped {
    /// Publishes the positions (latest map, operators) and returns the gateway's reply:
    /// `estimate` for a single sample, `estimates` for a batch, nothing for a single bad sample.
    pub fn publish(self, state: &AppState, batch: bool, durable_seq: i64) -> Option<GatewayOut> {
        let msgs: Vec<EstimateMsg> = self.positions.iter().map(EstimateMsg::from).collect();
        state.hub.publish(self.positions);
        if batch {
            Some(GatewayOut::Estimates {
                estimates: msgs,
                durable_seq,
            })
        } else {
            msgs.into_iter()
                .next()
                .map(|estimate| GatewayOut::Estimate {
                    estimate,
                    durable_seq,
                })
        }
    }
}
