//! The HTTP and WebSocket layer (axum): routes under `/api/v1`, the OpenAPI document (utoipa),
//! interactive docs at `/docs`, the static pages at `/`, and the server's start and graceful stop.

pub mod alerts;
pub mod auth;
pub mod calibrations;
pub mod error;
pub mod evaluations;
pub mod extract;
pub mod idem;
pub mod middleware;
pub mod models;
pub mod positions;
pub mod sessions;
pub mod sites;
pub mod subjects;
pub mod tracks;
pub mod ws_gateway;
pub mod ws_live;

use crate::service::live::{LiveHub, Position};
use crate::service::metrics::Metrics;
use crate::service::{AppState, jobs};
use crate::storage::{Store, StoreError};
use axum::Json;
use axum::extract::{DefaultBodyLimit, State};
use axum::serve::ListenerExt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use tower_http::services::ServeDir;
use tower_http::trace::TraceLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use utoipa_swagger_ui::SwaggerUi;

/// Largest request body (a batch of mocap files), bytes. CMU's longest BVH trials are a few tens
/// of megabytes; half a gigabyte is a whole capture day in one request, and with one upload parsed
/// at a time (service::ingest::HEAVY_UPLOADS) the memory it takes stays a small multiple of it.
pub const MAX_BODY_BYTES: usize = 512 << 20;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "posetrack",
        description = "Position and posture tracking from body-worn inertial sensors through learned translation manifolds. Every route but /healthz needs `Authorization: Bearer <token>`. Errors are `{\"error\": {\"code\", \"message\", \"details\"}}`, with `details.field` naming the field and `details.frame_index` the frame."
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "subjects", description = "People tracked"),
        (name = "sessions", description = "Capture sessions (calibration recordings)"),
        (name = "models", description = "Training jobs and model versions"),
        (name = "evaluations", description = "Models against double integration"),
        (name = "calibrations", description = "Sensor-to-segment calibrations: made from a session or uploaded, versioned, attached to sessions"),
        (name = "tracks", description = "Tracking stored sessions offline, with or without ground truth"),
        (name = "positions", description = "Live and past positions"),
        (name = "live", description = "WebSockets for gateways and operators"),
        (name = "alerts", description = "Safety alerts (motionless, fall, lying, novel motion, stream lost, zones): list, acknowledge"),
        (name = "sites", description = "Site plans, floors and zones"),
        (name = "access", description = "Tokens"),
        (name = "health", description = "Liveness"),
    )
)]
struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// Health.
#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct Health {
    /// `ok`, or `degraded` when the NATS connection is down.
    pub status: String,
    /// The database backend: `sqlite` or `postgres`.
    pub database: String,
    /// SQLite's journal mode (`wal`); `wal` on PostgreSQL, which always writes ahead.
    pub journal_mode: String,
    /// Whether the database enforces foreign keys (true).
    pub foreign_keys: bool,
    /// This process's id among the replicas (the owner of the job leases it takes).
    pub replica: String,
    /// The NATS connection to the other replicas: `connected`, `pending` or `disconnected`;
    /// absent for a service without `--nats`. Not connected makes `status` `degraded`: this
    /// replica serves its own gateways, but its operators miss the other replicas' subjects.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nats: Option<String>,
}

#[utoipa::path(get, path = "/healthz", tag = "health",
    responses((status = 200, body = Health), (status = 500, body = error::ErrorBody)))]
async fn healthz(State(state): State<Arc<AppState>>) -> error::ApiResult<Json<Health>> {
    let h = state.store.health().await?;
    let nats = state.bus.as_ref().map(|b| b.state().to_string());
    let ok = nats.as_deref().is_none_or(|n| n == "connected");
    Ok(Json(Health {
        status: if ok { "ok" } else { "degraded" }.into(),
        database: h.backend.into(),
        journal_mode: h.journal_mode,
        foreign_keys: h.foreign_keys,
        replica: state.replica_id.clone(),
        nats,
    }))
}

fn api() -> OpenApiRouter<Arc<AppState>> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(subjects::create_token))
        .routes(routes!(subjects::token_self))
        .routes(routes!(subjects::create_subject, subjects::list_subjects))
        .routes(routes!(
            subjects::get_subject,
            subjects::update_subject,
            subjects::delete_subject
        ))
        .routes(routes!(sessions::upload_session, sessions::list_sessions))
        .routes(routes!(sessions::get_session, sessions::delete_session))
        .routes(routes!(sessions::download_frames))
        .routes(routes!(models::train, models::list_models))
        .routes(routes!(models::get_model))
        .routes(routes!(models::download_model))
        .routes(routes!(models::activate))
        .routes(routes!(models::get_job))
        .routes(routes!(calibrations::calibrate_session))
        .routes(routes!(
            calibrations::upload_calibration,
            calibrations::list_calibrations
        ))
        .routes(routes!(calibrations::get_calibration))
        .routes(routes!(calibrations::activate_calibration))
        .routes(routes!(
            calibrations::attach_calibration,
            calibrations::session_calibration,
            calibrations::detach_calibration
        ))
        .routes(routes!(evaluations::create_evaluation))
        .routes(routes!(evaluations::get_evaluation))
        .routes(routes!(evaluations::list_evaluations))
        .routes(routes!(positions::position))
        .routes(routes!(positions::positions))
        .routes(routes!(positions::track))
        .routes(routes!(tracks::start_track))
        .routes(routes!(tracks::list_tracks))
        .routes(routes!(tracks::download_track))
        .routes(routes!(ws_gateway::gateway_ws))
        .routes(routes!(ws_live::live_ws))
        .routes(routes!(alerts::list_alerts))
        .routes(routes!(alerts::get_alert))
        .routes(routes!(alerts::acknowledge_alert))
        .routes(routes!(sites::create_site, sites::list_sites))
        .routes(routes!(
            sites::get_site,
            sites::update_site,
            sites::delete_site
        ))
        .routes(routes!(sites::put_plan, sites::get_plan))
        .routes(routes!(sites::create_zone))
        .routes(routes!(sites::update_zone, sites::delete_zone))
}

/// The OpenAPI document (what `/api/v1/openapi.json` serves and `openapi/openapi.json` holds):
/// the generated one, completed by [`complete`].
pub fn openapi() -> serde_json::Value {
    let mut v = serde_json::to_value(api().into_openapi()).unwrap_or_default();
    complete(&mut v);
    v
}

/// What the annotations cannot say, added to the generated document in one place:
/// - a 400 on every operation with parameters or a body (the extractors answer it, naming the
///   parameter, for anything that does not parse);
/// - the Idempotency-Key header's form;
/// - `clusters` and `cluster_fraction` not both (non-null) in a training request, and each
///   session once;
/// - `subjects` only for gateway tokens.
fn complete(v: &mut serde_json::Value) {
    use serde_json::json;
    let bad_request = json!({
        "description": "A path or query parameter, a header or the body that does not parse or is out of range; `details.field` names it",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    });
    if let Some(paths) = v["paths"].as_object_mut() {
        for item in paths.values_mut() {
            let Some(ops) = item.as_object_mut() else {
                continue;
            };
            for op in ops.values_mut() {
                // OpenAPI requires a description on every response.
                if let Some(rs) = op["responses"].as_object_mut() {
                    for (status, r) in rs.iter_mut() {
                        if r.get("description").is_none() {
                            r["description"] = json!(status_text(status));
                        }
                    }
                }
                let has_input = op.get("requestBody").is_some()
                    || op["parameters"].as_array().is_some_and(|a| !a.is_empty());
                if has_input && op["responses"].get("400").is_none() {
                    op["responses"]["400"] = bad_request.clone();
                }
                if let Some(params) = op.get_mut("parameters").and_then(|p| p.as_array_mut()) {
                    for p in params {
                        if p["name"] == "Idempotency-Key" {
                            p["schema"] = json!({
                                "type": "string", "minLength": 1,
                                "maxLength": crate::service::idempotency::MAX_KEY_BYTES,
                                "pattern": "^[!-~]+$"
                            });
                        }
                    }
                }
            }
        }
    }
    let schemas = &mut v["components"]["schemas"];
    // Each session once (the annotations have no uniqueItems).
    for name in ["TrainRequest", "EvaluationRequest"] {
        if schemas[name]["properties"].get("session_ids").is_some() {
            schemas[name]["properties"]["session_ids"]["uniqueItems"] = json!(true);
        }
    }
    if schemas.get("TrainRequest").is_some() {
        schemas["TrainRequest"]["not"] = json!({
            "description": "clusters and cluster_fraction together",
            "required": ["clusters", "cluster_fraction"],
            "properties": {"clusters": {"type": "integer"}, "cluster_fraction": {"type": "number"}}
        });
    }
    if schemas.get("NewToken").is_some() {
        schemas["NewToken"]["anyOf"] = json!([
            {"properties": {"role": {"const": "gateway"}}},
            {"properties": {"subjects": {"maxItems": 0}}}
        ]);
    }
}

/// The reason phrase of a status code in a response map ("404" -> "Not Found").
fn status_text(status: &str) -> &'static str {
    status
        .parse::<u16>()
        .ok()
        .and_then(|s| axum::http::StatusCode::from_u16(s).ok())
        .and_then(|s| s.canonical_reason())
        .unwrap_or("")
}

/// The OpenAPI document as committed: pretty JSON with a final newline.
pub fn openapi_json() -> String {
    let mut s = serde_json::to_string_pretty(&openapi()).unwrap_or_default();
    s.push('\n');
    s
}

/// The whole application.
pub fn router(state: Arc<AppState>, static_dir: PathBuf) -> axum::Router {
    let (api_router, _) = api().split_for_parts();
    api_router
        .route("/metrics", axum::routing::get(metrics))
        .route("/api/v1/{*rest}", axum::routing::any(no_such_route))
        .merge(SwaggerUi::new("/docs").external_url_unchecked("/api/v1/openapi.json", openapi()))
        .fallback_service(ServeDir::new(static_dir).append_index_html_on_directories(true))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            middleware::http_metrics,
        ))
        .layer(axum::middleware::from_fn(middleware::security_headers))
        .layer(axum::middleware::from_fn(middleware::catch_panics))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(middleware::RedactedSpan)
                .on_request(())
                .on_failure(()),
        )
        .with_state(state)
}

/// Prometheus metrics (OpenMetrics text): an admin token, or the metrics token the server was
/// started with (`--metrics-token`).
async fn metrics(
    State(state): State<Arc<AppState>>,
    headers: axum::http::HeaderMap,
) -> error::ApiResult<axum::response::Response> {
    use axum::response::IntoResponse;
    middleware::metrics_auth(&state, &headers).await?;
    state
        .metrics
        .writer_queue_depth
        .set(state.hub.writer_queue_depth() as i64);
    if let Some(bus) = &state.bus {
        state
            .metrics
            .nats_connected
            .set(i64::from(bus.state() == "connected"));
    }
    Ok((
        [(
            axum::http::header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response())
}

/// Unknown routes under `/api/v1` answer with the API's JSON error, not the static pages' 404.
async fn no_such_route(uri: axum::http::Uri) -> error::ApiError {
    error::ApiError::not_found(format!("no such route: {}", uri.path())).with("field", "path")
}

/// How to run the server.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// The database: a SQLite file path or `sqlite:` URL, or a `postgres://` URL.
    pub db: String,
    pub bind: String,
    pub static_dir: PathBuf,
    /// A bearer secret that may read `/metrics` (for a Prometheus scraper), besides admin tokens.
    pub metrics_token: Option<String>,
    /// Shed a gateway message whose samples are later than the stream's usual by more than
    /// this many milliseconds.
    pub shed_after_ms: u64,
    /// Delete the history older than this many days (`None`: keep it all).
    pub retention_days: Option<u32>,
    /// The NATS server the replicas share (`nats://host:4222`), if this is one of several.
    pub nats: Option<String>,
    /// The alert thresholds.
    pub safety: crate::service::safety::SafetyConfig,
}

impl ServerConfig {
    /// A database and an address; the source tree's pages, no metrics token.
    pub fn new(db: impl Into<String>, bind: impl Into<String>) -> ServerConfig {
        ServerConfig {
            db: db.into(),
            bind: bind.into(),
            static_dir: default_static_dir(),
            metrics_token: None,
            shed_after_ms: crate::service::DEFAULT_SHED_AFTER_MS,
            retention_days: None,
            nats: None,
            safety: Default::default(),
        }
    }
}

/// The default static directory: `./static` where it exists, else the source tree's.
pub fn default_static_dir() -> PathBuf {
    let here = PathBuf::from("static");
    if here.is_dir() {
        here
    } else {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("static")
    }
}

/// A running server.
pub struct Server {
    /// The address it listens on.
    pub addr: SocketAddr,
    /// The admin token created on first start with an empty database (shown once; call
    /// [`Server::admin_token_shown`] once it was).
    pub admin_token: Option<String>,
    admin_token_id: Option<i64>,
    pub state: Arc<AppState>,
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
    worker: tokio::task::JoinHandle<()>,
    writer: tokio::task::JoinHandle<()>,
    alert_task: tokio::task::JoinHandle<()>,
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("{0}")]
    Store(#[from] StoreError),
    #[error("bind {addr}: {source}")]
    Bind {
        addr: String,
        source: std::io::Error,
    },
    #[error("installing the Ctrl-C/SIGTERM handlers: {0}")]
    Signals(std::io::Error),
    #[error("{0}")]
    Bus(#[from] crate::service::bus::BusError),
    #[error("alert settings: {0}")]
    Safety(String),
}

impl Server {
    /// Binds first (a bad address or a port in use creates nothing), then opens the database
    /// (creating and migrating it), creates the first admin token if there is none (or replaces
    /// one that was never shown), queues unfinished jobs again and starts serving.
    pub async fn start(cfg: ServerConfig) -> Result<Server, StartError> {
        cfg.safety.validate().map_err(StartError::Safety)?;
        let listener = tokio::net::TcpListener::bind(&cfg.bind)
            .await
            .map_err(|source| StartError::Bind {
                addr: cfg.bind.clone(),
                source,
            })?;
        let addr = listener.local_addr().map_err(|source| StartError::Bind {
            addr: cfg.bind.clone(),
            source,
        })?;
        // Replies are small and latency matters more than packet count (a gateway waits for each
        // estimate).
        let listener = listener.tap_io(|tcp| {
            let _ = tcp.set_nodelay(true);
        });
        let store = Store::open(&cfg.db).await?;
        let db_shown = cfg
            .db
            .parse::<crate::storage::DbUrl>()
            .map(|u| u.to_string())
            .unwrap_or_default();
        let (admin_token, admin_token_id) = {
            let token = crate::service::new_token();
            match store
                .first_admin_token(&crate::service::token_hash(&token))
                .await?
            {
                Some(id) => (Some(token), Some(id)),
                None => (None, None),
            }
        };
        let latest: Vec<Position> = store
            .latest_estimates()
            .await?
            .iter()
            .map(|(r, v)| Position::from_row(r, *v))
            .collect();
        let replica_id = crate::service::new_replica_id();
        let metrics = Arc::new(Metrics::new(crate::service::metrics::ReplicaLabels {
            replica: replica_id.clone(),
            backend: store.backend().to_string(),
            nats: cfg.nats.is_some(),
        }));
        let writer_store = store.dedicated_writer().await?;
        let (hub, writer) = LiveHub::start(writer_store, latest, metrics.clone());
        let (jobs_q, rx) = jobs::Jobs::new(metrics.jobs_queued.clone());
        let (stop, stop_rx) = tokio::sync::watch::channel(false);
        let mut app_state =
            AppState::new(store.clone(), hub.clone(), jobs_q, stop_rx.clone(), metrics);
        app_state.replica_id = replica_id;
        app_state.metrics_token = cfg.metrics_token.as_deref().map(crate::service::token_hash);
        app_state.shed_after_s = cfg.shed_after_ms as f64 / 1000.0;
        let (alerts, alert_rx) = crate::service::alerts::Alerts::new(cfg.safety);
        app_state.alerts = alerts;
        if let Some(url) = &cfg.nats {
            let outbox = hub
                .outbox(crate::service::bus::OUTBOX)
                .expect("a new hub has no outbox");
            let bus = crate::service::bus::Bus::start(
                url,
                app_state.replica_id.clone(),
                hub.clone(),
                outbox,
                app_state.metrics.clone(),
            )
            .await?;
            app_state.bus = Some(bus);
        }
        let state = Arc::new(app_state);
        // A SQLite database has one process: the jobs it left unfinished are its own, queued
        // again now. Replicas on PostgreSQL leave each other's alone; a dead one's job is claimed
        // again when its lease runs out.
        if store.backend() == "sqlite" {
            let n = store.requeue_unfinished().await?;
            if n > 0 {
                tracing::info!(jobs = n, "queued again after a restart");
            }
        }
        let worker = tokio::spawn(jobs::run(state.clone(), rx, stop_rx.clone()));
        crate::service::sites::load(&state)
            .await
            .map_err(|e| StartError::Safety(format!("loading the sites: {e}")))?;
        let alert_task = tokio::spawn(crate::service::alerts::run(
            store.clone(),
            hub.clone(),
            state.metrics.clone(),
            alert_rx,
            stop_rx.clone(),
        ));
        tokio::spawn(crate::service::alerts::supervise(
            state.clone(),
            stop_rx.clone(),
        ));
        tokio::spawn(crate::service::sites::reload(
            state.clone(),
            stop_rx.clone(),
        ));
        tokio::spawn(crate::service::upkeep::run(
            store.clone(),
            cfg.retention_days,
            stop_rx.clone(),
        ));
        let app = router(state.clone(), cfg.static_dir.clone());
        let mut rx = stop_rx;
        let task = tokio::spawn(async move {
            axum::serve(listener, app)
                .with_graceful_shutdown(async move {
                    let _ = rx.wait_for(|s| *s).await;
                })
                .await
        });
        tracing::info!(%addr, db = %db_shown, "posetrack listening");
        Ok(Server {
            addr,
            admin_token,
            admin_token_id,
            state,
            stop,
            task,
            worker,
            writer,
            alert_task,
        })
    }

    /// Records that the first admin token was shown (printed): until then, every start replaces
    /// it with a new one, so an operator is never locked out by a start that failed to print it.
    pub async fn admin_token_shown(&self) -> Result<(), StoreError> {
        match self.admin_token_id {
            Some(id) => self.state.store.token_shown(id).await,
            None => Ok(()),
        }
    }

    /// Stops gracefully: no new requests, sockets closed with 1001, the running training job
    /// finished, every estimate written, the database closed.
    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        let _ = self.task.await;
        let _ = self.worker.await;
        self.state.hub.flush().await;
        let Server {
            state,
            writer,
            alert_task,
            ..
        } = self;
        // The alert task stores what is queued, then ends.
        if tokio::time::timeout(std::time::Duration::from_secs(5), alert_task)
            .await
            .is_err()
        {
            tracing::warn!("the alert task did not end within 5 s of the stop");
        }
        let store = state.store.clone();
        if let Some(bus) = &state.bus {
            bus.stop();
        }
        drop(state);
        // The writer ends when the hub's last sender is gone; do not wait on open sockets.
        if tokio::time::timeout(std::time::Duration::from_secs(5), writer)
            .await
            .is_err()
        {
            tracing::warn!("the estimate writer did not end within 5 s of the stop");
        }
        store.close().await;
        tracing::info!("posetrack stopped");
    }
}

/// Ctrl-C and SIGTERM, with their handlers installed when this is made: a signal that arrives
/// after [`StopSignal::install`] and before [`StopSignal::wait`] is not lost (nor does it kill the
/// process with the default action, as it would before installation).
pub struct StopSignal {
    #[cfg(unix)]
    term: tokio::signal::unix::Signal,
    #[cfg(unix)]
    int: tokio::signal::unix::Signal,
}

impl StopSignal {
    /// Installs the handlers (call inside the runtime).
    pub fn install() -> std::io::Result<StopSignal> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(StopSignal {
                term: signal(SignalKind::terminate())?,
                int: signal(SignalKind::interrupt())?,
            })
        }
        #[cfg(not(unix))]
        Ok(StopSignal {})
    }

    /// Waits for either signal.
    pub async fn wait(mut self) {
        #[cfg(unix)]
        tokio::select! {
            _ = self.term.recv() => {},
            _ = self.int.recv() => {},
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Runs `posetrack serve` until Ctrl-C or SIGTERM.
pub async fn serve(cfg: ServerConfig) -> Result<(), StartError> {
    // Before anything is printed: whoever reads "listening" may send SIGTERM at once.
    let stop = StopSignal::install().map_err(StartError::Signals)?;
    let server = Server::start(cfg).await?;
    if let Some(t) = &server.admin_token {
        use std::io::Write;
        println!("Created the first admin token (shown only this once; keep it):\n{t}");
        // Only a token that reached stdout counts as shown.
        if std::io::stdout().flush().is_ok() {
            server.admin_token_shown().await?;
        }
    }
    println!("posetrack listening on http://{}", server.addr);
    stop.wait().await;
    tracing::info!("stopping");
    server.shutdown().await;
    Ok(())
}
