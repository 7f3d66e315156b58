//! Prometheus metrics of one process (prometheus-client, no global registry, so every server in
//! a test process has its own), rendered in the OpenMetrics text format at `/metrics`.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::metrics::info::Info;
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct HttpLabels {
    pub method: String,
    /// The route's template (`/api/v1/subjects/:id`), so the label set stays bounded.
    pub route: String,
    pub status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ShedLabels {
    /// `late` (the sample waited longer than the shed limit before it was read) or `storage`
    /// (the estimate writer's queue was full).
    pub reason: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct JobLabels {
    /// `done` or `failed`.
    pub status: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct AlertLabels {
    /// The alert kind (`motionless_pre`, `fall`, `stream_lost`, `zone`, ...).
    pub kind: String,
}

/// Which replica this is (`posetrack_replica_info`): every replica's `/metrics` is its own
/// process's, and these labels tell the scrapes of replicas behind one address apart.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReplicaLabels {
    /// The replica id (`host-pid-random`), as `/healthz` and the job leases name it.
    pub replica: String,
    /// `sqlite` or `postgres`.
    pub backend: String,
    /// `true` when the replica was started with `--nats`.
    pub nats: bool,
}

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

/// Latency buckets from 100 us to about 105 s, doubling: estimate latencies are sub-millisecond
/// when idle and seconds under overload, HTTP requests span the same range.
fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(1e-4, 2.0, 21))
}

/// Job durations: 10 ms to about 5.8 hours, doubling (a small model trains in tens of
/// milliseconds, a million-frame one in minutes).
fn job_histogram() -> Histogram {
    Histogram::new(exponential_buckets(1e-2, 2.0, 21))
}

/// Every metric of the service.
pub struct Metrics {
    registry: Registry,
    pub streams_open: Gauge,
    pub operators_connected: Gauge,
    pub samples: Counter,
    pub estimates_stored: Counter,
    pub estimate_latency: Histogram,
    pub operator_lag_dropped: Counter,
    pub writer_queue_depth: Gauge,
    pub shed_samples: Family<ShedLabels, Counter>,
    pub opens_refused: Counter,
    pub jobs_queued: Gauge,
    pub jobs: Family<JobLabels, Counter>,
    pub job_duration: HistogramFamily<JobLabels>,
    pub http_requests: Family<HttpLabels, Counter>,
    pub http_duration: HistogramFamily<HttpLabels>,
    /// Positions this replica published to NATS, and those it could not (a failed publish).
    pub nats_published: Counter,
    pub nats_publish_failed: Counter,
    /// Positions the NATS outbox could not take (the connection behind by a full outbox).
    pub nats_outbox_dropped: Counter,
    /// Positions received from the other replicas, and those that did not parse.
    pub nats_received: Counter,
    pub nats_received_bad: Counter,
    /// 1 while the NATS connection is up (set at each scrape; absent without `--nats`).
    pub nats_connected: Gauge,
    /// Alerts this replica raised, cleared and had acknowledged, by kind.
    pub alerts_raised: Family<AlertLabels, Counter>,
    pub alerts_cleared: Family<AlertLabels, Counter>,
    pub alerts_acknowledged: Family<AlertLabels, Counter>,
    /// Alert events the alert queue could not take, or storage failed to record.
    pub alerts_lost: Counter,
}

impl Default for Metrics {
    /// A lone replica's metrics (tests of the parts).
    fn default() -> Self {
        Metrics::new(ReplicaLabels {
            replica: "local".into(),
            backend: "sqlite".into(),
            nats: false,
        })
    }
}

impl Metrics {
    pub fn new(replica: ReplicaLabels) -> Metrics {
        let mut r = Registry::with_prefix("posetrack");
        let nats = replica.nats;
        r.register(
            "replica",
            "This replica: its id, storage backend and whether it has NATS",
            Info::new(replica),
        );
        let m = Metrics {
            streams_open: Gauge::default(),
            operators_connected: Gauge::default(),
            samples: Counter::default(),
            estimates_stored: Counter::default(),
            estimate_latency: latency_histogram(),
            operator_lag_dropped: Counter::default(),
            writer_queue_depth: Gauge::default(),
            shed_samples: Family::default(),
            opens_refused: Counter::default(),
            jobs_queued: Gauge::default(),
            jobs: Family::default(),
            job_duration: Family::new_with_constructor(job_histogram),
            http_requests: Family::default(),
            http_duration: Family::new_with_constructor(latency_histogram),
            nats_published: Counter::default(),
            nats_publish_failed: Counter::default(),
            nats_outbox_dropped: Counter::default(),
            nats_received: Counter::default(),
            nats_received_bad: Counter::default(),
            nats_connected: Gauge::default(),
            alerts_raised: Family::default(),
            alerts_cleared: Family::default(),
            alerts_acknowledged: Family::default(),
            alerts_lost: Counter::default(),
            registry: Registry::default(),
        };
        r.register(
            "streams_open",
            "Gateway connections with an open stream",
            m.streams_open.clone(),
        );
        r.register(
            "operators_connected",
            "Operator WebSocket connections",
            m.operators_connected.clone(),
        );
        r.register(
            "samples",
            "Posture samples answered with an estimate",
            m.samples.clone(),
        );
        r.register(
            "estimates_stored",
            "Estimates committed to the database",
            m.estimates_stored.clone(),
        );
        r.register(
            "estimate_latency_seconds",
            "From a gateway message's arrival to its estimates being sent",
            m.estimate_latency.clone(),
        );
        r.register(
            "operator_lag_dropped",
            "Estimates a lagging operator skipped",
            m.operator_lag_dropped.clone(),
        );
        r.register(
            "writer_queue_depth",
            "Gateway messages waiting for the estimate writer",
            m.writer_queue_depth.clone(),
        );
        r.register(
            "gateway_shed_samples",
            "Samples refused under overload (the gateway was told with a shed message), by reason",
            m.shed_samples.clone(),
        );
        r.register(
            "gateway_opens_refused",
            "New streams refused (close 1013) because samples were shed in the last seconds",
            m.opens_refused.clone(),
        );
        r.register(
            "jobs_queued",
            "Training jobs queued or running",
            m.jobs_queued.clone(),
        );
        r.register("jobs", "Training jobs finished, by status", m.jobs.clone());
        r.register(
            "job_duration_seconds",
            "Training job durations, by status",
            m.job_duration.clone(),
        );
        r.register(
            "http_requests",
            "HTTP requests by method, route and status",
            m.http_requests.clone(),
        );
        r.register(
            "http_request_duration_seconds",
            "HTTP request durations by method, route and status",
            m.http_duration.clone(),
        );
        r.register(
            "alerts_raised",
            "Alerts raised on this replica's streams, by kind",
            m.alerts_raised.clone(),
        );
        r.register(
            "alerts_cleared",
            "Alerts cleared on this replica's streams (their condition ended), by kind",
            m.alerts_cleared.clone(),
        );
        r.register(
            "alerts_acknowledged",
            "Alerts acknowledged through this replica, by kind",
            m.alerts_acknowledged.clone(),
        );
        r.register(
            "alerts_lost",
            "Alert events not recorded: the alert queue was full or storage failed",
            m.alerts_lost.clone(),
        );
        if nats {
            r.register(
                "nats_published",
                "Positions published to the other replicas over NATS",
                m.nats_published.clone(),
            );
            r.register(
                "nats_publish_failed",
                "Positions whose NATS publish failed",
                m.nats_publish_failed.clone(),
            );
            r.register(
                "nats_outbox_dropped",
                "Positions not sent to the other replicas because the NATS outbox was full",
                m.nats_outbox_dropped.clone(),
            );
            r.register(
                "nats_received",
                "Positions received from the other replicas",
                m.nats_received.clone(),
            );
            r.register(
                "nats_received_bad",
                "Messages from the other replicas that did not parse",
                m.nats_received_bad.clone(),
            );
            r.register(
                "nats_connected",
                "1 while the NATS connection is up",
                m.nats_connected.clone(),
            );
        }
        Metrics { registry: r, ..m }
    }

    /// The OpenMetrics text.
    pub fn render(&self) -> String {
        let mut s = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut s, &self.registry);
        s
    }
}
