//! The WebSocket protocol as types: every message of the gateway socket (`/api/v1/ws/gateway`)
//! and the operator socket (`/api/v1/ws/live`), in both directions, and the close codes.
//! `openapi/websocket-messages.schema.json` documents the same messages; a test serialises every
//! variant here and checks it against that schema, and checks that each message the schema names
//! parses into these types, so the two cannot drift apart.
//!
//! The gateway socket speaks protocol 1 (`sample`/`samples`: one frame of every device, by
//! position) and protocol 2 (`device_sample`/`device_samples`/`calibrate`: devices by name, each
//! on its own clock; see `service::gateway_v2`), chosen at `open`. Protocol 1's two sample
//! messages have the fast parse path below; protocol 2's go through the full parser.

use super::live::Position;
use crate::core::session::Orientation;
use serde::{Deserialize, Deserializer, Serialize};

/// Largest gateway message (a batch of samples), bytes. A 10-sample batch of 7 quaternion
/// devices is about 2.5 KB; 4 MiB allows batches of over ten thousand samples (minutes of a
/// gateway's backlog after a network cut) while a single message stays far below what the
/// service can hold for a thousand gateways at once.
pub const MAX_GATEWAY_MESSAGE_BYTES: usize = 4 << 20;

/// Read buffer of a service WebSocket, bytes (tungstenite's default is 128 KiB). tungstenite 0.29
/// zero-fills the buffer's free capacity before every socket read (`FrameCodec::read_in`), so
/// with the default that memset was 7.9 % of the server's CPU at 1000 gateways x 100 Hz single
/// samples (perf, cpu-clock samples), and every connection held 128 KiB. 16 KiB holds a
/// 10-sample batch in one read; a larger message still arrives whole (the buffer grows to the
/// frame, up to [`MAX_GATEWAY_MESSAGE_BYTES`]), in more reads.
pub const READ_BUFFER_BYTES: usize = 16 << 10;
/// Largest operator message (a `subscribe`), bytes: [`MAX_SUBSCRIPTION`] ids of up to 20 digits
/// and a separator each is under 220 KB.
pub const MAX_OPERATOR_MESSAGE_BYTES: usize = 256 << 10;
/// Most subject ids one operator may subscribe to. A site with ten thousand tracked people is
/// beyond this service's one-process scale (see BENCHMARKS.md); a dashboard that wants all of
/// them subscribes with `null`.
pub const MAX_SUBSCRIPTION: usize = 10_000;

/// Close codes of both sockets. 44xx codes are named after the HTTP status they resemble.
pub mod close {
    /// The gateway sent `close`; everything is stored.
    pub const NORMAL: u16 = 1000;
    /// The service is shutting down (reconnect and resume).
    pub const GOING_AWAY: u16 = 1001;
    /// A binary message: only JSON text is spoken.
    pub const UNSUPPORTED: u16 = 1003;
    /// A message over the size limit.
    pub const TOO_BIG: u16 = 1009;
    /// The service failed (the cause is in its log).
    pub const INTERNAL: u16 = 1011;
    /// The service is at capacity (it shed samples in the last seconds): try again later, or
    /// another replica. Only `open` is refused so; resumed streams keep their place.
    pub const TRY_AGAIN_LATER: u16 = 1013;
    /// Protocol violation: first message not `open`/`resume`, a second `open`, an unknown type.
    pub const PROTOCOL: u16 = 4400;
    /// The token may not stream for the subject (or the subject does not exist: a gateway
    /// token does not learn which subjects exist).
    pub const FORBIDDEN: u16 = 4403;
    /// Unknown subject (admin tokens only) or stream.
    pub const NOT_FOUND: u16 = 4404;
    /// No `open` or `resume` within 30 s.
    pub const TIMEOUT: u16 = 4408;
    /// The subject has no model, or a newer connection took the stream over.
    pub const CONFLICT: u16 = 4409;
    /// The stream was closed by its gateway and cannot be resumed.
    pub const GONE: u16 = 4410;
}

/// A message from a gateway.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum GatewayIn {
    /// First message: a new stream for a subject. The fields after `initial_heading` are
    /// protocol 2's (named devices, per-device samples); a protocol-1 `open` must leave them out.
    Open {
        subject_id: i64,
        /// Metres; default the origin.
        #[serde(default)]
        initial_position: Option<[f64; 3]>,
        /// Radians; default the first sample's heading as it is.
        #[serde(default)]
        initial_heading: Option<f64>,
        /// 1 (default: one synchronised frame of every device per sample, by position) or 2.
        #[serde(default)]
        protocol: Option<u32>,
        /// Protocol 2: the devices the gateway will send, by name (matched to the model's).
        #[serde(default)]
        devices: Option<Vec<DeviceDecl>>,
        /// Protocol 2: the component order of the quaternions (default `wxyz`).
        #[serde(default)]
        quaternion_order: Option<QuaternionOrder>,
        /// Protocol 2: the unit of the timestamps (default `s`).
        #[serde(default)]
        time_unit: Option<TimeUnitName>,
        /// Protocol 2: the grid rate, Hz (default the rate of the model's training sessions).
        #[serde(default)]
        rate_hz: Option<f64>,
        /// Protocol 2: a stored calibration to apply from the first sample.
        #[serde(default)]
        calibration_id: Option<i64>,
    },
    /// First message: continue a stream after a reconnect.
    Resume { stream_id: String },
    /// One posture sample.
    Sample(SampleMsg),
    /// A batch; each element is parsed on its own, so one bad sample does not lose the others.
    Samples { samples: Vec<SampleItem> },
    /// End the stream: everything stored, no resume. (A struct variant, so that unknown fields
    /// are refused as in the others.)
    Close {},
    /// Protocol 2: one device's sample, on its own time.
    DeviceSample(DeviceSampleMsg),
    /// Protocol 2: a batch of device samples, in any order of devices; each element is parsed
    /// on its own.
    DeviceSamples { samples: Vec<DeviceItem> },
    /// Protocol 2: calibrate from the interval in which the subject stood still (gateway clock,
    /// in the stream's time unit; it may lie in the past, within the kept history, or ahead).
    Calibrate { standing: IntervalMsg },
}

impl GatewayIn {
    /// The message types a gateway may send (to tell a malformed known message, answered with
    /// an `error`, from an unknown type, which closes the socket).
    pub const TYPES: [&'static str; 8] = [
        "open",
        "resume",
        "sample",
        "samples",
        "close",
        "device_sample",
        "device_samples",
        "calibrate",
    ];
}

/// A device a protocol-2 gateway declares at `open`: its name (as the model names it), or the
/// name and the segment it is on (checked against the model's).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(
    untagged,
    expecting = "a device name, or an object {\"name\": ..., \"segment\": ...}"
)]
pub enum DeviceDecl {
    Name(String),
    Full(DeviceSpec),
}

/// The object form of [`DeviceDecl`].
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSpec {
    pub name: String,
    #[serde(default)]
    pub segment: Option<String>,
}

impl DeviceDecl {
    pub fn name(&self) -> &str {
        match self {
            DeviceDecl::Name(n) => n,
            DeviceDecl::Full(d) => &d.name,
        }
    }
    pub fn segment(&self) -> Option<&str> {
        match self {
            DeviceDecl::Name(_) => None,
            DeviceDecl::Full(d) => d.segment.as_deref(),
        }
    }
}

/// The order of a protocol-2 stream's quaternion components.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QuaternionOrder {
    /// `[w, x, y, z]` (the service's own order, and protocol 1's).
    #[default]
    Wxyz,
    /// `[x, y, z, w]` (ROS, Unity, Android, Eigen's storage order).
    Xyzw,
}

impl QuaternionOrder {
    /// The quaternion as `[w, x, y, z]`.
    pub fn to_wxyz(self, q: [f64; 4]) -> [f64; 4] {
        match self {
            QuaternionOrder::Wxyz => q,
            QuaternionOrder::Xyzw => [q[3], q[0], q[1], q[2]],
        }
    }
}

/// The unit of a protocol-2 stream's timestamps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum TimeUnitName {
    #[default]
    #[serde(rename = "s")]
    Seconds,
    #[serde(rename = "ms")]
    Milliseconds,
    #[serde(rename = "us")]
    Microseconds,
    #[serde(rename = "ns")]
    Nanoseconds,
}

impl TimeUnitName {
    /// The core's unit.
    pub fn unit(self) -> crate::core::sync::TimeUnit {
        use crate::core::sync::TimeUnit;
        match self {
            TimeUnitName::Seconds => TimeUnit::Seconds,
            TimeUnitName::Milliseconds => TimeUnit::Milliseconds,
            TimeUnitName::Microseconds => TimeUnit::Microseconds,
            TimeUnitName::Nanoseconds => TimeUnit::Nanoseconds,
        }
    }
    /// Units per second: a timestamp in this unit divided by it is seconds (a division, not a
    /// multiplication by the reciprocal, so that seconds pass through exactly and other units
    /// are correctly rounded).
    pub fn per_second(self) -> f64 {
        match self {
            TimeUnitName::Seconds => 1.0,
            TimeUnitName::Milliseconds => 1e3,
            TimeUnitName::Microseconds => 1e6,
            TimeUnitName::Nanoseconds => 1e9,
        }
    }
}

/// One device's sample in protocol 2: a quaternion (`q`, in the stream's component order) or a
/// raw inertial sample (`gyro` rad/s and `accel` m/s^2, optionally `mag` in any unit), never
/// both; `t` in the stream's time unit, strictly increasing per device.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSampleMsg {
    pub device: String,
    pub t: f64,
    #[serde(default)]
    pub q: Option<[f64; 4]>,
    #[serde(default)]
    pub gyro: Option<[f64; 3]>,
    #[serde(default)]
    pub accel: Option<[f64; 3]>,
    #[serde(default)]
    pub mag: Option<[f64; 3]>,
}

/// One element of a `device_samples` batch: a device sample, or why it is not one.
#[derive(Clone, Debug, PartialEq)]
pub enum DeviceItem {
    Ok(DeviceSampleMsg),
    Bad { field: String, message: String },
}

impl<'de> Deserialize<'de> for DeviceItem {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<DeviceItem, D::Error> {
        let mut v = serde_json::Value::deserialize(d)?;
        // Batch elements may carry "type": "device_sample" (as single samples do).
        if let Some(o) = v.as_object_mut()
            && o.get("type").and_then(|t| t.as_str()) == Some("device_sample")
        {
            o.remove("type");
        }
        Ok(
            match serde_path_to_error::deserialize::<_, DeviceSampleMsg>(v) {
                Ok(s) => DeviceItem::Ok(s),
                Err(e) => {
                    let (field, message) = path_and_message(e);
                    DeviceItem::Bad { field, message }
                }
            },
        )
    }
}

/// An interval on the gateway's clock, in the stream's time unit.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntervalMsg {
    pub start: f64,
    pub end: f64,
}

/// A gateway's text frame, once parsed.
#[derive(Clone, Debug, PartialEq)]
pub enum Incoming {
    Msg(GatewayIn),
    /// A known type with bad content, or not JSON: answered with an error, the stream goes on.
    Bad(ErrorMsg),
    /// An unknown type: a protocol violation (the socket closes with 4400).
    Unknown(String),
}

/// The common messages (`sample`, `samples`) parsed straight from the text into a flat struct,
/// without the intermediate `serde_json::Value` and without serde's buffering of internally
/// tagged enums (together most of the parse cost at 1000 gateways). A message this does not
/// take, malformed ones included, goes through the full parser, which gives the same result
/// for the messages taken here and the precise errors for the rest.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Fast {
    #[serde(rename = "type")]
    kind: FastKind,
    #[serde(default)]
    t: Field<f64>,
    #[serde(default)]
    orientations: Field<Vec<Orientation>>,
    #[serde(default)]
    heading: Field<f64>,
    #[serde(default)]
    samples: Field<Vec<FastItem>>,
}

/// A field that may be absent, `null` or a value (an `Option` cannot tell the first two apart,
/// and the full parser refuses a `null` where a field does not belong).
#[derive(Default)]
enum Field<T> {
    #[default]
    Absent,
    Given(Option<T>),
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Field<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Option::<T>::deserialize(d).map(Field::Given)
    }
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum FastKind {
    Sample,
    Samples,
}

/// A batch element on the fast path: exactly a sample, with an optional `"type":"sample"`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FastItem {
    #[serde(rename = "type", default)]
    kind: Option<SampleTag>,
    t: f64,
    orientations: Vec<Orientation>,
    #[serde(default)]
    heading: Option<f64>,
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum SampleTag {
    Sample,
}

impl Fast {
    fn message(self) -> Option<GatewayIn> {
        use Field::{Absent, Given};
        match (
            self.kind,
            self.t,
            self.orientations,
            self.heading,
            self.samples,
        ) {
            (FastKind::Sample, Given(Some(t)), Given(Some(orientations)), heading, Absent) => {
                Some(GatewayIn::Sample(SampleMsg {
                    t,
                    orientations,
                    heading: match heading {
                        Absent => None,
                        Given(h) => h,
                    },
                }))
            }
            (FastKind::Samples, Absent, Absent, Absent, Given(Some(samples))) => {
                Some(GatewayIn::Samples {
                    samples: samples
                        .into_iter()
                        .map(|i| {
                            let (Some(SampleTag::Sample) | None) = i.kind;
                            SampleItem::Ok(SampleMsg {
                                t: i.t,
                                orientations: i.orientations,
                                heading: i.heading,
                            })
                        })
                        .collect(),
                })
            }
            _ => None,
        }
    }
}

/// Parses a gateway's text frame.
pub fn parse_gateway(text: &str) -> Incoming {
    if let Ok(m) = serde_json::from_str::<Fast>(text)
        && let Some(m) = m.message()
    {
        return Incoming::Msg(m);
    }
    parse_gateway_full(text)
}

/// The full parser: every message, with the field of any error.
fn parse_gateway_full(text: &str) -> Incoming {
    let v: serde_json::Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(e) => return Incoming::Bad(ErrorMsg::bad_message(format!("not JSON: {e}"), "")),
    };
    let kind = v.get("type").and_then(|t| t.as_str()).map(str::to_owned);
    match serde_path_to_error::deserialize::<_, GatewayIn>(v) {
        Ok(m) => Incoming::Msg(m),
        Err(e) => match kind.as_deref() {
            Some(k) if GatewayIn::TYPES.contains(&k) => {
                let (field, message) = path_and_message(e);
                let code = if k == "sample" || k == "device_sample" {
                    "bad_sample"
                } else {
                    "bad_message"
                };
                Incoming::Bad(ErrorMsg {
                    code,
                    message: format!("{k}: {message}"),
                    field,
                    sample_index: None,
                })
            }
            other => Incoming::Unknown(format!(
                "unknown message type {other:?}; expected one of {:?}",
                GatewayIn::TYPES
            )),
        },
    }
}

/// Parses an operator's text frame: its new subscription (`None` is every subject), or the
/// error to send back. At most [`MAX_SUBSCRIPTION`] ids.
pub fn parse_operator(text: &str) -> Result<Option<Vec<i64>>, ErrorMsg> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| ErrorMsg::bad_message(format!("not JSON: {e}"), ""))?;
    let m: OperatorIn = serde_path_to_error::deserialize(v).map_err(|e| {
        let (field, message) = path_and_message(e);
        ErrorMsg::bad_message(
            format!("{message}; expected {{\"type\":\"subscribe\",\"subjects\":[ids] or null}}"),
            if field.is_empty() {
                "type".into()
            } else {
                field
            },
        )
    })?;
    let OperatorIn::Subscribe { subjects } = m;
    check_subscription(subjects.as_deref()).map_err(|m| ErrorMsg::bad_message(m, "subjects"))?;
    Ok(subjects)
}

/// A subscription's size.
pub fn check_subscription(ids: Option<&[i64]>) -> Result<(), String> {
    match ids {
        Some(v) if v.len() > MAX_SUBSCRIPTION => Err(format!(
            "subjects: at most {MAX_SUBSCRIPTION} ids (subscribe with null for every subject)"
        )),
        _ => Ok(()),
    }
}

/// A posture sample as the gateway sends it.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleMsg {
    /// Seconds, strictly increasing within a stream.
    pub t: f64,
    /// One per model device, in the order `opened.devices` gives.
    pub orientations: Vec<Orientation>,
    /// Radians, from the heading device; default its orientation's yaw.
    #[serde(default)]
    pub heading: Option<f64>,
}

/// One element of a `samples` batch: a sample, or why it is not one (with the field).
#[derive(Clone, Debug, PartialEq)]
pub enum SampleItem {
    Ok(SampleMsg),
    Bad { field: String, message: String },
}

impl<'de> Deserialize<'de> for SampleItem {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<SampleItem, D::Error> {
        let mut v = serde_json::Value::deserialize(d)?;
        // Batch elements may carry "type": "sample" (as single samples do).
        if let Some(o) = v.as_object_mut()
            && o.get("type").and_then(|t| t.as_str()) == Some("sample")
        {
            o.remove("type");
        }
        Ok(match serde_path_to_error::deserialize::<_, SampleMsg>(v) {
            Ok(s) => SampleItem::Ok(s),
            Err(e) => {
                let (field, message) = path_and_message(e);
                SampleItem::Bad { field, message }
            }
        })
    }
}

/// The field path and message of a serde error (unknown and missing fields are named in the
/// message, not the path); the path is empty when there is none.
pub fn path_and_message<E: std::fmt::Display>(
    e: serde_path_to_error::Error<E>,
) -> (String, String) {
    let path = e.path().to_string();
    let inner = e.into_inner().to_string();
    let field = if path == "." {
        if inner.contains("field `") {
            inner.split('`').nth(1).unwrap_or("").to_string()
        } else {
            String::new()
        }
    } else {
        path
    };
    (field, inner)
}

/// An estimate as the gateway receives it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EstimateMsg {
    pub seq: i64,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub heading: f64,
    pub cluster: Option<u32>,
    pub gap: bool,
    /// Radial RMS horizontal error the model expects, metres (`sqrt(cov[0] + cov[2])`).
    pub sigma_m: f64,
    /// Horizontal position covariance `[xx, xy, yy]`, m^2.
    pub cov: [f64; 3],
    /// Distance to the nearest cluster centre over that cluster's RMS member distance.
    pub novelty: f64,
    /// `novelty` above the model's threshold.
    pub novel: bool,
}

impl From<&Position> for EstimateMsg {
    fn from(p: &Position) -> EstimateMsg {
        EstimateMsg {
            seq: p.seq,
            t: p.t,
            x: p.x,
            y: p.y,
            z: p.z,
            heading: p.heading,
            cluster: p.cluster,
            gap: p.gap,
            sigma_m: p.sigma_m,
            cov: p.cov,
            novelty: p.novelty,
            novel: p.novel,
        }
    }
}

/// A message to a gateway.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum GatewayOut {
    Opened {
        stream_id: String,
        subject_id: i64,
        model_version: i64,
        resumed: bool,
        /// The seq the next sample will get. After a restart of the service this is
        /// `durable_seq + 1`: the gateway resends its samples from there.
        next_seq: i64,
        /// Every estimate with `seq <= durable_seq` is stored; -1 when none is.
        durable_seq: i64,
        devices: Vec<String>,
        /// The last estimate (on resume).
        last: Option<EstimateMsg>,
    },
    Estimate {
        #[serde(flatten)]
        estimate: EstimateMsg,
        durable_seq: i64,
    },
    Estimates {
        estimates: Vec<EstimateMsg>,
        durable_seq: i64,
    },
    Error(ErrorMsg),
    /// The message's samples were refused under overload and got no seq: the stream goes on
    /// (the interval is a gap in its track). Counted in `/metrics`.
    Shed {
        samples: usize,
        reason: ShedReason,
        message: &'static str,
    },
    Closed {
        stream_id: String,
        estimates: i64,
    },
    /// Protocol 2's `opened`: protocol 1's fields and what the stream was opened with.
    #[serde(rename = "opened")]
    OpenedV2(Box<OpenedV2>),
    /// Protocol 2's answer to device samples: the estimates of the grid frames they completed
    /// (none when they completed no frame; then nothing is sent).
    #[serde(rename = "estimates")]
    DeviceEstimates {
        estimates: Vec<EstimateV2Msg>,
        durable_seq: i64,
    },
    /// Protocol 2: the result of a calibration pass.
    Calibration(Box<CalibrationMsg>),
}

/// Protocol 2's `opened` (see [`GatewayOut::OpenedV2`]).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OpenedV2 {
    pub stream_id: String,
    pub subject_id: i64,
    pub model_version: i64,
    pub resumed: bool,
    pub next_seq: i64,
    pub durable_seq: i64,
    /// The model's devices, each of which the gateway declared.
    pub devices: Vec<String>,
    pub last: Option<EstimateMsg>,
    /// Always 2.
    pub protocol: u32,
    /// The grid the service resamples the devices onto, Hz.
    pub rate_hz: f64,
    pub quaternion_order: QuaternionOrder,
    pub time_unit: TimeUnitName,
    /// Declared devices the model does not use: their samples are accepted and dropped.
    pub ignored_devices: Vec<String>,
    /// Whether a mounting calibration is applied.
    pub calibrated: bool,
}

/// A protocol-2 estimate: protocol 1's fields and whether the orientations were calibrated.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EstimateV2Msg {
    #[serde(flatten)]
    pub estimate: EstimateMsg,
    pub calibrated: bool,
}

/// Which pass of a calibration a [`CalibrationMsg`] reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationStage {
    /// From the standing interval alone: the mounting, applied while the walk is gathered.
    Standing,
    /// From standing and the following walk: the heading fixed and the plausibility checks run.
    Final,
}

/// An interval on the gateway's clock, seconds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SecondsInterval {
    pub start_s: f64,
    pub end_s: f64,
}

/// One device's mounting (`calibrated = sensor * mount`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MountMsg {
    pub device: String,
    pub segment: String,
    /// `[w, x, y, z]`.
    pub mount: [f64; 4],
}

/// A finding of a calibration's checks.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FindingMsg {
    pub kind: String,
    /// `warning` (applied anyway) or `error` (a refusal: the calibration is not applied).
    pub severity: String,
    pub devices: Vec<String>,
    pub message: String,
}

/// The result of a calibration pass.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CalibrationMsg {
    pub stage: CalibrationStage,
    /// Whether this pass's mounting is now applied.
    pub applied: bool,
    /// Whether the stream applies a mounting after this message (this one, or the one it kept).
    pub calibrated: bool,
    pub standing: SecondsInterval,
    /// The walk of the final pass.
    pub walk: Option<SecondsInterval>,
    /// Empty when the pass failed.
    pub devices: Vec<MountMsg>,
    pub heading_rad: Option<f64>,
    pub findings: Vec<FindingMsg>,
    /// Why no calibration could be computed (then `findings` is empty).
    pub error: Option<String>,
    /// What happened, in words.
    pub message: String,
}

/// Why samples were shed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ShedReason {
    /// The samples reached the service later than the stream's samples usually do by more than
    /// the shed limit (`--shed-after-ms`): they waited in buffers because the service is behind.
    Late,
    /// The estimate writer's queue was full (the database is behind).
    Storage,
}

impl ShedReason {
    pub fn as_str(self) -> &'static str {
        match self {
            ShedReason::Late => "late",
            ShedReason::Storage => "storage",
        }
    }
    /// The text of the `shed` message.
    pub fn message(self) -> &'static str {
        match self {
            ShedReason::Late => {
                "samples arrived too late (the service is behind); dropped, the stream goes on"
            }
            ShedReason::Storage => {
                "the service cannot store more now; samples dropped, the stream goes on"
            }
        }
    }
}

/// A malformed sample or message; the stream goes on.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ErrorMsg {
    /// `bad_sample`, `bad_message`; protocol 2 also `bad_time_unit` (the timestamps' intervals
    /// contradict the declared unit: the stream is closed) and `buffer_full` (a device's
    /// samples waited for the others beyond the buffer's cap: dropped).
    pub code: &'static str,
    pub message: String,
    /// The offending field (`t`, `orientations[3]`, `subjects`), empty when there is none.
    pub field: String,
    /// The sample's index in a `samples` batch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sample_index: Option<usize>,
}

impl ErrorMsg {
    pub fn bad_message(message: impl Into<String>, field: impl Into<String>) -> ErrorMsg {
        ErrorMsg {
            code: "bad_message",
            message: message.into(),
            field: field.into(),
            sample_index: None,
        }
    }
}

/// A message from an operator.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum OperatorIn {
    /// Replace the subscription (`null`: every subject) and get a new snapshot.
    Subscribe {
        #[serde(default)]
        subjects: Option<Vec<i64>>,
    },
}

/// A message to an operator.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum OperatorOut {
    Snapshot {
        subjects: Option<Vec<i64>>,
        positions: Vec<Position>,
        /// The open alerts of the subscribed subjects, newest first (at most 1,000).
        alerts: Vec<super::alerts::Alert>,
    },
    Estimate(Position),
    /// An alert was raised, cleared or acknowledged.
    Alert(super::alerts::AlertNotice),
    Lagged {
        missed: u64,
    },
    Error(ErrorMsg),
}

/// Serialises a message (these types always serialise).
pub fn to_text<T: Serialize>(m: &T) -> String {
    serde_json::to_string(m).unwrap_or_else(|e| {
        // Only a non-string map key could fail; none of these types has one.
        tracing::error!(error = %e, "serialising a WebSocket message");
        String::from("{\"type\":\"error\",\"code\":\"internal\",\"message\":\"\",\"field\":\"\"}")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gateway_messages_parse_from_their_documented_form() {
        let m: GatewayIn =
            serde_json::from_str(r#"{"type":"open","subject_id":3,"initial_heading":0.5}"#)
                .unwrap();
        assert_eq!(
            m,
            GatewayIn::Open {
                subject_id: 3,
                initial_position: None,
                initial_heading: Some(0.5),
                protocol: None,
                devices: None,
                quaternion_order: None,
                time_unit: None,
                rate_hz: None,
                calibration_id: None,
            }
        );
        let m: GatewayIn = serde_json::from_str(
            r#"{"type":"open","subject_id":3,"protocol":2,"devices":["pelvis",{"name":"lfemur","segment":"lfemur"}],"quaternion_order":"xyzw","time_unit":"us"}"#,
        )
        .unwrap();
        let GatewayIn::Open {
            devices: Some(d),
            quaternion_order: Some(QuaternionOrder::Xyzw),
            time_unit: Some(TimeUnitName::Microseconds),
            ..
        } = m
        else {
            panic!("{m:?}")
        };
        assert_eq!(d[0].name(), "pelvis");
        assert_eq!(d[1].segment(), Some("lfemur"));
        assert_eq!(
            QuaternionOrder::Xyzw.to_wxyz([1.0, 2.0, 3.0, 4.0]),
            [4.0, 1.0, 2.0, 3.0]
        );
        let m: GatewayIn = serde_json::from_str(
            r#"{"type":"device_samples","samples":[{"device":"a","t":1,"q":[1,0,0,0]},{"type":"device_sample","device":"b","t":2,"gyro":[0,0,0],"accel":[0,0,9.8]},{"device":"c","t":"x"}]}"#,
        )
        .unwrap();
        let GatewayIn::DeviceSamples { samples } = m else {
            panic!()
        };
        assert!(matches!(&samples[0], DeviceItem::Ok(s) if s.q.is_some()));
        assert!(matches!(&samples[1], DeviceItem::Ok(s) if s.gyro.is_some()));
        assert!(matches!(&samples[2], DeviceItem::Bad { field, .. } if field == "t"));
        assert!(matches!(
            parse_gateway(r#"{"type":"device_sample","device":"a","t":1,"quat":[1,0,0,0]}"#),
            Incoming::Bad(ErrorMsg {
                code: "bad_sample",
                ..
            })
        ));
        let m: GatewayIn = serde_json::from_str(
            r#"{"type":"sample","t":1.5,"orientations":[{"quat":[1,0,0,0]}]}"#,
        )
        .unwrap();
        assert!(matches!(m, GatewayIn::Sample(SampleMsg { t, .. }) if t == 1.5));
        let m: GatewayIn = serde_json::from_str(
            r#"{"type":"samples","samples":[{"t":1,"orientations":[]},{"t":"x","orientations":[]},{"type":"sample","t":2,"orientations":[],"gyro":[0,0,0]}]}"#,
        )
        .unwrap();
        let GatewayIn::Samples { samples } = m else {
            panic!()
        };
        assert!(matches!(samples[0], SampleItem::Ok(_)));
        assert!(matches!(&samples[1], SampleItem::Bad { field, .. } if field == "t"));
        assert!(matches!(&samples[2], SampleItem::Bad { field, .. } if field == "gyro"));
        assert!(serde_json::from_str::<GatewayIn>(r#"{"type":"close","x":1}"#).is_err());
        assert!(serde_json::from_str::<GatewayIn>(r#"{"type":"nope"}"#).is_err());
    }

    /// The fast path takes only what the full parser parses the same way: for each of these
    /// texts (valid messages in several spellings, and near misses that must fall through to the
    /// full parser's errors) both give the same result, bit for bit in the numbers.
    #[test]
    fn the_fast_parser_agrees_with_the_full_one() {
        let q = r#"{"quat":[0.7071067811865476,0.0,-0.7071067811865475,1e-300]}"#;
        let texts = [
            format!(
                r#"{{"type":"sample","t":1.5,"orientations":[{q},{{"euler":[0.1,0.2,0.3]}}]}}"#
            ),
            format!(
                r#"{{"t":0.1,"type":"sample","orientations":[{q}],"heading":-3.141592653589793}}"#
            ),
            format!(r#"{{"type":"sample","t":2,"orientations":[{q}],"heading":null}}"#),
            format!(
                r#"{{"type":"samples","samples":[{{"t":1,"orientations":[{q}]}},{{"type":"sample","t":1.01,"orientations":[{q}],"heading":0.5}}]}}"#
            ),
            r#"{"type":"samples","samples":[]}"#.to_string(),
            // Near misses: the full parser's answer (an error naming the field) must win.
            format!(r#"{{"type":"sample","orientations":[{q}]}}"#),
            format!(r#"{{"type":"sample","t":null,"orientations":[{q}]}}"#),
            format!(r#"{{"type":"sample","t":1,"orientations":[{q}],"gyro":[0,0,0]}}"#),
            format!(r#"{{"type":"sample","t":1,"orientations":[{q}],"samples":[]}}"#),
            format!(r#"{{"type":"samples","t":1,"samples":[{{"t":1,"orientations":[{q}]}}]}}"#),
            r#"{"type":"samples","heading":null,"samples":[]}"#.to_string(),
            r#"{"type":"samples","samples":null}"#.to_string(),
            format!(
                r#"{{"type":"samples","samples":[{{"t":"x","orientations":[{q}]}},{{"t":2,"orientations":[{q}]}}]}}"#
            ),
            format!(
                r#"{{"type":"samples","samples":[{{"type":"open","t":1,"orientations":[{q}]}}]}}"#
            ),
            format!(r#"{{"type":"sample","t":1,"t":2,"orientations":[{q}]}}"#),
            r#"{"type":"sample","t":1,"orientations":[{"quat":[1,0,0]}]}"#.to_string(),
            r#"{"type":"open","subject_id":1}"#.to_string(),
            r#"{"type":"nope"}"#.to_string(),
            r#"not json"#.to_string(),
            r#"{"type":"sample","t":1e999,"orientations":[]}"#.to_string(),
            // Protocol 2's messages are the full parser's.
            r#"{"type":"device_sample","device":"a","t":1,"q":[1,0,0,0]}"#.to_string(),
            r#"{"type":"device_samples","samples":[{"device":"a","t":1,"gyro":[0,0,0],"accel":[0,0,9.8]}]}"#.to_string(),
            r#"{"type":"calibrate","standing":{"start":0,"end":2}}"#.to_string(),
            r#"{"type":"samples","samples":[{"device":"a","t":1,"q":[1,0,0,0]}]}"#.to_string(),
        ];
        for t in &texts {
            let fast = parse_gateway(t);
            let full = parse_gateway_full(t);
            assert_eq!(format!("{fast:?}"), format!("{full:?}"), "{t}");
        }
        // And the valid ones did take the fast path.
        for t in &texts[..5] {
            assert!(
                serde_json::from_str::<Fast>(t)
                    .ok()
                    .and_then(Fast::message)
                    .is_some(),
                "{t}"
            );
        }
    }

    #[test]
    fn estimates_carry_their_type_and_durable_seq() {
        let e = EstimateMsg {
            seq: 4,
            t: 0.5,
            x: 1.0,
            y: 2.0,
            z: 0.0,
            heading: 0.1,
            cluster: None,
            gap: false,
            sigma_m: 0.25,
            cov: [0.04, -0.01, 0.0225],
            novelty: 1.5,
            novel: true,
        };
        let v: serde_json::Value = serde_json::from_str(&to_text(&GatewayOut::Estimate {
            estimate: e,
            durable_seq: 2,
        }))
        .unwrap();
        assert_eq!(v["type"], "estimate");
        assert_eq!(v["seq"], 4);
        assert_eq!(v["durable_seq"], 2);
        assert!(v["cluster"].is_null());
        assert_eq!(v["sigma_m"], 0.25);
        assert_eq!(v["cov"], serde_json::json!([0.04, -0.01, 0.0225]));
        assert_eq!(
            (&v["novelty"], &v["novel"]),
            (&serde_json::json!(1.5), &serde_json::json!(true))
        );
    }
}
