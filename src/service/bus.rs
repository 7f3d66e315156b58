//! The live fan-out between replicas over NATS (`--nats nats://...`): every position a replica
//! publishes to its own operators also goes to NATS subject `posetrack.pos.<subject id>`, and
//! every replica feeds what the others published to its operators and its latest-position view,
//! so an operator on any replica sees every subject live. Control events (a deleted subject) go
//! to `posetrack.ctl`. Core NATS, not JetStream: live positions are worth nothing late, the
//! durable record is the database, and an operator that falls behind skips ahead as it does on
//! one replica. NATS keeps one publisher's messages in order, and a subject streams through one
//! replica at a time, so each subject's positions arrive in seq order.

use super::live::{LiveHub, Outbound, Position};
use super::metrics::Metrics;
use futures_util::StreamExt;
use std::sync::Arc;
use tokio::sync::mpsc;

/// NATS subject prefix of positions (`posetrack.pos.<subject id>`).
pub const POSITIONS: &str = "posetrack.pos";
/// NATS subject of control events.
pub const CONTROL: &str = "posetrack.ctl";
/// The header naming the replica a message came from (a replica ignores its own).
pub const ORIGIN: &str = "Posetrack-Replica";
/// Positions waiting for NATS at most; past it the newest are dropped (and counted), as the
/// operators' own queues drop what a slow client cannot take.
pub const OUTBOX: usize = 65_536;

/// A control event between replicas.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Control {
    /// A subject was deleted: forget its latest position and streams.
    SubjectDeleted { subject_id: i64 },
}

/// Why the bus could not start.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("NATS at {url}: {source}")]
    Connect {
        url: String,
        source: async_nats::ConnectError,
    },
    #[error("NATS subscribe: {0}")]
    Subscribe(#[from] async_nats::SubscribeError),
}

/// A replica's connection to the others.
pub struct Bus {
    client: async_nats::Client,
    /// The task feeding the other replicas' positions to the hub. It holds the hub, whose
    /// writer ends only when the last holder is gone, so a stopping server ends it first
    /// ([`Bus::stop`]).
    receiver: tokio::task::AbortHandle,
}

impl Bus {
    /// Connects, subscribes to the other replicas' positions and control events, and starts
    /// forwarding this replica's own (`outbox`, filled by [`LiveHub`]). Returns the bus and its
    /// two tasks.
    pub async fn start(
        url: &str,
        replica: String,
        hub: Arc<LiveHub>,
        outbox: mpsc::Receiver<Outbound>,
        metrics: Arc<Metrics>,
    ) -> Result<Arc<Bus>, BusError> {
        let client = async_nats::ConnectOptions::new()
            .name(format!("posetrack {replica}"))
            .retry_on_initial_connect()
            .connect(url)
            .await
            .map_err(|source| BusError::Connect {
                url: url.to_string(),
                source,
            })?;
        let positions = client.subscribe(format!("{POSITIONS}.>")).await?;
        let control = client.subscribe(CONTROL.to_string()).await?;
        tokio::spawn(forward(
            client.clone(),
            replica.clone(),
            outbox,
            metrics.clone(),
        ));
        let receiver = tokio::spawn(receive(replica, hub, positions, control, metrics));
        Ok(Arc::new(Bus {
            client,
            receiver: receiver.abort_handle(),
        }))
    }

    /// Stops taking the other replicas' positions (the server is stopping). What this replica
    /// still publishes goes out: the forwarding task ends when the hub's outbox closes.
    pub fn stop(&self) {
        self.receiver.abort();
    }

    /// `connected`, `pending` (connecting) or `disconnected`.
    pub fn state(&self) -> &'static str {
        match self.client.connection_state() {
            async_nats::connection::State::Connected => "connected",
            async_nats::connection::State::Pending => "pending",
            async_nats::connection::State::Disconnected => "disconnected",
        }
    }
}

fn headers(replica: &str) -> async_nats::HeaderMap {
    let mut h = async_nats::HeaderMap::new();
    h.insert(ORIGIN, replica);
    h
}

/// Publishes this replica's positions and control events, in the order the hub gave them.
async fn forward(
    client: async_nats::Client,
    replica: String,
    mut outbox: mpsc::Receiver<Outbound>,
    metrics: Arc<Metrics>,
) {
    while let Some(m) = outbox.recv().await {
        let (subject, body) = match &m {
            Outbound::Position(p) => (
                format!("{POSITIONS}.{}", p.subject_id),
                serde_json::to_vec(&**p),
            ),
            Outbound::Control(c) => (CONTROL.to_string(), serde_json::to_vec(c)),
        };
        let Ok(body) = body else { continue };
        let position = matches!(m, Outbound::Position(_));
        let sent = client
            .publish_with_headers(subject, headers(&replica), body.into())
            .await;
        if let Err(e) = &sent {
            tracing::warn!(error = %e, "publishing to NATS failed");
        }
        if position {
            match sent {
                Ok(()) => metrics.nats_published.inc(),
                Err(_) => metrics.nats_publish_failed.inc(),
            };
        }
    }
}

/// Feeds the other replicas' positions and control events to this replica's hub.
async fn receive(
    replica: String,
    hub: Arc<LiveHub>,
    mut positions: async_nats::Subscriber,
    mut control: async_nats::Subscriber,
    metrics: Arc<Metrics>,
) {
    let own = |m: &async_nats::Message| {
        m.headers
            .as_ref()
            .and_then(|h| h.get(ORIGIN))
            .is_some_and(|o| o.as_str() == replica)
    };
    loop {
        tokio::select! {
            m = positions.next() => {
                let Some(m) = m else { break };
                if own(&m) {
                    continue;
                }
                match serde_json::from_slice::<Position>(&m.payload) {
                    Ok(p) => {
                        metrics.nats_received.inc();
                        hub.publish_remote(p);
                    }
                    Err(e) => {
                        metrics.nats_received_bad.inc();
                        tracing::warn!(subject = %m.subject, error = %e, "a position from NATS does not parse");
                    }
                }
            }
            m = control.next() => {
                let Some(m) = m else { break };
                if own(&m) {
                    continue;
                }
                match serde_json::from_slice::<Control>(&m.payload) {
                    Ok(Control::SubjectDeleted { subject_id }) => hub.forget_subject_here(subject_id),
                    Err(e) => tracing::warn!(error = %e, "a control event from NATS does not parse"),
                }
            }
        }
    }
    tracing::warn!("the NATS subscriptions ended");
}
