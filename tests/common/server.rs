//! A real server for the service tests: `posetrack::http::Server` on 127.0.0.1 port 0 with a
//! fresh database per test, an HTTP client, and WebSocket helpers (tokio-tungstenite).
//!
//! The backend: a SQLite file under the target directory, or, when `POSETRACK_TEST_PG` holds a
//! PostgreSQL server URL (`postgres://postgres@127.0.0.1:5432`), a fresh database on that server
//! per test (`scripts/test` runs the service suites once each way). A test that is about one
//! backend only says so in its name and opens that backend itself.
#![allow(dead_code)]

use futures_util::{SinkExt, StreamExt};
use posetrack::http::{Server, ServerConfig};
use serde_json::Value;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

pub type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

static COUNTER: AtomicU32 = AtomicU32::new(0);

/// The metrics token every test server is started with.
pub const METRICS_TOKEN: &str = "pt_test_metrics_token";

/// A fresh directory under the target directory for one test's database.
pub fn fresh_dir(name: &str) -> PathBuf {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("service-{name}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The PostgreSQL server the tests run on, if `POSETRACK_TEST_PG` names one.
pub fn test_pg() -> Option<String> {
    std::env::var("POSETRACK_TEST_PG")
        .ok()
        .map(|s| s.trim_end_matches('/').to_string())
        .filter(|s| !s.is_empty())
}

/// A fresh, empty database for one test, as `--db` takes it: a new database on the
/// `POSETRACK_TEST_PG` server (created here; `scripts/test` drops the `pt_t_` databases of
/// earlier runs), else a new SQLite file.
pub async fn fresh_db(name: &str) -> String {
    match test_pg() {
        Some(base) => fresh_pg_db(&base, name).await,
        None => fresh_dir(name).join("posetrack.db").display().to_string(),
    }
}

/// A new database on the PostgreSQL server `base` (`postgres://user@host:port`); its URL.
pub async fn fresh_pg_db(base: &str, name: &str) -> String {
    use sqlx::Connection;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let clean: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .take(30)
        .collect();
    let db = format!("pt_t_{clean}_{}_{n}", std::process::id());
    let mut c = sqlx::PgConnection::connect(&format!("{base}/postgres"))
        .await
        .unwrap_or_else(|e| panic!("PostgreSQL at {base} (scripts/services starts it): {e}"));
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {db}")))
        .execute(&mut c)
        .await
        .unwrap();
    c.close().await.unwrap();
    format!("{base}/{db}")
}

/// Runs one SQL statement on the test's database behind the service's back (as a crash or an
/// operator would leave it).
pub async fn raw_exec(db: &str, sql: &str) {
    use sqlx::Connection;
    let sql = sqlx::AssertSqlSafe(sql.to_string());
    if is_pg(db) {
        let mut c = sqlx::PgConnection::connect(db).await.unwrap();
        sqlx::query(sql).execute(&mut c).await.unwrap();
        c.close().await.unwrap();
    } else {
        let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{db}"))
            .await
            .unwrap();
        sqlx::query(sql).execute(&mut c).await.unwrap();
        c.close().await.unwrap();
    }
}

/// The first column of a query's rows, as text, on the test's PostgreSQL database.
pub async fn raw_strings(db: &str, sql: &str) -> Vec<String> {
    use sqlx::Connection;
    assert!(is_pg(db), "raw_strings is for PostgreSQL");
    let mut c = sqlx::PgConnection::connect(db).await.unwrap();
    let v: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_string()))
        .fetch_all(&mut c)
        .await
        .unwrap();
    c.close().await.unwrap();
    v
}

/// Whether nothing was created in `db`: no SQLite file, or no table in the PostgreSQL database.
pub async fn db_is_empty(db: &str) -> bool {
    use sqlx::Connection;
    if !is_pg(db) {
        return !std::path::Path::new(db).exists();
    }
    let mut c = sqlx::PgConnection::connect(db).await.unwrap();
    let n: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM information_schema.tables WHERE table_schema = 'public'",
    )
    .fetch_one(&mut c)
    .await
    .unwrap();
    c.close().await.unwrap();
    n == 0
}

/// Whether `db` (as [`fresh_db`] gave it) is a PostgreSQL database.
pub fn is_pg(db: &str) -> bool {
    db.starts_with("postgres://") || db.starts_with("postgresql://")
}

pub struct TestServer {
    pub server: Option<Server>,
    pub base: String,
    pub ws_base: String,
    pub admin: String,
    pub http: reqwest::Client,
    /// The database as `--db` takes it.
    pub db: String,
}

impl TestServer {
    /// Starts a server on a fresh database.
    pub async fn start(name: &str) -> TestServer {
        let db = fresh_db(name).await;
        let mut s = TestServer::start_on(db).await;
        assert!(
            !s.admin.is_empty(),
            "a fresh database prints an admin token"
        );
        s.admin = s.admin.clone();
        s
    }

    /// Starts a server on an existing (or new) database file; `admin` is empty unless the
    /// database was new.
    pub async fn start_on(db: impl Into<String>) -> TestServer {
        TestServer::start_with(db, posetrack::service::DEFAULT_SHED_AFTER_MS).await
    }

    /// [`TestServer::start_on`] with a shed limit (`--shed-after-ms`).
    pub async fn start_with(db: impl Into<String>, shed_after_ms: u64) -> TestServer {
        TestServer::start_configured(db, |c| c.shed_after_ms = shed_after_ms).await
    }

    /// [`TestServer::start_on`] with the configuration changed by `f`.
    pub async fn start_configured(
        db: impl Into<String>,
        f: impl FnOnce(&mut ServerConfig),
    ) -> TestServer {
        let db: String = db.into();
        let mut cfg = ServerConfig {
            db: db.clone(),
            bind: "127.0.0.1:0".into(),
            static_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("static"),
            metrics_token: Some(METRICS_TOKEN.into()),
            shed_after_ms: posetrack::service::DEFAULT_SHED_AFTER_MS,
            retention_days: None,
            nats: None,
            safety: Default::default(),
        };
        f(&mut cfg);
        let server = Server::start(cfg).await.expect("server starts");
        // The tests keep the token, as an operator who read it would.
        server.admin_token_shown().await.unwrap();
        let addr = server.addr;
        TestServer {
            admin: server.admin_token.clone().unwrap_or_default(),
            server: Some(server),
            base: format!("http://{addr}"),
            ws_base: format!("ws://{addr}"),
            http: reqwest::Client::new(),
            db,
        }
    }

    pub async fn stop(&mut self) {
        if let Some(s) = self.server.take() {
            s.shutdown().await;
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// A request with a bearer token.
    pub fn req(&self, method: reqwest::Method, path: &str, token: &str) -> reqwest::RequestBuilder {
        self.http.request(method, self.url(path)).bearer_auth(token)
    }

    /// Sends and returns (status, JSON body).
    pub async fn call(&self, rb: reqwest::RequestBuilder) -> (u16, Value) {
        let r = rb.send().await.expect("request sent");
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        let v = if text.is_empty() {
            Value::Null
        } else {
            serde_json::from_str(&text).unwrap_or(Value::String(text))
        };
        (status, v)
    }

    pub async fn get(&self, path: &str, token: &str) -> (u16, Value) {
        self.call(self.req(reqwest::Method::GET, path, token)).await
    }

    pub async fn post(&self, path: &str, token: &str, body: &Value) -> (u16, Value) {
        self.call(self.req(reqwest::Method::POST, path, token).json(body))
            .await
    }

    /// A new token of a role (bound to `subjects` for gateways).
    pub async fn token(&self, role: &str, subjects: &[i64]) -> String {
        let (st, v) = self
            .post(
                "/api/v1/tokens",
                &self.admin,
                &serde_json::json!({"role": role, "subjects": subjects}),
            )
            .await;
        assert_eq!(st, 201, "{v}");
        v["token"].as_str().unwrap().to_string()
    }

    /// Opens a WebSocket with the token in the Authorization header.
    pub async fn ws(&self, path: &str, token: &str) -> Ws {
        let mut req = format!("{}{path}", self.ws_base)
            .into_client_request()
            .unwrap();
        req.headers_mut()
            .insert("Authorization", format!("Bearer {token}").parse().unwrap());
        let (ws, _) = tokio_tungstenite::connect_async(req)
            .await
            .expect("ws connects");
        ws
    }

    /// Opens a WebSocket whose TCP receive buffer is small (4 KiB), as a slow client on a poor
    /// link: the server's sends block soon after the client stops reading.
    pub async fn ws_small_buffer(&self, path: &str, token: &str) -> Ws {
        let mut req = format!("{}{path}", self.ws_base)
            .into_client_request()
            .unwrap();
        req.headers_mut()
            .insert("Authorization", format!("Bearer {token}").parse().unwrap());
        let addr = self.server.as_ref().unwrap().addr;
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.set_recv_buffer_size(4096).unwrap();
        let tcp = sock.connect(addr).await.unwrap();
        let (ws, _) =
            tokio_tungstenite::client_async(req, tokio_tungstenite::MaybeTlsStream::Plain(tcp))
                .await
                .expect("ws connects");
        ws
    }

    /// Opens a WebSocket with the token as a query parameter (as a browser does).
    pub async fn ws_query(&self, path: &str, token: &str) -> Ws {
        let sep = if path.contains('?') { '&' } else { '?' };
        let url = format!("{}{path}{sep}token={token}", self.ws_base);
        let (ws, _) = tokio_tungstenite::connect_async(url)
            .await
            .expect("ws connects");
        ws
    }
}

/// Sends a message that must be valid for `gateway_to_service` or `operator_to_service`
/// (tests sending malformed messages on purpose use [`send`]).
pub async fn send_valid(ws: &mut Ws, v: &Value) {
    let g = super::schema::check_message("gateway_to_service", v);
    let o = super::schema::check_message("operator_to_service", v);
    assert!(g.is_ok() || o.is_ok(), "{g:?} {o:?}");
    send(ws, v).await;
}

pub async fn send(ws: &mut Ws, v: &Value) {
    ws.send(Message::Text(v.to_string().into())).await.unwrap();
}

/// The next JSON text message (panics after 60 s or on close).
pub async fn recv(ws: &mut Ws) -> Value {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next())
            .await
            .expect("a message within 60 s")
            .expect("socket open")
            .expect("no socket error");
        match m {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                // Every message the service sends is one the committed schema describes.
                super::schema::assert_from_service(&v);
                return v;
            }
            Message::Close(c) => panic!("socket closed: {c:?}"),
            _ => continue,
        }
    }
}

/// Waits for the close frame and returns its code and reason.
pub async fn close_code(ws: &mut Ws) -> (u16, String) {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .expect("a close within 30 s");
        match m {
            Some(Ok(Message::Close(Some(f)))) => return (u16::from(f.code), f.reason.to_string()),
            Some(Ok(Message::Close(None))) | None => return (1005, String::new()),
            Some(Ok(_)) => continue,
            Some(Err(e)) => panic!("socket error before close: {e}"),
        }
    }
}

/// Uploads BVH files in one multipart request with `mems` virtual sensors, seed 0; returns the
/// session ids.
pub async fn upload_bvh(
    s: &TestServer,
    token: &str,
    subject: i64,
    files: &[std::path::PathBuf],
) -> Vec<i64> {
    let mut form = reqwest::multipart::Form::new()
        .text("noise", "mems")
        .text("seed", "0");
    for f in files {
        let bytes = std::fs::read(f).unwrap();
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        form = form.part(
            "file",
            reqwest::multipart::Part::bytes(bytes).file_name(name),
        );
    }
    let (st, v) = s
        .call(
            s.req(
                reqwest::Method::POST,
                &format!("/api/v1/subjects/{subject}/sessions"),
                token,
            )
            .multipart(form),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let sessions = v["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), files.len());
    sessions.iter().map(|x| x["id"].as_i64().unwrap()).collect()
}

/// Polls a training job until it ends; checks that progress stays in [0, 1] and never goes back.
pub async fn wait_for_job(s: &TestServer, token: &str, job: i64) -> Value {
    let mut last_progress = 0.0;
    for _ in 0..1200 {
        let (st, j) = s.get(&format!("/api/v1/jobs/{job}"), token).await;
        assert_eq!(st, 200, "{j}");
        let p = j["progress"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&p), "progress {p}");
        assert!(
            p + 1e-12 >= last_progress,
            "progress went back: {last_progress} -> {p}"
        );
        last_progress = p;
        match j["status"].as_str().unwrap() {
            "done" | "failed" => return j,
            "queued" | "running" => {}
            other => panic!("unknown status {other}"),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("job {job} did not finish in 2 minutes");
}

/// Starts a training job (`body`: session ids and parameters), checks the 202 and waits for the
/// job to end; returns the finished job.
pub async fn train(s: &TestServer, token: &str, subject: i64, body: &Value) -> Value {
    let (st, job) = s
        .post(&format!("/api/v1/subjects/{subject}/models"), token, body)
        .await;
    assert_eq!(st, 202, "{job}");
    wait_for_job(s, token, job["id"].as_i64().unwrap()).await
}

/// A subject named `name` with a model trained on two S16 walks (16_11 and 16_13, mems, seed
/// 0): the subject id, a gateway token for it and the model.
pub async fn trained_s16(
    s: &TestServer,
    name: &str,
) -> (i64, String, posetrack::core::model::TranslationModel) {
    let (_, subj) = s
        .post(
            "/api/v1/subjects",
            &s.admin,
            &serde_json::json!({"name": name}),
        )
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let files: Vec<_> = ["16_11", "16_13"]
        .iter()
        .map(|n| super::data_file(&format!("cmu/subject16_snu_retargeted_30fps/{n}.bvh")))
        .collect();
    let ids = upload_bvh(s, &s.admin, sid, &files).await;
    let job = train(s, &s.admin, sid, &serde_json::json!({"session_ids": ids})).await;
    assert_eq!(job["status"], serde_json::json!("done"), "{job}");
    let v = job["model_version"].as_i64().unwrap();
    let r = s
        .req(
            reqwest::Method::GET,
            &format!("/api/v1/subjects/{sid}/models/{v}/download"),
            &s.admin,
        )
        .send()
        .await
        .unwrap();
    let model =
        posetrack::core::model::TranslationModel::from_json(&r.text().await.unwrap()).unwrap();
    let gw = s.token("gateway", &[sid]).await;
    (sid, gw, model)
}
