//! History on PostgreSQL at scale (issue 12, item 2): the live writer's insert rate, the disk per
//! million estimates and `Store::track` latency at 10 M and 100 M stored estimates. A bench
//! binary, never a timed test; figures in BENCHMARKS.md ("PostgreSQL history").
//!
//! ```sh
//! cargo bench --locked --bench pg_history                                  # 10 M, then 100 M
//! POSETRACK_BENCH_ESTIMATES=1000000,3000000 cargo bench --locked --bench pg_history   # quick
//! ```
//!
//! What it does, on the server `POSETRACK_BENCH_PG` (default `postgres://postgres@127.0.0.1:5432`):
//!
//! 1. *Insert rate, 1,000 streams per flush* (database `<db>_rate`, dropped after): 100 subjects
//!    with 10 streams each, all 1,000 written at once as 1,000 gateways at 100 Hz are: every
//!    `Store::insert_estimates` call is one 250 ms flush of the live writer (`src/service/live.rs`),
//!    one block of 25 estimates and one checkpoint per stream (25,000 estimates, 1,000 blocks,
//!    1,000 checkpoints), `POSETRACK_BENCH_RATE_ESTIMATES` in all (default 2,000,000; 0 skips it).
//! 2. *The first size* (database `<db>`, dropped and created at the start): `SUBJECTS` subjects
//!    with `SESSIONS` streams each (defaults 10 and 10), every stream the same length
//!    (first size / streams: 100,000 estimates, 1,000 s at 100 Hz, for 10 M), a subject's
//!    streams one after another in stream time (10 min apart). All streams are written at once,
//!    flush by flush (100 blocks of 25 and 100 checkpoints per call), so their blocks interleave
//!    in the table as concurrent gateways' do. A subject then holds 1 M estimates, the size of
//!    `benches/history.rs` (SQLite), and a stream is long enough for a 10-minute window.
//! 3. *Larger sizes*, generated in the database: copies of the first size's blocks onto new
//!    subjects and streams (`INSERT INTO estimate_blocks SELECT ...`, one statement per copy),
//!    the new streams' rows made through `Store::insert_stream` first. Copy g is written g days
//!    ago (`written_at`; its partition made by `Store::upkeep` for that day), so 100 M estimates
//!    span ten daily partitions as a store kept for days does (`POSETRACK_BENCH_SPREAD_DAYS=0`
//!    puts every copy in today's partition). Not the service's write path; its rate is reported
//!    as the generation rate.
//!
//! At every size, after `VACUUM ANALYZE`: the disk of every partition of `estimate_blocks` (table,
//! TOAST and indexes, `pg_total_relation_size`) per million estimates; `Store::track` over
//! `POSETRACK_BENCH_QUERIES` rounds (default 200, after 5 untimed) of three shapes, each round
//! one of each on a random subject or stream of all stored: a subject's last 60 s, a subject's
//! whole history thinned to 1,000 points, one stream's 10-minute window thinned to 1,000 points
//! (every answer is checked: its total and every returned estimate's stream and seq against the
//! generator's); `Store::latest_estimates`; and `EXPLAIN (ANALYZE, BUFFERS)` of the stream-window
//! query's count and block pick, with literals and as the prepared statement it is after six
//! executions, and of the whole-history block pick (printed, not asserted); and the
//! whole-history query's statements timed one by one (max id, count, pick, fetch of the picked
//! blocks), to show where its time goes.
//!
//! Environment: `POSETRACK_BENCH_PG`, `POSETRACK_BENCH_DB` (default `pt_bench_history`),
//! `POSETRACK_BENCH_ESTIMATES` (sizes, comma-separated, each a multiple of the first; default
//! `10000000,100000000`), `POSETRACK_BENCH_SUBJECTS`, `POSETRACK_BENCH_SESSIONS`,
//! `POSETRACK_BENCH_QUERIES`, `POSETRACK_BENCH_RATE_ESTIMATES`, `POSETRACK_BENCH_SPREAD_DAYS`,
//! `POSETRACK_BENCH_LAYOUT` (2, the default, stores uncertainty: 85-byte records; 1 stores none:
//! 45 bytes), `POSETRACK_BENCH_KEEP=1` (leave the database in place). Memory stays bounded: one
//! flush of estimates at a time, the copies made by the server.

use posetrack::core::metrics::downsample_indices;
use posetrack::core::tracker::TrackerState;
use posetrack::storage::{BlockWrite, CheckpointRow, DAY_MS, EstimateRow, Packed, Store, now_ms};
use sqlx::{AssertSqlSafe, Connection, PgConnection, PgPool};
use std::time::Instant;

/// Estimates per block and per stream per flush: 250 ms of a 100 Hz stream
/// (`live::FLUSH_EVERY`).
const PER_FLUSH: usize = 25;
/// Sample period, seconds.
const DT: f64 = 0.01;
/// Stream time between the end of a subject's stream and the start of its next.
const SESSION_GAP_S: f64 = 600.0;

fn env_str(name: &str, default: &str) -> String {
    std::env::var(name)
        .ok()
        .filter(|s| !s.trim().is_empty())
        .unwrap_or_else(|| default.to_string())
}

fn env_usize(name: &str, default: usize) -> usize {
    let s = env_str(name, &default.to_string());
    s.replace('_', "")
        .parse()
        .unwrap_or_else(|_| panic!("{name}={s}: expected a whole number"))
}

/// splitmix64: a small, seeded, deterministic generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [-1, 1).
    fn sym(&mut self) -> f64 {
        2.0 * self.unit() - 1.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// The estimates of one stream, as a tracker would give them: a random walk at walking pace,
/// full-precision values (nothing a compressor could shorten beyond what real output allows).
struct StreamGen {
    rng: Rng,
    /// Stream time of seq 0.
    base_t: f64,
    seq: usize,
    pos: [f64; 3],
    heading: f64,
    cluster: Option<u32>,
    cov: [f64; 3],
    layout2: bool,
}

impl StreamGen {
    fn new(seed: u64, base_t: f64, layout2: bool) -> StreamGen {
        let mut rng = Rng(seed);
        let pos = [rng.sym() * 50.0, rng.sym() * 50.0, 0.95];
        let heading = rng.sym() * std::f64::consts::PI;
        StreamGen {
            rng,
            base_t,
            seq: 0,
            pos,
            heading,
            cluster: None,
            cov: [0.0; 3],
            layout2,
        }
    }

    fn next(&mut self) -> Packed {
        let r = &mut self.rng;
        let t = t_of(self.base_t, self.seq);
        if self.seq > 0 {
            self.heading += r.sym() * 0.02;
            if self.heading > std::f64::consts::PI {
                self.heading -= std::f64::consts::TAU;
            } else if self.heading < -std::f64::consts::PI {
                self.heading += std::f64::consts::TAU;
            }
            let step = 0.012 * (1.0 + 0.3 * r.sym());
            self.pos[0] += step * self.heading.cos();
            self.pos[1] += step * self.heading.sin();
            self.pos[2] = 0.95 + 0.03 * (t * 11.0).sin() + 0.002 * r.sym();
            if self.cluster.is_none() || r.unit() < 0.1 {
                self.cluster = Some(r.below(67) as u32);
            }
            let grow = 1e-6 * (1.0 + r.unit());
            self.cov[0] += grow;
            self.cov[2] += grow * (0.8 + 0.4 * r.unit());
            self.cov[1] = 0.1 * r.sym() * (self.cov[0] * self.cov[2]).sqrt();
        }
        let novelty = if self.seq == 0 { 0.0 } else { 2.0 * r.unit() };
        let p = Packed {
            t,
            x: self.pos[0],
            y: self.pos[1],
            z: self.pos[2],
            heading: self.heading,
            cluster: self.cluster,
            gap: self.seq > 0 && r.unit() < 0.001,
            cov: if self.layout2 { self.cov } else { [0.0; 3] },
            sigma_m: if self.layout2 {
                (self.cov[0] + self.cov[2]).sqrt()
            } else {
                0.0
            },
            novelty: if self.layout2 { novelty } else { 0.0 },
            novel: self.layout2 && novelty > 1.9,
        };
        self.seq += 1;
        p
    }

    /// The tracker checkpoint after the last estimate (a 21-entry posture, 7 devices x 3 angles,
    /// as the protocol-L model's).
    fn checkpoint(&mut self, last: &Packed) -> String {
        let prev: Vec<f64> = (0..21).map(|_| self.rng.sym() * 3.0).collect();
        let state = TrackerState {
            position: self.pos,
            heading_offset: 0.25,
            prev_t: Some(last.t),
            prev_heading: last.heading,
            prev,
            cov: self.cov,
            contact: None,
        };
        serde_json::to_string(&state).expect("a finite state serialises")
    }
}

/// Stream time of estimate `seq` of a stream starting at `base`: the generator's and the checks'
/// one formula, so counts are exact.
fn t_of(base: f64, seq: usize) -> f64 {
    base + seq as f64 * DT
}

/// One stream of the bench.
#[derive(Clone, Debug)]
struct StreamInfo {
    id: String,
    num: i64,
    subject_id: i64,
    /// Stream time of seq 0.
    base_t: f64,
}

/// A subject and its streams, in time order.
#[derive(Clone, Debug)]
struct SubjectInfo {
    id: i64,
    streams: Vec<StreamInfo>,
}

/// Stream time between the starts of a subject's consecutive streams of `len` estimates.
fn session_spacing(len: usize) -> f64 {
    (len as f64 * DT + SESSION_GAP_S).round()
}

async fn make_subjects(
    store: &Store,
    subjects: usize,
    sessions: usize,
    len: usize,
    tag: &str,
) -> Vec<SubjectInfo> {
    let mut out = Vec::with_capacity(subjects);
    let spacing = session_spacing(len);
    for s in 0..subjects {
        let subj = store
            .create_subject(
                &format!("bench {tag} {s}"),
                &serde_json::json!({}),
                None,
                None,
            )
            .await
            .expect("create_subject");
        let mut streams = Vec::with_capacity(sessions);
        for j in 0..sessions {
            let id = format!("bench-{tag}-s{}-{j}", subj.id);
            let num = store
                .insert_stream(&id, subj.id, 1, "{}")
                .await
                .expect("insert_stream");
            streams.push(StreamInfo {
                id,
                num,
                subject_id: subj.id,
                base_t: j as f64 * spacing,
            });
        }
        out.push(SubjectInfo {
            id: subj.id,
            streams,
        });
    }
    out
}

/// Nearest-rank percentile of sorted values.
fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[k - 1]
}

#[derive(Clone, Debug, Default)]
struct Lat {
    ms: Vec<f64>,
}

impl Lat {
    fn push(&mut self, ms: f64) {
        self.ms.push(ms);
    }
    fn sorted(&self) -> Vec<f64> {
        let mut v = self.ms.clone();
        v.sort_by(f64::total_cmp);
        v
    }
    /// `p50 / p99 / max` in ms.
    fn summary(&self) -> String {
        let v = self.sorted();
        format!(
            "{:.2} / {:.2} / {:.2}",
            pct(&v, 0.5),
            pct(&v, 0.99),
            v.last().copied().unwrap_or(f64::NAN)
        )
    }
    fn p50_p99(&self) -> String {
        let v = self.sorted();
        format!("{:.1} / {:.1}", pct(&v, 0.5), pct(&v, 0.99))
    }
}

/// CPU seconds so far: this process, every `postgres` process (the server's backends and
/// background workers, from `/proc`), and the machine's busy and total (`/proc/stat`, all cores).
#[derive(Clone, Copy, Debug, Default)]
struct Cpu {
    bench: f64,
    postgres: f64,
    busy: f64,
    total: f64,
}

impl Cpu {
    fn now() -> Cpu {
        // SAFETY: sysconf only reads its integer argument.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        // utime + stime of /proc/PID/stat (fields 14 and 15, after the parenthesised name).
        let proc_cpu = |stat: &str| -> Option<(String, f64)> {
            let open = stat.find('(')?;
            let close = stat.rfind(')')?;
            let name = stat[open + 1..close].to_string();
            let f: Vec<&str> = stat[close + 2..].split(' ').collect();
            let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
            Some((name, ticks / hz))
        };
        let mut c = Cpu::default();
        if let Ok(s) = std::fs::read_to_string("/proc/self/stat") {
            c.bench = proc_cpu(&s).map(|x| x.1).unwrap_or(0.0);
        }
        if let Ok(dir) = std::fs::read_dir("/proc") {
            for e in dir.flatten() {
                let is_pid = e
                    .file_name()
                    .to_str()
                    .is_some_and(|n| n.bytes().all(|b| b.is_ascii_digit()));
                if !is_pid {
                    continue;
                }
                if let Some((name, s)) = std::fs::read_to_string(e.path().join("stat"))
                    .ok()
                    .and_then(|s| proc_cpu(&s))
                    && name == "postgres"
                {
                    c.postgres += s;
                }
            }
        }
        if let Ok(s) = std::fs::read_to_string("/proc/stat")
            && let Some(line) = s.lines().next()
        {
            let v: Vec<f64> = line
                .split_whitespace()
                .skip(1)
                .filter_map(|x| x.parse().ok())
                .collect();
            let total: f64 = v.iter().take(8).sum();
            let idle = v.get(3).copied().unwrap_or(0.0) + v.get(4).copied().unwrap_or(0.0);
            c.total = total / hz;
            c.busy = (total - idle) / hz;
        }
        c
    }

    /// What was used since `start`, as a sentence.
    fn since(&self, start: &Cpu, wall_s: f64) -> String {
        let busy = self.busy - start.busy;
        let pg = self.postgres - start.postgres;
        let bench = self.bench - start.bench;
        format!(
            "CPU over {wall_s:.1} s: bench {bench:.1} s, postgres processes {pg:.1} s \
             (ended ones not counted), machine busy {:.0} % of its cores, of which others \
             {:.1} s",
            100.0 * busy / (self.total - start.total).max(1e-9),
            (busy - pg - bench).max(0.0)
        )
    }
}

/// Result of a fill through `Store::insert_estimates`.
struct Fill {
    estimates: usize,
    blocks: usize,
    /// Sum of the `insert_estimates` calls' durations, seconds.
    insert_s: f64,
    /// Wall time including the generation of the estimates, seconds.
    wall_s: f64,
    per_call: Lat,
    cpu: String,
}

impl Fill {
    fn line(&self, shape: &str) -> String {
        format!(
            "{} estimates in {} blocks ({shape}): {:.1} s in insert_estimates ({:.1} s wall): \
             {:.0} estimates/s, {:.0} blocks/s; per call p50 / p99 / max {} ms; {}",
            self.estimates,
            self.blocks,
            self.insert_s,
            self.wall_s,
            self.estimates as f64 / self.insert_s,
            self.blocks as f64 / self.insert_s,
            self.per_call.summary(),
            self.cpu
        )
    }
}

/// Writes `len` estimates to every stream of `subjects`, all streams at once, one flush (one
/// block of [`PER_FLUSH`] and one checkpoint per stream) per `insert_estimates` call, as the live
/// writer does.
async fn fill(store: &Store, subjects: &[SubjectInfo], len: usize, layout2: bool) -> Fill {
    let streams: Vec<&StreamInfo> = subjects.iter().flat_map(|s| &s.streams).collect();
    let mut gens: Vec<StreamGen> = streams
        .iter()
        .map(|s| StreamGen::new(s.num as u64 * 7919 + 1, s.base_t, layout2))
        .collect();
    let flushes = len.div_ceil(PER_FLUSH);
    let mut out = Fill {
        estimates: 0,
        blocks: 0,
        insert_s: 0.0,
        wall_s: 0.0,
        per_call: Lat::default(),
        cpu: String::new(),
    };
    let cpu0 = Cpu::now();
    let t_wall = Instant::now();
    let mut next_report = 0.1;
    let mut seg = (Instant::now(), 0usize, 0.0f64);
    for f in 0..flushes {
        let first = f * PER_FLUSH;
        let k = PER_FLUSH.min(len - first);
        let mut blocks = Vec::with_capacity(streams.len());
        let mut cps = Vec::with_capacity(streams.len());
        for (s, g) in streams.iter().zip(gens.iter_mut()) {
            let est: Vec<Packed> = (0..k).map(|_| g.next()).collect();
            let state = g.checkpoint(est.last().expect("k >= 1"));
            cps.push(CheckpointRow {
                stream: s.num,
                seq: (first + k - 1) as i64,
                state,
            });
            blocks.push(BlockWrite {
                stream: s.num,
                subject_id: s.subject_id,
                first_seq: first as i64,
                estimates: est,
            });
        }
        let t = Instant::now();
        store
            .insert_estimates(&blocks, &cps)
            .await
            .expect("insert_estimates");
        let dt = t.elapsed().as_secs_f64();
        out.insert_s += dt;
        out.per_call.push(dt * 1e3);
        out.blocks += blocks.len();
        out.estimates += blocks.len() * k;
        seg.1 += blocks.len() * k;
        seg.2 += dt;
        if (f + 1) as f64 / flushes as f64 >= next_report - 1e-9 {
            println!(
                "  {:>5.1} %: {} estimates, {:.0}/s in insert_estimates over the last {} \
                 ({:.1} s wall)",
                (f + 1) as f64 / flushes as f64 * 100.0,
                out.estimates,
                seg.1 as f64 / seg.2,
                seg.1,
                seg.0.elapsed().as_secs_f64()
            );
            seg = (Instant::now(), 0, 0.0);
            next_report += 0.1;
        }
    }
    out.wall_s = t_wall.elapsed().as_secs_f64();
    out.cpu = Cpu::now().since(&cpu0, out.wall_s);
    out
}

async fn admin(base: &str) -> PgConnection {
    PgConnection::connect(&format!("{base}/postgres"))
        .await
        .unwrap_or_else(|e| panic!("POSETRACK_BENCH_PG={base}: {e}"))
}

async fn drop_db(base: &str, db: &str) {
    let mut c = admin(base).await;
    sqlx::raw_sql(AssertSqlSafe(format!(
        "DROP DATABASE IF EXISTS {db} WITH (FORCE)"
    )))
    .execute(&mut c)
    .await
    .expect("DROP DATABASE");
    c.close().await.ok();
}

async fn create_db(base: &str, db: &str) {
    drop_db(base, db).await;
    let mut c = admin(base).await;
    sqlx::raw_sql(AssertSqlSafe(format!("CREATE DATABASE {db}")))
        .execute(&mut c)
        .await
        .expect("CREATE DATABASE");
    c.close().await.ok();
}

/// Disk of `estimate_blocks`: every partition's table (main fork), TOAST (with its index),
/// indexes, and total (`pg_total_relation_size`), bytes.
#[derive(Clone, Debug, Default)]
struct Disk {
    heap: i64,
    toast: i64,
    index: i64,
    total: i64,
    partitions: Vec<(String, i64)>,
}

async fn disk(pool: &PgPool) -> Disk {
    let rows: Vec<(String, i64, i64, i64, i64)> = sqlx::query_as(
        "SELECT c.relname::TEXT, pg_relation_size(c.oid), \
         COALESCE(pg_total_relation_size(NULLIF(c.reltoastrelid, 0)), 0), \
         pg_indexes_size(c.oid), pg_total_relation_size(c.oid) \
         FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid \
         WHERE i.inhparent = 'estimate_blocks'::regclass ORDER BY 1",
    )
    .fetch_all(pool)
    .await
    .expect("partition sizes");
    let mut d = Disk::default();
    for (name, heap, toast, index, total) in rows {
        d.heap += heap;
        d.toast += toast;
        d.index += index;
        d.total += total;
        d.partitions.push((name, total));
    }
    d
}

/// Prints a query's plan (EXPLAIN output lines, indented).
async fn print_plan(c: &mut PgConnection, sql: &str) {
    let lines: Vec<String> = sqlx::query_scalar(AssertSqlSafe(sql.to_string()))
        .fetch_all(&mut *c)
        .await
        .unwrap_or_else(|e| vec![format!("EXPLAIN failed: {e}")]);
    for l in lines {
        println!("    {l}");
    }
}

/// The clause `Store::track` puts in its queries for one stream's window (see
/// `src/storage/estimates.rs`): `$N` parameters subject, max id, stream, from - 10, from, to; the
/// count adds `$7`, `$8` (from, to) for the blocks wholly inside.
const WINDOW_W: &str = "subject_id = $1 AND id <= $2 AND stream = $3 AND t_first >= $4 AND \
                        t_last >= $5 AND t_first <= $6";
/// The clause of a subject's whole history: subject, max id.
const WHOLE_W: &str = "subject_id = $1 AND id <= $2";

/// The window sum `Store::track` runs to pick the blocks holding the thinned answer, over the
/// blocks of `w` (`total` in range, `max_points`, `short` estimates of the straddling blocks
/// outside the range, the straddling blocks' ids).
fn pick_sql(w: &str, total: i64, max_points: i64, short: i64, straddling: &[i64]) -> String {
    let m = max_points.min(total);
    let span = total - 1;
    let steps = (m - 1).max(1);
    let h = steps / 2;
    let k0 = format!(
        "((GREATEST(GREATEST(cum - n - {short}, 0) * {steps} - {h}, 0) + {span} - 1) / {span})"
    );
    let filter = format!("({k0} < {m} AND ({k0} * {span} + {h}) / {steps} < cum)");
    let ids: Vec<String> = straddling.iter().map(|i| i.to_string()).collect();
    format!(
        "SELECT id, n, cum FROM (SELECT id, n, CAST(SUM(n) OVER (ORDER BY subject_id, t_first, \
         t_last, n, stream, id ROWS UNBOUNDED PRECEDING) AS BIGINT) AS cum FROM estimate_blocks \
         WHERE {w}) AS ranked WHERE {filter} OR id IN ({}) ORDER BY cum",
        if ids.is_empty() {
            "NULL".to_string()
        } else {
            ids.join(", ")
        }
    )
}

/// The count and the pick of one stream's window (see [`WINDOW_W`]).
fn window_sql(total: i64, max_points: i64, short: i64, straddling: &[i64]) -> (String, String) {
    let count = format!(
        "SELECT CAST(COALESCE(SUM(n), 0) AS BIGINT) FROM estimate_blocks WHERE {WINDOW_W} AND \
         (t_first >= $7 AND t_last <= $8)"
    );
    (
        count,
        pick_sql(WINDOW_W, total, max_points, short, straddling),
    )
}

/// Where a subject's whole-history `track` (1,000 points) spends its time: each of its
/// statements run alone through sqlx (prepared, as `Store` runs them) on `reps` random subjects,
/// medians in ms: the max id, the count, the pick (window sum over all the subject's blocks),
/// and the fetch of the picked blocks with their data (256 ids a statement, as `blocks_by_id`).
/// Then `EXPLAIN (ANALYZE, BUFFERS)` of the pick for one subject.
async fn whole_history_parts(pool: &PgPool, subjects: &[SubjectInfo], per_subject: i64, seed: u64) {
    let mut rng = Rng(seed ^ 0x5eed);
    let pick = pick_sql(WHOLE_W, per_subject, 1000, 0, &[]);
    let count = format!(
        "SELECT CAST(COALESCE(SUM(n), 0) AS BIGINT) FROM estimate_blocks WHERE {WHOLE_W} AND TRUE"
    );
    let fetch = format!(
        "SELECT id, stream, first_seq, n, data FROM estimate_blocks WHERE id IN ({})",
        (1..=256)
            .map(|i| format!("${i}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let reps = 21;
    let mut parts = [
        Lat::default(),
        Lat::default(),
        Lat::default(),
        Lat::default(),
    ];
    let mut picked = 0usize;
    let mut bytes = 0usize;
    for _ in 0..reps {
        let subj = &subjects[rng.below(subjects.len())];
        let t = Instant::now();
        let max_id: i64 = sqlx::query_scalar("SELECT MAX(id) FROM estimate_blocks")
            .fetch_one(pool)
            .await
            .expect("max id");
        parts[0].push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let total: i64 = sqlx::query_scalar(AssertSqlSafe(count.clone()))
            .bind(subj.id)
            .bind(max_id)
            .fetch_one(pool)
            .await
            .expect("count");
        parts[1].push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(total, per_subject, "count of subject {}", subj.id);
        let t = Instant::now();
        let rows: Vec<(i64, i64, i64)> = sqlx::query_as(AssertSqlSafe(pick.clone()))
            .bind(subj.id)
            .bind(max_id)
            .fetch_all(pool)
            .await
            .expect("pick");
        parts[2].push(t.elapsed().as_secs_f64() * 1e3);
        picked = rows.len();
        let ids: Vec<i64> = rows.iter().map(|r| r.0).collect();
        let t = Instant::now();
        bytes = 0;
        for chunk in ids.chunks(256) {
            let sql = if chunk.len() == 256 {
                fetch.clone()
            } else {
                format!(
                    "SELECT id, stream, first_seq, n, data FROM estimate_blocks WHERE id IN ({})",
                    (1..=chunk.len())
                        .map(|i| format!("${i}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            let mut q = sqlx::query_as::<_, (i64, i64, i64, i64, Vec<u8>)>(AssertSqlSafe(sql));
            for id in chunk {
                q = q.bind(id);
            }
            for r in q.fetch_all(pool).await.expect("fetch") {
                bytes += r.4.len();
            }
        }
        parts[3].push(t.elapsed().as_secs_f64() * 1e3);
    }
    let med = |l: &Lat| pct(&l.sorted(), 0.5);
    println!(
        "  whole-history track by statement, median of {reps} (ms): max id {:.2}, count {:.2}, \
         pick {:.2} ({picked} blocks returned), fetch of the picked blocks {:.2} ({:.2} MB)",
        med(&parts[0]),
        med(&parts[1]),
        med(&parts[2]),
        med(&parts[3]),
        bytes as f64 / 1e6
    );
    let subj = &subjects[subjects.len() / 2];
    let max_id: i64 = sqlx::query_scalar("SELECT MAX(id) FROM estimate_blocks")
        .fetch_one(pool)
        .await
        .expect("max id");
    let lit = pick
        .replace("$1", &subj.id.to_string())
        .replace("$2", &max_id.to_string());
    println!(
        "  EXPLAIN (ANALYZE, BUFFERS) of the whole-history pick, subject {}:",
        subj.id
    );
    let mut c = pool.acquire().await.expect("connection");
    print_plan(&mut c, &format!("EXPLAIN (ANALYZE, BUFFERS) {lit}")).await;
    // One fetch of `blocks_by_id` (256 of the picked blocks), with its data read: `md5(data)`
    // detoasts every value (EXPLAIN sends nothing, and `length` reads only the TOAST pointer).
    // Every partition's id index is probed, as the query names no partition key.
    let ids: Vec<i64> = sqlx::query_as::<_, (i64, i64, i64)>(AssertSqlSafe(pick.clone()))
        .bind(subj.id)
        .bind(max_id)
        .fetch_all(&mut *c)
        .await
        .expect("pick")
        .into_iter()
        .map(|r| r.0)
        .take(256)
        .collect();
    let list: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
    println!(
        "  EXPLAIN (ANALYZE, BUFFERS) of one fetch of {} picked blocks, subject {} (the data \
         read through md5(), as EXPLAIN does not send them):",
        ids.len(),
        subj.id
    );
    print_plan(
        &mut c,
        &format!(
            "EXPLAIN (ANALYZE, BUFFERS) SELECT id, stream, first_seq, n, md5(data) \
             FROM estimate_blocks WHERE id IN ({})",
            list.join(", ")
        ),
    )
    .await;
}

/// `EXPLAIN (ANALYZE, BUFFERS)` of one stream-window query: its count and its block pick, with
/// literal values, then the count as a prepared statement after six executions (the plan the
/// service's pooled connections use once PostgreSQL may switch to a generic plan).
async fn explain_window(url: &str, s: &StreamInfo, len: usize) {
    let mut c = PgConnection::connect(url).await.expect("connect");
    let max_id: i64 = sqlx::query_scalar("SELECT MAX(id) FROM estimate_blocks")
        .fetch_one(&mut c)
        .await
        .expect("max id");
    let from = t_of(s.base_t, len / 3);
    let to = from + 600.0;
    // The blocks straddling a bound and their estimates outside (as track finds them).
    let edge: Vec<(i64, f64, f64, i64)> = sqlx::query_as(
        "SELECT id, t_first, t_last, n FROM estimate_blocks WHERE subject_id = $1 AND id <= $2 \
         AND stream = $3 AND t_first >= $4 AND t_last >= $5 AND t_first <= $6 \
         AND NOT (t_first >= $5 AND t_last <= $6)",
    )
    .bind(s.subject_id)
    .bind(max_id)
    .bind(s.num)
    .bind(from - 10.0)
    .bind(from)
    .bind(to)
    .fetch_all(&mut c)
    .await
    .expect("edge blocks");
    let total = (0..len)
        .filter(|&i| (from..=to).contains(&t_of(s.base_t, i)))
        .count() as i64;
    // Estimates of the straddling blocks outside the window (a block holds consecutive seqs,
    // t_first to t_last).
    let mut short = 0i64;
    for &(_, tf, tl, n) in &edge {
        let inside = (0..len)
            .map(|i| t_of(s.base_t, i))
            .filter(|t| (tf..=tl).contains(t) && (from..=to).contains(t))
            .count() as i64;
        short += n - inside;
    }
    let ids: Vec<i64> = edge.iter().map(|e| e.0).collect();
    let (count, pick) = window_sql(total, 1000, short, &ids);
    let lit = |sql: &str, with_bounds: bool| {
        let mut q = sql
            .replace("$1", &s.subject_id.to_string())
            .replace("$2", &max_id.to_string())
            .replace("$3", &s.num.to_string())
            .replace("$4", &format!("{:?}", from - 10.0))
            .replace("$5", &format!("{from:?}"))
            .replace("$6", &format!("{to:?}"));
        if with_bounds {
            q = q
                .replace("$7", &format!("{from:?}"))
                .replace("$8", &format!("{to:?}"));
        }
        q
    };
    println!(
        "  EXPLAIN (ANALYZE, BUFFERS) of stream {} ({}), window [{from:.2}, {to:.2}] s, {total} \
         estimates in range, {} straddling blocks; the count:",
        s.id,
        s.num,
        edge.len()
    );
    print_plan(
        &mut c,
        &format!("EXPLAIN (ANALYZE, BUFFERS) {}", lit(&count, true)),
    )
    .await;
    println!("  the block pick (window sum):");
    print_plan(
        &mut c,
        &format!("EXPLAIN (ANALYZE, BUFFERS) {}", lit(&pick, false)),
    )
    .await;
    let prep = format!(
        "PREPARE pt_bench_count (BIGINT, BIGINT, BIGINT, DOUBLE PRECISION, DOUBLE PRECISION, \
         DOUBLE PRECISION, DOUBLE PRECISION, DOUBLE PRECISION) AS {count}"
    );
    sqlx::raw_sql(AssertSqlSafe(prep))
        .execute(&mut c)
        .await
        .expect("PREPARE");
    let args = format!(
        "({}, {max_id}, {}, {:?}, {from:?}, {to:?}, {from:?}, {to:?})",
        s.subject_id,
        s.num,
        from - 10.0
    );
    for _ in 0..6 {
        sqlx::raw_sql(AssertSqlSafe(format!("EXECUTE pt_bench_count {args}")))
            .execute(&mut c)
            .await
            .expect("EXECUTE");
    }
    println!("  the count as a prepared statement, after six executions:");
    print_plan(
        &mut c,
        &format!("EXPLAIN (ANALYZE, BUFFERS) EXECUTE pt_bench_count {args}"),
    )
    .await;
    c.close().await.ok();
}

/// What one size measured.
struct Measured {
    estimates: usize,
    blocks: i64,
    subjects: usize,
    streams: usize,
    vacuum_s: f64,
    disk: Disk,
    last60: Lat,
    whole: Lat,
    window: Lat,
    latest: Lat,
    /// Totals seen (min, max) per shape.
    totals: [(usize, usize); 3],
    wrong: usize,
}

/// Checks a `track` answer against the generator: `expect` are the (stream, seq) of every
/// estimate in range, in time order; the answer must have their count as total and exactly the
/// thinned picks. Returns a description of the first difference.
fn check(
    total: usize,
    rows: &[EstimateRow],
    max_points: usize,
    expect_total: usize,
    expect: impl Fn(usize) -> (String, i64),
) -> Option<String> {
    if total != expect_total {
        return Some(format!("total {total}, expected {expect_total}"));
    }
    let idx = downsample_indices(expect_total, max_points);
    if rows.len() != idx.len() {
        return Some(format!("{} rows, expected {}", rows.len(), idx.len()));
    }
    for (r, &i) in rows.iter().zip(&idx) {
        let (sid, seq) = expect(i);
        if r.stream_id != sid || r.seq != seq {
            return Some(format!(
                "pick {i}: got {} seq {}, expected {sid} seq {seq}",
                r.stream_id, r.seq
            ));
        }
    }
    None
}

/// The first seq of a stream with `t >= from` and the count with `from <= t <= to`.
fn seq_range(base: f64, len: usize, from: f64, to: f64) -> (usize, usize) {
    let first = (0..len).find(|&i| t_of(base, i) >= from).unwrap_or(len);
    let n = (first..len).take_while(|&i| t_of(base, i) <= to).count();
    (first, n)
}

async fn measure(
    store: &Store,
    pool: &PgPool,
    url: &str,
    subjects: &[SubjectInfo],
    len: usize,
    rounds: usize,
    seed: u64,
) -> Measured {
    let t = Instant::now();
    sqlx::raw_sql("VACUUM ANALYZE")
        .execute(pool)
        .await
        .expect("VACUUM ANALYZE");
    let vacuum_s = t.elapsed().as_secs_f64();
    let (blocks, estimates): (i64, i64) =
        sqlx::query_as("SELECT COUNT(*), CAST(COALESCE(SUM(n), 0) AS BIGINT) FROM estimate_blocks")
            .fetch_one(pool)
            .await
            .expect("count");
    let d = disk(pool).await;
    let mpm = |b: i64| b as f64 / 1e6 / (estimates as f64 / 1e6);
    println!(
        "  VACUUM ANALYZE {vacuum_s:.1} s; {estimates} estimates in {blocks} blocks; \
         estimate_blocks {:.1} MB = {:.1} MB per million estimates (table {:.1}, TOAST {:.1}, \
         indexes {:.1}, other forks {:.1})",
        d.total as f64 / 1e6,
        mpm(d.total),
        mpm(d.heap),
        mpm(d.toast),
        mpm(d.index),
        mpm(d.total - d.heap - d.toast - d.index)
    );
    for (name, bytes) in &d.partitions {
        println!("    {name}: {:.1} MB", *bytes as f64 / 1e6);
    }
    // Each index of the parent, summed over its partitions' indexes (attached to it).
    let by_parent: Vec<(String, i64)> = sqlx::query_as(
        "SELECT p.relname::TEXT, CAST(SUM(pg_relation_size(i.inhrelid)) AS BIGINT) \
         FROM pg_inherits i JOIN pg_class p ON p.oid = i.inhparent \
         JOIN pg_index x ON x.indexrelid = p.oid \
         WHERE x.indrelid = 'estimate_blocks'::regclass GROUP BY 1 ORDER BY 1",
    )
    .fetch_all(pool)
    .await
    .expect("index sizes");
    for (k, b) in &by_parent {
        println!("    index {k}: {:.1} MB per million estimates", mpm(*b));
    }

    let all_streams: Vec<&StreamInfo> = subjects.iter().flat_map(|s| &s.streams).collect();
    explain_window(url, all_streams[all_streams.len() / 2], len).await;
    let per_subject = len * subjects[0].streams.len();
    whole_history_parts(pool, subjects, per_subject as i64, seed).await;
    let mut rng = Rng(seed);
    let (mut last60, mut whole, mut window) = (Lat::default(), Lat::default(), Lat::default());
    let mut totals = [(usize::MAX, 0usize); 3];
    let mut wrong = 0usize;
    let mut note = |shape: usize, total: usize, err: Option<String>, what: &str| {
        totals[shape].0 = totals[shape].0.min(total);
        totals[shape].1 = totals[shape].1.max(total);
        if let Some(e) = err {
            wrong += 1;
            if wrong <= 10 {
                println!("  WRONG ANSWER ({what}): {e}");
            }
        }
    };
    let warmup = 5;
    let mut cpu0 = Cpu::now();
    let mut t_rounds = Instant::now();
    for round in 0..rounds + warmup {
        if round == warmup {
            cpu0 = Cpu::now();
            t_rounds = Instant::now();
        }
        let timed = round >= warmup;
        // A subject's last 60 s.
        let subj = &subjects[rng.below(subjects.len())];
        let last = subj.streams.last().expect("streams");
        let t_end = t_of(last.base_t, len - 1);
        let from = t_end - 60.0;
        let (first, n) = seq_range(last.base_t, len, from, f64::INFINITY);
        let t = Instant::now();
        let (total, rows) = store
            .track(subj.id, None, Some(from), None, 1000)
            .await
            .expect("track");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if timed {
            last60.push(ms);
            let err = check(total, &rows, 1000, n, |i| {
                (last.id.clone(), (first + i) as i64)
            });
            note(0, total, err, &format!("subject {} last 60 s", subj.id));
        }
        // A subject's whole history, 1,000 points.
        let subj = &subjects[rng.below(subjects.len())];
        let t = Instant::now();
        let (total, rows) = store
            .track(subj.id, None, None, None, 1000)
            .await
            .expect("track");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if timed {
            whole.push(ms);
            let err = check(total, &rows, 1000, per_subject, |i| {
                (subj.streams[i / len].id.clone(), (i % len) as i64)
            });
            note(1, total, err, &format!("subject {} whole history", subj.id));
        }
        // One stream's 10-minute window, 1,000 points.
        let subj = &subjects[rng.below(subjects.len())];
        let s = &subj.streams[rng.below(subj.streams.len())];
        let dur = (len - 1) as f64 * DT;
        let from = if dur > 600.0 {
            s.base_t + rng.unit() * (dur - 600.0)
        } else {
            s.base_t - 1.0
        };
        let to = from + 600.0;
        let (first, n) = seq_range(s.base_t, len, from, to);
        let t = Instant::now();
        let (total, rows) = store
            .track(subj.id, Some(&s.id), Some(from), Some(to), 1000)
            .await
            .expect("track");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if timed {
            window.push(ms);
            let err = check(total, &rows, 1000, n, |i| {
                (s.id.clone(), (first + i) as i64)
            });
            note(2, total, err, &format!("stream {} 10 min window", s.id));
        }
    }
    println!(
        "  the {rounds} timed rounds (3 queries each, with the checks): {}",
        Cpu::now().since(&cpu0, t_rounds.elapsed().as_secs_f64())
    );
    let mut latest = Lat::default();
    for _ in 0..20 {
        let t = Instant::now();
        let l = store.latest_estimates().await.expect("latest_estimates");
        latest.push(t.elapsed().as_secs_f64() * 1e3);
        if l.len() != subjects.len() {
            println!(
                "  WRONG ANSWER (latest_estimates): {} positions for {} subjects",
                l.len(),
                subjects.len()
            );
            wrong += 1;
        }
    }
    println!(
        "  track over {rounds} rounds, p50 / p99 / max ms: last 60 s {} (totals {}-{}); \
         whole history {} ({}-{}); stream 10 min {} ({}-{}); latest_estimates (20) {}; \
         wrong answers {wrong}",
        last60.summary(),
        totals[0].0,
        totals[0].1,
        whole.summary(),
        totals[1].0,
        totals[1].1,
        window.summary(),
        totals[2].0,
        totals[2].1,
        latest.summary()
    );
    Measured {
        estimates: estimates as usize,
        blocks,
        subjects: subjects.len(),
        streams: all_streams.len(),
        vacuum_s,
        disk: d,
        last60,
        whole,
        window,
        latest,
        totals,
        wrong,
    }
}

/// Copies the first size's blocks (ids up to `base_max_id`) onto `copy`'s new subjects and
/// streams, in the database, with `written_at` (the partition key) the given one or, for `None`,
/// the column's default (now); marks the new streams written as the originals are. Returns the
/// INSERT's duration, seconds.
async fn copy_generation(
    pool: &PgPool,
    base: &[SubjectInfo],
    copy: &[SubjectInfo],
    base_max_id: i64,
    written_at: Option<i64>,
) -> f64 {
    let map: Vec<String> = base
        .iter()
        .flat_map(|s| &s.streams)
        .zip(copy.iter().flat_map(|s| &s.streams))
        .map(|(o, c)| format!("({}, {}, {})", o.num, c.num, c.subject_id))
        .collect();
    let values = map.join(", ");
    let (col, val) = match written_at {
        Some(ms) => (", written_at", format!(", CAST({ms} AS BIGINT)")),
        None => ("", String::new()),
    };
    let t = Instant::now();
    sqlx::query(AssertSqlSafe(format!(
        "INSERT INTO estimate_blocks (stream, first_seq, n, subject_id, t_first, t_last, data{col}) \
         SELECT m.ns, b.first_seq, b.n, m.nj, b.t_first, b.t_last, b.data{val} \
         FROM estimate_blocks b JOIN (VALUES {values}) AS m (os, ns, nj) ON b.stream = m.os \
         WHERE b.id <= {base_max_id}"
    )))
    .execute(pool)
    .await
    .expect("INSERT ... SELECT");
    let insert_s = t.elapsed().as_secs_f64();
    sqlx::query(AssertSqlSafe(format!(
        "UPDATE streams s SET durable_seq = o.durable_seq, checkpoint = o.checkpoint, \
         updated_at = $1 FROM streams o, (VALUES {values}) AS m (os, ns, nj) \
         WHERE o.num = m.os AND s.num = m.ns"
    )))
    .bind(now_ms())
    .execute(pool)
    .await
    .expect("UPDATE streams");
    insert_s
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let base = env_str("POSETRACK_BENCH_PG", "postgres://postgres@127.0.0.1:5432")
        .trim_end_matches('/')
        .to_string();
    let db = env_str("POSETRACK_BENCH_DB", "pt_bench_history");
    assert!(
        db.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_'),
        "POSETRACK_BENCH_DB={db}: lower-case letters, digits and _ only"
    );
    let sizes: Vec<usize> = env_str("POSETRACK_BENCH_ESTIMATES", "10000000,100000000")
        .split(',')
        .map(|s| {
            s.trim()
                .replace('_', "")
                .parse()
                .unwrap_or_else(|_| panic!("POSETRACK_BENCH_ESTIMATES: {s:?} is not a number"))
        })
        .collect();
    let n_subjects = env_usize("POSETRACK_BENCH_SUBJECTS", 10);
    let sessions = env_usize("POSETRACK_BENCH_SESSIONS", 10);
    let rounds = env_usize("POSETRACK_BENCH_QUERIES", 200);
    let rate_n = env_usize("POSETRACK_BENCH_RATE_ESTIMATES", 2_000_000);
    let layout2 = match env_usize("POSETRACK_BENCH_LAYOUT", 2) {
        1 => false,
        2 => true,
        l => panic!("POSETRACK_BENCH_LAYOUT={l}: 1 or 2"),
    };
    let keep = std::env::var("POSETRACK_BENCH_KEEP").is_ok_and(|v| v == "1");
    let spread = match env_usize("POSETRACK_BENCH_SPREAD_DAYS", 1) {
        0 => false,
        1 => true,
        v => panic!("POSETRACK_BENCH_SPREAD_DAYS={v}: 0 or 1"),
    };
    let streams_n = n_subjects * sessions;
    let first = sizes[0];
    assert!(
        first.is_multiple_of(streams_n * PER_FLUSH),
        "the first size ({first}) must be a multiple of {} (streams x {PER_FLUSH})",
        streams_n * PER_FLUSH
    );
    for &s in &sizes[1..] {
        assert!(
            s.is_multiple_of(first) && s > first,
            "every size must be a larger multiple of the first ({first}); {s} is not"
        );
    }
    let len = first / streams_n;

    // The server.
    {
        let mut c = admin(&base).await;
        let version: String = sqlx::query_scalar("SELECT version()")
            .fetch_one(&mut c)
            .await
            .expect("version");
        println!("server: {version}");
        for name in [
            "shared_buffers",
            "work_mem",
            "effective_cache_size",
            "synchronous_commit",
            "wal_level",
            "max_wal_size",
            "jit",
        ] {
            let v: String = sqlx::query_scalar(AssertSqlSafe(format!("SHOW {name}")))
                .fetch_one(&mut c)
                .await
                .unwrap_or_else(|e| e.to_string());
            print!("{name} = {v}; ");
        }
        println!();
        c.close().await.ok();
    }
    println!(
        "layout {} ({} bytes a record); sizes {sizes:?}; base set {n_subjects} subjects x \
         {sessions} streams x {len} estimates; copies {}",
        if layout2 { 2 } else { 1 },
        if layout2 { 85 } else { 45 },
        if spread {
            "each in an earlier day's partition (copy g written g days ago)"
        } else {
            "in today's partition"
        }
    );

    // 1. Insert rate with 1,000 streams per flush, in a database of its own.
    let mut rate = None;
    if rate_n > 0 {
        let (rs, rj) = (100usize, 10usize);
        let rlen = rate_n / (rs * rj);
        let rdb = format!("{db}_rate");
        create_db(&base, &rdb).await;
        let store = Store::open(&format!("{base}/{rdb}"))
            .await
            .expect("Store::open");
        // All 1,000 streams live at once: the same stream time for every session.
        let mut subj = make_subjects(&store, rs, rj, rlen, "rate").await;
        for s in &mut subj {
            for st in &mut s.streams {
                st.base_t = 0.0;
            }
        }
        println!(
            "\n== insert rate, {} streams per flush ({rs} subjects x {rj}), {rlen} estimates each",
            rs * rj
        );
        let f = fill(&store, &subj, rlen, layout2).await;
        let shape = format!(
            "{} streams per call, {PER_FLUSH} estimates a block, one checkpoint per stream",
            rs * rj
        );
        println!("  {}", f.line(&shape));
        store.close().await;
        drop_db(&base, &rdb).await;
        rate = Some((f, shape));
    }

    // 2. The first size through insert_estimates.
    create_db(&base, &db).await;
    let url = format!("{base}/{db}");
    let store = Store::open(&url).await.expect("Store::open");
    let pool = PgPool::connect(&url).await.expect("connect");
    let base_set = make_subjects(&store, n_subjects, sessions, len, "g0").await;
    println!(
        "\n== {first} estimates through Store::insert_estimates: {streams_n} streams per call \
         ({n_subjects} subjects x {sessions} streams, consecutive in stream time), {PER_FLUSH} \
         estimates a block"
    );
    let f0 = fill(&store, &base_set, len, layout2).await;
    let shape0 = format!(
        "{streams_n} streams per call, {PER_FLUSH} estimates a block, one checkpoint per stream"
    );
    println!("  {}", f0.line(&shape0));
    let stats: (f64, f64, f64) = sqlx::query_as(
        "SELECT AVG(n)::FLOAT8, AVG(octet_length(data))::FLOAT8, AVG(pg_column_size(data))::FLOAT8 \
         FROM estimate_blocks",
    )
    .fetch_one(&pool)
    .await
    .expect("block stats");
    println!(
        "  blocks: {:.1} estimates, {:.0} bytes of data, {:.0} bytes stored (pg_column_size) \
         on average",
        stats.0, stats.1, stats.2
    );
    let base_max_id: i64 = sqlx::query_scalar("SELECT MAX(id) FROM estimate_blocks")
        .fetch_one(&pool)
        .await
        .expect("max id");
    let mut all = base_set.clone();
    let mut results: Vec<(String, Measured)> = Vec::new();
    println!("\n== measured at {first}");
    let m = measure(&store, &pool, &url, &all, len, rounds, 1).await;
    results.push((format!("{:.0} M", first as f64 / 1e6), m));

    // 3. Larger sizes, generated in the database.
    let mut gens: Vec<(usize, f64, f64)> = Vec::new(); // (estimates, insert s, wall s)
    let mut generation = 1usize;
    for &size in &sizes[1..] {
        println!("\n== growing to {size} in the database (copies of the first {first})");
        let mut copied = 0usize;
        let mut insert_s = 0.0;
        let cpu0 = Cpu::now();
        let t_wall = Instant::now();
        while all.len() * len * sessions < size {
            let copy =
                make_subjects(&store, n_subjects, sessions, len, &format!("g{generation}")).await;
            // Copy g written g days ago (its day's partition made by the service's own upkeep),
            // or today with the rest.
            let written_at = spread.then(|| {
                let day = now_ms().div_euclid(DAY_MS) - generation as i64;
                day * DAY_MS + DAY_MS / 2
            });
            if let Some(ms) = written_at {
                store.upkeep(ms, None).await.expect("upkeep (partitions)");
            }
            let s = copy_generation(&pool, &base_set, &copy, base_max_id, written_at).await;
            insert_s += s;
            copied += first;
            println!(
                "  copy {generation}: {first} estimates in {s:.1} s ({:.0}/s), {} stored",
                first as f64 / s,
                all.len() * len * sessions + first
            );
            all.extend(copy);
            generation += 1;
        }
        let wall = t_wall.elapsed().as_secs_f64();
        println!(
            "  generated {copied} estimates in {insert_s:.1} s of INSERT ... SELECT ({:.0}/s; \
             {wall:.1} s wall with the subjects and streams); {}",
            copied as f64 / insert_s,
            Cpu::now().since(&cpu0, wall)
        );
        gens.push((copied, insert_s, wall));
        println!("\n== measured at {size}");
        let m = measure(&store, &pool, &url, &all, len, rounds, size as u64).await;
        results.push((format!("{:.0} M", size as f64 / 1e6), m));
    }

    // Summary.
    println!("\n== summary (PostgreSQL; track latencies p50 / p99 ms over {rounds} queries)\n");
    if let Some((f, shape)) = &rate {
        println!(
            "insert rate, {shape}: {:.0} estimates/s, {:.0} blocks/s ({} estimates; per call \
             p50 / p99 / max {} ms)",
            f.estimates as f64 / f.insert_s,
            f.blocks as f64 / f.insert_s,
            f.estimates,
            f.per_call.summary()
        );
    }
    println!(
        "insert rate, {shape0}: {:.0} estimates/s, {:.0} blocks/s ({} estimates; per call \
         p50 / p99 / max {} ms)",
        f0.estimates as f64 / f0.insert_s,
        f0.blocks as f64 / f0.insert_s,
        f0.estimates,
        f0.per_call.summary()
    );
    for (copied, s, wall) in &gens {
        println!(
            "in-database generation (INSERT ... SELECT, not the service's path): {copied} \
             estimates at {:.0}/s ({wall:.0} s wall)",
            *copied as f64 / s
        );
    }
    let mut head = "| figure |".to_string();
    let mut sep = "|---|".to_string();
    for (label, _) in &results {
        head.push_str(&format!(" {label} |"));
        sep.push_str("---|");
    }
    println!("\n{head}\n{sep}");
    type Row = Box<dyn Fn(&Measured) -> String>;
    let mpm = |m: &Measured, b: i64| b as f64 / (m.estimates as f64 / 1e6) / 1e6;
    let rows: Vec<(&str, Row)> = vec![
        (
            "estimates / blocks / subjects / streams",
            Box::new(|m: &Measured| {
                format!(
                    "{} / {} / {} / {}",
                    m.estimates, m.blocks, m.subjects, m.streams
                )
            }),
        ),
        (
            "disk, MB per million estimates (all partitions, table + TOAST + indexes)",
            Box::new(move |m: &Measured| format!("{:.1}", mpm(m, m.disk.total))),
        ),
        (
            "of which table / TOAST / indexes",
            Box::new(move |m: &Measured| {
                format!(
                    "{:.1} / {:.1} / {:.1}",
                    mpm(m, m.disk.heap),
                    mpm(m, m.disk.toast),
                    mpm(m, m.disk.index)
                )
            }),
        ),
        (
            "VACUUM ANALYZE, s",
            Box::new(|m: &Measured| format!("{:.1}", m.vacuum_s)),
        ),
        (
            "track: subject's last 60 s, 1,000 points",
            Box::new(|m: &Measured| {
                format!(
                    "{} ({} in range)",
                    m.last60.p50_p99(),
                    if m.totals[0].0 == m.totals[0].1 {
                        m.totals[0].0.to_string()
                    } else {
                        format!("{}-{}", m.totals[0].0, m.totals[0].1)
                    }
                )
            }),
        ),
        (
            "track: subject's whole history, 1,000 points",
            Box::new(|m: &Measured| format!("{} ({} in range)", m.whole.p50_p99(), m.totals[1].1)),
        ),
        (
            "track: one stream's 10-minute window, 1,000 points",
            Box::new(|m: &Measured| {
                format!(
                    "{} ({}-{} in range)",
                    m.window.p50_p99(),
                    m.totals[2].0,
                    m.totals[2].1
                )
            }),
        ),
        (
            "latest_estimates (every subject), 20 calls",
            Box::new(|m: &Measured| m.latest.p50_p99()),
        ),
        (
            "wrong answers",
            Box::new(|m: &Measured| m.wrong.to_string()),
        ),
    ];
    for (label, f) in &rows {
        let mut line = format!("| {label} |");
        for (_, m) in &results {
            line.push_str(&format!(" {} |", f(m)));
        }
        println!("{line}");
    }

    store.close().await;
    pool.close().await;
    if keep {
        println!("\ndatabase kept: {url}");
    } else {
        drop_db(&base, &db).await;
        println!("\ndatabase {db} dropped");
    }
}
