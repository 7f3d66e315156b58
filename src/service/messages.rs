//! The WebSocket protocol as types: every message of the gateway socket (`/api/v1/ws/gateway`)
//! and the operator socket (`/api/v1/ws/live`), in both directions, and the close codes.
//! `openapi/websocket-messages.schema.json` documents the same messages; a test serialises every
//! variant here and checks it against that schema, and checks that each message the schema names
//! parses into these types, so the two cannot drift apart.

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
    /// First message: a new stream for a subject.
    Open {
        subject_id: i64,
        /// Metres; default the origin.
        #[serde(default)]
        initial_position: Option<[f64; 3]>,
        /// Radians; default the first sample's heading as it is.
        #[serde(default)]
        initial_heading: Option<f64>,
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
}

impl GatewayIn {
    /// The message types a gateway may send (to tell a malformed known message, answered with
    /// an `error`, from an unknown type, which closes the socket).
    pub const TYPES: [&'static str; 5] = ["open", "resume", "sample", "samples", "close"];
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
                let code = if k == "sample" {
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
    /// `bad_sample`, `bad_message`.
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
    },
    Estimate(Position),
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
                initial_heading: Some(0.5)
            }
        );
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
    }
}
