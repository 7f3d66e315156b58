//! Alerts (issue 13, item 2): the task that records what the streams' [`super::safety`] states
//! raise and clear, and the operators' use cases (list, show, acknowledge).
//!
//! A stream queues its changes under its lock, in order, into one bounded queue
//! ([`ALERT_QUEUE`]); one task stores each (an alert is open at most once per stream and key, see
//! [`crate::storage::AlertRow`]), counts it (`posetrack_alerts_*`) and announces it to the
//! operators here and, through NATS, on the other replicas. Alerts are rare (a few per subject
//! an hour), so the queue is never full unless storage is down; a change it cannot take is
//! counted in `posetrack_alerts_lost` and logged.

use super::AppState;
use super::error::{ServiceError, ServiceResult};
use super::live::LiveHub;
use super::metrics::{AlertLabels, Metrics};
use super::safety::{AlertJob, SafetyConfig, Sites};
use crate::storage::{AlertFilter, AlertRow, Store, TokenInfo};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use utoipa::ToSchema;

/// Alert changes waiting for storage at most.
pub const ALERT_QUEUE: usize = 4096;
/// Attempts to store one change (storage failing briefly), [`RETRY_EVERY`] apart.
const ATTEMPTS: u32 = 5;
const RETRY_EVERY: Duration = Duration::from_millis(200);
/// Alerts one listing returns at most.
pub const MAX_LIST: i64 = 1000;

/// The kinds of alert.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlertKindName {
    /// No motion for `--alert-motionless-pre-s` (default 30 s).
    MotionlessPre,
    /// No motion for `--alert-motionless-alarm-s` (default 40 s).
    MotionlessAlarm,
    /// Lying within `--alert-fall-window-s` of being upright.
    Fall,
    /// Lying for `--alert-lying-s`.
    Lying,
    /// Every estimate novel for `--alert-novel-s`.
    Novel,
    /// No samples for `--stream-lost-s` while open, or the connection dropped without `close`.
    StreamLost,
    /// Inside a zone of a site (raised at entry, cleared at exit).
    Zone,
}

impl AlertKindName {
    pub const ALL: [AlertKindName; 7] = [
        AlertKindName::MotionlessPre,
        AlertKindName::MotionlessAlarm,
        AlertKindName::Fall,
        AlertKindName::Lying,
        AlertKindName::Novel,
        AlertKindName::StreamLost,
        AlertKindName::Zone,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            AlertKindName::MotionlessPre => "motionless_pre",
            AlertKindName::MotionlessAlarm => "motionless_alarm",
            AlertKindName::Fall => "fall",
            AlertKindName::Lying => "lying",
            AlertKindName::Novel => "novel",
            AlertKindName::StreamLost => "stream_lost",
            AlertKindName::Zone => "zone",
        }
    }

    pub fn parse(s: &str) -> Option<AlertKindName> {
        AlertKindName::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

/// Who acknowledged an alert, and when.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Acknowledgement {
    /// The operator's token id.
    pub token_id: i64,
    /// The token's label when it acknowledged (the operator's name, as the admin gave it).
    pub label: Option<String>,
    /// Unix milliseconds.
    pub at: i64,
}

/// An alert.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Alert {
    pub id: i64,
    pub subject_id: i64,
    pub stream_id: String,
    pub kind: AlertKindName,
    /// Kind-specific facts: `stream_lost` has `reason` (`silent` or `disconnected`) and
    /// `last_t`; `zone` has `site_id`, `site`, `zone_id`, `zone` and `floor`.
    #[schema(value_type = Option<Object>)]
    pub detail: Option<serde_json::Value>,
    /// Stream time (s, the gateway's clock) its condition was met.
    pub started_t: f64,
    /// Unix milliseconds it was recorded.
    pub started_at: i64,
    /// Stream time its condition ended; `null` while active.
    pub ended_t: Option<f64>,
    pub ended_at: Option<i64>,
    /// Not cleared yet.
    pub active: bool,
    /// Where the subject was (map frame, metres).
    pub position: [f64; 3],
    /// `null` until an operator acknowledges it.
    pub acknowledgement: Option<Acknowledgement>,
}

impl Alert {
    /// The API form of a stored alert.
    pub fn from_row(r: AlertRow) -> ServiceResult<Alert> {
        let kind = AlertKindName::parse(&r.kind).ok_or_else(|| {
            ServiceError::Internal(format!("alert {} has an unknown kind {:?}", r.id, r.kind))
        })?;
        Ok(Alert {
            id: r.id,
            subject_id: r.subject_id,
            stream_id: r.stream_id,
            kind,
            detail: r.detail,
            started_t: r.started_t,
            started_at: r.started_at,
            ended_t: r.ended_t,
            active: r.ended_at.is_none(),
            ended_at: r.ended_at,
            position: r.position,
            acknowledgement: match (r.acked_by, r.acked_at) {
                (Some(token_id), Some(at)) => Some(Acknowledgement {
                    token_id,
                    label: r.acked_label,
                    at,
                }),
                _ => None,
            },
        })
    }
}

/// What happened to an alert.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlertChange {
    Raised,
    Cleared,
    Acknowledged,
}

/// An alert change as operators receive it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AlertNotice {
    pub event: AlertChange,
    pub alert: Alert,
}

/// The alert queue and the settings the streams read.
pub struct Alerts {
    tx: mpsc::Sender<AlertJob>,
    pub config: SafetyConfig,
    /// The sites' zones, replaced when one changes.
    pub sites: Sites,
}

impl Alerts {
    /// The queue (the receiver for [`run`]).
    pub fn new(config: SafetyConfig) -> (Alerts, mpsc::Receiver<AlertJob>) {
        let (tx, rx) = mpsc::channel(ALERT_QUEUE);
        let alerts = Alerts {
            tx,
            config,
            sites: Default::default(),
        };
        (alerts, rx)
    }

    /// Queues a stream's changes (never waits).
    pub fn submit(&self, jobs: Vec<AlertJob>, metrics: &Metrics) {
        for j in jobs {
            if let Err(e) = self.tx.try_send(j) {
                metrics.alerts_lost.inc();
                tracing::error!(change = ?e.into_inner(), "the alert queue is full; an alert change is lost");
            }
        }
    }
}

async fn retried<T, F, Fut>(what: &str, mut f: F) -> Option<T>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = crate::storage::Result<T>>,
{
    for attempt in 1..=ATTEMPTS {
        match f().await {
            Ok(v) => return Some(v),
            Err(e) if attempt == ATTEMPTS => {
                tracing::error!(error = %e, "storing {what} failed; it is lost");
            }
            Err(e) => {
                tracing::warn!(error = %e, attempt, "storing {what} failed; trying again");
                tokio::time::sleep(RETRY_EVERY).await;
            }
        }
    }
    None
}

/// Announces a stored change: counted, to this replica's operators and the other replicas'.
fn announce(hub: &LiveHub, metrics: &Metrics, event: AlertChange, row: AlertRow) {
    let labels = AlertLabels {
        kind: row.kind.clone(),
    };
    match event {
        AlertChange::Raised => metrics.alerts_raised.get_or_create(&labels).inc(),
        AlertChange::Cleared => metrics.alerts_cleared.get_or_create(&labels).inc(),
        AlertChange::Acknowledged => metrics.alerts_acknowledged.get_or_create(&labels).inc(),
    };
    match Alert::from_row(row) {
        Ok(alert) => hub.publish_alert(AlertNotice { event, alert }),
        Err(e) => tracing::error!(error = %e, "an alert cannot be announced"),
    }
}

/// Stores one change and announces what it changed.
async fn apply(store: &Store, hub: &LiveHub, metrics: &Metrics, job: AlertJob) {
    match job {
        AlertJob::Raise(a) => match retried("a raised alert", || store.insert_alert(&a)).await {
            Some(Some(row)) => announce(hub, metrics, AlertChange::Raised, row),
            Some(None) => {} // already open (raised before a resume)
            None => {
                metrics.alerts_lost.inc();
            }
        },
        AlertJob::Clear { stream_id, key, t } => {
            clear(store, hub, metrics, &stream_id, &key, t).await;
        }
        AlertJob::CloseStream { stream_id, t } => {
            let Some(open) =
                retried("a closed stream's alerts", || store.open_alerts(&stream_id)).await
            else {
                metrics.alerts_lost.inc();
                return;
            };
            for a in open {
                clear(store, hub, metrics, &stream_id, &a.key, t).await;
            }
        }
    }
}

/// Ends a stream's open alert of `key` at stream time `t` and announces it (nothing when none
/// is open).
async fn clear(
    store: &Store,
    hub: &LiveHub,
    metrics: &Metrics,
    stream_id: &str,
    key: &str,
    t: f64,
) {
    match retried("a cleared alert", || store.end_alert(stream_id, key, t)).await {
        Some(Some(row)) => announce(hub, metrics, AlertChange::Cleared, row),
        Some(None) => {}
        None => {
            metrics.alerts_lost.inc();
        }
    }
}

/// The alert task: stores the queued changes in order until the queue closes, or the service
/// stops (then what is queued is still stored).
pub async fn run(
    store: Store,
    hub: Arc<LiveHub>,
    metrics: Arc<Metrics>,
    mut rx: mpsc::Receiver<AlertJob>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    loop {
        let job = tokio::select! {
            biased;
            j = rx.recv() => j,
            _ = stop.wait_for(|s| *s) => break,
        };
        match job {
            Some(j) => apply(&store, &hub, &metrics, j).await,
            None => return,
        }
    }
    while let Ok(j) = rx.try_recv() {
        apply(&store, &hub, &metrics, j).await;
    }
}

/// `GET /alerts`'s filters, as the request gave them.
#[derive(Clone, Debug, Default)]
pub struct ListQuery {
    pub subject_id: Option<i64>,
    pub kind: Option<String>,
    pub active: Option<bool>,
    pub acknowledged: Option<bool>,
    pub before: Option<i64>,
    pub limit: Option<i64>,
}

/// Alerts, newest first.
pub async fn list(state: &AppState, q: ListQuery) -> ServiceResult<Vec<Alert>> {
    let limit = q.limit.unwrap_or(100);
    if !(1..=MAX_LIST).contains(&limit) {
        return Err(ServiceError::invalid(
            "limit",
            format!("must be 1 to {MAX_LIST}"),
        ));
    }
    if let Some(k) = &q.kind
        && AlertKindName::parse(k).is_none()
    {
        let names: Vec<&str> = AlertKindName::ALL.iter().map(|k| k.as_str()).collect();
        return Err(ServiceError::invalid(
            "kind",
            format!("unknown kind {k:?}: expected one of {}", names.join(", ")),
        ));
    }
    let rows = state
        .store
        .alerts(&AlertFilter {
            subject_id: q.subject_id,
            kind: q.kind,
            active: q.active,
            acknowledged: q.acknowledged,
            before_id: q.before,
            limit,
        })
        .await?;
    rows.into_iter().map(Alert::from_row).collect()
}

/// One alert.
pub async fn get(state: &AppState, id: i64) -> ServiceResult<Alert> {
    Alert::from_row(state.store.alert(id).await?)
}

/// Acknowledges an alert as `who`. The first acknowledgement stands; acknowledging again
/// returns the alert as it is.
pub async fn acknowledge(state: &AppState, id: i64, who: &TokenInfo) -> ServiceResult<Alert> {
    let (row, newly) = state.store.ack_alert(id, who.id).await?;
    if newly {
        let alert = Alert::from_row(row.clone())?;
        announce(&state.hub, &state.metrics, AlertChange::Acknowledged, row);
        return Ok(alert);
    }
    Alert::from_row(row)
}

/// The open alerts, newest first (for an operator's snapshot).
pub async fn open(state: &AppState) -> ServiceResult<Vec<Alert>> {
    list(
        state,
        ListQuery {
            active: Some(true),
            limit: Some(MAX_LIST),
            ..Default::default()
        },
    )
    .await
}

/// How often the supervisor looks for silent streams.
pub const SUPERVISE_EVERY: Duration = Duration::from_millis(500);

/// Raises stream-lost for every attached stream silent for `--stream-lost-s` (checked every
/// [`SUPERVISE_EVERY`], so raised at most that late), until the service stops.
pub async fn supervise(state: Arc<AppState>, mut stop: tokio::sync::watch::Receiver<bool>) {
    let mut tick = tokio::time::interval(SUPERVISE_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        let now = state.hub.secs_at(std::time::Instant::now());
        for s in state.hub.streams() {
            let mut core = s.lock().expect("stream lock");
            if core.owner == super::live::DETACHED {
                continue;
            }
            core.safety.check_silence(now);
            let jobs = core.safety.take_jobs();
            if !jobs.is_empty() {
                state.alerts.submit(jobs, &state.metrics);
            }
        }
    }
}

/// Ends the open alerts of a deleted zone.
pub async fn end_zone(state: &AppState, zone_id: i64) -> ServiceResult<()> {
    for row in state
        .store
        .end_alerts_of_key(&format!("zone:{zone_id}"))
        .await?
    {
        announce(&state.hub, &state.metrics, AlertChange::Cleared, row);
    }
    Ok(())
}
