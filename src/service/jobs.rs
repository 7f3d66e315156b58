//! Training jobs: a queue worked by one task, each job trained off the async runtime
//! (`spawn_blocking`), its progress kept in memory and its state in the database. Jobs left queued
//! or running by a previous process are queued again at start-up.

use super::{AppState, analysis};
use crate::core::model::{Stage, TrainParams};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;

/// What a training job was asked to do (stored with the job).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct TrainJobRequest {
    pub session_ids: Vec<i64>,
    pub params: TrainParams,
}

/// The queue.
pub struct Jobs {
    tx: mpsc::UnboundedSender<i64>,
    /// Live progress of the running job: (fraction, stage).
    progress: Mutex<HashMap<i64, (f64, String)>>,
}

impl Jobs {
    pub fn new() -> (Jobs, mpsc::UnboundedReceiver<i64>) {
        let (tx, rx) = mpsc::unbounded_channel();
        (
            Jobs {
                tx,
                progress: Mutex::new(HashMap::new()),
            },
            rx,
        )
    }

    /// Queues a job id.
    pub fn enqueue(&self, id: i64) {
        let _ = self.tx.send(id);
    }

    /// In-memory progress of a running job.
    pub fn progress(&self, id: i64) -> Option<(f64, String)> {
        self.progress
            .lock()
            .expect("progress lock")
            .get(&id)
            .cloned()
    }

    fn set_progress(&self, id: i64, fraction: f64, stage: &str) {
        self.progress
            .lock()
            .expect("progress lock")
            .insert(id, (fraction, stage.to_string()));
    }

    fn clear(&self, id: i64) {
        self.progress.lock().expect("progress lock").remove(&id);
    }
}

fn stage_name(s: Stage) -> &'static str {
    match s {
        Stage::Features => "features",
        Stage::Pca => "pca",
        Stage::Clustering => "clustering",
        Stage::Regression => "regression",
        Stage::Summary => "summary",
    }
}

/// Works the queue until the process stops. Each job runs to its end once started; on shutdown the
/// caller waits for the running one (in-flight work) and leaves the queued ones for the next start.
pub async fn run(
    state: Arc<AppState>,
    mut rx: mpsc::UnboundedReceiver<i64>,
    mut shutdown: tokio::sync::watch::Receiver<bool>,
) {
    loop {
        let id = tokio::select! {
            biased;
            _ = stopped(&mut shutdown) => break,
            id = rx.recv() => match id { Some(id) => id, None => break },
        };
        run_one(&state, id).await;
    }
    tracing::debug!("job worker stopped");
}

async fn run_one(state: &Arc<AppState>, id: i64) {
    let job = match state.store.job(id).await {
        Ok(j) => j,
        Err(e) => {
            tracing::error!(job = id, error = %e, "job vanished");
            return;
        }
    };
    if job.status == "done" || job.status == "failed" {
        return;
    }
    tracing::info!(job = id, subject = job.subject_id, "training started");
    let _ = state
        .store
        .update_job(id, "running", 0.0, Some("loading"), None, None)
        .await;
    state.jobs.set_progress(id, 0.0, "loading");
    let result = train_job(state, id, job.subject_id, &job.request).await;
    state.jobs.clear(id);
    match result {
        Ok(version) => {
            tracing::info!(job = id, version, "training done");
            let _ = state
                .store
                .update_job(id, "done", 1.0, Some("done"), None, Some(version))
                .await;
        }
        Err(msg) => {
            tracing::warn!(job = id, error = %msg, "training failed");
            let _ = state
                .store
                .update_job(id, "failed", 1.0, Some("failed"), Some(&msg), None)
                .await;
        }
    }
}

async fn train_job(
    state: &Arc<AppState>,
    id: i64,
    subject_id: i64,
    request: &serde_json::Value,
) -> Result<i64, String> {
    let req: TrainJobRequest =
        serde_json::from_value(request.clone()).map_err(|e| format!("request: {e}"))?;
    let sessions = analysis::load_sessions(&state.store, subject_id, &req.session_ids)
        .await
        .map_err(|e| e.message)?;
    let digest = analysis::sessions_digest(&state.store, subject_id, &req.session_ids)
        .await
        .map_err(|e| e.message)?;
    let st = state.clone();
    let params = req.params.clone();
    let model = tokio::task::spawn_blocking(move || {
        let refs: Vec<&_> = sessions.iter().collect();
        crate::core::model::train_with_progress(&refs, &params, &mut |stage, f| {
            st.jobs.set_progress(id, f, stage_name(stage));
        })
    })
    .await
    .map_err(|e| format!("training task: {e}"))?
    .map_err(|e| e.to_string())?;
    let row = state
        .store
        .insert_model(
            subject_id,
            &serde_json::to_value(&model.params).map_err(|e| e.to_string())?,
            &serde_json::to_value(&model.summary).map_err(|e| e.to_string())?,
            &digest,
            &model.to_json(),
            &req.session_ids,
            Some(id),
        )
        .await
        .map_err(|e| e.to_string())?;
    Ok(row.version)
}

async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
