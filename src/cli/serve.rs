//! `posetrack serve`, `posetrack token create` and `posetrack openapi`.

use crate::http::{ServerConfig, default_static_dir};
use crate::storage::{Role, Store};
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// Options of `posetrack serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The database: a SQLite file (created if missing) or `sqlite:PATH`, or a PostgreSQL URL
    /// `postgres://user@host/dbname` (the database must exist; the schema is created).
    #[arg(long, env = "POSETRACK_DB", default_value = "posetrack.db")]
    pub db: String,
    /// Address to listen on.
    #[arg(long, env = "POSETRACK_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Directory of the web pages served at `/` (default `./static`, else the source tree's).
    #[arg(long, env = "POSETRACK_STATIC")]
    pub static_dir: Option<PathBuf>,
    /// A bearer secret that may read `/metrics` besides admin tokens (for a Prometheus scraper).
    #[arg(long, env = "POSETRACK_METRICS_TOKEN", hide_env_values = true)]
    pub metrics_token: Option<String>,
    /// Shed (refuse with a `shed` message) gateway samples that reach the service more than this
    /// many milliseconds later than the stream's samples usually do: the service is behind.
    #[arg(long, env = "POSETRACK_SHED_AFTER_MS", default_value_t = crate::service::DEFAULT_SHED_AFTER_MS)]
    pub shed_after_ms: u64,
    /// Delete stored positions older than this many days (PostgreSQL: whole daily partitions;
    /// both backends: streams not written for that long). Default: keep everything.
    #[arg(long, env = "POSETRACK_RETENTION_DAYS", value_parser = clap::value_parser!(u32).range(1..))]
    pub retention_days: Option<u32>,
    /// The NATS server shared by replicas of one deployment (`nats://127.0.0.1:4222`): live
    /// positions fan out through it, so an operator on any replica sees every subject. Use with
    /// a shared PostgreSQL `--db`.
    #[arg(long, env = "POSETRACK_NATS")]
    pub nats: Option<String>,
    #[command(flatten)]
    pub alerts: AlertArgs,
}

/// The alert thresholds (seconds), as NFPA 1982 PASS devices have them by default.
#[derive(Debug, Clone, Args)]
pub struct AlertArgs {
    /// Motionless pre-alert after this many seconds without motion.
    #[arg(long, env = "POSETRACK_ALERT_MOTIONLESS_PRE_S", default_value_t = 30.0)]
    pub alert_motionless_pre_s: f64,
    /// Motionless alarm after this many seconds without motion.
    #[arg(
        long,
        env = "POSETRACK_ALERT_MOTIONLESS_ALARM_S",
        default_value_t = 40.0
    )]
    pub alert_motionless_alarm_s: f64,
    /// A fall: lying within this many seconds of being upright.
    #[arg(long, env = "POSETRACK_ALERT_FALL_WINDOW_S", default_value_t = 2.0)]
    pub alert_fall_window_s: f64,
    /// Lying alert after this many seconds lying.
    #[arg(long, env = "POSETRACK_ALERT_LYING_S", default_value_t = 60.0)]
    pub alert_lying_s: f64,
    /// Novel-motion alert after this many seconds of novel estimates only.
    #[arg(long, env = "POSETRACK_ALERT_NOVEL_S", default_value_t = 10.0)]
    pub alert_novel_s: f64,
    /// Stream-lost alert after this many seconds without samples on an open stream.
    #[arg(long, env = "POSETRACK_STREAM_LOST_S", default_value_t = crate::service::safety::DEFAULT_STREAM_LOST_S)]
    pub stream_lost_s: f64,
}

impl AlertArgs {
    pub fn config(&self) -> crate::service::safety::SafetyConfig {
        let d = crate::core::alerts::AlertConfig::default();
        crate::service::safety::SafetyConfig {
            alerts: crate::core::alerts::AlertConfig {
                motionless_pre_s: self.alert_motionless_pre_s,
                motionless_alarm_s: self.alert_motionless_alarm_s,
                fall_window_s: self.alert_fall_window_s,
                lying_s: self.alert_lying_s,
                novel_s: self.alert_novel_s,
                ..d
            },
            stream_lost_s: self.stream_lost_s,
        }
    }
}

/// `posetrack token ...`.
#[derive(Debug, Subcommand)]
pub enum TokenCommand {
    /// Create a token and print it (only its hash is stored).
    Create(TokenCreateArgs),
}

/// Options of `posetrack token create`.
#[derive(Debug, Args)]
pub struct TokenCreateArgs {
    /// admin, analyst, operator or gateway.
    #[arg(long)]
    pub role: Role,
    /// For gateway tokens: a subject it may stream for (repeatable).
    #[arg(long = "subject")]
    pub subjects: Vec<i64>,
    /// A label to remember it by.
    #[arg(long)]
    pub label: Option<String>,
    /// The database (as `serve --db`).
    #[arg(long, env = "POSETRACK_DB", default_value = "posetrack.db")]
    pub db: String,
}

fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
}

pub(super) fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("POSETRACK_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=info,sqlx=warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Runs `posetrack serve`.
pub fn serve(a: ServeArgs) -> Result<(), Box<dyn std::error::Error>> {
    init_tracing();
    let cfg = ServerConfig {
        db: a.db,
        bind: a.bind,
        static_dir: a.static_dir.unwrap_or_else(default_static_dir),
        metrics_token: a.metrics_token,
        shed_after_ms: a.shed_after_ms,
        retention_days: a.retention_days,
        nats: a.nats,
        safety: a.alerts.config(),
    };
    runtime()?.block_on(crate::http::serve(cfg))?;
    Ok(())
}

/// Runs `posetrack token ...`.
pub fn token(c: TokenCommand) -> Result<(), Box<dyn std::error::Error>> {
    match c {
        TokenCommand::Create(a) => {
            if a.role != Role::Gateway && !a.subjects.is_empty() {
                return Err("--subject is only for gateway tokens".into());
            }
            let token = runtime()?.block_on(async {
                let store = Store::open(&a.db).await.map_err(|e| e.to_string())?;
                let t = crate::service::create_token(
                    &store,
                    a.role,
                    &a.subjects,
                    a.label.as_deref(),
                    None,
                )
                .await
                .map_err(|e| e.to_string());
                store.close().await;
                t
            })?;
            println!("{token}");
            Ok(())
        }
    }
}

/// Runs `posetrack openapi`: the OpenAPI document on stdout.
pub fn openapi() -> Result<(), Box<dyn std::error::Error>> {
    print!("{}", crate::http::openapi_json());
    Ok(())
}
