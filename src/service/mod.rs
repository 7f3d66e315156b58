//! The service's application layer, between the HTTP routes and storage: shared state, access
//! tokens, the training queue, live tracking, uploads and evaluations.

pub mod analysis;
pub mod ingest;
pub mod jobs;
pub mod live;

use crate::core::model::TranslationModel;
use crate::http::error::ApiError;
use crate::storage::{Role, Store, sha256_hex};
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
}

impl AppState {
    pub fn new(
        store: Store,
        hub: Arc<live::LiveHub>,
        jobs: jobs::Jobs,
        shutdown: tokio::sync::watch::Receiver<bool>,
    ) -> AppState {
        AppState {
            store,
            hub,
            jobs,
            models: Mutex::new(HashMap::new()),
            shutdown,
        }
    }

    /// A model version, parsed once.
    pub async fn model(
        &self,
        subject_id: i64,
        version: i64,
    ) -> Result<Arc<TranslationModel>, ApiError> {
        if let Some(m) = self
            .models
            .lock()
            .expect("models lock")
            .get(&(subject_id, version))
        {
            return Ok(m.clone());
        }
        let body = self.store.model_body(subject_id, version).await?;
        let m = Arc::new(
            TranslationModel::from_json(&body)
                .map_err(|e| ApiError::internal(format!("stored model: {e}")))?,
        );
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

/// A new random token: `pt_` and 64 hex digits (256 bits from the OS).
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

/// Creates a token and returns the secret (shown once; only its hash is stored).
pub async fn create_token(
    store: &Store,
    role: Role,
    subjects: &[i64],
    label: Option<&str>,
) -> Result<String, crate::storage::StoreError> {
    let token = new_token();
    store
        .insert_token(&token_hash(&token), role, subjects, label)
        .await?;
    Ok(token)
}

/// A random stream id: 32 hex digits.
pub fn new_stream_id() -> String {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).expect("the OS random source");
    b.iter().map(|x| format!("{x:02x}")).collect()
}
