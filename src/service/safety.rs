//! One stream's safety state (issue 13): its posture, the alerts of [`crate::core::alerts`], its
//! zones, and whether it went silent. Kept in the stream's [`super::live::StreamCore`] and fed
//! every estimate under the stream's lock; what changes is queued as [`AlertJob`]s, which the
//! caller hands to the alert task ([`super::alerts`]) once the message is stepped.
//!
//! Posture needs the pelvis, thighs and shins ([`contact::leg_devices`]); a model whose devices
//! do not cover them gets the alerts that need no posture (motionless by translation, novel,
//! stream lost, zones), and its positions carry no posture.

use crate::core::alerts::{AlertConfig, AlertDetector, AlertEvent, AlertKind};
use crate::core::contact;
use crate::core::posture::{self, Angles, Figure, Posture, PostureState, PostureTracker};
use crate::core::session::{Device, Orientation};
use crate::core::zones::{Floor, Zone, ZoneEvent, ZoneTracker};
use crate::storage::NewAlert;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, RwLock};
use utoipa::ToSchema;

/// The alert kinds the service raises besides [`AlertKind`]'s.
pub const STREAM_LOST: &str = "stream_lost";
pub const ZONE: &str = "zone";

/// Default of `--stream-lost-s`: a stream silent for 5 s while open is lost. Gateways send at
/// 10 to 100 Hz; a radio fade of a second or two is common, five seconds of nothing is not.
pub const DEFAULT_STREAM_LOST_S: f64 = 5.0;

/// The service's alert thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafetyConfig {
    pub alerts: AlertConfig,
    pub stream_lost_s: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            alerts: AlertConfig::default(),
            stream_lost_s: DEFAULT_STREAM_LOST_S,
        }
    }
}

impl SafetyConfig {
    /// Every threshold positive and finite (the message names the setting).
    pub fn validate(&self) -> Result<(), String> {
        self.alerts.validate()?;
        if !(self.stream_lost_s.is_finite() && self.stream_lost_s > 0.0) {
            return Err(format!(
                "stream_lost_s: {} is not a positive number",
                self.stream_lost_s
            ));
        }
        Ok(())
    }
}

/// A site's floors and zones, as the streams check them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SiteZones {
    pub site_id: i64,
    pub site: String,
    pub floors: Vec<Floor>,
    pub zones: Vec<Zone>,
}

/// Every site's zones; replaced whole when a site or zone changes.
pub type Sites = Arc<RwLock<Arc<Vec<SiteZones>>>>;

/// An alert change for the alert task.
#[derive(Clone, Debug, PartialEq)]
pub enum AlertJob {
    Raise(NewAlert),
    /// The stream's open alert of `key` ends at stream time `t`.
    Clear {
        stream_id: String,
        key: String,
        t: f64,
    },
    /// The stream was closed: every open alert of it ends at `t`.
    CloseStream {
        stream_id: String,
        t: f64,
    },
}

/// The posture a position carries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PostureView {
    /// `standing`, `walking`, `running`, `crouching`, `crawling`, `lying_prone`,
    /// `lying_supine` or `lying_side`.
    #[schema(value_type = String, example = "standing")]
    pub posture: Posture,
    /// 0.5 (at a rule's threshold) to 1.
    #[schema(minimum = 0.5, maximum = 1.0)]
    pub confidence: f64,
    /// Stream time (s) since which the posture holds.
    pub since: f64,
    /// The segments' directions for a stick figure.
    pub figure: FigureView,
}

/// Unit vectors in the body's heading frame (x forward, y left, z up): the trunk (hip to neck)
/// and each leg's thigh and shin pointing down (left, right).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FigureView {
    pub trunk: [f64; 3],
    pub thighs: [[f64; 3]; 2],
    pub shins: [[f64; 3]; 2],
}

impl From<Figure> for FigureView {
    fn from(f: Figure) -> Self {
        FigureView {
            trunk: f.trunk,
            thighs: f.thighs,
            shins: f.shins,
        }
    }
}

/// One stream's safety state.
#[derive(Debug)]
pub struct Safety {
    subject_id: i64,
    stream_id: String,
    cfg: SafetyConfig,
    legs: Option<[usize; 7]>,
    posture: PostureTracker,
    detector: AlertDetector,
    sites: Sites,
    zones: HashMap<i64, ZoneTracker>,
    /// A stream-lost alert is open.
    lost: bool,
    /// Hub-clock time of the last sample, and its stream time and position.
    last: Option<(f64, f64, [f64; 3])>,
    jobs: Vec<AlertJob>,
}

/// The upright state standing in for a posture where there is none.
const NO_POSTURE: PostureState = PostureState {
    posture: Posture::Standing,
    confidence: 0.5,
    since: 0.0,
};

impl Safety {
    /// The state of a new stream of `devices` (the model's).
    pub fn new(
        subject_id: i64,
        stream_id: &str,
        devices: &[Device],
        cfg: SafetyConfig,
        sites: Sites,
    ) -> Safety {
        Safety {
            subject_id,
            stream_id: stream_id.to_string(),
            cfg,
            legs: contact::leg_devices(devices).ok(),
            posture: PostureTracker::new(),
            detector: AlertDetector::new(cfg.alerts),
            sites,
            zones: HashMap::new(),
            lost: false,
            last: None,
            jobs: Vec::new(),
        }
    }

    /// Takes the alerts open in storage as this stream's (a stream resumed after a restart or
    /// on another replica), so they are cleared when their condition ends.
    pub fn assume_open(&mut self, keys: impl IntoIterator<Item = String>) {
        for key in keys {
            if let Some(k) = AlertKind::ALL.into_iter().find(|k| k.name() == key) {
                self.detector.assume_active(k);
            } else if key == STREAM_LOST {
                self.lost = true;
            } else if let Some(zone) = key.strip_prefix("zone:").and_then(|z| z.parse().ok()) {
                let sites = self.sites.read().expect("sites lock").clone();
                if let Some(s) = sites.iter().find(|s| s.zones.iter().any(|z| z.id == zone)) {
                    self.zones.entry(s.site_id).or_default().assume_inside(zone);
                }
            }
        }
    }

    fn raise(
        &mut self,
        kind: &str,
        key: String,
        detail: Option<serde_json::Value>,
        t: f64,
        at: [f64; 3],
    ) {
        self.jobs.push(AlertJob::Raise(NewAlert {
            subject_id: self.subject_id,
            stream_id: self.stream_id.clone(),
            kind: kind.to_string(),
            key,
            detail,
            started_t: t,
            position: at,
        }));
    }

    fn clear(&mut self, key: String, t: f64) {
        self.jobs.push(AlertJob::Clear {
            stream_id: self.stream_id.clone(),
            key,
            t,
        });
    }

    /// Feeds one estimate: its time `t` (stream clock), position, the sample's orientations,
    /// whether it was novel, and `arrived` (hub clock). Returns the posture, when the model's
    /// devices give one.
    pub fn observe(
        &mut self,
        devices: &[Device],
        orientations: &[Orientation],
        t: f64,
        at: [f64; 3],
        novel: bool,
        arrived: f64,
    ) -> Option<PostureView> {
        self.last = Some((arrived, t, at));
        if std::mem::take(&mut self.lost) {
            self.clear(STREAM_LOST.into(), t);
        }
        let body = self
            .legs
            .and_then(|legs| posture::Segments::of_frame(orientations, devices, &legs))
            .map(|s| (s.angles(), s.figure()));
        let (angles, view) = match body {
            Some((a, figure)) => {
                let s = self.posture.push(t, &a);
                let view = PostureView {
                    posture: s.posture,
                    confidence: s.confidence,
                    since: s.since,
                    figure: figure.into(),
                };
                (a, Some((s, view)))
            }
            None => (
                Angles {
                    trunk_tilt: 0.0,
                    facing_z: 0.0,
                    thigh: [0.0; 2],
                    shin: [0.0; 2],
                    thigh_pitch: [0.0; 2],
                },
                None,
            ),
        };
        let state = view.as_ref().map_or(NO_POSTURE, |v| v.0);
        for e in self.detector.push(t, at, &angles, &state, novel) {
            match e {
                AlertEvent::Raised { kind, t, position } => {
                    self.raise(kind.name(), kind.name().into(), None, t, position)
                }
                AlertEvent::Cleared { kind, t } => self.clear(kind.name().into(), t),
            }
        }
        self.zones_at(t, at);
        view.map(|v| v.1)
    }

    fn zones_at(&mut self, t: f64, at: [f64; 3]) {
        let sites = self.sites.read().expect("sites lock").clone();
        for s in sites.iter() {
            let events = self
                .zones
                .entry(s.site_id)
                .or_default()
                .push(t, at, &s.floors, &s.zones);
            for e in events {
                match e {
                    ZoneEvent::Entered { zone, t, position } => {
                        let z = s.zones.iter().find(|z| z.id == zone);
                        let detail = serde_json::json!({
                            "site_id": s.site_id,
                            "site": s.site,
                            "zone_id": zone,
                            "zone": z.map(|z| z.name.as_str()),
                            "floor": z.and_then(|z| s.floors.get(z.floor)).map(|f| f.name.as_str()),
                        });
                        self.raise(ZONE, format!("zone:{zone}"), Some(detail), t, position);
                    }
                    ZoneEvent::Left { zone, t, .. } => self.clear(format!("zone:{zone}"), t),
                }
            }
        }
        // A deleted site's zones are left silently (their alerts end with the zones' rows).
        self.zones
            .retain(|id, _| sites.iter().any(|s| s.site_id == *id));
    }

    /// The supervisor's check at hub time `now`: a stream silent for `stream_lost_s` is lost
    /// (raised once, at the stream time its silence reached the threshold).
    pub fn check_silence(&mut self, now: f64) {
        if self.lost {
            return;
        }
        if let Some((arrived, t, at)) = self.last
            && now - arrived >= self.cfg.stream_lost_s
        {
            self.lost = true;
            let detail = serde_json::json!({ "reason": "silent", "last_t": t });
            self.raise(
                STREAM_LOST,
                STREAM_LOST.into(),
                Some(detail),
                t + self.cfg.stream_lost_s,
                at,
            );
        }
    }

    /// The gateway's connection ended without a `close`: the stream is lost now.
    pub fn disconnected(&mut self) {
        if self.lost {
            return;
        }
        if let Some((_, t, at)) = self.last {
            self.lost = true;
            let detail = serde_json::json!({ "reason": "disconnected", "last_t": t });
            self.raise(STREAM_LOST, STREAM_LOST.into(), Some(detail), t, at);
        }
    }

    /// The stream was closed: its open alerts end.
    pub fn closed(&mut self) {
        let t = self.last.map_or(0.0, |l| l.1);
        self.jobs.push(AlertJob::CloseStream {
            stream_id: self.stream_id.clone(),
            t,
        });
    }

    /// The changes since the last call.
    pub fn take_jobs(&mut self) -> Vec<AlertJob> {
        std::mem::take(&mut self.jobs)
    }
}
