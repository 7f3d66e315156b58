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
//!
//! Protocol 2 streams (named devices on their own clocks, raw samples, calibration) pass the same
//! use cases; what differs, turning device samples into frames, is in [`super::gateway_v2`].

use super::AppState;
use super::gateway_v2::{self, V2Params, V2Request, V2Stream};
use super::live::{Position, StreamCore, Unit, WriterPermit};
use super::messages::{
    DeviceItem, ErrorMsg, EstimateMsg, GatewayIn, GatewayOut, IntervalMsg, OpenedV2, SampleItem,
    SampleMsg, ShedReason, close,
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
    /// An `open` the service refuses, with the error message sent before the close (its
    /// message may be longer than a close reason can be).
    #[error("{}", .0.message)]
    Refused(ErrorMsg),
}

impl StreamError {
    /// The WebSocket close code.
    pub fn close_code(&self) -> u16 {
        match self {
            StreamError::Protocol(_) | StreamError::Refused(_) => close::PROTOCOL,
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

/// What `open` asked for, stored with the stream (protocol 1's streams store no `v2`, as
/// before it existed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenParams {
    pub initial_position: Option<[f64; 3]>,
    pub initial_heading: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub v2: Option<V2Params>,
}

/// An `open` message, sorted into protocol 1's parameters and protocol 2's request.
pub struct OpenRequest {
    pub subject_id: i64,
    pub params: OpenParams,
    pub v2: Option<V2Request>,
}

impl OpenRequest {
    /// From an `open` message; a protocol-1 `open` with protocol 2's fields, or a protocol-2
    /// `open` without devices, is refused naming the field.
    pub fn from_message(m: GatewayIn) -> Result<OpenRequest, StreamError> {
        let GatewayIn::Open {
            subject_id,
            initial_position,
            initial_heading,
            protocol,
            devices,
            quaternion_order,
            time_unit,
            rate_hz,
            calibration_id,
        } = m
        else {
            return Err(StreamError::Protocol("expected open".into()));
        };
        let refuse = |field: &str, m: String| {
            StreamError::Refused(ErrorMsg::bad_message(format!("open: {field}: {m}"), field))
        };
        let v2 = match protocol.unwrap_or(1) {
            1 => {
                let v2_fields = [
                    ("devices", devices.is_some()),
                    ("quaternion_order", quaternion_order.is_some()),
                    ("time_unit", time_unit.is_some()),
                    ("rate_hz", rate_hz.is_some()),
                    ("calibration_id", calibration_id.is_some()),
                ];
                if let Some((f, _)) = v2_fields.iter().find(|(_, given)| *given) {
                    return Err(refuse(f, "only with \"protocol\": 2".into()));
                }
                None
            }
            2 => Some(V2Request {
                devices: devices.ok_or_else(|| {
                    refuse(
                        "devices",
                        "protocol 2 needs the list of devices the gateway will send".into(),
                    )
                })?,
                quaternion_order,
                time_unit,
                rate_hz,
                calibration_id,
            }),
            p => return Err(refuse("protocol", format!("1 or 2, got {p}"))),
        };
        Ok(OpenRequest {
            subject_id,
            params: OpenParams {
                initial_position,
                initial_heading,
                v2: None,
            },
            v2,
        })
    }
}

/// A stream attached to one connection.
pub struct Attached {
    pub stream: Arc<Mutex<StreamCore>>,
    pub generation: u64,
    pub opened: GatewayOut,
    /// 1 or 2 (what the stream was opened with).
    pub protocol: u32,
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
    let devices = core
        .model
        .features
        .devices
        .iter()
        .map(|d| d.name.clone())
        .collect();
    let last = core.last.as_ref().map(EstimateMsg::from);
    let durable_seq = core.durable.load(Ordering::Acquire);
    match &core.v2 {
        None => GatewayOut::Opened {
            stream_id: core.id.to_string(),
            subject_id: core.subject_id,
            model_version: core.model_version,
            resumed,
            next_seq: core.next_seq,
            durable_seq,
            devices,
            last,
        },
        Some(v2) => GatewayOut::OpenedV2(Box::new(OpenedV2 {
            stream_id: core.id.to_string(),
            subject_id: core.subject_id,
            model_version: core.model_version,
            resumed,
            next_seq: core.next_seq,
            durable_seq,
            devices,
            last,
            protocol: 2,
            rate_hz: v2.params.rate_hz,
            quaternion_order: v2.params.quaternion_order,
            time_unit: v2.params.time_unit,
            ignored_devices: v2.ignored_devices(),
            calibrated: v2.calibrated(),
        })),
    }
}

fn protocol_of(core: &StreamCore) -> u32 {
    if core.v2.is_some() { 2 } else { 1 }
}

/// Opens a new stream for a subject with its active model.
pub async fn open(
    state: &AppState,
    info: &TokenInfo,
    generation: u64,
    req: OpenRequest,
) -> Result<Attached, StreamError> {
    let OpenRequest {
        subject_id,
        mut params,
        v2,
    } = req;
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
    let v2 = match v2 {
        None => None,
        Some(req) => {
            let p = gateway_v2::resolve(state, subject_id, version, &model, req).await?;
            let cal = match p.calibration_id {
                Some(c) => Some(gateway_v2::stored_calibration(state, subject_id, c).await?),
                None => None,
            };
            let start = (params.initial_position, params.initial_heading);
            let s = V2Stream::new(p.clone(), &model, cal.as_ref(), start, None)?;
            params.v2 = Some(p);
            Some(Box::new(s))
        }
    };
    let id = super::new_stream_id();
    let initial = serde_json::to_string(&params).map_err(internal)?;
    let num = state
        .store
        .insert_stream(&id, subject_id, version, &initial)
        .await
        .map_err(internal)?;
    let core = StreamCore {
        id: Arc::from(id.as_str()),
        num,
        subject_id,
        model_version: version,
        model: model.clone(),
        tracker,
        next_seq: 0,
        last: None,
        owner: generation,
        durable: Arc::new(AtomicI64::new(-1)),
        clock: None,
        v2,
        safety: safety_for(state, subject_id, &id, &model),
    };
    let msg = opened(&core, false);
    let protocol = protocol_of(&core);
    Ok(Attached {
        stream: state.hub.insert_stream(core),
        generation,
        opened: msg,
        protocol,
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
            if let Some(v2) = core.v2.as_deref_mut() {
                v2.on_resume();
            }
            (opened(&core, true), protocol_of(&core))
        };
        return Ok(Attached {
            stream: s,
            generation,
            opened: msg.0,
            protocol: msg.1,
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
            v2: None,
        },
    };
    if let Some(p) = &open.v2 {
        return resume_v2(state, generation, row, model, open.clone(), p.clone(), last).await;
    }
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
                v2: None,
            };
            (tracker_for(&model, &legacy, None)?, l.seq)
        }
    };
    attach_resumed(
        state,
        generation,
        &row,
        model,
        tracker,
        durable_seq,
        last,
        None,
    )
    .await
}

/// Resumes a protocol-2 stream after a restart of the service. Its aligner, AHRS filters and a
/// calibration made on the stream were in memory only: the tracker starts afresh at the last
/// stored position and heading with its covariance (the posture reference restarts at the next
/// frame), the grid
/// goes on after the last stored frame, and a stored calibration named at `open` is applied
/// again (one made on the stream is not: the gateway calibrates again).
async fn resume_v2(
    state: &AppState,
    generation: u64,
    row: crate::storage::StreamRow,
    model: Arc<TranslationModel>,
    open: OpenParams,
    params: V2Params,
    last: Option<crate::storage::EstimateRow>,
) -> Result<Attached, StreamError> {
    let checkpoint: Option<TrackerState> = match &row.checkpoint {
        Some(c) => Some(serde_json::from_str(c).map_err(internal)?),
        None => None,
    };
    let durable_seq = if checkpoint.is_some() {
        row.durable_seq
    } else {
        -1
    };
    let (start, after) = match &checkpoint {
        Some(st) => (
            OpenParams {
                initial_position: Some(st.position),
                initial_heading: Some(st.prev_heading),
                v2: None,
            },
            st.prev_t,
        ),
        None => (open.clone(), None),
    };
    let mut tracker = tracker_for(&model, &start, None)?;
    // The posture reference restarts, but the position is as uncertain as it was: the fresh
    // tracker carries the checkpoint's covariance on (its sigma would otherwise drop to 0).
    if let Some(st) = &checkpoint {
        let mut fresh = tracker.state();
        fresh.cov = st.cov;
        tracker.restore(&fresh).map_err(internal)?;
    }
    let cal = match params.calibration_id {
        Some(c) => Some(gateway_v2::stored_calibration(state, row.subject_id, c).await?),
        None => None,
    };
    let v2 = V2Stream::new(
        params,
        &model,
        cal.as_ref(),
        (start.initial_position, start.initial_heading),
        after,
    )?;
    attach_resumed(
        state,
        generation,
        &row,
        model,
        tracker,
        durable_seq,
        last,
        Some(Box::new(v2)),
    )
    .await
}

/// A resumed stream's core, registered with the hub: what protocol 1 and 2 resumes share.
#[allow(clippy::too_many_arguments)]
async fn attach_resumed(
    state: &AppState,
    generation: u64,
    row: &crate::storage::StreamRow,
    model: Arc<TranslationModel>,
    tracker: Tracker,
    durable_seq: i64,
    last: Option<crate::storage::EstimateRow>,
    v2: Option<Box<V2Stream>>,
) -> Result<Attached, StreamError> {
    let protocol = if v2.is_some() { 2 } else { 1 };
    // The alerts open in storage are this stream's still (raised before a restart, or by the
    // replica that fed it until a handover): cleared when their condition ends.
    let mut safety = safety_for(state, row.subject_id, &row.id, &model);
    let open = state.store.open_alerts(&row.id).await.map_err(internal)?;
    safety.assume_open(open.into_iter().map(|a| a.key));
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
        v2,
        safety,
    };
    let opened = opened(&core, true);
    Ok(Attached {
        stream: state.hub.insert_stream(core),
        generation,
        opened,
        protocol,
    })
}

/// A new stream's safety state.
fn safety_for(
    state: &AppState,
    subject_id: i64,
    stream_id: &str,
    model: &TranslationModel,
) -> super::safety::Safety {
    super::safety::Safety::new(
        subject_id,
        stream_id,
        &model.features.devices,
        state.alerts.config,
        state.alerts.sites.clone(),
    )
}

/// How long new streams are refused after a sample was shed.
pub const REFUSE_OPENS_AFTER_SHED: std::time::Duration = std::time::Duration::from_secs(5);

/// The outcome of one gateway message's samples.
pub enum Outcome<S = Stepped> {
    Stepped(S),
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

/// Whether a message goes on (with a place in the writer's queue when it has samples to step)
/// or is shed.
enum Admit<'a> {
    Go(Option<WriterPermit<'a>>),
    Shed(ShedReason),
}

/// The checks every message with samples passes first: the connection still owns the stream
/// (else a conflict), and the message is not shed: while the service is behind (many streams'
/// messages late), a message whose oldest sample (`oldest`, seconds) arrived more than
/// `state.shed_after_s` later than the stream's samples usually do; or when the writer's queue
/// is full. `arrived` is the hub clock when the message was read.
fn admit<'a>(
    state: &'a AppState,
    core: &mut StreamCore,
    generation: u64,
    oldest: Option<f64>,
    arrived: f64,
) -> Result<Admit<'a>, StreamError> {
    if core.owner != generation {
        return Err(StreamError::Conflict(
            "a newer connection resumed this stream".into(),
        ));
    }
    let late = oldest.is_some_and(|t| core.lateness(arrived, t) > state.shed_after_s);
    if state.hub.note_message(arrived, late) && late {
        return Ok(Admit::Shed(ShedReason::Late));
    }
    // A place in the writer's queue, unless there is nothing to step (all samples bad).
    Ok(match oldest {
        None => Admit::Go(None),
        Some(_) => match state.hub.reserve() {
            Some(p) => Admit::Go(Some(p)),
            None => Admit::Shed(ShedReason::Storage),
        },
    })
}

/// Queues a message's estimates for the writer, with the tracker's state after the last.
/// Called under the stream's lock: the writer gets each stream's units in seq order.
fn queue<'p>(
    permit: Option<WriterPermit<'_>>,
    core: &StreamCore,
    positions: impl Iterator<Item = &'p Position>,
) {
    let mut positions = positions.peekable();
    if let (Some(permit), Some(first)) = (permit, positions.peek()) {
        permit.send(Unit {
            stream: core.num,
            subject_id: core.subject_id,
            first_seq: first.seq,
            estimates: positions.map(Position::packed).collect(),
            state: core.tracker.state(),
            durable: core.durable.clone(),
        });
    }
}

impl Attached {
    /// Steps one message's samples through the tracker (`batch`: they came in a `samples`
    /// message, so errors name the sample index), unless the message is shed (see [`admit`]).
    /// `arrived` is the hub clock when the message was read. A newer connection owning the
    /// stream is a conflict.
    pub fn step(
        &self,
        state: &AppState,
        samples: Vec<SampleItem>,
        batch: bool,
        arrived: f64,
    ) -> Result<Outcome, StreamError> {
        let mut core = self.stream.lock().expect("stream lock");
        let oldest = samples.iter().find_map(|s| match s {
            SampleItem::Ok(s) if s.t.is_finite() => Some(s.t),
            _ => None,
        });
        let permit = match admit(state, &mut core, self.generation, oldest, arrived)? {
            Admit::Go(p) => p,
            Admit::Shed(reason) => {
                return Ok(Outcome::Shed {
                    samples: samples.len(),
                    reason,
                });
            }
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
                Ok(e) => positions.push(core.position(&e, &s.orientations, arrived)),
                Err(e) => errors.push(ErrorMsg {
                    code: "bad_sample",
                    message: format!("sample: {e}"),
                    field: e.field(),
                    sample_index,
                }),
            }
        }
        queue(permit, &core, positions.iter());
        state.alerts.submit(core.safety.take_jobs(), &state.metrics);
        Ok(Outcome::Stepped(Stepped { positions, errors }))
    }

    /// Protocol 2: steps one message's device samples (`batch`: a `device_samples` message),
    /// unless it is shed as [`Attached::step`]'s messages are; its oldest sample decides.
    pub fn step_devices(
        &self,
        state: &AppState,
        items: Vec<DeviceItem>,
        batch: bool,
        arrived: f64,
    ) -> Result<Outcome<gateway_v2::Effects>, StreamError> {
        let mut core = self.stream.lock().expect("stream lock");
        let per = core
            .v2
            .as_ref()
            .map_or(1.0, |v| v.params.time_unit.per_second());
        let oldest = items
            .iter()
            .filter_map(|i| match i {
                DeviceItem::Ok(s) if s.t.is_finite() => Some(s.t / per),
                _ => None,
            })
            .reduce(f64::min);
        let permit = match admit(state, &mut core, self.generation, oldest, arrived)? {
            Admit::Go(p) => p,
            Admit::Shed(reason) => {
                return Ok(Outcome::Shed {
                    samples: items.len(),
                    reason,
                });
            }
        };
        let fx = gateway_v2::step(&mut core, items, batch, arrived);
        queue(permit, &core, fx.positions.iter().map(|(p, _)| p));
        state.alerts.submit(core.safety.take_jobs(), &state.metrics);
        Ok(Outcome::Stepped(fx))
    }

    /// Protocol 2: a `calibrate` (see [`gateway_v2::request_calibration`]).
    pub fn calibrate(&self, standing: IntervalMsg) -> Result<gateway_v2::Effects, StreamError> {
        let mut core = self.stream.lock().expect("stream lock");
        if core.owner != self.generation {
            return Err(StreamError::Conflict(
                "a newer connection resumed this stream".into(),
            ));
        }
        Ok(gateway_v2::request_calibration(&mut core, standing))
    }

    /// The newest durable seq of the stream.
    pub fn durable_seq(&self) -> i64 {
        self.stream
            .lock()
            .expect("stream lock")
            .durable
            .load(Ordering::Acquire)
    }

    /// The connection went away: the stream stays in memory for a resume, attached to no
    /// connection (unless a newer connection already took it over). `lost`: it went away
    /// without `close` (not at the service's stop), which raises a stream-lost alert.
    pub fn detach(&self, state: &AppState, lost: bool) {
        let mut core = self.stream.lock().expect("stream lock");
        if core.owner == self.generation {
            core.owner = super::live::DETACHED;
            if lost {
                core.safety.disconnected();
                state.alerts.submit(core.safety.take_jobs(), &state.metrics);
            }
        }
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
        let mut core = self.stream.lock().expect("stream lock");
        core.safety.closed();
        state.alerts.submit(core.safety.take_jobs(), &state.metrics);
        Ok(core.next_seq)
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
