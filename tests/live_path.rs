//! The live path of the throughput issue over real sockets against a real server: estimates
//! stored in blocks (history counted and thinned exactly across block boundaries, version-1
//! databases converted), and explicit shedding when the service is behind.

mod common;

use common::data_file;
use common::server::{TestServer, close_code, fresh_db, fresh_dir, recv, send, train, upload_bvh};
use futures_util::SinkExt;
use posetrack::storage::{BlockWrite, Packed, Store};
use serde_json::{Value, json};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

fn packed(t: f64, x: f64) -> Packed {
    Packed {
        t,
        x,
        y: -x,
        z: 1.0,
        heading: 0.25,
        cluster: Some(3),
        gap: false,
        ..Packed::default()
    }
}

/// Stores `n` estimates of one stream (t = t0 + i dt, x = i) in blocks of `block` estimates.
async fn store_stream(
    store: &Store,
    sid: i64,
    name: &str,
    n: usize,
    block: usize,
    t0: f64,
    dt: f64,
) -> Vec<(f64, i64, f64)> {
    let num = store.insert_stream(name, sid, 1, "{}").await.unwrap();
    let all: Vec<Packed> = (0..n)
        .map(|i| packed(t0 + i as f64 * dt, i as f64))
        .collect();
    let blocks: Vec<BlockWrite> = all
        .chunks(block)
        .enumerate()
        .map(|(k, c)| BlockWrite {
            stream: num,
            subject_id: sid,
            first_seq: (k * block) as i64,
            estimates: c.to_vec(),
        })
        .collect();
    store.insert_estimates(&blocks, &[]).await.unwrap();
    all.iter()
        .enumerate()
        .map(|(i, p)| (p.t, i as i64, p.x))
        .collect()
}

/// The track's total and points, for every kind of range, against a plain filter of what was
/// stored: bounds inside blocks, on block edges, outside the data, one of two streams whose
/// times overlap, and thinning.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn history_is_counted_and_thinned_exactly_across_blocks() {
    let mut s = TestServer::start("blocks-track").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let store = Store::open(&s.db).await.unwrap();
    // Stream a: 1000 estimates at 100 Hz from t = 0 in blocks of 25; stream b: 300 at 10 Hz
    // from t = 5 in blocks of 7 (overlapping a's times).
    let a = store_stream(&store, sid, "stream-a", 1000, 25, 0.0, 0.01).await;
    let b = store_stream(&store, sid, "stream-b", 300, 7, 5.0, 0.1).await;
    store.close().await;
    let ranges: [(Option<f64>, Option<f64>); 8] = [
        (None, None),
        (Some(2.005), None),
        (None, Some(7.333)),
        (Some(0.25), Some(0.5)), // block edges of a (25 x 0.01 s)
        (Some(3.1234), Some(3.1299)),
        (Some(6.0), Some(6.0)),
        (Some(100.0), None),
        (Some(9.99), Some(40.0)),
    ];
    for (from, to) in ranges {
        let inside = |t: f64| from.is_none_or(|f| t >= f) && to.is_none_or(|x| t <= x);
        let want_total = a.iter().chain(&b).filter(|e| inside(e.0)).count();
        let mut q = String::from("max_points=100000");
        if let Some(f) = from {
            q.push_str(&format!("&from={f}"));
        }
        if let Some(t) = to {
            q.push_str(&format!("&to={t}"));
        }
        let (st, all) = s
            .get(&format!("/api/v1/subjects/{sid}/track?{q}"), &s.admin)
            .await;
        assert_eq!(st, 200, "{all}");
        assert_eq!(all["total"], json!(want_total), "{from:?}..{to:?}");
        assert_eq!(all["points"].as_array().unwrap().len(), want_total);
        // One stream: its estimates in order, with their values.
        let (st, one) = s
            .get(
                &format!("/api/v1/subjects/{sid}/track?{q}&stream_id=stream-a"),
                &s.admin,
            )
            .await;
        assert_eq!(st, 200, "{one}");
        let want: Vec<&(f64, i64, f64)> = a.iter().filter(|e| inside(e.0)).collect();
        let got = one["points"].as_array().unwrap();
        assert_eq!(one["total"], json!(want.len()));
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g["seq"], json!(w.1));
            assert_eq!(g["t"].as_f64().unwrap().to_bits(), w.0.to_bits());
            assert_eq!(g["x"].as_f64().unwrap().to_bits(), w.2.to_bits());
            assert_eq!(g["stream_id"], json!("stream-a"));
        }
        // Thinned to 10: the indices downsample_indices picks from the same list.
        let (_, thin) = s
            .get(
                &format!(
                    "/api/v1/subjects/{sid}/track?{}&stream_id=stream-a",
                    q.replace("max_points=100000", "max_points=10")
                ),
                &s.admin,
            )
            .await;
        let picks = posetrack::core::metrics::downsample_indices(want.len(), 10);
        let seqs: Vec<i64> = thin["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["seq"].as_i64().unwrap())
            .collect();
        let want_seqs: Vec<i64> = picks.iter().map(|&i| want[i].1).collect();
        assert_eq!(seqs, want_seqs, "{from:?}..{to:?}");
    }
    let (_, none) = s
        .get(
            &format!("/api/v1/subjects/{sid}/track?stream_id=nope"),
            &s.admin,
        )
        .await;
    assert_eq!(none["total"], json!(0));
    s.stop().await;
}

/// A SQLite database written by version 1 (one row per estimate in `estimates`; PostgreSQL
/// came later and never had them) is converted to
/// blocks when the service opens it: same history, same latest position, old table gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_version_1_sqlite_history_is_converted_to_blocks() {
    let db = fresh_dir("blocks-legacy").join("posetrack.db");
    {
        let store = Store::open(&db.display().to_string()).await.unwrap();
        store.close().await;
    }
    // Put back what version 1 had: its estimates table with rows of two streams (one with a
    // seq gap), as that version wrote them.
    let n = 600usize;
    {
        use sqlx::Connection;
        let mut c = sqlx::sqlite::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
            .await
            .unwrap();
        for q in [
            "INSERT INTO subjects (id, name, metadata, created_at, updated_at) VALUES (1, 'S', '{}', 0, 0)",
            "INSERT INTO streams (id, subject_id, model_version, created_at, num) VALUES ('old-a', 1, 1, 0, 1)",
            "INSERT INTO streams (id, subject_id, model_version, created_at, num) VALUES ('old-b', 1, 1, 5, 2)",
            "CREATE TABLE estimates (id INTEGER PRIMARY KEY, stream_id TEXT NOT NULL REFERENCES streams (id) ON DELETE CASCADE, \
             seq INTEGER NOT NULL, subject_id INTEGER NOT NULL, t REAL NOT NULL, x REAL NOT NULL, y REAL NOT NULL, \
             z REAL NOT NULL, heading REAL NOT NULL, cluster INTEGER, gap INTEGER NOT NULL, UNIQUE (stream_id, seq))",
        ] {
            sqlx::query(q).execute(&mut c).await.unwrap();
        }
        for i in 0..n {
            let (stream, seq) = if i < 400 {
                ("old-a", i)
            } else {
                ("old-b", i - 400 + (i >= 500) as usize * 3)
            };
            sqlx::query("INSERT INTO estimates (stream_id, seq, subject_id, t, x, y, z, heading, cluster, gap) VALUES (?, ?, 1, ?, ?, 0.5, 1.0, 0.1, ?, ?)")
                .bind(stream)
                .bind(seq as i64)
                .bind(i as f64 / 30.0)
                .bind(i as f64 * 0.1)
                .bind(if i % 2 == 0 { Some(i as i64 % 5) } else { None })
                .bind((i % 7 == 0) as i64)
                .execute(&mut c)
                .await
                .unwrap();
        }
    }
    let mut s = TestServer::start_on(db.display().to_string()).await;
    let (st, track) = s
        .get("/api/v1/subjects/1/track?max_points=100000", &s.admin)
        .await;
    assert_eq!(st, 200, "{track}");
    let pts = track["points"].as_array().unwrap();
    assert_eq!(pts.len(), n);
    for (i, p) in pts.iter().enumerate() {
        assert_eq!(p["t"].as_f64().unwrap(), i as f64 / 30.0);
        assert_eq!(p["x"].as_f64().unwrap(), i as f64 * 0.1);
        let want_cluster = if i % 2 == 0 {
            json!(i as i64 % 5)
        } else {
            Value::Null
        };
        assert_eq!(p["cluster"], want_cluster);
        assert_eq!(p["gap"], json!(i % 7 == 0));
    }
    assert_eq!(pts[599]["seq"], json!(202), "the seq gap of old-b survives");
    let (_, pos) = s.get("/api/v1/positions", &s.admin).await;
    assert_eq!(
        pos.as_array().unwrap()[0]["stream_id"],
        json!("old-b"),
        "{pos}"
    );
    assert_eq!(pos.as_array().unwrap()[0]["seq"], json!(202));
    s.stop().await;
    use sqlx::Connection;
    let mut c = sqlx::sqlite::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    let old: Option<String> =
        sqlx::query_scalar("SELECT name FROM sqlite_master WHERE name = 'estimates'")
            .fetch_optional(&mut c)
            .await
            .unwrap();
    assert_eq!(old, None, "the version-1 table is dropped");
}

/// SQLite blocks written before estimates carried their uncertainty (PostgreSQL came later;
/// 45-byte records, written here
/// byte by byte as that version did, not by today's encoder) read back beside new blocks (with
/// `sigma_m`, `cov`, `novelty`, `novel`) in one history, over HTTP, before and after a restart:
/// the old with zero uncertainty, the new bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_blocks_without_uncertainty_read_back_beside_blocks_with_it() {
    let db = fresh_dir("blocks-layouts").join("posetrack.db");
    {
        let store = Store::open(&db.display().to_string()).await.unwrap();
        store.close().await;
    }
    let old_n = 30usize;
    {
        use sqlx::Connection;
        let mut c = sqlx::sqlite::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
            .await
            .unwrap();
        for q in [
            "INSERT INTO subjects (id, name, metadata, created_at, updated_at) VALUES (1, 'S', '{}', 0, 0)",
            "INSERT INTO streams (id, subject_id, model_version, created_at, num, updated_at) VALUES ('old', 1, 1, 0, 1, 1)",
        ] {
            sqlx::query(q).execute(&mut c).await.unwrap();
        }
        let mut data = Vec::new();
        for i in 0..old_n {
            for v in [i as f64 * 0.1, i as f64, -0.5, 1.0, 0.25] {
                data.extend_from_slice(&v.to_le_bytes());
            }
            let cluster = if i == 0 { u32::MAX } else { (i % 4) as u32 };
            data.extend_from_slice(&cluster.to_le_bytes());
            data.push((i == 7) as u8);
        }
        assert_eq!(data.len(), old_n * 45);
        sqlx::query(
            "INSERT INTO estimate_blocks (stream, first_seq, n, subject_id, t_first, t_last, data) \
             VALUES (1, 0, ?, 1, 0.0, ?, ?)",
        )
        .bind(old_n as i64)
        .bind((old_n - 1) as f64 * 0.1)
        .bind(data)
        .execute(&mut c)
        .await
        .unwrap();
    }
    // A newer stream with uncertainty, written as the live writer writes (with a checkpoint).
    let new_est: Vec<Packed> = (0..20)
        .map(|i| {
            let f = i as f64;
            Packed {
                t: 10.0 + f * 0.1,
                x: f,
                y: 2.0,
                z: 1.0,
                heading: 0.5,
                cluster: Some(2),
                gap: false,
                cov: [1e-4 * f, -3e-6 * f, 2e-4 * f],
                sigma_m: (3e-4 * f).sqrt(),
                novelty: 0.1 * f,
                novel: i % 5 == 4,
            }
        })
        .collect();
    {
        let store = Store::open(&db.display().to_string()).await.unwrap();
        let num = store.insert_stream("new", 1, 1, "{}").await.unwrap();
        store
            .insert_estimates(
                &[BlockWrite {
                    stream: num,
                    subject_id: 1,
                    first_seq: 0,
                    estimates: new_est.clone(),
                }],
                &[posetrack::storage::CheckpointRow {
                    stream: num,
                    seq: 19,
                    state: "{}".into(),
                }],
            )
            .await
            .unwrap();
        store.close().await;
    }
    let check = |track: &Value| {
        let pts = track["points"].as_array().unwrap();
        assert_eq!(pts.len(), old_n + new_est.len(), "{track}");
        for (i, p) in pts[..old_n].iter().enumerate() {
            assert_eq!(p["stream_id"], json!("old"));
            assert_eq!(p["x"].as_f64().unwrap(), i as f64);
            assert_eq!(p["gap"], json!(i == 7));
            assert_eq!(
                p["cluster"],
                if i == 0 { Value::Null } else { json!(i % 4) }
            );
            assert_eq!(p["sigma_m"], json!(0.0), "{p}");
            assert_eq!(p["cov"], json!([0.0, 0.0, 0.0]), "{p}");
            assert_eq!(p["novelty"], json!(0.0), "{p}");
            assert_eq!(p["novel"], json!(false), "{p}");
        }
        for (p, e) in pts[old_n..].iter().zip(&new_est) {
            assert_eq!(p["stream_id"], json!("new"));
            assert_eq!(p["x"].as_f64().unwrap(), e.x);
            assert_eq!(
                p["sigma_m"].as_f64().unwrap().to_bits(),
                e.sigma_m.to_bits(),
                "{p}"
            );
            assert_eq!(
                p["novelty"].as_f64().unwrap().to_bits(),
                e.novelty.to_bits(),
                "{p}"
            );
            for k in 0..3 {
                assert_eq!(
                    p["cov"][k].as_f64().unwrap().to_bits(),
                    e.cov[k].to_bits(),
                    "{p}"
                );
            }
            assert_eq!(p["novel"], json!(e.novel), "{p}");
        }
    };
    let mut admin = String::new();
    for _restart in 0..2 {
        let mut s = TestServer::start_on(db.display().to_string()).await;
        if admin.is_empty() {
            admin = s.admin.clone();
        }
        let (st, track) = s
            .get("/api/v1/subjects/1/track?max_points=100000", &admin)
            .await;
        assert_eq!(st, 200, "{track}");
        check(&track);
        // The latest position (from storage at start-up) is the new stream's last, with its
        // uncertainty.
        let (_, pos) = s.get("/api/v1/subjects/1/position", &admin).await;
        let last = new_est.last().unwrap();
        assert_eq!(pos["stream_id"], json!("new"), "{pos}");
        assert_eq!(
            pos["sigma_m"].as_f64().unwrap().to_bits(),
            last.sigma_m.to_bits()
        );
        assert_eq!(pos["novel"], json!(last.novel));
        s.stop().await;
    }
}

/// While the service is behind, a gateway whose samples arrive ever later is told its samples
/// are shed (`shed`, reason `late`), the count is in /metrics, the stream goes on with no seq
/// given to a shed sample, every answered estimate is stored once, and a new stream is refused
/// with 1013 until the shedding stops.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_service_that_is_behind_sheds_late_samples_and_says_so() {
    let mut s = TestServer::start_with(fresh_db("shed").await, 50).await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let files = vec![data_file("cmu/subject16_snu_retargeted_30fps/16_12.bvh")];
    let ids = upload_bvh(&s, &s.admin, sid, &files).await;
    let job = train(&s, &s.admin, sid, &json!({"session_ids": ids})).await;
    assert_eq!(job["status"], json!("done"), "{job}");
    let mut gw = s.ws("/api/v1/ws/gateway", &s.admin).await;
    send(&mut gw, &json!({"type": "open", "subject_id": sid})).await;
    let opened = recv(&mut gw).await;
    let stream_id = opened["stream_id"].as_str().unwrap().to_string();
    let devices = opened["devices"].as_array().unwrap().len();
    let orientations: Vec<Value> = (0..devices)
        .map(|_| json!({"quat": [1.0, 0.0, 0.0, 0.0]}))
        .collect();
    // The sample clock advances 1 ms per message while messages go out every 2 ms or so: each
    // arrives later than the one before by about 1 ms, which is how samples look when they
    // wait in the socket because the service is behind. After 50 ms of that every message is
    // late; after a full second of late messages the service counts as behind and sheds.
    let (mut answered, mut shed, mut seqs) = (0u64, 0u64, Vec::new());
    let start = Instant::now();
    let mut i = 0u64;
    while start.elapsed() < Duration::from_millis(3000) {
        let m = json!({"type": "sample", "t": i as f64 * 0.001, "orientations": orientations});
        gw.send(Message::Text(m.to_string().into())).await.unwrap();
        i += 1;
        let r = recv(&mut gw).await;
        match r["type"].as_str().unwrap() {
            "estimate" => {
                answered += 1;
                seqs.push(r["seq"].as_i64().unwrap());
            }
            "shed" => {
                assert_eq!(r["reason"], json!("late"), "{r}");
                assert_eq!(r["samples"], json!(1));
                shed += 1;
            }
            other => panic!("unexpected {other}: {r}"),
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    assert!(shed > 0, "nothing shed in {i} messages");
    assert!(answered > 0);
    assert_eq!(
        seqs,
        (0..answered as i64).collect::<Vec<_>>(),
        "a shed sample got no seq"
    );
    // While shedding, a new stream is refused with 1013.
    let mut other = s.ws("/api/v1/ws/gateway", &s.admin).await;
    send(&mut other, &json!({"type": "open", "subject_id": sid})).await;
    assert_eq!(close_code(&mut other).await.0, 1013);
    let (_, metrics) = {
        let r = s
            .http
            .get(s.url("/metrics"))
            .bearer_auth(&s.admin)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.text().await.unwrap())
    };
    let line = metrics
        .lines()
        .find(|l| l.starts_with("posetrack_gateway_shed_samples_total{reason=\"late\"}"))
        .unwrap_or_else(|| panic!("no shed count in\n{metrics}"));
    let counted: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
    assert_eq!(counted as u64, shed);
    assert!(
        metrics.contains("posetrack_gateway_opens_refused_total 1"),
        "{metrics}"
    );
    send(&mut gw, &json!({"type": "close"})).await;
    let closed = recv(&mut gw).await;
    assert_eq!(closed["estimates"], json!(answered), "{closed}");
    let (_, track) = s
        .get(
            &format!("/api/v1/subjects/{sid}/track?max_points=100000&stream_id={stream_id}"),
            &s.admin,
        )
        .await;
    assert_eq!(
        track["total"],
        json!(answered),
        "every answered estimate stored once"
    );
    s.stop().await;
}

/// The history's upkeep on either backend: a stream written now is kept by an upkeep now and by
/// one within the retention, and gone (with its blocks) after it; on PostgreSQL the blocks sit
/// in today's partition (not the default one), the partitions of yesterday to two days ahead
/// exist, and the retention drops whole days.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_history_upkeep_keeps_the_retention_and_partitions_by_day() {
    use posetrack::storage::{DAY_MS, DAYS_AHEAD, now_ms, partition_name};
    let db = fresh_db("upkeep").await;
    let store = Store::open(&db).await.unwrap();
    let sid = store
        .create_subject("S", &json!({}), None, None)
        .await
        .unwrap()
        .id;
    store_stream(&store, sid, "kept", 500, 50, 0.0, 0.01).await;
    let now = now_ms();
    let today = now.div_euclid(DAY_MS);
    let u = store.upkeep(now, None).await.unwrap();
    assert!(u.created.is_empty(), "open made today's partitions: {u:?}");
    assert_eq!(u.streams_deleted, 0);
    if common::server::is_pg(&db) {
        let parts = common::server::raw_strings(
            &db,
            "SELECT c.relname::TEXT FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid \
             WHERE i.inhparent = 'estimate_blocks'::regclass ORDER BY 1",
        )
        .await;
        for day in today - 1..=today + DAYS_AHEAD {
            assert!(parts.contains(&partition_name(day)), "{parts:?}");
        }
        let in_default =
            common::server::raw_strings(&db, "SELECT COUNT(*)::TEXT FROM estimate_blocks_default")
                .await;
        assert_eq!(in_default, ["0"], "no block reached the default partition");
        let in_today = common::server::raw_strings(
            &db,
            &format!("SELECT COUNT(*)::TEXT FROM {}", partition_name(today)),
        )
        .await;
        assert_eq!(in_today, ["10"], "500 estimates in blocks of 50, today");
    }
    // Within a 3-day retention two days later: kept.
    let u = store
        .upkeep(now + 2 * DAY_MS, Some(3 * DAY_MS))
        .await
        .unwrap();
    assert_eq!(u.streams_deleted, 0, "{u:?}");
    assert!(!u.dropped.contains(&partition_name(today)), "{u:?}");
    let (total, _) = store.track(sid, None, None, None, 10).await.unwrap();
    assert_eq!(total, 500);
    // Ten days later: the stream and its history are gone.
    let u = store
        .upkeep(now + 10 * DAY_MS, Some(3 * DAY_MS))
        .await
        .unwrap();
    assert_eq!(u.streams_deleted, 1, "{u:?}");
    if common::server::is_pg(&db) {
        assert!(u.dropped.contains(&partition_name(today)), "{u:?}");
        assert!(u.created.contains(&partition_name(today + 10)), "{u:?}");
    }
    let (total, pts) = store.track(sid, None, None, None, 10).await.unwrap();
    assert_eq!((total, pts.len()), (0, 0));
    assert!(store.stream("kept").await.unwrap().is_none());
    store.close().await;
}
