//! Upkeep of the stored history: PostgreSQL's daily partitions of `estimate_blocks` (created ahead,
//! dropped past the retention) and, on both backends, the streams not written within the
//! retention (deleted with their blocks).

use super::{Pool, Result, Store, on_pool};
use sqlx::AssertSqlSafe;

/// Milliseconds per UTC day: one partition spans one.
pub const DAY_MS: i64 = 86_400_000;
/// Partitions made ahead of today: writes never reach the default partition unless every
/// replica's upkeep (hourly) stopped for this long.
pub const DAYS_AHEAD: i64 = 2;
/// The key of the advisory lock under which replicas change partitions (any constant no other
/// code of this database uses).
const PARTITION_LOCK: i64 = 0x7074_6274; // "ptbt"

/// What one upkeep did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Upkeep {
    /// Partitions created (names).
    pub created: Vec<String>,
    /// Partitions dropped (names).
    pub dropped: Vec<String>,
    /// Streams deleted because nothing was written to them within the retention.
    pub streams_deleted: u64,
}

/// The civil (proleptic Gregorian, UTC) date of a day number since 1970-01-01: (year, month,
/// day). Howard Hinnant's `civil_from_days`.
pub fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// The day number of a civil date (the inverse of [`civil_from_days`]).
pub fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y.rem_euclid(400);
    let mp = i64::from((m + 9) % 12);
    let doy = (153 * mp + 2) / 5 + i64::from(d) - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The partition of day `day` (days since 1970-01-01): `estimate_blocks_pYYYYMMDD`.
pub fn partition_name(day: i64) -> String {
    let (y, m, d) = civil_from_days(day);
    format!("estimate_blocks_p{y:04}{m:02}{d:02}")
}

/// The day a partition name stands for (`None` for the default partition or a foreign name).
pub fn partition_day(name: &str) -> Option<i64> {
    let s = name.strip_prefix("estimate_blocks_p")?;
    if s.len() != 8 || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let (y, m, d) = (
        s[..4].parse().ok()?,
        s[4..6].parse().ok()?,
        s[6..].parse().ok()?,
    );
    ((1..=12).contains(&m) && (1..=31).contains(&d)).then(|| days_from_civil(y, m, d))
}

impl Store {
    /// Keeps the history: on PostgreSQL, creates the partitions from yesterday to
    /// [`DAYS_AHEAD`] days ahead of `now_ms` and, with a retention, drops the partitions whose
    /// whole day ended more than `retention_ms` before `now_ms`; on both backends, with a
    /// retention, deletes the streams whose last write (or creation, if never written) is older
    /// than that, with their blocks. Safe to run on every replica at once.
    pub async fn upkeep(&self, now_ms: i64, retention_ms: Option<i64>) -> Result<Upkeep> {
        let mut out = Upkeep::default();
        if let Pool::Postgres(pool) = &self.pool {
            let today = now_ms.div_euclid(DAY_MS);
            let mut tx = pool.begin().await?;
            sqlx::query("SELECT pg_advisory_xact_lock($1)")
                .bind(PARTITION_LOCK)
                .execute(&mut *tx)
                .await?;
            let existing: Vec<String> = sqlx::query_scalar(
                "SELECT c.relname::TEXT FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid \
                 WHERE i.inhparent = 'estimate_blocks'::regclass",
            )
            .fetch_all(&mut *tx)
            .await?;
            for day in today - 1..=today + DAYS_AHEAD {
                let name = partition_name(day);
                if existing.contains(&name) {
                    continue;
                }
                let (a, b) = (day * DAY_MS, (day + 1) * DAY_MS);
                sqlx::query(AssertSqlSafe(format!(
                    "CREATE TABLE {name} PARTITION OF estimate_blocks FOR VALUES FROM ({a}) TO ({b})"
                )))
                .execute(&mut *tx)
                .await?;
                out.created.push(name);
            }
            if let Some(keep) = retention_ms {
                let cutoff = now_ms - keep;
                for name in &existing {
                    let Some(day) = partition_day(name) else {
                        continue;
                    };
                    if (day + 1) * DAY_MS <= cutoff {
                        sqlx::query(AssertSqlSafe(format!("DROP TABLE {name}")))
                            .execute(&mut *tx)
                            .await?;
                        out.dropped.push(name.clone());
                    }
                }
                // What reached the default partition (upkeep fell behind) ages out by row.
                sqlx::query("DELETE FROM estimate_blocks_default WHERE written_at < $1")
                    .bind(cutoff)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
        }
        if let Some(keep) = retention_ms {
            let cutoff = now_ms - keep;
            out.streams_deleted = on_pool!(self, p => sqlx::query(
                "DELETE FROM streams WHERE COALESCE(updated_at, created_at) < $1",
            )
            .bind(cutoff)
            .execute(p)
            .await
            .map(|r| r.rows_affected()))?;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn days_and_dates_agree() {
        // Hand-checked anchors: the epoch, a leap day, the day this was written.
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(days_from_civil(2000, 2, 29), 11_016);
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(civil_from_days(20_444), (2025, 12, 22));
        assert_eq!(civil_from_days(20_809), (2026, 12, 22));
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
        for z in -1000..30_000 {
            let (y, m, d) = civil_from_days(z);
            assert_eq!(days_from_civil(y, m, d), z, "{y}-{m}-{d}");
        }
    }

    #[test]
    fn partition_names_round_trip() {
        assert_eq!(partition_name(20_444), "estimate_blocks_p20251222");
        assert_eq!(partition_day("estimate_blocks_p20251222"), Some(20_444));
        assert_eq!(partition_day("estimate_blocks_default"), None);
        assert_eq!(partition_day("estimate_blocks_p2025122"), None);
        assert_eq!(partition_day("estimate_blocks_p20251322"), None);
    }
}
