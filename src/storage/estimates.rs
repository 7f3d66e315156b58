//! Streams and their estimates, stored in blocks.
//!
//! A block is one row of `estimate_blocks`: consecutive seqs of one stream (at most
//! [`MAX_BLOCK`] estimates spanning at most [`MAX_BLOCK_SPAN_S`] of stream time), packed
//! little-endian in `data`, in one of two record layouts:
//!
//! | bytes | field | layout |
//! |---|---|---|
//! | 0..40 | `t`, `x`, `y`, `z`, `heading` (f64) | 1 and 2 |
//! | 40..44 | `cluster` (u32; `u32::MAX` for none) | 1 and 2 |
//! | 44 | flags: bit 0 `gap`; layout 2 also bit 1 `novel` | 1 and 2 |
//! | 45..69 | `cov` `[xx, xy, yy]` (f64, m^2) | 2 |
//! | 69..77 | `sigma_m` (f64) | 2 |
//! | 77..85 | `novelty` (f64) | 2 |
//!
//! Layout 1 ([`RECORD`], 45 bytes) is every block written before estimates carried their
//! uncertainty; it reads back with zero `cov`, `sigma_m` and `novelty` and `novel` false, which
//! is what the tracker gives for a model without an error model. Layout 2 ([`RECORD_V2`], 85
//! bytes) carries the uncertainty. A block's layout is told by its length (`n * 45` or `n * 85`
//! bytes, never both for `n >= 1`), so no column or migration is needed and old databases read
//! as they are; a block whose estimates all have zero uncertainty is still written in layout 1.
//!
//! seq is `first_seq + i`. The values are the f64 bits the gateway was sent, so a stored estimate
//! is bit-identical to the answer. Per estimate that is 45 or 85 bytes of data plus a share of
//! one row and two index entries per block (see BENCHMARKS.md for the measured disk per estimate).

use super::{Result, Store, StoreError, Tx, now_ms, on_pool, on_tx, placeholders};
use crate::core::metrics::downsample_indices;
use serde::{Deserialize, Serialize};
use sqlx::AssertSqlSafe;
use std::collections::HashMap;

/// Bytes per packed estimate in layout 1 (no uncertainty).
pub const RECORD: usize = 45;
/// Bytes per packed estimate in layout 2 (with the uncertainty).
pub const RECORD_V2: usize = 85;
/// Estimates per block at most (the `n` check of the table).
pub const MAX_BLOCK: usize = 256;
/// Stream time one block spans at most, seconds. A history query with a lower time bound
/// `from` reads the blocks with `t_first >= from - MAX_BLOCK_SPAN_S`, an index range.
pub const MAX_BLOCK_SPAN_S: f64 = 10.0;

/// One stored estimate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EstimateRow {
    pub stream_id: String,
    pub seq: i64,
    pub subject_id: i64,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub heading: f64,
    pub cluster: Option<i64>,
    pub gap: bool,
    /// Horizontal position covariance `[xx, xy, yy]`, m^2 (zeros in a layout-1 block).
    pub cov: [f64; 3],
    /// Radial RMS horizontal error, metres.
    pub sigma_m: f64,
    /// Distance to the nearest centre over that cluster's RMS member distance.
    pub novelty: f64,
    /// `novelty` above the model's threshold.
    pub novel: bool,
}

/// An estimate's values as a block stores them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Packed {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub heading: f64,
    pub cluster: Option<u32>,
    pub gap: bool,
    pub cov: [f64; 3],
    pub sigma_m: f64,
    pub novelty: f64,
    pub novel: bool,
}

impl Packed {
    /// Whether the estimate carries no uncertainty (every bit of it zero: `-0.0` counts as
    /// uncertainty, so that layout 1 never loses a bit).
    fn without_uncertainty(&self) -> bool {
        !self.novel
            && self
                .cov
                .iter()
                .chain([&self.sigma_m, &self.novelty])
                .all(|v| v.to_bits() == 0)
    }

    fn write(&self, out: &mut Vec<u8>, layout2: bool) {
        for v in [self.t, self.x, self.y, self.z, self.heading] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.cluster.unwrap_or(u32::MAX).to_le_bytes());
        out.push(self.gap as u8 | ((self.novel as u8) << 1));
        if layout2 {
            for v in [
                self.cov[0],
                self.cov[1],
                self.cov[2],
                self.sigma_m,
                self.novelty,
            ] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
    }

    /// One record of either layout (`b` is [`RECORD`] or [`RECORD_V2`] bytes).
    fn read(b: &[u8]) -> Packed {
        let f = |i: usize| f64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
        let c = u32::from_le_bytes(b[40..44].try_into().expect("4 bytes"));
        let layout2 = b.len() == RECORD_V2;
        let g = |i: usize| if layout2 { f(i) } else { 0.0 };
        Packed {
            t: f(0),
            x: f(8),
            y: f(16),
            z: f(24),
            heading: f(32),
            cluster: (c != u32::MAX).then_some(c),
            gap: b[44] & 1 != 0,
            cov: [g(45), g(53), g(61)],
            sigma_m: g(69),
            novelty: g(77),
            novel: layout2 && b[44] & 2 != 0,
        }
    }
}

/// Packs estimates for a block's `data`: layout 2 when any of them carries uncertainty, else
/// layout 1 (see the module's documentation).
pub fn encode(estimates: &[Packed]) -> Vec<u8> {
    let layout2 = !estimates.iter().all(Packed::without_uncertainty);
    let record = if layout2 { RECORD_V2 } else { RECORD };
    let mut out = Vec::with_capacity(estimates.len() * record);
    for e in estimates {
        e.write(&mut out, layout2);
    }
    out
}

/// Unpacks a block's `data` (`n` estimates, either layout).
pub fn decode(data: &[u8], n: usize) -> Result<Vec<Packed>> {
    let record = if n > 0 && data.len() == n * RECORD_V2 {
        RECORD_V2
    } else if data.len() == n * RECORD {
        RECORD
    } else {
        return Err(StoreError::Conflict(format!(
            "an estimate block holds {} bytes for {n} estimates",
            data.len()
        )));
    };
    Ok(data.chunks_exact(record).map(Packed::read).collect())
}

/// Consecutive estimates of one stream to store as one block (`estimates` is not empty, at most
/// [`MAX_BLOCK`] long and spans at most [`MAX_BLOCK_SPAN_S`]; the writer cuts blocks so).
#[derive(Clone, Debug, PartialEq)]
pub struct BlockWrite {
    /// The stream's `num`.
    pub stream: i64,
    pub subject_id: i64,
    pub first_seq: i64,
    pub estimates: Vec<Packed>,
}

/// A stream's tracker checkpoint, written with its estimates up to `seq`.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointRow {
    /// The stream's `num`.
    pub stream: i64,
    pub seq: i64,
    pub state: String,
}

/// A stream row.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamRow {
    pub id: String,
    /// The stream's small integer key (estimate blocks refer to it).
    pub num: i64,
    pub subject_id: i64,
    pub model_version: i64,
    pub closed: bool,
    /// What `open` asked for (JSON), `None` for streams opened before schema version 2.
    pub initial: Option<String>,
    /// Every estimate with `seq <= durable_seq` is stored; -1 when none is.
    pub durable_seq: i64,
    /// The tracker's state after estimate `durable_seq` (JSON), where one was written.
    pub checkpoint: Option<String>,
}

fn est_row(stream_id: &str, subject_id: i64, seq: i64, p: &Packed) -> EstimateRow {
    EstimateRow {
        stream_id: stream_id.to_string(),
        seq,
        subject_id,
        t: p.t,
        x: p.x,
        y: p.y,
        z: p.z,
        heading: p.heading,
        cluster: p.cluster.map(i64::from),
        gap: p.gap,
        cov: p.cov,
        sigma_m: p.sigma_m,
        novelty: p.novelty,
        novel: p.novel,
    }
}

/// A bound parameter of a query built at run time.
#[derive(Clone, Copy, Debug)]
enum Param {
    I(i64),
    F(f64),
}

/// Binds `$ps` (a slice of [`Param`]) to the query `$q`, in order.
macro_rules! bind_params {
    ($q:expr, $ps:expr) => {{
        let mut q = $q;
        for p in $ps {
            q = match *p {
                Param::I(v) => q.bind(v),
                Param::F(v) => q.bind(v),
            };
        }
        q
    }};
}

/// Where a history query reads: `subject_id`, optionally one stream, optionally `from <= t <= to`.
struct Range {
    subject_id: i64,
    stream: Option<i64>,
    from: Option<f64>,
    to: Option<f64>,
    max_id: i64,
}

impl Range {
    /// The WHERE clause (only the bounds that are given, so the database uses the index range)
    /// and its parameters, `$1` on.
    fn clause(&self) -> (String, Vec<Param>) {
        let mut w = String::from("subject_id = $1 AND id <= $2");
        let mut ps = vec![Param::I(self.subject_id), Param::I(self.max_id)];
        if let Some(s) = self.stream {
            ps.push(Param::I(s));
            w.push_str(&format!(" AND stream = ${}", ps.len()));
        }
        if let Some(f) = self.from {
            ps.push(Param::F(f - MAX_BLOCK_SPAN_S));
            ps.push(Param::F(f));
            w.push_str(&format!(
                " AND t_first >= ${} AND t_last >= ${}",
                ps.len() - 1,
                ps.len()
            ));
        }
        if let Some(t) = self.to {
            ps.push(Param::F(t));
            w.push_str(&format!(" AND t_first <= ${}", ps.len()));
        }
        (w, ps)
    }

    /// The condition of a block wholly in range (only the given bounds), its parameters numbered
    /// after the clause's `after`.
    fn interior(&self, after: usize) -> (String, Vec<Param>) {
        let (a, b) = (after + 1, after + 2);
        match (self.from, self.to) {
            (None, None) => ("TRUE".into(), vec![]),
            (Some(f), None) => (format!("t_first >= ${a}"), vec![Param::F(f)]),
            (None, Some(t)) => (format!("t_last <= ${a}"), vec![Param::F(t)]),
            (Some(f), Some(t)) => (
                format!("(t_first >= ${a} AND t_last <= ${b})"),
                vec![Param::F(f), Param::F(t)],
            ),
        }
    }

    fn contains(&self, t: f64) -> bool {
        self.from.is_none_or(|f| t >= f) && self.to.is_none_or(|to| t <= to)
    }
}

/// A `streams` row as stored.
#[derive(sqlx::FromRow)]
struct StreamRecord {
    id: String,
    num: i64,
    subject_id: i64,
    model_version: i64,
    closed: bool,
    initial: Option<String>,
    durable_seq: i64,
    checkpoint: Option<String>,
}

impl From<StreamRecord> for StreamRow {
    fn from(r: StreamRecord) -> StreamRow {
        StreamRow {
            id: r.id,
            num: r.num,
            subject_id: r.subject_id,
            model_version: r.model_version,
            closed: r.closed,
            initial: r.initial,
            durable_seq: r.durable_seq,
            checkpoint: r.checkpoint,
        }
    }
}

/// The last block of a stream: (stream id, model version, subject, first_seq, n, data).
type LastBlock = (String, i64, i64, i64, i64, Vec<u8>);

fn last_of(b: LastBlock) -> Result<(EstimateRow, i64)> {
    let (id, version, subject_id, first, n, data) = b;
    let e = decode(&data, n as usize)?;
    let last = e.last().expect("n >= 1");
    Ok((est_row(&id, subject_id, first + n - 1, last), version))
}

impl Store {
    /// A new stream; `initial` is what `open` asked for (JSON). Returns its `num`.
    pub async fn insert_stream(
        &self,
        id: &str,
        subject_id: i64,
        model_version: i64,
        initial: &str,
    ) -> Result<i64> {
        // SQLite numbers under its write lock; PostgreSQL's `num` is an identity column (two
        // replicas may insert at once).
        let sql = match self.pool {
            super::Pool::Sqlite(_) => {
                "INSERT INTO streams (id, subject_id, model_version, created_at, initial, num) \
                 VALUES ($1, $2, $3, $4, $5, (SELECT COALESCE(MAX(num), 0) + 1 FROM streams)) \
                 RETURNING num"
            }
            super::Pool::Postgres(_) => {
                "INSERT INTO streams (id, subject_id, model_version, created_at, initial) \
                 VALUES ($1, $2, $3, $4, $5) RETURNING num"
            }
        };
        let num: i64 = on_pool!(self, p => sqlx::query_scalar(sql)
            .bind(id)
            .bind(subject_id)
            .bind(model_version)
            .bind(now_ms())
            .bind(initial)
            .fetch_one(p)
            .await)?;
        Ok(num)
    }

    pub async fn stream(&self, id: &str) -> Result<Option<StreamRow>> {
        let row: Option<StreamRecord> = on_pool!(self, p => sqlx::query_as(
            "SELECT id, num, subject_id, model_version, closed, initial, durable_seq, checkpoint \
             FROM streams WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(p)
        .await)?;
        Ok(row.map(StreamRow::from))
    }

    pub async fn close_stream(&self, id: &str) -> Result<()> {
        on_pool!(self, p => sqlx::query("UPDATE streams SET closed = TRUE WHERE id = $1")
            .bind(id)
            .execute(p)
            .await.map(|r| r.rows_affected()))?;
        Ok(())
    }

    /// Writes estimate blocks and the streams' checkpoints in one transaction: a checkpoint is
    /// durable exactly when the estimates up to its seq are.
    ///
    /// Each seq is stored once, whoever writes: the streams' rows are read (on PostgreSQL locked,
    /// `FOR UPDATE`) first, estimates at or below a stream's `durable_seq` are left out (another
    /// writer stored them first: a replica that took the stream over, while a stale one still
    /// flushed), and `durable_seq` only moves forward. A lone writer never has any to leave out.
    /// Returns the estimates left out.
    pub async fn insert_estimates(
        &self,
        blocks: &[BlockWrite],
        checkpoints: &[CheckpointRow],
    ) -> Result<usize> {
        if blocks.is_empty() && checkpoints.is_empty() {
            return Ok(0);
        }
        let mut tx = self.write_tx().await?;
        let mut nums: Vec<i64> = blocks
            .iter()
            .map(|b| b.stream)
            .chain(checkpoints.iter().map(|c| c.stream))
            .collect();
        nums.sort_unstable();
        nums.dedup();
        let lock = match self.pool {
            super::Pool::Sqlite(_) => "",
            super::Pool::Postgres(_) => " FOR UPDATE",
        };
        let mut durable: HashMap<i64, i64> = HashMap::with_capacity(nums.len());
        for chunk in nums.chunks(500) {
            let sql = format!(
                "SELECT num, durable_seq FROM streams WHERE num IN ({}) ORDER BY num{lock}",
                placeholders(1, chunk.len())
            );
            let rows: Vec<(i64, i64)> = on_tx!(&mut tx, c => {
                let mut q = sqlx::query_as(AssertSqlSafe(sql));
                for n in chunk {
                    q = q.bind(n);
                }
                q.fetch_all(&mut *c).await
            })?;
            durable.extend(rows);
        }
        let skip_of = |b: &BlockWrite| {
            let d = durable.get(&b.stream).copied().unwrap_or(-1);
            (d + 1 - b.first_seq).clamp(0, b.estimates.len() as i64) as usize
        };
        let left_out: usize = blocks.iter().map(skip_of).sum();
        if left_out == 0 {
            // The lone writer's case: the blocks as they are, no copy.
            insert_blocks(&mut tx, blocks).await?;
        } else {
            tracing::warn!(
                estimates = left_out,
                "estimates already stored by another writer were left out"
            );
            let fresh: Vec<BlockWrite> = blocks
                .iter()
                .filter_map(|b| {
                    let skip = skip_of(b);
                    (skip < b.estimates.len()).then(|| BlockWrite {
                        first_seq: b.first_seq + skip as i64,
                        estimates: b.estimates[skip..].to_vec(),
                        ..*b
                    })
                })
                .collect();
            insert_blocks(&mut tx, &fresh).await?;
        }
        // One UPDATE ... FROM (VALUES ...) per 100 streams (3 parameters each, after the time).
        let now = now_ms();
        for chunk in checkpoints.chunks(100) {
            let mut sql = String::from(
                "UPDATE streams SET durable_seq = v.column2, checkpoint = v.column3, \
                 updated_at = $1 FROM (VALUES ",
            );
            for i in 0..chunk.len() {
                let k = 2 + 3 * i;
                if i > 0 {
                    sql.push_str(", ");
                }
                sql.push_str(&format!("(${}, ${}, ${})", k, k + 1, k + 2));
            }
            sql.push_str(
                ") AS v WHERE streams.num = v.column1 AND streams.durable_seq < v.column2",
            );
            on_tx!(&mut tx, c => {
                let mut q = sqlx::query(AssertSqlSafe(sql)).bind(now);
                for cp in chunk {
                    q = q.bind(cp.stream).bind(cp.seq).bind(&cp.state);
                }
                q.execute(&mut *c).await.map(|r| r.rows_affected())
            })?;
        }
        tx.commit().await?;
        Ok(left_out)
    }

    /// The last stored estimate of a stream.
    pub async fn last_estimate_of_stream(&self, stream_id: &str) -> Result<Option<EstimateRow>> {
        let row: Option<LastBlock> = on_pool!(self, p => sqlx::query_as(
            "SELECT s.id, s.model_version, b.subject_id, b.first_seq, b.n, b.data \
             FROM estimate_blocks b JOIN streams s ON s.num = b.stream WHERE s.id = $1 \
             ORDER BY b.first_seq DESC LIMIT 1",
        )
        .bind(stream_id)
        .fetch_optional(p)
        .await)?;
        Ok(row.map(last_of).transpose()?.map(|(e, _)| e))
    }

    /// The last durable estimate of every subject (of its most recently written stream), with
    /// the stream's model version. One index lookup per subject, not a scan of the history.
    pub async fn latest_estimates(&self) -> Result<Vec<(EstimateRow, i64)>> {
        let rows: Vec<LastBlock> = on_pool!(self, p => sqlx::query_as(
            "SELECT s.id, s.model_version, b.subject_id, b.first_seq, b.n, b.data \
             FROM subjects j \
             JOIN streams s ON s.num = (SELECT num FROM streams WHERE subject_id = j.id \
                 AND updated_at IS NOT NULL ORDER BY updated_at DESC, num DESC LIMIT 1) \
             JOIN estimate_blocks b ON b.id = (SELECT id FROM estimate_blocks \
                 WHERE stream = s.num ORDER BY first_seq DESC LIMIT 1) \
             ORDER BY j.id",
        )
        .fetch_all(p)
        .await)?;
        rows.into_iter().map(last_of).collect()
    }

    /// A subject's estimates with `from <= t <= to` (each bound optional), optionally of one
    /// stream, in time order (blocks by `t_first`, then seq), thinned to at most `max_points` by
    /// [`downsample_indices`]. Returns the total in range and the picked rows.
    ///
    /// Served by the covering index `(subject_id, t_first, t_last, n, stream)`: the total is a sum
    /// over index entries (blocks wholly inside the range) plus the estimates of the few blocks
    /// that straddle a bound; a window sum picks the blocks that hold the answer, and only those
    /// are read. Memory is bounded by what is picked and the straddling blocks, not by the
    /// history's length; the count and the rows read the same blocks (those up to the largest
    /// block id at the start).
    pub async fn track(
        &self,
        subject_id: i64,
        stream_id: Option<&str>,
        from: Option<f64>,
        to: Option<f64>,
        max_points: usize,
    ) -> Result<(usize, Vec<EstimateRow>)> {
        let stream = match stream_id {
            Some(id) => {
                let num: Option<i64> = on_pool!(self, p => sqlx::query_scalar(
                    "SELECT num FROM streams WHERE id = $1 AND subject_id = $2",
                )
                .bind(id)
                .bind(subject_id)
                .fetch_optional(p)
                .await)?;
                match num {
                    Some(n) => Some(n),
                    None => return Ok((0, Vec::new())),
                }
            }
            None => None,
        };
        let max_id: Option<i64> = on_pool!(self, p => sqlx::query_scalar(
            "SELECT MAX(id) FROM estimate_blocks",
        )
        .fetch_one(p)
        .await)?;
        let Some(max_id) = max_id else {
            return Ok((0, Vec::new()));
        };
        let range = Range {
            subject_id,
            stream,
            from,
            to,
            max_id,
        };
        let (w, wp) = range.clause();
        // The count: the database sums n over the blocks wholly in range (an index-only
        // aggregate); the few blocks that straddle a bound are read and counted estimate by
        // estimate.
        let (interior, ip) = range.interior(wp.len());
        let params: Vec<Param> = wp.iter().chain(ip.iter()).copied().collect();
        let sum_sql = format!(
            "SELECT CAST(COALESCE(SUM(n), 0) AS BIGINT) FROM estimate_blocks \
             WHERE {w} AND {interior}"
        );
        let inner: i64 = on_pool!(self, p => bind_params!(
            sqlx::query_scalar(AssertSqlSafe(sum_sql)), &params)
            .fetch_one(p)
            .await)?;
        let mut total = inner as usize;
        let mut straddling: HashMap<i64, Vec<usize>> = HashMap::new();
        // Estimates of the straddling blocks outside the range (C below).
        let mut short = 0usize;
        if range.from.is_some() || range.to.is_some() {
            let edge_sql = format!("SELECT id FROM estimate_blocks WHERE {w} AND NOT ({interior})");
            let edge: Vec<i64> = on_pool!(self, p => bind_params!(
                sqlx::query_scalar(AssertSqlSafe(edge_sql)), &params)
                .fetch_all(p)
                .await)?;
            for (id, _, _, est) in self.blocks_by_id(&edge).await? {
                let inside: Vec<usize> = (0..est.len())
                    .filter(|&i| range.contains(est[i].t))
                    .collect();
                total += inside.len();
                short += est.len() - inside.len();
                straddling.insert(id, inside);
            }
        }
        let wanted = downsample_indices(total, max_points);
        if wanted.is_empty() {
            return Ok((total, Vec::new()));
        }
        let need = self
            .blocks_holding(&w, &wp, &wanted, total, short, &straddling)
            .await?;
        let mut out = Vec::with_capacity(wanted.len());
        let mut names: HashMap<i64, String> = HashMap::new();
        for chunk in need.chunks(256) {
            let ids: Vec<i64> = chunk.iter().map(|(id, _)| *id).collect();
            let blocks: HashMap<i64, (i64, i64, Vec<Packed>)> = self
                .blocks_by_id(&ids)
                .await?
                .into_iter()
                .map(|(id, stream, first, est)| (id, (stream, first, est)))
                .collect();
            for (id, offsets) in chunk {
                let (stream, first, est) = &blocks[id];
                if !names.contains_key(stream) {
                    let name: String = on_pool!(self, p => sqlx::query_scalar(
                        "SELECT id FROM streams WHERE num = $1",
                    )
                    .bind(stream)
                    .fetch_one(p)
                    .await)?;
                    names.insert(*stream, name);
                }
                let name = &names[stream];
                for &o in offsets {
                    // The o-th in-range estimate of the block.
                    let i = match straddling.get(id) {
                        Some(inside) => inside[o],
                        None => o,
                    };
                    out.push(est_row(name, subject_id, first + i as i64, &est[i]));
                }
            }
        }
        Ok((total, out))
    }

    /// Which block (and which of its in-range estimates) holds each wanted index of a history
    /// query: `(block id, offsets among its in-range estimates)`, in order.
    ///
    /// The database sums the blocks' n in order (`cum`) and returns only the blocks that may hold
    /// a wanted index, plus every straddling block: with `corr` the out-of-range estimates of the
    /// straddling blocks before it, a block holds the in-range indices from cum - n - corr on,
    /// inside [cum - n - C, cum) for C = `short`. The wanted indices are downsample_indices'
    /// p_k = (k span + h) / steps (integer division), and the smallest k with p_k >= a is
    /// ceil((a steps - h) / span); the block may hold one iff that k < m and its p_k < cum. So
    /// at most `wanted.len()` blocks and the straddling ones come back.
    async fn blocks_holding(
        &self,
        w: &str,
        wp: &[Param],
        wanted: &[usize],
        total: usize,
        short: usize,
        straddling: &HashMap<i64, Vec<usize>>,
    ) -> Result<Vec<(i64, Vec<usize>)>> {
        let all = wanted.len() == total;
        let m = wanted.len() as i64;
        let span = total as i64 - 1;
        let steps = (m - 1).max(1);
        let h = steps / 2;
        let c = short as i64;
        // The two-argument maximum: SQLite's scalar MAX, PostgreSQL's GREATEST.
        let g = match self.pool {
            super::Pool::Sqlite(_) => "MAX",
            super::Pool::Postgres(_) => "GREATEST",
        };
        let filter = if all {
            "TRUE".to_string()
        } else {
            let k0 =
                format!("(({g}({g}(cum - n - {c}, 0) * {steps} - {h}, 0) + {span} - 1) / {span})");
            format!("({k0} < {m} AND ({k0} * {span} + {h}) / {steps} < cum)")
        };
        let ids: Vec<String> = straddling.keys().map(|i| i.to_string()).collect();
        let sql = format!(
            "SELECT id, n, cum FROM (SELECT id, n, CAST(SUM(n) OVER (ORDER BY subject_id, \
             t_first, t_last, n, stream, id ROWS UNBOUNDED PRECEDING) AS BIGINT) AS cum \
             FROM estimate_blocks WHERE {w}) AS ranked WHERE {filter} OR id IN ({}) ORDER BY cum",
            if ids.is_empty() {
                "NULL".to_string()
            } else {
                ids.join(", ")
            }
        );
        let rows: Vec<(i64, i64, i64)> = on_pool!(self, p => bind_params!(
            sqlx::query_as(AssertSqlSafe(sql)), wp)
            .fetch_all(p)
            .await)?;
        let mut need = Vec::new();
        let mut next = wanted.iter().copied().peekable();
        let mut corr = 0usize;
        for (id, n, cum) in rows {
            if next.peek().is_none() {
                break;
            }
            let base = cum as usize - n as usize - corr;
            let k = match straddling.get(&id) {
                Some(inside) => {
                    corr += n as usize - inside.len();
                    inside.len()
                }
                None => n as usize,
            };
            let mut here = Vec::new();
            while let Some(&i) = next.peek() {
                if i >= base + k {
                    break;
                }
                here.push(i - base);
                next.next();
            }
            if !here.is_empty() {
                need.push((id, here));
            }
        }
        Ok(need)
    }

    /// Blocks by id: (id, stream num, first_seq, estimates).
    async fn blocks_by_id(&self, ids: &[i64]) -> Result<Vec<(i64, i64, i64, Vec<Packed>)>> {
        let mut out = Vec::with_capacity(ids.len());
        for chunk in ids.chunks(256) {
            let sql = format!(
                "SELECT id, stream, first_seq, n, data FROM estimate_blocks WHERE id IN ({})",
                placeholders(1, chunk.len())
            );
            let rows: Vec<(i64, i64, i64, i64, Vec<u8>)> = on_pool!(self, p => {
                let mut q = sqlx::query_as(AssertSqlSafe(sql));
                for id in chunk {
                    q = q.bind(id);
                }
                q.fetch_all(p).await
            })?;
            for (id, stream, first, n, data) in rows {
                out.push((id, stream, first, decode(&data, n as usize)?));
            }
        }
        Ok(out)
    }

    /// Converts the estimates of schema version 1 (one row each, table `estimates`) into blocks
    /// and drops that table, in one transaction. Nothing to do once it is gone (and never on
    /// PostgreSQL, whose schema starts with blocks).
    pub(super) async fn convert_legacy_estimates(&self) -> Result<u64> {
        let super::Pool::Sqlite(pool) = &self.pool else {
            return Ok(0);
        };
        let exists: Option<String> = sqlx::query_scalar(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name = 'estimates'",
        )
        .fetch_optional(pool)
        .await?;
        if exists.is_none() {
            return Ok(0);
        }
        let mut tx = self.write_tx().await?;
        let streams: Vec<(String, i64, i64)> = on_tx!(&mut tx, c => sqlx::query_as(
            "SELECT s.id, s.num, s.subject_id FROM streams s \
             WHERE EXISTS (SELECT 1 FROM estimates e WHERE e.stream_id = s.id) ORDER BY s.num",
        )
        .fetch_all(&mut *c)
        .await)?;
        let mut converted = 0u64;
        type Legacy = (i64, f64, f64, f64, f64, f64, Option<i64>, i64);
        for (id, num, subject_id) in streams {
            let mut after = -1i64;
            loop {
                let rows: Vec<Legacy> = on_tx!(&mut tx, c => sqlx::query_as(
                    "SELECT seq, t, x, y, z, heading, cluster, gap FROM estimates \
                     WHERE stream_id = $1 AND seq > $2 ORDER BY seq LIMIT 25600",
                )
                .bind(&id)
                .bind(after)
                .fetch_all(&mut *c)
                .await)?;
                let Some(last) = rows.last() else { break };
                after = last.0;
                let mut cut = BlockCutter::new(num, subject_id);
                for &(seq, t, x, y, z, heading, cluster, gap) in &rows {
                    let p = Packed {
                        t,
                        x,
                        y,
                        z,
                        heading,
                        cluster: cluster.map(|c| c as u32),
                        gap: gap != 0,
                        ..Packed::default()
                    };
                    cut.push(seq, p);
                }
                converted += rows.len() as u64;
                insert_blocks(&mut tx, &cut.finish()).await?;
            }
            on_tx!(&mut tx, c => sqlx::query(
                "UPDATE streams SET updated_at = created_at WHERE num = $1",
            )
            .bind(num)
            .execute(&mut *c)
            .await.map(|r| r.rows_affected()))?;
        }
        on_tx!(&mut tx, c => sqlx::query("DROP TABLE estimates").execute(&mut *c).await.map(|r| r.rows_affected()))?;
        tx.commit().await?;
        if converted > 0 {
            tracing::info!(
                estimates = converted,
                "converted stored estimates to blocks"
            );
        }
        Ok(converted)
    }
}

/// Multi-row inserts of up to 100 blocks (7 parameters each). PostgreSQL fills `written_at`
/// (the partition key) by its default, the time of the insert.
async fn insert_blocks(tx: &mut Tx, blocks: &[BlockWrite]) -> Result<()> {
    for chunk in blocks.chunks(100) {
        let mut sql = String::from(
            "INSERT INTO estimate_blocks (stream, first_seq, n, subject_id, t_first, t_last, data) \
             VALUES ",
        );
        for i in 0..chunk.len() {
            let k = 1 + 7 * i;
            if i > 0 {
                sql.push_str(", ");
            }
            sql.push_str(&format!(
                "(${}, ${}, ${}, ${}, ${}, ${}, ${})",
                k,
                k + 1,
                k + 2,
                k + 3,
                k + 4,
                k + 5,
                k + 6
            ));
        }
        let mut rows = Vec::with_capacity(chunk.len());
        for b in chunk {
            let (Some(first), Some(last)) = (b.estimates.first(), b.estimates.last()) else {
                return Err(StoreError::Conflict("an empty estimate block".into()));
            };
            rows.push((b, first.t, last.t, encode(&b.estimates)));
        }
        on_tx!(tx, c => {
            let mut q = sqlx::query(AssertSqlSafe(sql));
            for (b, t_first, t_last, data) in &rows {
                q = q
                    .bind(b.stream)
                    .bind(b.first_seq)
                    .bind(b.estimates.len() as i64)
                    .bind(b.subject_id)
                    .bind(*t_first)
                    .bind(*t_last)
                    .bind(data.as_slice());
            }
            q.execute(&mut *c).await.map(|r| r.rows_affected())
        })?;
    }
    Ok(())
}

/// Cuts one stream's estimates (in seq order) into blocks: a new block at a seq gap, at
/// [`MAX_BLOCK`] estimates, or past [`MAX_BLOCK_SPAN_S`] of stream time.
#[derive(Debug)]
pub struct BlockCutter {
    stream: i64,
    subject_id: i64,
    done: Vec<BlockWrite>,
    cur: Option<BlockWrite>,
}

impl BlockCutter {
    pub fn new(stream: i64, subject_id: i64) -> BlockCutter {
        BlockCutter {
            stream,
            subject_id,
            done: Vec::new(),
            cur: None,
        }
    }

    pub fn push(&mut self, seq: i64, p: Packed) {
        if let Some(b) = &self.cur {
            let next = b.first_seq + b.estimates.len() as i64;
            let full = b.estimates.len() >= MAX_BLOCK;
            let long = p.t - b.estimates[0].t > MAX_BLOCK_SPAN_S;
            if seq != next || full || long || p.t.is_nan() {
                self.done.extend(self.cur.take());
            }
        }
        match &mut self.cur {
            Some(b) => b.estimates.push(p),
            None => {
                self.cur = Some(BlockWrite {
                    stream: self.stream,
                    subject_id: self.subject_id,
                    first_seq: seq,
                    estimates: {
                        // A 100 Hz stream's 250 ms (the live writer's flush) without regrowing.
                        let mut v = Vec::with_capacity(32);
                        v.push(p);
                        v
                    },
                })
            }
        }
    }

    /// Whether nothing was pushed.
    pub fn is_empty(&self) -> bool {
        self.cur.is_none() && self.done.is_empty()
    }

    pub fn finish(mut self) -> Vec<BlockWrite> {
        self.done.extend(self.cur.take());
        self.done
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(t: f64) -> Packed {
        Packed {
            t,
            x: t * 2.0,
            y: -t,
            z: 1.0 / 3.0,
            heading: -std::f64::consts::PI,
            cluster: if t > 1.0 { Some(7) } else { None },
            gap: t > 2.0,
            cov: [t * 1e-3, -t * 1e-4, t * 2e-3],
            sigma_m: (t * 3e-3).sqrt(),
            novelty: t / 7.0,
            novel: t > 1.2,
        }
    }

    fn assert_same(a: &Packed, b: &Packed) {
        for (x, y) in [
            (a.t, b.t),
            (a.x, b.x),
            (a.y, b.y),
            (a.z, b.z),
            (a.heading, b.heading),
            (a.cov[0], b.cov[0]),
            (a.cov[1], b.cov[1]),
            (a.cov[2], b.cov[2]),
            (a.sigma_m, b.sigma_m),
            (a.novelty, b.novelty),
        ] {
            assert_eq!(x.to_bits(), y.to_bits());
        }
        assert_eq!((a.cluster, a.gap, a.novel), (b.cluster, b.gap, b.novel));
    }

    #[test]
    fn packing_keeps_every_bit() {
        let v: Vec<Packed> = [0.0, 0.5, 1.5, 2.5, f64::MIN_POSITIVE, 1e300]
            .iter()
            .map(|&t| p(t))
            .collect();
        let data = encode(&v);
        assert_eq!(data.len(), v.len() * RECORD_V2);
        let back = decode(&data, v.len()).unwrap();
        for (a, b) in v.iter().zip(&back) {
            assert_same(a, b);
        }
        assert!(
            decode(&data[1..], v.len()).is_err(),
            "a short blob is refused"
        );
        // One estimate with uncertainty makes the whole block layout 2; -0.0 counts.
        let mut w: Vec<Packed> = v
            .iter()
            .map(|e| Packed {
                cov: [0.0; 3],
                sigma_m: 0.0,
                novelty: 0.0,
                novel: false,
                ..*e
            })
            .collect();
        assert_eq!(encode(&w).len(), w.len() * RECORD);
        w[3].novelty = -0.0;
        let data = encode(&w);
        assert_eq!(data.len(), w.len() * RECORD_V2);
        assert_eq!(
            decode(&data, w.len()).unwrap()[3].novelty.to_bits(),
            (-0.0f64).to_bits()
        );
        w[3].novelty = 0.0;
        w[5].novel = true;
        assert_eq!(encode(&w).len(), w.len() * RECORD_V2);
        assert!(decode(&encode(&w), w.len()).unwrap()[5].novel);
    }

    /// A block as every build before the uncertainty wrote it (45 bytes a record, written out
    /// by hand here, not by [`encode`]) reads back with its values and zero uncertainty.
    #[test]
    fn layout_1_blocks_read_back_without_uncertainty() {
        let mut data = Vec::new();
        for (i, (cluster, gap)) in [(u32::MAX, 0u8), (7, 0), (u32::MAX, 1)].iter().enumerate() {
            for v in [i as f64 * 0.01, 1.5 + i as f64, -2.25, 0.125, 0.5] {
                data.extend_from_slice(&v.to_le_bytes());
            }
            data.extend_from_slice(&cluster.to_le_bytes());
            data.push(*gap);
        }
        assert_eq!(data.len(), 3 * RECORD);
        let back = decode(&data, 3).unwrap();
        assert_eq!(back[1].x, 2.5);
        assert_eq!(back[1].cluster, Some(7));
        assert_eq!((back[0].cluster, back[2].gap), (None, true));
        for e in &back {
            assert_eq!(
                (e.cov, e.sigma_m, e.novelty, e.novel),
                ([0.0; 3], 0.0, 0.0, false)
            );
        }
        // Re-encoded without uncertainty it is the same bytes.
        assert_eq!(encode(&back), data);
    }

    #[test]
    fn blocks_are_cut_at_gaps_size_and_span() {
        let mut c = BlockCutter::new(1, 2);
        for s in 0..300 {
            c.push(s, p(s as f64 * 0.01));
        }
        c.push(301, p(3.01)); // a seq gap
        c.push(302, p(20.0)); // more than 10 s after the block's first t
        let b = c.finish();
        let shape: Vec<(i64, usize)> = b.iter().map(|b| (b.first_seq, b.estimates.len())).collect();
        assert_eq!(shape, vec![(0, 256), (256, 44), (301, 1), (302, 1)]);
    }
}
