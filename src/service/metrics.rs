//! Prometheus metrics of one process (prometheus-client, no global registry, so every server in
//! a test process has its own), rendered in the OpenMetrics text format at `/metrics`.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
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
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut r = Registry::with_prefix("posetrack");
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
