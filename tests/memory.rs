//! Memory of requests, measured by a counting global allocator in this test process (the server
//! runs in it): the peak of live heap bytes during one request, above what was live before it.
//! Allocation counts, not timings, so the checks are repeatable. (SQLite allocates with the C
//! allocator, outside this count; its page cache and sorter are bounded by its own settings.)

mod common;

use common::data_file;
use common::server::TestServer;
use posetrack::storage::{BlockCutter, BlockWrite, Packed, Store};
use serde_json::{Value, json};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = LIVE.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            if new > l.size() {
                let now = LIVE.fetch_add(new - l.size(), Ordering::Relaxed) + new - l.size();
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(l.size() - new, Ordering::Relaxed);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f` and returns its result with the peak of live bytes above the start.
async fn peak_of<T>(f: impl std::future::Future<Output = T>) -> (T, usize) {
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let r = f.await;
    (r, PEAK.load(Ordering::Relaxed).saturating_sub(base))
}

const MB: usize = 1 << 20;

/// One measurement at a time: the counter is the whole process's.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// `GET .../track` thins in the database: with 300,000 stored estimates and `max_points=1000`
/// the request's peak stays under 4 MB (loading every estimate first, as before, took about
/// 300,000 x 150 bytes = 45 MB), and the answer is the thinned history with the right total.
#[tokio::test(flavor = "current_thread")]
async fn a_track_request_takes_memory_by_max_points_not_by_history() {
    let _one = ONE_AT_A_TIME.lock().await;
    let mut s = TestServer::start("mem-track").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let store = Store::open(&s.db).await.unwrap();
    let stream = "f".repeat(32);
    let num = store.insert_stream(&stream, sid, 1, "{}").await.unwrap();
    const N: usize = 300_000;
    // Blocks as the writer cuts them (25 estimates: 100 Hz for its 250 ms).
    let mut cut = BlockCutter::new(num, sid);
    for i in 0..N {
        let p = Packed {
            t: i as f64 * 0.01,
            x: i as f64,
            y: 0.0,
            z: 1.0,
            heading: 0.0,
            cluster: Some(1),
            gap: false,
            ..Packed::default()
        };
        cut.push(i as i64, p);
    }
    let blocks: Vec<BlockWrite> = cut
        .finish()
        .into_iter()
        .flat_map(|b| {
            let (first, stream, subject) = (b.first_seq, b.stream, b.subject_id);
            b.estimates
                .chunks(25)
                .enumerate()
                .map(|(k, c)| BlockWrite {
                    stream,
                    subject_id: subject,
                    first_seq: first + 25 * k as i64,
                    estimates: c.to_vec(),
                })
                .collect::<Vec<_>>()
        })
        .collect();
    for chunk in blocks.chunks(1000) {
        store.insert_estimates(chunk, &[]).await.unwrap();
    }
    store.close().await;
    let path = format!("/api/v1/subjects/{sid}/track?max_points=1000");
    let ((st, track), peak) = peak_of(s.get(&path, &s.admin)).await;
    assert_eq!(st, 200, "{track}");
    assert_eq!(track["total"], json!(N));
    let points = track["points"].as_array().unwrap();
    assert_eq!(points.len(), 1000);
    let want = posetrack::core::metrics::downsample_indices(N, 1000);
    for (p, &i) in points.iter().zip(&want) {
        assert_eq!(p["seq"], json!(i), "thinned as downsample_indices");
    }
    eprintln!("track peak: {:.2} MB", peak as f64 / MB as f64);
    assert!(
        peak < 4 * MB,
        "a 1000-point track took {peak} bytes at its peak"
    );
    s.stop().await;
}

/// A big BVH upload's peak heap is a small multiple of its size: measured 40 MB of BVH (a real
/// trial's frames repeated) through multipart, virtual sensors and the stored JSON. The bound
/// checked is 6x the body (measured 4.5-4.7x; the issue measured 10x before the fix); the figure is printed and in
/// BENCHMARKS.md.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_big_upload_takes_a_small_multiple_of_its_size() {
    let _one = ONE_AT_A_TIME.lock().await;
    let mut s = TestServer::start("mem-upload").await;
    let (_, subj) = s
        .post("/api/v1/subjects", &s.admin, &json!({"name": "S"}))
        .await;
    let sid = subj["id"].as_i64().unwrap();
    let text =
        std::fs::read_to_string(data_file("cmu/subject16_snu_retargeted_30fps/16_15.bvh")).unwrap();
    let (head, motion) = text.split_once("MOTION").unwrap();
    let mut lines = motion.lines().filter(|l| !l.trim().is_empty());
    lines.next();
    let frame_time = lines.next().unwrap().to_string();
    let frames: Vec<&str> = lines.collect();
    let mut body = String::new();
    let mut n = 0;
    while body.len() < 40 * MB {
        for f in &frames {
            body.push_str(f);
            body.push('\n');
            n += 1;
        }
    }
    let bvh = format!("{head}MOTION\nFrames: {n}\n{frame_time}\n{body}").into_bytes();
    drop(body);
    let size = bvh.len();
    let form = reqwest::multipart::Form::new().part(
        "file",
        reqwest::multipart::Part::bytes(bvh).file_name("big.bvh"),
    );
    let req = s
        .req(
            reqwest::Method::POST,
            &format!("/api/v1/subjects/{sid}/sessions"),
            &s.admin,
        )
        .multipart(form);
    let ((st, v), peak): ((u16, Value), usize) = peak_of(s.call(req)).await;
    assert_eq!(st, 201, "{v}");
    let ratio = peak as f64 / size as f64;
    eprintln!(
        "upload of {:.1} MB: peak {:.1} MB above the start ({ratio:.2}x the body)",
        size as f64 / MB as f64,
        peak as f64 / MB as f64
    );
    // On PostgreSQL the stored session body is copied twice more than on SQLite: sqlx encodes
    // it into the statement's arguments, then into the connection's write buffer for the Bind
    // message (measured: 4.65x on SQLite, 7.27x on PostgreSQL, 2026-12-22).
    let limit = if common::server::is_pg(&s.db) {
        8.0
    } else {
        6.0
    };
    assert!(ratio < limit, "peak {ratio:.2}x the body");
    s.stop().await;
}
