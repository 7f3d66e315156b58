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
    /// An alert was raised, cleared or acknowledged on another replica.
    Alert(Box<super::alerts::AlertNotice>),
    /// Sites or zones changed: read them again.
    SitesChanged,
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
    #[error("the NATS thread: {0}")]
    Runtime(std::io::Error),
}

/// Outbox entries the forwarder takes per turn at most. Under load it finds many waiting and
/// sends them as few messages (one per posetrack subject, its positions in seq order); idle, it
/// sends each as it comes.
pub const FORWARD_BATCH: usize = 4096;

/// Nice value of the bus thread: below the gateways' connections (0) and the estimate writer
/// ([`super::live::WRITER_NICE`], 5). When the cores are saturated, answering gateways comes
/// first, storing what was answered second, and copying positions to other replicas' operators
/// last: the outbox then overflows (counted, as a slow operator skips ahead) instead of the
/// gateways' answers waiting. At nice 10 a thread weighs 110 against 1024. Measured in
/// BENCHMARKS.md ("Replicas"): at normal priority the bus thread's work raised the gateways'
/// p99 several times over on a saturated machine.
pub const BUS_NICE: i32 = 10;

/// What goes over NATS on `posetrack.pos.<subject id>`: a JSON array of that subject's
/// positions in seq order. A lone JSON object (what replicas before batching sent) is read too,
/// so replicas of both versions can run side by side during an upgrade.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum Wire {
    Many(Vec<Position>),
    One(Box<Position>),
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
    /// forwarding this replica's own (`outbox`, filled by [`LiveHub`]).
    ///
    /// The NATS connection and both tasks run on a thread of their own ("pt-bus", a
    /// single-threaded runtime), for the reason the estimate writer does: as tasks among a
    /// thousand busy gateway connections they got a turn too rarely, and the outbox overflowed
    /// while the process still had CPU to spare (BENCHMARKS.md, "Replicas").
    pub async fn start(
        url: &str,
        replica: String,
        hub: Arc<LiveHub>,
        outbox: mpsc::Receiver<Outbound>,
        metrics: Arc<Metrics>,
    ) -> Result<Arc<Bus>, BusError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let url = url.to_string();
        let run = move || {
            super::live::lower_own_priority(BUS_NICE);
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    let _ = tx.send(Err(BusError::Runtime(e)));
                    return;
                }
            };
            rt.block_on(async move {
                match connect(&url, &replica).await {
                    Ok((client, positions, control)) => {
                        let fwd = tokio::spawn(forward(
                            client.clone(),
                            replica.clone(),
                            outbox,
                            metrics.clone(),
                        ));
                        let recv = tokio::spawn(receive(replica, hub, positions, control, metrics));
                        if tx.send(Ok((client, recv.abort_handle()))).is_err() {
                            recv.abort();
                        }
                        let _ = recv.await;
                        // The forwarder ends when the hub (and so the outbox) is gone.
                        let _ = fwd.await;
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e));
                    }
                }
            });
        };
        std::thread::Builder::new()
            .name("pt-bus".into())
            .spawn(run)
            .map_err(BusError::Runtime)?;
        let (client, receiver) = rx.await.map_err(|_| {
            BusError::Runtime(std::io::Error::other("the bus thread ended while starting"))
        })??;
        Ok(Arc::new(Bus { client, receiver }))
    }

    /// `connected`, `pending` (connecting) or `disconnected`.
    pub fn state(&self) -> &'static str {
        match self.client.connection_state() {
            async_nats::connection::State::Connected => "connected",
            async_nats::connection::State::Pending => "pending",
            async_nats::connection::State::Disconnected => "disconnected",
        }
    }

    /// Stops taking the other replicas' positions (the server is stopping). What this replica
    /// still publishes goes out: the forwarding task ends when the hub's outbox closes.
    pub fn stop(&self) {
        self.receiver.abort();
    }
}

async fn connect(
    url: &str,
    replica: &str,
) -> Result<
    (
        async_nats::Client,
        async_nats::Subscriber,
        async_nats::Subscriber,
    ),
    BusError,
> {
    // no_echo: the server does not send a replica its own messages back (it would parse each
    // header and drop it; the header check stays for a server that echoes anyway).
    let client = async_nats::ConnectOptions::new()
        .name(format!("posetrack {replica}"))
        .no_echo()
        .retry_on_initial_connect()
        .connect(url)
        .await
        .map_err(|source| BusError::Connect {
            url: url.to_string(),
            source,
        })?;
    let positions = client.subscribe(format!("{POSITIONS}.>")).await?;
    let control = client.subscribe(CONTROL.to_string()).await?;
    Ok((client, positions, control))
}

fn headers(replica: &str) -> async_nats::HeaderMap {
    let mut h = async_nats::HeaderMap::new();
    h.insert(ORIGIN, replica);
    h
}

/// Publishes this replica's positions and control events: each turn takes what the outbox
/// holds (at most [`FORWARD_BATCH`]) and sends one message per subject, its positions in the
/// order the hub gave them. A control event goes after the positions taken before it.
async fn forward(
    client: async_nats::Client,
    replica: String,
    mut outbox: mpsc::Receiver<Outbound>,
    metrics: Arc<Metrics>,
) {
    let headers = headers(&replica);
    let mut taken = Vec::with_capacity(FORWARD_BATCH);
    // Subjects in the order they first appear this turn, with their positions.
    let mut groups: Vec<(i64, Vec<Arc<Position>>)> = Vec::new();
    let mut index: std::collections::HashMap<i64, usize> = Default::default();
    while outbox.recv_many(&mut taken, FORWARD_BATCH).await > 0 {
        for m in taken.drain(..) {
            match m {
                Outbound::Position(p) => {
                    let i = *index.entry(p.subject_id).or_insert_with(|| {
                        groups.push((p.subject_id, Vec::new()));
                        groups.len() - 1
                    });
                    groups[i].1.push(p);
                }
                Outbound::Control(c) => {
                    send_groups(&client, &headers, &mut groups, &metrics).await;
                    index.clear();
                    if let Ok(body) = serde_json::to_vec(&c)
                        && let Err(e) = client
                            .publish_with_headers(CONTROL, headers.clone(), body.into())
                            .await
                    {
                        tracing::warn!(error = %e, "publishing to NATS failed");
                    }
                }
            }
        }
        send_groups(&client, &headers, &mut groups, &metrics).await;
        index.clear();
    }
}

/// One message per subject: its positions as a JSON array.
async fn send_groups(
    client: &async_nats::Client,
    headers: &async_nats::HeaderMap,
    groups: &mut Vec<(i64, Vec<Arc<Position>>)>,
    metrics: &Metrics,
) {
    for (subject_id, ps) in groups.drain(..) {
        let items: Vec<&Position> = ps.iter().map(|p| &**p).collect();
        let Ok(body) = serde_json::to_vec(&items) else {
            continue;
        };
        let n = ps.len() as u64;
        match client
            .publish_with_headers(
                format!("{POSITIONS}.{subject_id}"),
                headers.clone(),
                body.into(),
            )
            .await
        {
            Ok(()) => {
                metrics.nats_published.inc_by(n);
            }
            Err(e) => {
                tracing::warn!(error = %e, "publishing to NATS failed");
                metrics.nats_publish_failed.inc_by(n);
            }
        };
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
                match serde_json::from_slice::<Wire>(&m.payload) {
                    Ok(Wire::Many(ps)) => {
                        metrics.nats_received.inc_by(ps.len() as u64);
                        hub.publish_remote_all(ps);
                    }
                    Ok(Wire::One(p)) => {
                        metrics.nats_received.inc();
                        hub.publish_remote(*p);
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
                    Ok(Control::Alert(notice)) => hub.publish_alert_here(*notice),
                    Ok(Control::SitesChanged) => hub.sites_notify().notify_one(),
                    Err(e) => tracing::warn!(error = %e, "a control event from NATS does not parse"),
                }
            }
        }
    }
    tracing::warn!("the NATS subscriptions ended");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn position(subject_id: i64, seq: i64) -> Position {
        Position {
            subject_id,
            stream_id: Arc::from("s"),
            seq,
            model_version: 1,
            t: seq as f64 / 100.0,
            x: 0.1,
            y: -0.2,
            z: 1.0,
            heading: 0.5,
            cluster: Some(3),
            gap: false,
            sigma_m: 0.05,
            cov: [0.001, 0.0, 0.0015],
            novelty: 0.7,
            novel: false,
            // The posture travels with the position (replicas' operators see it too).
            posture: Some(crate::service::safety::PostureView {
                posture: crate::core::posture::Posture::LyingProne,
                confidence: 0.75,
                since: 0.25,
                figure: crate::service::safety::FigureView {
                    trunk: [1.0, 0.0, 0.0],
                    thighs: [[0.0, 0.0, -1.0]; 2],
                    shins: [[0.0, 0.0, -1.0]; 2],
                },
            }),
        }
    }

    /// A batch (what this version sends) and a lone position (what replicas before batching
    /// sent) both read back as the positions they were, in order.
    #[test]
    fn the_wire_reads_batches_and_lone_positions() {
        let batch = vec![position(7, 0), position(7, 1), position(7, 2)];
        let refs: Vec<&Position> = batch.iter().collect();
        match serde_json::from_slice::<Wire>(&serde_json::to_vec(&refs).unwrap()).unwrap() {
            Wire::Many(ps) => assert_eq!(ps, batch),
            Wire::One(_) => panic!("a batch read as one position"),
        }
        let one = position(9, 4);
        match serde_json::from_slice::<Wire>(&serde_json::to_vec(&one).unwrap()).unwrap() {
            Wire::One(p) => assert_eq!(*p, one),
            Wire::Many(_) => panic!("a position read as a batch"),
        }
        assert!(serde_json::from_slice::<Wire>(br#"{"type":"subject_deleted"}"#).is_err());
    }
}
