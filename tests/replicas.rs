//! Three replicas of `posetrack serve` as processes on loopback ports, sharing one PostgreSQL
//! database and one NATS server (the topology of `deploy/compose.yaml`, without Docker): gateways
//! spread over the replicas, operators on every replica, a training job running; then kill -9 of
//! the replica that runs the job. The gateways of the dead replica resume on a survivor from the
//! durable state, every acknowledged estimate is stored exactly once, the surviving operators
//! see every subject before and after the handover, and the job finishes on a survivor.
//!
//! Needs PostgreSQL (`POSETRACK_TEST_PG` or `POSETRACK_PG_URL`, default
//! `postgres://postgres@127.0.0.1:5432`) and NATS
//! (`POSETRACK_TEST_NATS`, default `nats://127.0.0.1:4222`); `scripts/test` starts both where
//! they are not running. Without them the test fails, naming what is missing.
// Replica i, gateway i, subject i and operator i go together: one index over parallel arrays.
#![allow(clippy::needless_range_loop)]

mod common;

use common::data_file;
use common::process::{Child, sample_json, spawn_server, ws_to};
use common::server::{Ws, recv, send};
use futures_util::StreamExt;
use posetrack::core::sensors::NoisePreset;
use posetrack::protocols::{LoadOptions, load_session};
use serde_json::{Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

const S16: &str = "cmu/subject16_snu_retargeted_30fps";

fn pg_base() -> String {
    common::server::test_pg()
        .or_else(|| std::env::var("POSETRACK_PG_URL").ok())
        .unwrap_or_else(|| "postgres://postgres@127.0.0.1:5432".into())
}

fn nats_url() -> String {
    std::env::var("POSETRACK_TEST_NATS").unwrap_or_else(|_| "nats://127.0.0.1:4222".into())
}

struct Api {
    c: reqwest::Client,
    token: String,
}

impl Api {
    async fn call(&self, rb: reqwest::RequestBuilder) -> Value {
        let r = rb.bearer_auth(&self.token).send().await.unwrap();
        let st = r.status();
        let v: Value = r.json().await.unwrap_or(Value::Null);
        assert!(st.is_success(), "{st}: {v}");
        v
    }
    async fn get(&self, addr: &str, path: &str) -> Value {
        self.call(self.c.get(format!("http://{addr}{path}"))).await
    }
    async fn post(&self, addr: &str, path: &str, body: &Value) -> Value {
        self.call(self.c.post(format!("http://{addr}{path}")).json(body))
            .await
    }
    async fn upload(&self, addr: &str, sid: i64, trials: &[&str]) -> Vec<i64> {
        let mut form = reqwest::multipart::Form::new().text("noise", "mems");
        for n in trials {
            let f = data_file(&format!("{S16}/{n}.bvh"));
            form = form.part(
                "file",
                reqwest::multipart::Part::bytes(std::fs::read(&f).unwrap())
                    .file_name(format!("{n}.bvh")),
            );
        }
        let up = self
            .call(
                self.c
                    .post(format!("http://{addr}/api/v1/subjects/{sid}/sessions"))
                    .multipart(form),
            )
            .await;
        up["sessions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["id"].as_i64().unwrap())
            .collect()
    }
    async fn wait_job(&self, addr: &str, id: i64) -> Value {
        for _ in 0..1200 {
            let j = self.get(addr, &format!("/api/v1/jobs/{id}")).await;
            match j["status"].as_str() {
                Some("done") => return j,
                Some("failed") => panic!("job {id} failed: {j}"),
                _ => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
        panic!("job {id} did not finish within 120 s");
    }
}

/// Every estimate message an operator socket receives, in order, until the socket ends.
fn watch(mut ws: Ws) -> tokio::task::JoinHandle<Vec<Value>> {
    tokio::spawn(async move {
        let mut out = Vec::new();
        while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["type"] == json!("estimate") {
                    out.push(v);
                } else {
                    assert_ne!(v["type"], json!("lagged"), "an operator lagged: {v}");
                }
            }
        }
        out
    })
}

/// Sends samples `from..to` and reads their estimates, keeping them by seq.
async fn stream(
    gw: &mut Ws,
    samples: &[Value],
    from: usize,
    to: usize,
    received: &mut BTreeMap<i64, Value>,
) -> i64 {
    let mut durable = -1;
    for s in &samples[from..to] {
        send(gw, s).await;
    }
    for _ in from..to {
        let e = recv(gw).await;
        durable = durable.max(e["durable_seq"].as_i64().unwrap());
        let seq = e["seq"].as_i64().unwrap();
        if let Some(before) = received.get(&seq) {
            for k in ["t", "x", "y", "z", "heading", "cluster", "gap"] {
                assert_eq!(e[k], before[k], "seq {seq} named two estimates ({k})");
            }
        }
        received.insert(seq, e);
    }
    durable
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_replicas_share_the_work_and_a_killed_one_loses_nothing() {
    let db = common::server::fresh_pg_db(&pg_base(), "replicas").await;
    let nats = nats_url();
    let extra = ["--nats", nats.as_str()];
    // One at a time, so that the first prints the admin token and the others find it.
    let mut replicas: Vec<Child> = Vec::new();
    // Their stderr stays open (a closed pipe would fail their writes).
    let mut stderrs = Vec::new();
    for _ in 0..3 {
        let (child, err) = spawn_server(&db, &extra, None).await;
        replicas.push(child);
        stderrs.push(err);
    }
    let api = Api {
        c: reqwest::Client::new(),
        token: replicas[0]
            .token
            .clone()
            .expect("the first replica's admin token"),
    };
    assert!(replicas[1].token.is_none() && replicas[2].token.is_none());
    let addrs: Vec<String> = replicas.iter().map(|r| r.addr.clone()).collect();
    for a in &addrs {
        // A replica serves at once and connects to NATS in the background (`pending` and
        // `degraded` until then): wait for it, as a load balancer's readiness check would.
        let mut h = api.get(a, "/healthz").await;
        for _ in 0..100 {
            if h["nats"] == json!("connected") {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
            h = api.get(a, "/healthz").await;
        }
        assert_eq!(h["database"], json!("postgres"), "{h}");
        assert_eq!(h["nats"], json!("connected"), "{h}");
        assert_eq!(h["status"], json!("ok"), "{h}");
    }
    // Three subjects, created and trained through different replicas (the jobs go to whichever
    // replica claims them).
    let mut subjects = Vec::new();
    let mut jobs = Vec::new();
    for (i, a) in addrs.iter().enumerate() {
        let sid = api
            .post(a, "/api/v1/subjects", &json!({"name": format!("S{i}")}))
            .await["id"]
            .as_i64()
            .unwrap();
        let ids = api.upload(a, sid, &["16_11", "16_13"]).await;
        let job = api
            .post(
                a,
                &format!("/api/v1/subjects/{sid}/models"),
                &json!({"session_ids": ids}),
            )
            .await;
        subjects.push(sid);
        jobs.push(job["id"].as_i64().unwrap());
    }
    for (i, j) in jobs.iter().enumerate() {
        // Any replica answers for any job.
        api.wait_job(&addrs[(i + 1) % 3], *j).await;
    }
    // Operators on every replica, watching every subject.
    let mut watchers = Vec::new();
    for a in &addrs {
        let mut live = ws_to(a, "/api/v1/ws/live", &api.token).await;
        assert_eq!(recv(&mut live).await["type"], json!("snapshot"));
        watchers.push(watch(live));
    }
    // Gateway i streams subject i through replica i.
    let trial = load_session(
        &data_file(&format!("{S16}/16_12.bvh")),
        &LoadOptions::with_noise(NoisePreset::Mems, 0),
    )
    .unwrap();
    let samples: Vec<Value> = trial.frames.iter().map(sample_json).collect();
    let n = samples.len();
    let first = 150.min(n - 60);
    let mut gws = Vec::new();
    let mut streams = Vec::new();
    let mut received: Vec<BTreeMap<i64, Value>> = vec![BTreeMap::new(); 3];
    for (i, a) in addrs.iter().enumerate() {
        let mut gw = ws_to(a, "/api/v1/ws/gateway", &api.token).await;
        send(&mut gw, &json!({"type": "open", "subject_id": subjects[i]})).await;
        let opened = recv(&mut gw).await;
        assert_eq!(opened["type"], json!("opened"), "{opened}");
        streams.push(opened["stream_id"].as_str().unwrap().to_string());
        stream(&mut gw, &samples, 0, first, &mut received[i]).await;
        gws.push(gw);
    }
    // A few more samples everywhere after the writers' 250 ms, so some estimates are durable.
    tokio::time::sleep(Duration::from_millis(400)).await;
    let mut durable_before = [-1; 3];
    for i in 0..3 {
        durable_before[i] = stream(&mut gws[i], &samples, first, first + 5, &mut received[i]).await;
    }
    // A training job with more sessions and many k-means restarts, so that it is still running
    // at the kill (seconds, where the default parameters take tens of milliseconds).
    let big = api
        .upload(
            &addrs[0],
            subjects[0],
            &[
                "16_15", "16_16", "16_17", "16_18", "16_19", "16_20", "16_21", "16_22", "16_23",
                "16_24", "16_25", "16_26", "16_27", "16_28", "16_29", "16_30", "16_31", "16_32",
                "16_33", "16_34", "16_35", "16_36", "16_37", "16_38", "16_39", "16_40",
            ],
        )
        .await;
    let job = api
        .post(
            &addrs[0],
            &format!("/api/v1/subjects/{}/models", subjects[0]),
            &json!({"session_ids": big, "kmeans_restarts": 50, "kmeans_max_iter": 10000}),
        )
        .await["id"]
        .as_i64()
        .unwrap();
    // The replica that claimed it (its id is host-pid-random).
    let mut owner = None;
    for _ in 0..500 {
        let o = common::server::raw_strings(
            &db,
            &format!("SELECT COALESCE(lease_owner, '') FROM jobs WHERE id = {job}"),
        )
        .await;
        if !o[0].is_empty() {
            owner = Some(o[0].clone());
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let owner = owner.expect("the job is claimed within 5 s");
    let k = replicas
        .iter()
        .position(|r| owner.contains(&format!("-{}-", r.child.id().unwrap())))
        .expect("the owner is one of the replicas");
    // kill -9 the replica running the job (and streaming gateway k), at once.
    replicas[k].child.start_kill().unwrap();
    replicas[k].child.wait().await.unwrap();
    let status =
        common::server::raw_strings(&db, &format!("SELECT status FROM jobs WHERE id = {job}"))
            .await;
    assert_eq!(status, ["running"], "the job ran at the kill");
    let dead_watcher = watchers.remove(k);
    dead_watcher.abort();
    let survivors: Vec<usize> = (0..3).filter(|&i| i != k).collect();
    // Gateway k resumes on the next survivor from the durable state and replays the rest.
    let to = survivors[0];
    let mut gw = ws_to(&addrs[to], "/api/v1/ws/gateway", &api.token).await;
    send(&mut gw, &json!({"type": "resume", "stream_id": streams[k]})).await;
    let r = recv(&mut gw).await;
    assert_eq!(r["type"], json!("opened"), "{r}");
    let next = r["next_seq"].as_i64().unwrap();
    assert_eq!(next, r["durable_seq"].as_i64().unwrap() + 1, "{r}");
    assert!(
        next > durable_before[k],
        "the durable estimates survived: {r}"
    );
    gws[k] = gw;
    // Everyone streams to the end.
    for i in 0..3 {
        let from = if i == k { next as usize } else { first + 5 };
        stream(&mut gws[i], &samples, from, n, &mut received[i]).await;
        send(&mut gws[i], &json!({"type": "close"})).await;
        assert_eq!(recv(&mut gws[i]).await["type"], json!("closed"));
    }
    // Every acknowledged estimate stored exactly once, equal to what its gateway received, as
    // every survivor reports it.
    for i in 0..3 {
        for &a in &survivors {
            let track = api
                .get(
                    &addrs[a],
                    &format!(
                        "/api/v1/subjects/{}/track?max_points=100000&stream_id={}",
                        subjects[i], streams[i]
                    ),
                )
                .await;
            let points = track["points"].as_array().unwrap();
            assert_eq!(points.len(), n, "subject {i}: every seq stored once");
            for (s, p) in points.iter().enumerate() {
                assert_eq!(p["seq"], json!(s as i64));
                for key in ["t", "x", "y", "z", "heading"] {
                    assert_eq!(p[key], received[i][&(s as i64)][key], "subject {i} seq {s}");
                }
            }
        }
        // The latest-position view agrees on every survivor.
        let pos: Vec<Value> = {
            let mut v = Vec::new();
            for &a in &survivors {
                v.push(
                    api.get(
                        &addrs[a],
                        &format!("/api/v1/subjects/{}/position", subjects[i]),
                    )
                    .await,
                );
            }
            v
        };
        assert_eq!(pos[0]["seq"], json!(n as i64 - 1), "{:?}", pos);
        assert_eq!(pos[0], pos[1]);
    }
    // The job finishes on a survivor.
    let done = api.wait_job(&addrs[survivors[1]], job).await;
    assert_eq!(done["status"], json!("done"));
    let finisher = common::server::raw_strings(
        &db,
        &format!("SELECT lease_owner FROM jobs WHERE id = {job}"),
    )
    .await;
    assert_ne!(finisher[0], owner, "a survivor finished the job");
    // The surviving operators saw every subject: each one's estimates in seq order per stream
    // connection, all seqs of the subjects that stayed put, and the dead replica's subject before
    // the kill and again from the resumed seq to the end (the handover: seqs from `next` on are
    // published again by the survivor).
    for w in watchers {
        let got = w.await.unwrap();
        for i in 0..3 {
            let seqs: Vec<i64> = got
                .iter()
                .filter(|e| e["subject_id"] == json!(subjects[i]))
                .map(|e| e["seq"].as_i64().unwrap())
                .collect();
            let set: BTreeSet<i64> = seqs.iter().copied().collect();
            if i == k {
                // What the dead replica published long before the kill, and everything from the
                // resumed seq on (the last few it published may have died with it).
                for s in (0..first as i64).chain(next..n as i64) {
                    assert!(
                        set.contains(&s),
                        "subject {i}: seq {s} reached this operator"
                    );
                }
                let back = seqs.windows(2).filter(|w| w[1] <= w[0]).count();
                assert!(back <= 1, "one handover at most: {back}");
                // The handover is the survivor's `next`: the last time it arrives (the dead
                // replica may have published `next` and a few more before it died, unstored).
                let after = seqs.iter().rposition(|&s| s == next).unwrap();
                assert!(
                    seqs[after..].windows(2).all(|w| w[1] == w[0] + 1),
                    "in order after the handover (at {after}, next {next}): {:?}",
                    &seqs[after.saturating_sub(20)..(after + 40).min(seqs.len())]
                );
            } else {
                assert_eq!(set.len(), n, "subject {i}: every seq reached this operator");
                assert!(
                    seqs.windows(2).all(|w| w[1] == w[0] + 1),
                    "subject {i} in order"
                );
            }
        }
    }
    // Each survivor's /metrics is its own: its replica id (as /healthz names it) and its NATS
    // traffic. Each published at least its own gateway's n positions and received at least the
    // other survivor's n, with nothing dropped on the way out.
    for &s in &survivors {
        let id = api.get(&addrs[s], "/healthz").await["replica"]
            .as_str()
            .unwrap()
            .to_string();
        let text = api
            .c
            .get(format!("http://{}/metrics", addrs[s]))
            .bearer_auth(&api.token)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        let info = format!(
            "posetrack_replica_info{{replica=\"{id}\",backend=\"postgres\",nats=\"true\"}} 1"
        );
        assert!(text.lines().any(|l| l == info), "{info} in\n{text}");
        let value = |name: &str| -> f64 {
            text.lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
                .unwrap_or_else(|| panic!("{name} in\n{text}"))
        };
        assert!(value("posetrack_nats_published_total") >= n as f64);
        assert!(value("posetrack_nats_received_total") >= n as f64);
        assert_eq!(value("posetrack_nats_outbox_dropped_total"), 0.0);
        assert_eq!(value("posetrack_nats_received_bad_total"), 0.0);
        assert_eq!(value("posetrack_nats_connected"), 1.0);
    }
    // The survivors stop on SIGTERM, and their writers end with the hub (a bus task holding the
    // hub once kept the writer alive until a 5 s timeout).
    for &s in &survivors {
        let pid = replicas[s].child.id().unwrap().to_string();
        assert!(
            std::process::Command::new("kill")
                .args(["-TERM", &pid])
                .status()
                .unwrap()
                .success()
        );
    }
    for &s in &survivors {
        let status = tokio::time::timeout(Duration::from_secs(30), replicas[s].child.wait())
            .await
            .expect("exits after SIGTERM")
            .unwrap();
        assert!(status.success(), "{status:?}");
        let mut log = String::new();
        tokio::io::AsyncReadExt::read_to_string(&mut stderrs[s], &mut log)
            .await
            .unwrap();
        assert!(log.contains("posetrack stopped"), "{log}");
        assert!(!log.contains("did not end"), "{log}");
    }
}
