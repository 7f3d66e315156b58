//! Training and track jobs: the queue is the `jobs` table, worked by one task per process, each
//! job run off the async runtime (`spawn_blocking`), its progress kept in memory and its state in
//! the database. A process claims a job with a lease ([`LEASE_MS`], renewed every
//! [`RENEW_EVERY`] while it runs, [`crate::storage::Store::claim_job`]), so among replicas
//! sharing one PostgreSQL a job runs on exactly one, and a job whose replica died is claimed again
//! once its lease runs out. A single process on SQLite queues its unfinished jobs again at
//! start-up (they can only be its own). A track job (its request says `"kind": "track"`, see
//! [`super::tracking`]) tracks a stored session; every other job trains.

use super::error::{ServiceError, ServiceResult};
use super::idempotency::IdemRequest;
use super::{AppState, analysis, limits};
use crate::core::model::{Method, Stage, TrainParams};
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

/// How long a claimed job is its replica's without a renewal. A dead replica's job waits this
/// long (plus up to [`POLL_EVERY`]) before another takes it; a live one renews three times
/// within it, so a renewal delayed by a busy database does not lose the job.
pub const LEASE_MS: i64 = 15_000;
/// How often a running job's lease is renewed.
pub const RENEW_EVERY: std::time::Duration = std::time::Duration::from_secs(5);
/// How often an idle worker looks for jobs submitted to other replicas, or left by a dead one
/// (a job submitted here wakes it at once).
pub const POLL_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// The queue's local side: wakes this process's worker, and holds its running job's progress.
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

    /// Wakes the worker for a job just stored as queued (any replica's worker may claim it).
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

/// Why a training request cannot be queued.
#[derive(Debug, thiserror::Error)]
pub enum TrainingError {
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// A `contact` or `hybrid` model needs the lower-body devices and segment lengths, and a
    /// training session lacks some (the request is well formed but cannot be done with these
    /// sessions).
    #[error(
        "method {method} needs a device on each of the lower-body segments ({}) in every \
         training session, and segment lengths (the first session's or the subject's, or fitted \
         from optical positions in every session); session {session_id} {}",
        crate::core::features::KINEMATIC_SEGMENTS.map(|(role, _)| role).join(", "),
        lacks(missing_segments, *missing_segment_lengths)
    )]
    MethodInputs {
        method: Method,
        /// The session's place in `session_ids`.
        index: usize,
        session_id: i64,
        /// The lower-body segments with no device in the session.
        missing_segments: Vec<String>,
        /// No segment lengths are given (first session, subject) and this session has no
        /// optical positions to fit them from.
        missing_segment_lengths: bool,
    },
}

fn lacks(segments: &[String], lengths: bool) -> String {
    let devices = (!segments.is_empty()).then(|| {
        format!(
            "has no device on {} {}",
            if segments.len() == 1 {
                "segment"
            } else {
                "segments"
            },
            segments.join(", ")
        )
    });
    let lengths = lengths.then(|| {
        "has no optical positions to fit segment lengths from, and none are given (set the \
         subject's segment_lengths)"
            .to_string()
    });
    [devices, lengths]
        .into_iter()
        .flatten()
        .collect::<Vec<_>>()
        .join(" and ")
}

/// What a `contact` or `hybrid` model needs of a stored session: its devices' segments and
/// whether it has segment lengths (the frames are skipped, not kept).
#[derive(serde::Deserialize)]
struct SessionHead {
    devices: Vec<crate::core::session::Device>,
    #[serde(default)]
    segment_lengths: Option<serde::de::IgnoredAny>,
}

/// Checks, before a training job is queued, that its sessions have what the method needs, as
/// the engine's training will ask (`core::hybrid`): for `contact` and `hybrid`, a device on each
/// lower-body segment (by the names the kinematic encoding accepts) in every session, and
/// segment lengths: the first session's (else the subject's, which training fills in), or, when
/// none are given, optical positions in every session to fit them from. Nothing to check for
/// `manifold`. The session ids are checked first (as [`submit`] checks them: how many, repeats,
/// each the subject's), so no more bodies are read than a request may name. What the engine
/// still refuses (a length fit that fails) is the job's `error`.
pub async fn check_method_inputs(
    state: &AppState,
    subject_id: i64,
    request: &TrainJobRequest,
) -> Result<(), TrainingError> {
    let method = request.params.method;
    if method.is_manifold() {
        return Ok(());
    }
    check_session_ids(state, subject_id, &request.session_ids).await?;
    let subject = state
        .store
        .subject(subject_id)
        .await
        .map_err(ServiceError::from)?;
    let subject_lengths = subject
        .segment_lengths
        .as_ref()
        .is_some_and(|v| !v.is_null());
    let mut lengths_given = subject_lengths;
    for (index, &session_id) in request.session_ids.iter().enumerate() {
        let field = || format!("session_ids[{index}]");
        let row = state
            .store
            .session(subject_id, session_id)
            .await
            .map_err(|e| ServiceError::from(e).in_field(field()))?;
        let body = state
            .store
            .session_body(subject_id, session_id)
            .await
            .map_err(|e| ServiceError::from(e).in_field(field()))?;
        let head: SessionHead = serde_json::from_str(&body)
            .map_err(|e| ServiceError::internal(format!("stored session {session_id}: {e}")))?;
        if index == 0 {
            lengths_given |= head.segment_lengths.is_some();
        }
        let missing_segments: Vec<String> = crate::core::features::KINEMATIC_SEGMENTS
            .iter()
            .filter(|(_, names)| {
                !head
                    .devices
                    .iter()
                    .any(|d| names.contains(&d.segment.as_str()))
            })
            .map(|(role, _)| role.to_string())
            .collect();
        let missing_segment_lengths = !lengths_given && !row.has_ground_truth;
        if !missing_segments.is_empty() || missing_segment_lengths {
            return Err(TrainingError::MethodInputs {
                method,
                index,
                session_id,
                missing_segments,
                missing_segment_lengths,
            });
        }
    }
    Ok(())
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
        // Every job claimable now, one after another.
        loop {
            if *shutdown.borrow() {
                tracing::debug!("job worker stopped");
                return;
            }
            let claim = state
                .store
                .claim_job(&state.replica_id, crate::storage::now_ms(), LEASE_MS)
                .await;
            match claim {
                Ok(Some(job)) => run_one(&state, job).await,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "claiming a job failed; trying again later");
                    break;
                }
            }
        }
        if let Ok(n) = state.store.queued_jobs().await {
            state.jobs.queued.set(n);
        }
        tokio::select! {
            biased;
            _ = stopped(&mut shutdown) => break,
            id = rx.recv() => if id.is_none() { break },
            _ = tokio::time::sleep(POLL_EVERY) => {}
        }
    }
    tracing::debug!("job worker stopped");
}

/// Records a job's state (while this process holds its lease), retrying a failing database for a
/// while: a job must not stay "running" because one write failed (and if every retry fails, its
/// lease runs out and it runs again).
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
            .record_job(
                id,
                &state.replica_id,
                status,
                progress,
                Some(stage),
                error,
                version,
            )
            .await
        {
            Ok(true) => return,
            Ok(false) => {
                tracing::warn!(
                    job = id,
                    "the job's lease was lost; another replica runs it"
                );
                return;
            }
            Err(e) => {
                tracing::error!(job = id, attempt, error = %e, "recording the job's state failed");
                tokio::time::sleep(wait).await;
                wait *= 2;
            }
        }
    }
}

/// Renews a running job's lease every [`RENEW_EVERY`] until dropped.
fn keep_lease(state: &Arc<AppState>, id: i64) -> tokio::task::JoinHandle<()> {
    let st = state.clone();
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(RENEW_EVERY).await;
            let until = crate::storage::now_ms() + LEASE_MS;
            match st.store.renew_job_lease(id, &st.replica_id, until).await {
                Ok(true) => {}
                Ok(false) => {
                    tracing::warn!(job = id, "the job's lease was lost");
                    return;
                }
                Err(e) => tracing::warn!(job = id, error = %e, "renewing the job's lease failed"),
            }
        }
    })
}

async fn run_one(state: &Arc<AppState>, job: JobRow) {
    let id = job.id;
    let lease = keep_lease(state, id);
    run_claimed(state, job).await;
    lease.abort();
}

async fn run_claimed(state: &Arc<AppState>, job: JobRow) {
    let id = job.id;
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
