//! The service's application layer, between the HTTP routes and storage: shared state, access
//! tokens, the training queue, live tracking, uploads and evaluations.

pub mod alerts;
pub mod align;
pub mod analysis;
pub mod bus;
pub mod calibrations;
pub mod error;
pub mod gateway;
pub mod gateway_v2;
pub mod idempotency;
pub mod ingest;
pub mod jobs;
pub mod limits;
pub mod live;
pub mod messages;
pub mod metrics;
pub mod recording;
pub mod safety;
pub mod sites;
pub mod tracking;
pub mod upkeep;

use crate::core::model::TranslationModel;
use crate::storage::{IdemClaim, Role, Store, sha256_hex};
use error::{ServiceError, ServiceResult};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Everything a request handler may use.
pub struct AppState {
    pub store: Store,
    pub hub: Arc<live::LiveHub>,
    pub jobs: jobs::Jobs,
    /// Parsed models by (subject, version); versions are immutable, so entries never go stale.
    models: Mutex<HashMap<(i64, i64), Arc<TranslationModel>>>,
    /// Set to true when the service is stopping; long-lived connections close on it.
    pub shutdown: tokio::sync::watch::Receiver<bool>,
    pub metrics: Arc<metrics::Metrics>,
    /// Bounds the CPU-heavy uploads (parsing, virtual sensors) running at once; see
    /// [`ingest::HEAVY_UPLOADS`].
    pub uploads: Arc<tokio::sync::Semaphore>,
    /// SHA-256 of the metrics token (`--metrics-token`), which may read `/metrics`.
    pub metrics_token: Option<String>,
    /// A gateway message whose oldest sample is later than the stream's usual by more than
    /// this (seconds) is shed (`--shed-after-ms`).
    pub shed_after_s: f64,
    /// This process's name among the replicas sharing the database: the owner of the job
    /// leases it takes (random per start, so a restarted process never mistakes a dead one's
    /// lease for its own).
    pub replica_id: String,
    /// The connection to the other replicas (`--nats`), if any.
    pub bus: Option<Arc<bus::Bus>>,
    /// The alert queue, thresholds and sites' zones.
    pub alerts: alerts::Alerts,
}

/// Default of `--shed-after-ms`: half a second. An estimate older than that is of little use to
/// a gateway or an operator, and a service that is behind catches up by shedding instead of
/// answering ever later.
pub const DEFAULT_SHED_AFTER_MS: u64 = 500;

impl AppState {
    pub fn new(
        store: Store,
        hub: Arc<live::LiveHub>,
        jobs: jobs::Jobs,
        shutdown: tokio::sync::watch::Receiver<bool>,
        metrics: Arc<metrics::Metrics>,
    ) -> AppState {
        AppState {
            store,
            hub,
            jobs,
            models: Mutex::new(HashMap::new()),
            shutdown,
            metrics,
            uploads: Arc::new(tokio::sync::Semaphore::new(ingest::HEAVY_UPLOADS)),
            metrics_token: None,
            shed_after_s: DEFAULT_SHED_AFTER_MS as f64 / 1000.0,
            replica_id: new_replica_id(),
            bus: None,
            // Replaced by the server with its configured queue (whose task it runs).
            alerts: alerts::Alerts::new(safety::SafetyConfig::default()).0,
        }
    }

    /// A model version, parsed and checked once (a stored model that fails its checks, e.g. one
    /// with a non-finite number, is a conflict, never tracked with).
    pub async fn model(
        &self,
        subject_id: i64,
        version: i64,
    ) -> ServiceResult<Arc<TranslationModel>> {
        if let Some(m) = self
            .models
            .lock()
            .expect("models lock")
            .get(&(subject_id, version))
        {
            return Ok(m.clone());
        }
        let body = self.store.model_body(subject_id, version).await?;
        // A stored model that does not parse or fails its checks cannot be tracked with: a
        // conflict of the stored state, never a panic or a model with NaN in a live tracker.
        let unusable = |e: &dyn std::fmt::Display| {
            tracing::error!(subject = subject_id, version, error = %e, "stored model is unusable");
            ServiceError::Conflict(format!(
                "model version {version} of subject {subject_id} cannot be used: {e}"
            ))
        };
        let m = TranslationModel::from_json(&body).map_err(|e| unusable(&e))?;
        m.validate().map_err(|e| unusable(&e))?;
        let m = Arc::new(m);
        self.models
            .lock()
            .expect("models lock")
            .insert((subject_id, version), m.clone());
        Ok(m)
    }

    /// Forgets a deleted subject's cached models.
    pub fn forget_models(&self, subject_id: i64) {
        self.models
            .lock()
            .expect("models lock")
            .retain(|k, _| k.0 != subject_id);
    }
}

/// Makes a model version the one live tracking uses, once it has passed its checks (a stored
/// model that fails them, e.g. with a non-finite number, is refused with a conflict).
pub async fn activate(state: &AppState, subject_id: i64, version: i64) -> ServiceResult<()> {
    state.store.model(subject_id, version).await?;
    state.model(subject_id, version).await?;
    state.store.activate(subject_id, version).await?;
    Ok(())
}

/// A new random token: `pt_` and 64 hex digits (256 bits from the OS).
/// A replica's id: the host name, the process id and 32 random bits (`host-pid-1a2b3c4d`).
pub fn new_replica_id() -> String {
    let mut b = [0u8; 4];
    getrandom::fill(&mut b).expect("the OS random source");
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into());
    format!(
        "{host}-{}-{:08x}",
        std::process::id(),
        u32::from_be_bytes(b)
    )
}

pub fn new_token() -> String {
    let mut b = [0u8; 32];
    getrandom::fill(&mut b).expect("the OS random source");
    let hex: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!("pt_{hex}")
}

/// The stored form of a token.
pub fn token_hash(token: &str) -> String {
    sha256_hex(token.as_bytes())
}

/// What a token may do, as the dashboard asks for it (`GET /api/v1/tokens/self`).
#[derive(Clone, Debug, serde::Serialize, utoipa::ToSchema)]
pub struct TokenSelf {
    pub id: i64,
    pub role: Role,
    pub label: Option<String>,
    /// For gateway tokens: the subjects it may stream for.
    pub subjects: Vec<i64>,
}

/// The calling token's role, label and subjects.
pub async fn token_self(
    store: &Store,
    info: &crate::storage::TokenInfo,
) -> ServiceResult<TokenSelf> {
    Ok(TokenSelf {
        id: info.id,
        role: info.role,
        label: store.token_label(info.id).await?,
        subjects: info.subjects.clone(),
    })
}

/// Creates a token and returns the secret (shown once; only its hash is stored). With an
/// idempotency claim, the secret is kept sealed in the claim's record (see
/// [`idempotency::seal`]) so that a retry can be answered with it.
pub async fn create_token(
    store: &Store,
    role: Role,
    subjects: &[i64],
    label: Option<&str>,
    idem: Option<(&IdemClaim, &idempotency::SealKey)>,
) -> ServiceResult<String> {
    if role != Role::Gateway && !subjects.is_empty() {
        return Err(ServiceError::invalid(
            "subjects",
            "only gateway tokens are bound to subjects",
        ));
    }
    if subjects.len() > limits::MAX_TOKEN_SUBJECTS {
        return Err(ServiceError::invalid(
            "subjects",
            format!("at most {} subjects per token", limits::MAX_TOKEN_SUBJECTS),
        ));
    }
    if let Some(l) = label {
        limits::check_name("label", l)?;
    }
    let token = new_token();
    let claim = idem.map(|(c, key)| IdemClaim {
        extra: serde_json::json!({ "sealed_token": idempotency::seal(key, &token) }),
        ..c.clone()
    });
    store
        .insert_token(&token_hash(&token), role, subjects, label, claim.as_ref())
        .await
        .map_err(|e| ServiceError::from(e).in_field("subjects"))?;
    Ok(token)
}

/// A random stream id: 32 hex digits.
pub fn new_stream_id() -> String {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).expect("the OS random source");
    b.iter().map(|x| format!("{x:02x}")).collect()
}
