//! History at scale (throughput issue, target 2): a subject with N stored estimates (default
//! 1,000,000, in blocks of 25 as the writer stores a 100 Hz stream) and the time to answer
//! `GET /api/v1/subjects/{id}/track?max_points=1000` over HTTP from `posetrack serve`
//! (in-process, fresh SQLite file), for the whole history and for a time range in its middle;
//! the same through `Store::track` alone; and the start-up's latest-position query. A bench
//! binary, never a timed test; figures in BENCHMARKS.md.
//!
//! `cargo bench --bench history [-- --estimates N --repeat R --keep]` (`--keep`: leave the
//! database in place and print its path, to look at the queries with `sqlite3`)

use posetrack::http::{Server, ServerConfig};
use posetrack::storage::{BlockWrite, Packed, Store};
use serde_json::{Value, json};
use std::time::Instant;

fn arg(name: &str, default: usize) -> usize {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Median and maximum of the times, milliseconds.
fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[v.len() - 1])
}

/// Runs `query` (which checks its own answer) `repeat` times; median and maximum milliseconds.
async fn timed<F: std::future::Future<Output = ()>>(
    repeat: usize,
    mut query: impl FnMut() -> F,
) -> (f64, f64) {
    let mut times = Vec::new();
    for _ in 0..repeat {
        let t = Instant::now();
        query().await;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    stats(times)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let n = arg("--estimates", 1_000_000);
    let repeat = arg("--repeat", 20);
    let dir = std::env::temp_dir().join(format!("posetrack-history-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("posetrack.db");
    let server = Server::start(ServerConfig::new(db.display().to_string(), "127.0.0.1:0"))
        .await
        .unwrap();
    let admin = server.admin_token.clone().unwrap();
    let base = format!("http://{}", server.addr);
    let http = reqwest::Client::new();
    let subj: Value = http
        .post(format!("{base}/api/v1/subjects"))
        .bearer_auth(&admin)
        .json(&json!({"name": "S"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let sid = subj["id"].as_i64().unwrap();
    // The history, written the way the writer writes it: 25 estimates per block, 1,000 blocks
    // per transaction.
    let store = Store::open(&db.display().to_string()).await.unwrap();
    let num = store
        .insert_stream("bench-stream", sid, 1, "{}")
        .await
        .unwrap();
    let t_fill = Instant::now();
    let mut blocks = Vec::new();
    for b in 0..n.div_ceil(25) {
        let first = b * 25;
        let est: Vec<Packed> = (first..(first + 25).min(n))
            .map(|i| Packed {
                t: i as f64 * 0.01,
                x: (i as f64 * 0.001).sin(),
                y: (i as f64 * 0.001).cos(),
                z: 1.0,
                heading: 0.1,
                cluster: Some((i % 67) as u32),
                gap: false,
                ..Packed::default()
            })
            .collect();
        blocks.push(BlockWrite {
            stream: num,
            subject_id: sid,
            first_seq: first as i64,
            estimates: est,
        });
        if blocks.len() == 1000 {
            store.insert_estimates(&blocks, &[]).await.unwrap();
            blocks.clear();
        }
    }
    store.insert_estimates(&blocks, &[]).await.unwrap();
    let fill_s = t_fill.elapsed().as_secs_f64();
    let size = |p: &std::path::Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
    println!(
        "{n} estimates stored in {fill_s:.1} s ({:.0}/s); database {:.1} MB",
        n as f64 / fill_s,
        (size(&db) + size(&dir.join("posetrack.db-wal"))) as f64 / 1e6
    );
    let dur = n as f64 * 0.01;
    let mut report = Vec::new();
    for (label, q) in [
        ("whole history".to_string(), String::new()),
        (
            format!("10 % of it ({:.0} s) in the middle", dur * 0.1),
            format!("&from={}&to={}", dur * 0.45, dur * 0.55),
        ),
    ] {
        let url = format!("{base}/api/v1/subjects/{sid}/track?max_points=1000{q}");
        let mut times = Vec::new();
        let mut total = Value::Null;
        for _ in 0..repeat {
            let t = Instant::now();
            let r: Value = http
                .get(&url)
                .bearer_auth(&admin)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            times.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(r["points"].as_array().map(|p| p.len()), Some(1000), "{r}");
            total = r["total"].clone();
        }
        let (med, max) = stats(times);
        report.push(format!(
            "| HTTP track, {label} | {total} | {med:.1} | {max:.1} |"
        ));
    }
    let (med, max) = timed(repeat, || async {
        let (total, rows) = store.track(sid, None, None, None, 1000).await.unwrap();
        assert_eq!((total, rows.len()), (n, 1000));
    })
    .await;
    report.push(format!(
        "| Store::track, whole history | {n} | {med:.1} | {max:.1} |"
    ));
    let (med, max) = timed(repeat, || async {
        let latest = store.latest_estimates().await.unwrap();
        assert_eq!(latest.len(), 0, "no checkpoint written: no latest yet");
    })
    .await;
    report.push(format!(
        "| start-up latest positions | - | {med:.2} | {max:.2} |"
    ));
    println!("\n| query | total | median ms | max ms |\n|---|---|---|---|");
    for l in report {
        println!("{l}");
    }
    store.close().await;
    server.shutdown().await;
    if std::env::args().any(|a| a == "--keep") {
        println!("database kept: {}", db.display());
    } else {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
