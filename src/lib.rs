//! posetrack: position and posture tracking from body-worn inertial sensors through learned
//! translation manifolds (Valtazanos, Arvind and Ramamoorthy, IPSN 2013).
//!
//! The crate is layered; each layer uses only the ones above it:
//! - [`core`]: the numeric engine, pure (no I/O): sessions, rotations, virtual sensors, training
//!   (PCA, k-means, per-cluster least squares), the live tracker, the double-integration baseline
//!   and the metrics of `BENCHMARK.md`.
//! - [`formats`]: readers and writers of files: BVH, ASF/AMC, the session CSV and JSON forms.
//! - [`protocols`]: the named benchmark protocols (A, B, L) over a data directory.
//! - [`storage`]: the SQLite database of the service (sqlx, `migrations/`).
//! - [`service`]: the service's application layer: tokens, training jobs, live tracking, uploads,
//!   evaluations.
//! - [`http`]: the HTTP and WebSocket API (axum, utoipa), `posetrack serve`.
//! - [`client`]: a minimal gateway client (replays a session through the gateway socket).
//! - [`cli`]: the `posetrack` command line.

pub mod cli;
pub mod client;
pub mod core;
pub mod field;
pub mod formats;
pub mod http;
pub mod protocols;
pub mod service;
pub mod storage;
