//! Protocol 2 of the gateway socket: devices named at `open` and matched to the model by name,
//! per-device samples on their own timestamps (quaternions in a declared component order, or raw
//! gyroscope and accelerometer samples fused here by the project's AHRS), timestamps in a
//! declared unit that is checked against their intervals, alignment onto the model's grid
//! ([`super::align`]), and a calibration phase (a standing interval, then a walk) whose mounting
//! is applied to the following frames.
//!
//! The use cases around it (permissions, shedding, the writer, replies) are protocol 1's, in
//! [`super::gateway`]; this module turns one message's device samples into tracker frames and
//! estimates, and a `calibrate` into calibration results. It is synchronous and runs under the
//! stream's lock.

use super::AppState;
use super::align::{
    AlignConfig, Aligner, HISTORY_S, History, MAX_BUFFERED, MAX_GAP_S, MAX_HISTORY_FRAMES,
    MAX_WAIT_S, Probed, PushError, UnitProbe,
};
use super::gateway::StreamError;
use super::live::{Position, StreamCore};
use super::messages::{
    CalibrationMsg, CalibrationStage, DeviceDecl, DeviceItem, DeviceSampleMsg, ErrorMsg,
    EstimateMsg, EstimateV2Msg, FindingMsg, GatewayOut, IntervalMsg, MountMsg, QuaternionOrder,
    SecondsInterval, TimeUnitName,
};
use crate::core::ahrs::{Ahrs, AhrsParams};
use crate::core::calibration::{Calibration, CalibrationOptions, Interval, calibrate};
use crate::core::math::{quat_from_wxyz, quat_to_wxyz};
use crate::core::model::TranslationModel;
use crate::core::session::{
    AccelerationFrame, CaptureSession, Frame, MAX_ABS_ACCELERATION, MAX_ABS_TIME_S, Orientation,
    QUATERNION_NORM_TOLERANCE, SESSION_FORMAT_VERSION,
};
use crate::core::tracker::{Sample, Tracker, TrackerConfig};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Most devices an `open` may declare: the model's seven and room for a gateway's others.
pub const MAX_DECLARED_DEVICES: usize = 64;
/// Grid rates a stream may ask for, Hz (the rates units run at; see `core::sync`).
pub const RATE_HZ: std::ops::RangeInclusive<f64> = 1.0..=1000.0;
/// Longest standing interval, seconds: a calibration stands for a few seconds; longer is a
/// mistake, and it bounds the history a calibration pins.
pub const MAX_STANDING_S: f64 = 30.0;
/// The walk gathered after the standing interval for the final pass, seconds ("about 10 s":
/// the calibration reads at most 10 s of it).
pub const WALK_S: f64 = 10.0;
/// How long after the standing interval the final pass waits for a walk at most, seconds; then
/// it runs with what there is (without a walk: the heading assumed, the checks not run, as its
/// findings say).
pub const MAX_WALK_WAIT_S: f64 = 30.0;
/// How often the final pass looks again for a walk that has not started or not lasted, seconds.
pub const WALK_RETRY_S: f64 = 2.0;
/// Largest angular rate taken, rad/s (MEMS gyroscopes saturate at 35 - 70 rad/s).
pub const MAX_GYRO_RAD_S: f64 = 1e3;

/// What `open` asked for in protocol 2 (before it is checked against the model).
#[derive(Clone, Debug, PartialEq)]
pub struct V2Request {
    pub devices: Vec<DeviceDecl>,
    pub quaternion_order: Option<QuaternionOrder>,
    pub time_unit: Option<TimeUnitName>,
    pub rate_hz: Option<f64>,
    pub calibration_id: Option<i64>,
}

/// A declared device, as stored with the stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeclaredDevice {
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<String>,
}

/// A protocol-2 stream's settings, checked, stored with the stream (so that a resume after a
/// restart rebuilds it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct V2Params {
    pub devices: Vec<DeclaredDevice>,
    pub quaternion_order: QuaternionOrder,
    pub time_unit: TimeUnitName,
    pub rate_hz: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration_id: Option<i64>,
}

fn refused(message: impl Into<String>, field: &str) -> StreamError {
    StreamError::Refused(ErrorMsg::bad_message(
        format!("open: {}", message.into()),
        field,
    ))
}

/// Checks a protocol-2 `open` against the subject's model: every model device declared (the
/// error lists the missing ones), each once, on the model's segment where one is given; the
/// rate from the request or the model's training sessions.
pub async fn resolve(
    state: &AppState,
    subject_id: i64,
    version: i64,
    model: &TranslationModel,
    req: V2Request,
) -> Result<V2Params, StreamError> {
    if req.devices.len() > MAX_DECLARED_DEVICES {
        return Err(refused(
            format!("at most {MAX_DECLARED_DEVICES} devices"),
            "devices",
        ));
    }
    let mut devices: Vec<DeclaredDevice> = Vec::with_capacity(req.devices.len());
    for (i, d) in req.devices.iter().enumerate() {
        super::limits::check_name(&format!("devices[{i}]"), d.name())
            .map_err(|e| refused(e.to_string(), &format!("devices[{i}]")))?;
        if devices.iter().any(|x| x.name == d.name()) {
            return Err(refused(
                format!("device {:?} is declared twice", d.name()),
                &format!("devices[{i}]"),
            ));
        }
        if let (Some(seg), Some(m)) = (
            d.segment(),
            model.features.devices.iter().find(|m| m.name == d.name()),
        ) && seg != m.segment
        {
            return Err(refused(
                format!(
                    "device {:?} is declared on segment {seg:?}, the model has it on {:?}",
                    d.name(),
                    m.segment
                ),
                &format!("devices[{i}].segment"),
            ));
        }
        devices.push(DeclaredDevice {
            name: d.name().to_string(),
            segment: d.segment().map(str::to_string),
        });
    }
    let missing: Vec<&str> = model
        .features
        .devices
        .iter()
        .filter(|m| !devices.iter().any(|d| d.name == m.name))
        .map(|m| m.name.as_str())
        .collect();
    if !missing.is_empty() {
        return Err(refused(
            format!(
                "the model of subject {subject_id} (version {version}) needs devices that are \
                 not declared: missing {}",
                missing.join(", ")
            ),
            "devices",
        ));
    }
    let rate_hz = match req.rate_hz {
        Some(r) => r,
        None => model_rate(state, subject_id, version).await?,
    };
    if !RATE_HZ.contains(&rate_hz) {
        return Err(refused(
            format!(
                "rate_hz must be within {}-{} Hz, got {rate_hz}",
                RATE_HZ.start(),
                RATE_HZ.end()
            ),
            "rate_hz",
        ));
    }
    Ok(V2Params {
        devices,
        quaternion_order: req.quaternion_order.unwrap_or_default(),
        time_unit: req.time_unit.unwrap_or_default(),
        rate_hz,
        calibration_id: req.calibration_id,
    })
}

/// The rate of the model's training sessions: the median over them of (frames - 1) / duration.
async fn model_rate(state: &AppState, subject_id: i64, version: i64) -> Result<f64, StreamError> {
    let internal = |e: crate::storage::StoreError| StreamError::Internal(e.to_string());
    let row = state
        .store
        .model(subject_id, version)
        .await
        .map_err(internal)?;
    let sessions = state
        .store
        .sessions_by_id(subject_id, &row.session_ids)
        .await
        .map_err(internal)?;
    let mut rates: Vec<f64> = sessions
        .iter()
        .filter(|s| s.frames >= 2 && s.duration_s > 0.0)
        .map(|s| (s.frames - 1) as f64 / s.duration_s)
        .collect();
    rates.sort_by(f64::total_cmp);
    rates.get(rates.len() / 2).copied().ok_or_else(|| {
        refused(
            "the model's training sessions do not give a rate; give rate_hz",
            "rate_hz",
        )
    })
}

/// A stored calibration of the subject ([`super::calibrations::stored`]): an unknown id (or
/// another subject's) and one that fails its checks refuse the `open`, naming `calibration_id`.
pub async fn stored_calibration(
    state: &AppState,
    subject_id: i64,
    id: i64,
) -> Result<Calibration, StreamError> {
    use super::error::ServiceError;
    match super::calibrations::stored(state, subject_id, id).await {
        Ok(c) => Ok(c),
        Err(e @ (ServiceError::NotFound { .. } | ServiceError::Conflict(_))) => {
            Err(refused(format!("calibration_id: {e}"), "calibration_id"))
        }
        Err(e) => Err(StreamError::Internal(e.to_string())),
    }
}

/// The mounting of every model device from `cal`, or why it cannot be applied.
fn mounts_of(cal: &Calibration, model: &TranslationModel) -> Result<Mounts, String> {
    let refusals: Vec<&str> = cal.refusals().iter().map(|f| f.message.as_str()).collect();
    if !refusals.is_empty() {
        return Err(format!(
            "the calibration has refusals: {}",
            refusals.join("; ")
        ));
    }
    let mut out = Vec::with_capacity(model.features.devices.len());
    let mut missing = Vec::new();
    for d in &model.features.devices {
        match (
            cal.mount_for(&d.name),
            cal.devices.iter().find(|m| m.device == d.name),
        ) {
            (Some(q), Some(m)) if m.segment == d.segment => out.push(q),
            _ => missing.push(d.name.as_str()),
        }
    }
    if !missing.is_empty() {
        return Err(format!(
            "the calibration has no mounting for {} on the model's segments",
            missing.join(", ")
        ));
    }
    Ok(out)
}

/// One mounting per model device, in the model's order.
type Mounts = Vec<UnitQuaternion<f64>>;

/// What a device sample carries, checked.
#[derive(Clone, Copy, Debug)]
enum Reading {
    Quat([f64; 4]),
    Inertial {
        gyro: [f64; 3],
        accel: [f64; 3],
        mag: Option<[f64; 3]>,
    },
}

impl Reading {
    fn kind(&self) -> &'static str {
        match self {
            Reading::Quat(_) => "orientations (q)",
            Reading::Inertial { .. } => "raw inertial samples (gyro, accel)",
        }
    }
}

/// One model device's input side.
struct DeviceInput {
    /// What its first sample was: a device sends one kind.
    kind: Option<&'static str>,
    /// Its last accepted sample, seconds.
    last_t: Option<f64>,
    /// After a resume: samples at or before this are the gateway's resends, skipped quietly.
    skip_upto: Option<f64>,
    probe: UnitProbe<(f64, Reading)>,
    ahrs: Ahrs,
    ahrs_t: Option<f64>,
}

impl DeviceInput {
    fn new() -> DeviceInput {
        DeviceInput {
            kind: None,
            last_t: None,
            skip_upto: None,
            probe: UnitProbe::default(),
            ahrs: Ahrs::new(AhrsParams::default()),
            ahrs_t: None,
        }
    }
}

/// A calibration in progress.
#[derive(Clone, Copy, Debug)]
struct Pending {
    standing: Interval,
    /// `None` until the standing pass is applied; then the grid time of the final pass.
    walk_until: Option<f64>,
}

/// A protocol-2 stream's state beside its tracker.
pub struct V2Stream {
    pub params: V2Params,
    /// Declared name to model device index (`None`: declared, not used by the model).
    slots: HashMap<String, Option<usize>>,
    inputs: Vec<DeviceInput>,
    aligner: Aligner,
    history: History,
    /// The mounting applied to frames now, if any.
    mounts: Option<Mounts>,
    /// What a refused final pass falls back to: the stored calibration, or the last final pass
    /// accepted on this stream.
    accepted: Option<Mounts>,
    pending: Option<Pending>,
    /// The mounting changed: the tracker restarts its posture reference at the next frame.
    restart: bool,
    /// Where a restarted tracker starts when the stream has no estimate yet.
    initial_position: Option<[f64; 3]>,
    initial_heading: Option<f64>,
    /// The newest grid time stepped.
    last_grid: Option<f64>,
}

impl V2Stream {
    /// A new stream (`resume_after`: the last stored frame's time, for a stream rebuilt after a
    /// restart of the service).
    pub fn new(
        params: V2Params,
        model: &TranslationModel,
        calibration: Option<&Calibration>,
        start: (Option<[f64; 3]>, Option<f64>),
        resume_after: Option<f64>,
    ) -> Result<V2Stream, StreamError> {
        let n = model.features.devices.len();
        let slots = params
            .devices
            .iter()
            .map(|d| {
                let idx = model.features.devices.iter().position(|m| m.name == d.name);
                (d.name.clone(), idx)
            })
            .collect();
        let cfg = AlignConfig {
            dt: 1.0 / params.rate_hz,
            max_gap_s: MAX_GAP_S,
            max_wait_s: MAX_WAIT_S,
            max_buffered: MAX_BUFFERED,
        };
        let mounts = match calibration {
            Some(c) => Some(mounts_of(c, model).map_err(|m| refused(m, "calibration_id"))?),
            None => None,
        };
        Ok(V2Stream {
            slots,
            inputs: (0..n).map(|_| DeviceInput::new()).collect(),
            aligner: match resume_after {
                Some(t) => Aligner::after(n, cfg, t),
                None => Aligner::new(n, cfg),
            },
            history: History::new(MAX_HISTORY_FRAMES, HISTORY_S),
            accepted: mounts.clone(),
            mounts,
            pending: None,
            restart: false,
            initial_position: start.0,
            initial_heading: start.1,
            last_grid: resume_after,
            params,
        })
    }

    /// Whether a mounting is applied.
    pub fn calibrated(&self) -> bool {
        self.mounts.is_some()
    }

    /// Declared devices the model does not use.
    pub fn ignored_devices(&self) -> Vec<String> {
        self.params
            .devices
            .iter()
            .filter(|d| self.slots.get(&d.name).is_some_and(|s| s.is_none()))
            .map(|d| d.name.clone())
            .collect()
    }

    /// A new connection took the stream over: what it resends up to each device's last sample
    /// is skipped quietly.
    pub fn on_resume(&mut self) {
        for d in &mut self.inputs {
            d.skip_upto = d.last_t;
        }
    }
}

/// What one protocol-2 message did.
#[derive(Default)]
pub struct Effects {
    /// New estimates, each with whether its frame was calibrated.
    pub positions: Vec<(Position, bool)>,
    pub errors: Vec<ErrorMsg>,
    pub calibrations: Vec<CalibrationMsg>,
    /// The timestamps are not in the declared unit: the stream is closed with this error.
    pub fatal: Option<ErrorMsg>,
    /// Hub-clock time the message arrived (the safety state's clock for its frames).
    pub arrived: f64,
}

impl Effects {
    /// Publishes the new estimates (latest map, operators) and returns the gateway's reply,
    /// `estimates` with each estimate's `calibrated`, or nothing when the message completed no
    /// frame.
    pub fn publish(&mut self, state: &AppState, durable_seq: i64) -> Option<GatewayOut> {
        if self.positions.is_empty() {
            return None;
        }
        let positions = std::mem::take(&mut self.positions);
        let estimates = positions
            .iter()
            .map(|(p, calibrated)| EstimateV2Msg {
                estimate: EstimateMsg::from(p),
                calibrated: *calibrated,
            })
            .collect();
        state
            .hub
            .publish(positions.into_iter().map(|(p, _)| p).collect());
        Some(GatewayOut::DeviceEstimates {
            estimates,
            durable_seq,
        })
    }
}

fn sample_error(message: String, field: &str, sample_index: Option<usize>) -> ErrorMsg {
    ErrorMsg {
        code: "bad_sample",
        message: format!("device_sample: {message}"),
        field: field.to_string(),
        sample_index,
    }
}

/// Checks one sample's values: `t` in seconds and the reading. The field of an error is the
/// sample's (`t`, `q`, `gyro`, ...).
fn check_sample(
    s: &DeviceSampleMsg,
    order: QuaternionOrder,
    unit: TimeUnitName,
) -> Result<(f64, Reading), (String, &'static str)> {
    let t = s.t / unit.per_second();
    if !t.is_finite() || t.abs() > MAX_ABS_TIME_S {
        return Err((
            format!(
                "t: must be a finite time within {MAX_ABS_TIME_S} s, got {}",
                s.t
            ),
            "t",
        ));
    }
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let reading = match (s.q, s.gyro, s.accel) {
        (Some(_), g, a) if g.is_some() || a.is_some() || s.mag.is_some() => {
            return Err((
                "q: a sample carries an orientation (q) or raw inertial values (gyro, accel, \
                 mag), not both"
                    .into(),
                "q",
            ));
        }
        (Some(q), _, _) => {
            let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !finite(&q) || (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                return Err((
                    format!("q: must be a unit quaternion ({order:?} order), norm {n}"),
                    "q",
                ));
            }
            Reading::Quat(order.to_wxyz(q))
        }
        (None, Some(gyro), Some(accel)) => {
            if !finite(&gyro) || gyro.iter().any(|x| x.abs() > MAX_GYRO_RAD_S) {
                return Err((
                    format!("gyro: must be finite rad/s within {MAX_GYRO_RAD_S}"),
                    "gyro",
                ));
            }
            if !finite(&accel) || accel.iter().any(|x| x.abs() > MAX_ABS_ACCELERATION) {
                return Err((
                    format!("accel: must be finite m/s^2 within {MAX_ABS_ACCELERATION}"),
                    "accel",
                ));
            }
            if s.mag
                .is_some_and(|m| !finite(&m) || m.iter().any(|x| x.abs() > 1e6))
            {
                return Err(("mag: must be finite, within 1e6".into(), "mag"));
            }
            Reading::Inertial {
                gyro,
                accel,
                mag: s.mag,
            }
        }
        (None, None, Some(_)) => {
            return Err((
                "gyro: a raw sample needs gyro (rad/s) with accel".into(),
                "gyro",
            ));
        }
        (None, Some(_), None) => {
            return Err((
                "accel: a raw sample needs accel (m/s^2) with gyro".into(),
                "accel",
            ));
        }
        (None, None, None) => {
            return Err((
                "q: a sample needs q, or gyro and accel (and optionally mag)".into(),
                "q",
            ));
        }
    };
    Ok((t, reading))
}

/// A sample taken for a model device: its index in the message, the device, raw `t`, and the
/// checked seconds and reading.
struct Taken {
    index: usize,
    device: usize,
    raw_t: f64,
    t: f64,
    reading: Reading,
}

/// The message's samples for model devices, each checked (errors into `fx`; samples of
/// declared devices the model does not use are dropped).
fn take(v2: &V2Stream, items: Vec<DeviceItem>, batch: bool, fx: &mut Effects) -> Vec<Taken> {
    let mut taken = Vec::with_capacity(items.len());
    for (i, item) in items.into_iter().enumerate() {
        let idx = batch.then_some(i);
        let s = match item {
            DeviceItem::Ok(s) => s,
            DeviceItem::Bad { field, message } => {
                fx.errors.push(sample_error(message, &field, idx));
                continue;
            }
        };
        let device = match v2.slots.get(&s.device) {
            Some(Some(d)) => *d,
            Some(None) => continue,
            None => {
                let declared: Vec<&str> =
                    v2.params.devices.iter().map(|d| d.name.as_str()).collect();
                fx.errors.push(sample_error(
                    format!(
                        "device: {:?} was not declared at open (declared: {})",
                        s.device,
                        declared.join(", ")
                    ),
                    "device",
                    idx,
                ));
                continue;
            }
        };
        match check_sample(&s, v2.params.quaternion_order, v2.params.time_unit) {
            Ok((t, reading)) => taken.push(Taken {
                index: i,
                device,
                raw_t: s.t,
                t,
                reading,
            }),
            Err((m, field)) => fx.errors.push(sample_error(m, field, idx)),
        }
    }
    taken
}

/// Steps one message's device samples (`batch`: errors name the sample's index).
pub fn step(core: &mut StreamCore, items: Vec<DeviceItem>, batch: bool, arrived: f64) -> Effects {
    let mut fx = Effects {
        arrived,
        ..Effects::default()
    };
    let Some(v2) = core.v2.as_deref_mut() else {
        return fx;
    };
    let mut taken = take(v2, items, batch, &mut fx);
    // In time order across devices (stable: each device's own order stays), so that a batch
    // grouped by device does not fill one device's buffer while the others wait.
    taken.sort_by(|a, b| a.t.total_cmp(&b.t));
    let mut full: HashMap<usize, (usize, Vec<usize>)> = HashMap::new();
    let model = core.model.clone();
    for s in taken {
        let idx = batch.then_some(s.index);
        let name = &model.features.devices[s.device].name;
        let v2 = core.v2.as_deref_mut().expect("a protocol-2 stream");
        let input = &mut v2.inputs[s.device];
        if input.skip_upto.is_some_and(|u| s.t <= u) {
            continue;
        }
        if let Some(prev) = input.last_t
            && s.t <= prev
        {
            fx.errors.push(sample_error(
                format!(
                    "t: times must increase per device: {} follows {prev} (device {name:?})",
                    s.t
                ),
                "t",
                idx,
            ));
            continue;
        }
        let kind = s.reading.kind();
        if input.kind.is_some_and(|k| k != kind) {
            fx.errors.push(sample_error(
                format!(
                    "device {name:?} sends {}; this sample has {kind}",
                    input.kind.unwrap_or_default()
                ),
                if matches!(s.reading, Reading::Quat(_)) {
                    "q"
                } else {
                    "gyro"
                },
                idx,
            ));
            continue;
        }
        input.kind = Some(kind);
        input.last_t = Some(s.t);
        let unit = v2.params.time_unit.unit();
        let released = match input.probe.push(s.raw_t, (s.t, s.reading), unit, name) {
            Probed::Held => continue,
            Probed::Release(r) => r,
            Probed::WrongUnit(why) => {
                fx.fatal = Some(ErrorMsg {
                    code: "bad_time_unit",
                    message: format!("t: {why}"),
                    field: "t".into(),
                    sample_index: idx,
                });
                return fx;
            }
        };
        for (_, (t, reading)) in released {
            feed(core, s.device, t, reading, &mut fx, &mut full);
        }
    }
    for (d, (n, waiting)) in full {
        let names = &core.model.features.devices;
        fx.errors.push(ErrorMsg {
            code: "buffer_full",
            message: format!(
                "device_sample: {n} samples of device {:?} dropped: it has {MAX_BUFFERED} \
                 samples waiting for {} (no sample at or past the next grid time)",
                names[d].name,
                waiting
                    .iter()
                    .map(|&w| names[w].name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            field: "device".into(),
            sample_index: None,
        });
    }
    fx
}

/// One released sample of device `d` at `t` seconds into the aligner (through the device's AHRS
/// for raw samples), and every frame it completes through the tracker.
fn feed(
    core: &mut StreamCore,
    d: usize,
    t: f64,
    reading: Reading,
    fx: &mut Effects,
    full: &mut HashMap<usize, (usize, Vec<usize>)>,
) {
    let v2 = core.v2.as_deref_mut().expect("a protocol-2 stream");
    let q = match reading {
        Reading::Quat(q) => q,
        Reading::Inertial { gyro, accel, mag } => {
            let input = &mut v2.inputs[d];
            let dt = input.ahrs_t.map_or(0.0, |p| t - p);
            input.ahrs_t = Some(t);
            match input.ahrs.update(
                Vector3::from(gyro),
                Vector3::from(accel),
                mag.map(Vector3::from),
                dt,
            ) {
                Some(q) => quat_to_wxyz(&q),
                // No orientation yet (a zero specific force at the first sample).
                None => return,
            }
        }
    };
    match v2.aligner.push(d, t, q) {
        Ok(()) => {}
        Err(PushError::Full { waiting_for }) => {
            let e = full.entry(d).or_insert((0, waiting_for));
            e.0 += 1;
            return;
        }
        // Cannot happen: times were checked against the device's last sample.
        Err(PushError::NotIncreasing { .. }) => return,
    }
    while let Some((g, raw)) = core
        .v2
        .as_deref_mut()
        .and_then(|v2| v2.aligner.next_frame())
    {
        frame(core, g, raw, fx);
    }
}

/// One grid frame: into the history, the calibration's progress, the mounting, the tracker.
fn frame(core: &mut StreamCore, g: f64, raw: Vec<[f64; 4]>, fx: &mut Effects) {
    let v2 = core.v2.as_deref_mut().expect("a protocol-2 stream");
    let pin = v2.pending.map(|p| p.standing.start_s);
    v2.history.push(g, raw.clone(), pin);
    v2.last_grid = Some(g);
    progress(v2, &core.model, g, fx);
    let calibrated = v2.mounts.is_some();
    let orientations: Vec<Orientation> = match &v2.mounts {
        Some(m) => raw
            .iter()
            .zip(m)
            .map(|(q, m)| match quat_from_wxyz(*q) {
                Some(r) => Orientation::Quat(quat_to_wxyz(&(r * m))),
                None => Orientation::Quat(*q),
            })
            .collect(),
        None => raw.iter().map(|q| Orientation::Quat(*q)).collect(),
    };
    if std::mem::take(&mut v2.restart) {
        // A new mounting: the posture reference restarts here (as after a gap), the position
        // and map heading go on from the last estimate.
        let (position, heading) = match &core.last {
            Some(p) => (Some([p.x, p.y, p.z]), Some(p.heading)),
            None => (v2.initial_position, v2.initial_heading),
        };
        match Tracker::new(
            &core.model,
            TrackerConfig {
                initial_position: position.unwrap_or([0.0; 3]),
                initial_heading: heading,
                max_gap_s: core.model.params.max_gap_s,
            },
        ) {
            Ok(t) => core.tracker = t,
            Err(e) => tracing::error!(error = %e, "a tracker could not restart"),
        }
    }
    match core.tracker.step(&Sample {
        t: g,
        orientations: &orientations,
        heading: None,
    }) {
        Ok(e) => {
            let p = core.position(&e, &orientations, fx.arrived);
            fx.positions.push((p, calibrated));
        }
        Err(e) => fx.errors.push(ErrorMsg {
            code: "bad_sample",
            message: format!("frame at {g} s: {e}"),
            field: e.field(),
            sample_index: None,
        }),
    }
}

/// Takes a `calibrate`: the standing interval (in the stream's unit) is checked and the
/// calibration starts; when the grid is already past the interval, its standing pass runs now.
pub fn request_calibration(core: &mut StreamCore, standing: IntervalMsg) -> Effects {
    let mut fx = Effects::default();
    let Some(v2) = core.v2.as_deref_mut() else {
        return fx;
    };
    let per = v2.params.time_unit.per_second();
    let s = Interval {
        start_s: standing.start / per,
        end_s: standing.end / per,
    };
    let bad = |m: String, field: &str| ErrorMsg::bad_message(format!("calibrate: {m}"), field);
    if !(s.start_s.is_finite() && s.end_s.is_finite() && s.start_s < s.end_s) {
        fx.errors.push(bad(
            format!(
                "standing: start {} must be before end {}, both finite",
                standing.start, standing.end
            ),
            "standing",
        ));
        return fx;
    }
    if s.end_s - s.start_s > MAX_STANDING_S {
        fx.errors.push(bad(
            format!(
                "standing: {:.3} s long; at most {MAX_STANDING_S} s",
                s.end_s - s.start_s
            ),
            "standing.end",
        ));
        return fx;
    }
    if let (Some(oldest), Some(last)) = (v2.history.oldest(), v2.last_grid)
        && s.start_s < oldest
        && s.start_s < last - HISTORY_S
    {
        fx.errors.push(bad(
            format!(
                "standing: starts at {} s, before the oldest frame kept ({oldest} s): the last \
                 {HISTORY_S} s are kept; send calibrate sooner",
                s.start_s
            ),
            "standing.start",
        ));
        return fx;
    }
    // A new request replaces one in progress.
    v2.pending = Some(Pending {
        standing: s,
        walk_until: None,
    });
    if let Some(g) = v2.last_grid {
        progress(v2, &core.model, g, &mut fx);
    }
    fx
}

/// Runs the calibration pass that is due at grid time `now`, if any.
fn progress(v2: &mut V2Stream, model: &TranslationModel, now: f64, fx: &mut Effects) {
    let Some(p) = v2.pending else { return };
    match p.walk_until {
        None if now >= p.standing.end_s => {
            let r = run_pass(v2, model, p.standing, p.standing.end_s);
            let msg = match r {
                Ok((cal, mounts)) => {
                    let ok = mounts.is_ok();
                    if let Ok(m) = mounts {
                        v2.mounts = Some(m);
                        v2.restart = true;
                        v2.pending = Some(Pending {
                            walk_until: Some(p.standing.end_s + WALK_S),
                            ..p
                        });
                    } else {
                        v2.pending = None;
                    }
                    report(CalibrationStage::Standing, ok, v2, &p, Some(&cal), None)
                }
                Err(e) => {
                    v2.pending = None;
                    report(CalibrationStage::Standing, false, v2, &p, None, Some(e))
                }
            };
            fx.calibrations.push(msg);
        }
        Some(until) if now >= until => {
            let r = run_pass(v2, model, p.standing, now);
            if let Ok((cal, _)) = &r
                && let Some(later) = walk_not_over(cal, &p, now)
            {
                v2.pending = Some(Pending {
                    walk_until: Some(later),
                    ..p
                });
                return;
            }
            v2.pending = None;
            let (applied, cal, err) = match r {
                Ok((cal, Ok(m))) => {
                    v2.accepted = Some(m.clone());
                    v2.mounts = Some(m);
                    (true, Some(cal), None)
                }
                Ok((cal, Err(_))) => (false, Some(cal), None),
                Err(e) => (false, None, Some(e)),
            };
            if !applied {
                // Refused: back to what was accepted before (or uncalibrated).
                v2.mounts = v2.accepted.clone();
            }
            v2.restart = true;
            let msg = report(CalibrationStage::Final, applied, v2, &p, cal.as_ref(), err);
            fx.calibrations.push(msg);
        }
        _ => {}
    }
}

/// When the final pass should wait for more of the walk: no walk found yet (the subject still
/// standing, or moving for less than the calibration's shortest walk), or a walk shorter than
/// [`WALK_S`] that goes on at the newest frame; `None` once the walk is whole or the wait
/// ([`MAX_WALK_WAIT_S`] after the standing interval) is over.
fn walk_not_over(cal: &Calibration, p: &Pending, now: f64) -> Option<f64> {
    let later = match cal.walk {
        None => now + WALK_RETRY_S,
        Some(w) if w.end_s - w.start_s < WALK_S - WALK_RETRY_S && w.end_s >= now - 0.5 => {
            (w.start_s + WALK_S).max(now + WALK_RETRY_S)
        }
        Some(_) => return None,
    };
    (later <= p.standing.end_s + MAX_WALK_WAIT_S).then_some(later)
}

/// One calibration pass over the history from the standing interval's start to `end`: the
/// calibration, and its mounting or why it is not applied.
#[allow(clippy::type_complexity)]
fn run_pass(
    v2: &V2Stream,
    model: &TranslationModel,
    standing: Interval,
    end: f64,
) -> Result<(Calibration, Result<Mounts, String>), String> {
    let devices = model.features.devices.clone();
    let heading_device = devices[model.features.heading_device].name.clone();
    let frames: Vec<Frame> = v2
        .history
        .between(standing.start_s, end)
        .map(|(t, q)| Frame {
            t: *t,
            position: None,
            orientations: q.iter().map(|q| Orientation::Quat(*q)).collect(),
            heading: None,
            acceleration: None,
        })
        .collect();
    let session = CaptureSession {
        format_version: SESSION_FORMAT_VERSION,
        name: "stream".into(),
        devices,
        heading_device,
        acceleration_frame: AccelerationFrame::World,
        segment_lengths: None,
        initial_heading: None,
        frames,
    };
    let opts = CalibrationOptions {
        standing: Some(standing),
        walk: None,
        max_walk_s: WALK_S,
        ..CalibrationOptions::default()
    };
    let cal = calibrate(&session, &opts).map_err(|e| e.to_string())?;
    let mounts = mounts_of(&cal, model);
    Ok((cal, mounts))
}

/// The message for a pass.
fn report(
    stage: CalibrationStage,
    applied: bool,
    v2: &V2Stream,
    p: &Pending,
    cal: Option<&Calibration>,
    error: Option<String>,
) -> CalibrationMsg {
    let secs = |i: &Interval| SecondsInterval {
        start_s: i.start_s,
        end_s: i.end_s,
    };
    let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
    let findings: Vec<FindingMsg> = cal
        .map(|c| {
            c.findings
                .iter()
                .map(|f| FindingMsg {
                    kind: name(serde_json::to_value(f.kind).unwrap_or_default()),
                    severity: name(serde_json::to_value(f.severity).unwrap_or_default()),
                    devices: f.devices.clone(),
                    message: f.message.clone(),
                })
                .collect()
        })
        .unwrap_or_default();
    let refusals: Vec<&str> = cal
        .map(|c| c.refusals().iter().map(|f| f.message.as_str()).collect())
        .unwrap_or_default();
    let now = if v2.mounts.is_some() {
        "the stream keeps its previous calibration"
    } else {
        "the stream goes on uncalibrated"
    };
    let message = match (stage, applied, &error) {
        (_, _, Some(e)) => format!("no calibration: {e}; {now}"),
        (CalibrationStage::Standing, true, _) => format!(
            "standing pass applied (heading assumed); gathering {WALK_S} s of walking for the \
             final pass"
        ),
        (CalibrationStage::Final, true, _) => match cal.and_then(|c| c.walk) {
            Some(w) => format!(
                "final pass applied: heading from the walk at {:.2}-{:.2} s, no refusal{}",
                w.start_s,
                w.end_s,
                if cal.is_some_and(|c| !c.findings.is_empty()) {
                    " (see the warnings)"
                } else {
                    ""
                }
            ),
            None => format!(
                "final pass applied without a walk (none of 2 s within {MAX_WALK_WAIT_S} s of \
                 the standing interval): the heading is assumed and left/right is not checked"
            ),
        },
        (_, false, _) if !refusals.is_empty() => {
            format!("refused: {}; {now}", refusals.join("; "))
        }
        (_, false, _) => format!("not applied: the model's devices are not all calibrated; {now}"),
    };
    CalibrationMsg {
        stage,
        applied,
        calibrated: v2.mounts.is_some(),
        standing: secs(&p.standing),
        walk: cal.and_then(|c| c.walk.as_ref()).map(secs),
        devices: cal
            .map(|c| {
                c.devices
                    .iter()
                    .map(|d| MountMsg {
                        device: d.device.clone(),
                        segment: d.segment.clone(),
                        mount: d.mount,
                    })
                    .collect()
            })
            .unwrap_or_default(),
        heading_rad: cal.map(|c| c.heading_rad),
        findings,
        error,
        message,
    }
}
