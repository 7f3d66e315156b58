//! Training and track jobs: a queue worked by one task, each job run off the async runtime
//! (`spawn_blocking`), its progress kept in memory and its state in the database. Jobs left queued
//! or running by a previous process are queued again at start-up. A track job (its request says
//! `"kind": "track"`, see [`super::tracking`]) tracks a stored session; every other job trains.

use super::error::{ServiceError, ServiceResult};
use super::idempotency::IdemRequest;
use super::{AppState, analysis, limits};
use crate::core::model::{Stage, TrainParams};
use crate::storage::{JobRow, JobStatus};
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
    /// The metrics' queue length gauge.
    queued: prometheus_client::metrics::gauge::Gauge,
    /// Live progress of the running job: (fraction, stage).
    progress: Mutex<HashMap<i64, (f64, String)>>,
}

impl Jobs {
    pub fn new(
        queued: prometheus_client::metrics::gauge::Gauge,
    ) -> (Jobs, mpsc::UnboundedReceiver<i64>) {
        let (tx, rx) = mpsc::unbounded_channel();
        (
            Jobs {
                tx,
                queued,
                progress: Mutex::new(HashMap::new()),
            },
            rx,
        )
    }

    /// Queues a job id.
    pub fn enqueue(&self, id: i64) {
        let _ = self.tx.send(id);
        self.queued.inc();
    }

    /// In-memory progress of a running job.
    pub fn progress(&self, id: i64) -> Option<(f64, String)> {
        self.progress
            .lock()
            .expect("progress lock")
            .get(&id)
            .cloned()
    }

    /// Records the running job's progress (a fraction 0 to 1 and the stage's name).
    pub(crate) fn set_progress(&self, id: i64, fraction: f64, stage: &str) {
        self.progress
            .lock()
            .expect("progress lock")
            .insert(id, (fraction, stage.to_string()));
    }

    fn clear(&self, id: i64) {
        self.progress.lock().expect("progress lock").remove(&id);
    }
}

/// Queues a training job on sessions of a subject (each listed once, each the subject's own).
pub async fn submit(
    state: &AppState,
    subject_id: i64,
    request: TrainJobRequest,
    idem: Option<&IdemRequest>,
) -> ServiceResult<JobRow> {
    state.store.subject(subject_id).await?;
    check_session_ids(state, subject_id, &request.session_ids).await?;
    let body = serde_json::to_value(&request).map_err(|e| ServiceError::internal(e.to_string()))?;
    let row = state
        .store
        .create_job(subject_id, &body, idem.map(|r| &r.claim))
        .await?;
    state.jobs.enqueue(row.id);
    Ok(row)
}

/// Session ids of a training or evaluation request: 1 to [`limits::MAX_SESSION_IDS`], no
/// repeats, each a session of the subject.
pub async fn check_session_ids(
    state: &AppState,
    subject_id: i64,
    ids: &[i64],
) -> ServiceResult<()> {
    if ids.is_empty() {
        return Err(ServiceError::invalid(
            "session_ids",
            "at least one session is needed",
        ));
    }
    if ids.len() > limits::MAX_SESSION_IDS {
        return Err(ServiceError::invalid(
            "session_ids",
            format!("at most {} sessions", limits::MAX_SESSION_IDS),
        ));
    }
    let mut seen = std::collections::HashSet::new();
    for (i, sid) in ids.iter().enumerate() {
        if !seen.insert(*sid) {
            return Err(ServiceError::invalid(
                format!("session_ids[{i}]"),
                format!("session {sid} is listed twice"),
            ));
        }
        state
            .store
            .session(subject_id, *sid)
            .await
            .map_err(|e| ServiceError::from(e).in_field(format!("session_ids[{i}]")))?;
    }
    Ok(())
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
        state.metrics.jobs_queued.dec();
    }
    tracing::debug!("job worker stopped");
}

/// Records a job's state, retrying a failing database for a while: a job must not stay
/// "running" because one write failed (and if every retry fails, the next start queues it again).
async fn record(
    state: &AppState,
    id: i64,
    status: JobStatus,
    stage: &str,
    error: Option<&str>,
    version: Option<i64>,
) {
    let progress = if status.is_final() { 1.0 } else { 0.0 };
    let mut wait = std::time::Duration::from_millis(100);
    for attempt in 1..=6 {
        match state
            .store
            .update_job(id, status, progress, Some(stage), error, version)
            .await
        {
            Ok(()) => return,
            Err(e) => {
                tracing::error!(job = id, attempt, error = %e, "recording the job's state failed");
                tokio::time::sleep(wait).await;
                wait *= 2;
            }
        }
    }
}

async fn run_one(state: &Arc<AppState>, id: i64) {
    let job = match state.store.job(id).await {
        Ok(j) => j,
        Err(e) => {
            tracing::error!(job = id, error = %e, "job vanished");
            return;
        }
    };
    if job.status.is_final() {
        return;
    }
    let track = super::tracking::is_track_request(&job.request);
    let what = if track { "tracking" } else { "training" };
    tracing::info!(job = id, subject = job.subject_id, "{what} started");
    let started = std::time::Instant::now();
    record(state, id, JobStatus::Running, "loading", None, None).await;
    state.jobs.set_progress(id, 0.0, "loading");
    let result = if track {
        super::tracking::run_job(state, id, job.subject_id, &job.request).await
    } else {
        train_job(state, id, job.subject_id, &job.request).await
    };
    state.jobs.clear(id);
    let (status, label) = match &result {
        Ok(_) => (JobStatus::Done, "done"),
        Err(_) => (JobStatus::Failed, "failed"),
    };
    state
        .metrics
        .jobs
        .get_or_create(&super::metrics::JobLabels {
            status: label.into(),
        })
        .inc();
    state
        .metrics
        .job_duration
        .get_or_create(&super::metrics::JobLabels {
            status: label.into(),
        })
        .observe(started.elapsed().as_secs_f64());
    match result {
        Ok(version) => {
            tracing::info!(job = id, version, "{what} done");
            record(state, id, status, "done", None, Some(version)).await;
        }
        Err(e) => {
            let msg = match &e {
                ServiceError::Internal(_) | ServiceError::Store(_) => {
                    tracing::error!(job = id, error = %e, "{what} failed");
                    "internal error; the cause is in the service log".to_string()
                }
                other => other.to_string(),
            };
            tracing::warn!(job = id, error = %e, "{what} failed");
            record(state, id, status, "failed", Some(&msg), None).await;
        }
    }
}

async fn train_job(
    state: &Arc<AppState>,
    id: i64,
    subject_id: i64,
    request: &serde_json::Value,
) -> ServiceResult<i64> {
    let req: TrainJobRequest = serde_json::from_value(request.clone())
        .map_err(|e| ServiceError::internal(format!("stored job request: {e}")))?;
    let sessions = analysis::load_sessions(&state.store, subject_id, &req.session_ids).await?;
    let digest = analysis::sessions_digest(&state.store, subject_id, &req.session_ids).await?;
    let st = state.clone();
    let params = req.params.clone();
    let model = tokio::task::spawn_blocking(move || {
        let refs: Vec<&_> = sessions.iter().collect();
        crate::core::model::train_with_progress(&refs, &params, &mut |stage, f| {
            st.jobs.set_progress(id, f, stage_name(stage));
        })
    })
    .await
    .map_err(|e| ServiceError::internal(format!("training task: {e}")))?
    .map_err(|e| ServiceError::invalid("session_ids", format!("training: {e}")))?;
    // Never store a model that could not be tracked with (e.g. a non-finite number).
    model.validate().map_err(|e| {
        ServiceError::invalid(
            "session_ids",
            format!("training produced an unusable model: {e}"),
        )
    })?;
    let json = |v: serde_json::Result<serde_json::Value>| {
        v.map_err(|e| ServiceError::internal(e.to_string()))
    };
    let row = state
        .store
        .insert_model(
            subject_id,
            &json(serde_json::to_value(&model.params))?,
            &json(serde_json::to_value(&model.summary))?,
            &digest,
            &model.to_json(),
            &req.session_ids,
            Some(id),
        )
        .await?;
    Ok(row.version)
}

async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
