//! The history's upkeep, at start and every hour on every replica ([`Store::upkeep`]): the
//! partitions of the coming days (PostgreSQL) and, with `--retention-days`, what is older goes.

use crate::storage::{DAY_MS, Store, now_ms};
use std::time::Duration;

/// How often the upkeep runs: far more often than partitions are needed
/// ([`crate::storage::DAYS_AHEAD`] days ahead), so a replica that missed some runs is harmless.
pub const UPKEEP_EVERY: Duration = Duration::from_secs(3600);

/// Runs the upkeep until `stop` turns true. A failed run is logged and tried again at the next.
pub async fn run(
    store: Store,
    retention_days: Option<u32>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let retention_ms = retention_days.map(|d| i64::from(d) * DAY_MS);
    loop {
        match store.upkeep(now_ms(), retention_ms).await {
            Ok(u) => {
                if !(u.created.is_empty() && u.dropped.is_empty() && u.streams_deleted == 0) {
                    tracing::info!(
                        created = ?u.created,
                        dropped = ?u.dropped,
                        streams_deleted = u.streams_deleted,
                        "history upkeep"
                    );
                }
            }
            Err(e) => tracing::warn!(error = %e, "history upkeep failed; trying again later"),
        }
        tokio::select! {
            _ = tokio::time::sleep(UPKEEP_EVERY) => {}
            _ = stop.wait_for(|s| *s) => return,
        }
    }
}
