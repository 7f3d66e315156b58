//! What lets several replicas share one database (issue 12), on the backend the tests run on
//! (SQLite by default; PostgreSQL with `POSETRACK_TEST_PG`, as `scripts/test` runs it again):
//! job leases (a job goes to exactly one claimer, a dead claimer's job is claimed again, a
//! claimer that lost its lease cannot overwrite the new holder's record) and the writer's
//! exactly-once rule (a seq another writer stored first is left out, `durable_seq` only moves
//! forward).

mod common;

use common::server::fresh_db;
use posetrack::storage::{BlockWrite, CheckpointRow, JobStatus, Packed, Store};
use serde_json::json;

async fn store_with_subject(name: &str) -> (Store, i64) {
    let store = Store::open(&fresh_db(name).await).await.unwrap();
    let sid = store
        .create_subject("S", &json!({}), None, None)
        .await
        .unwrap()
        .id;
    (store, sid)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_goes_to_one_claimer_and_a_dead_claimers_job_is_claimed_again() {
    let (store, sid) = store_with_subject("leases").await;
    let mut ids = Vec::new();
    for _ in 0..6 {
        ids.push(store.create_job(sid, &json!({}), None).await.unwrap().id);
    }
    // Six claimers at once (each its own pool connection): six different jobs.
    let now = posetrack::storage::now_ms();
    let claims = futures_util::future::join_all((0..6).map(|i| {
        let s = store.clone();
        async move { s.claim_job(&format!("r{i}"), now, 15_000).await.unwrap() }
    }))
    .await;
    let mut got: Vec<i64> = claims.iter().map(|c| c.as_ref().unwrap().id).collect();
    got.sort_unstable();
    assert_eq!(got, ids, "each job claimed once");
    for c in claims.iter().flatten() {
        assert_eq!(c.status, JobStatus::Running);
    }
    // Nothing left while the leases hold.
    assert!(
        store
            .claim_job("r9", now + 14_000, 15_000)
            .await
            .unwrap()
            .is_none()
    );
    // r0 renews; the others die. After their leases ran out, their jobs go to a new claimer,
    // oldest first, and r0's stays r0's.
    let r0_job = claims[0].as_ref().unwrap().id;
    assert!(
        store
            .renew_job_lease(r0_job, "r0", now + 40_000)
            .await
            .unwrap()
    );
    let later = now + 16_000;
    let mut again = Vec::new();
    while let Some(j) = store.claim_job("r9", later, 15_000).await.unwrap() {
        again.push(j.id);
    }
    let mut others: Vec<i64> = ids.iter().copied().filter(|&i| i != r0_job).collect();
    others.sort_unstable();
    assert_eq!(again, others);
    // A claimer that lost its lease cannot renew it or record over the new holder.
    let lost = claims[1].as_ref().unwrap().id;
    assert!(
        !store
            .renew_job_lease(lost, "r1", later + 15_000)
            .await
            .unwrap()
    );
    let wrote = store
        .record_job(
            lost,
            "r1",
            JobStatus::Done,
            1.0,
            Some("done"),
            None,
            Some(1),
        )
        .await
        .unwrap();
    assert!(!wrote);
    assert_eq!(store.job(lost).await.unwrap().status, JobStatus::Running);
    assert!(
        store
            .record_job(lost, "r9", JobStatus::Done, 1.0, Some("done"), None, None)
            .await
            .unwrap()
    );
    assert_eq!(store.job(lost).await.unwrap().status, JobStatus::Done);
    assert_eq!(store.queued_jobs().await.unwrap(), 0);
    store.close().await;
}

fn packed(seq: i64, writer: f64) -> Packed {
    Packed {
        t: seq as f64 * 0.01,
        x: seq as f64,
        y: writer,
        z: 1.0,
        heading: 0.0,
        cluster: Some(1),
        gap: false,
        cov: [1e-4, 0.0, 1e-4],
        sigma_m: 0.01,
        novelty: 0.0,
        novel: false,
    }
}

fn block(stream: i64, sid: i64, seqs: std::ops::Range<i64>, writer: f64) -> BlockWrite {
    BlockWrite {
        stream,
        subject_id: sid,
        first_seq: seqs.start,
        estimates: seqs.map(|s| packed(s, writer)).collect(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seq_stored_by_one_writer_is_never_stored_again_by_another() {
    let (store, sid) = store_with_subject("exactly-once").await;
    let num = store.insert_stream("s", sid, 1, "{}").await.unwrap();
    let cp = |seq: i64, who: &str| CheckpointRow {
        stream: num,
        seq,
        state: format!("{{\"by\":\"{who}\",\"seq\":{seq}}}"),
    };
    // Writer A stores 0..100; writer B (which resumed from A's checkpoint at 49, while A still
    // flushed) then writes 50..150: the 50 seqs A stored first are left out.
    let left = store
        .insert_estimates(&[block(num, sid, 0..100, 1.0)], &[cp(99, "a")])
        .await
        .unwrap();
    assert_eq!(left, 0);
    let left = store
        .insert_estimates(&[block(num, sid, 50..150, 2.0)], &[cp(149, "b")])
        .await
        .unwrap();
    assert_eq!(left, 50);
    // A stale flush of A's older seqs changes nothing, not even the checkpoint.
    let left = store
        .insert_estimates(&[block(num, sid, 90..120, 1.0)], &[cp(119, "a")])
        .await
        .unwrap();
    assert_eq!(left, 30);
    let row = store.stream("s").await.unwrap().unwrap();
    assert_eq!(row.durable_seq, 149);
    assert!(row.checkpoint.unwrap().contains("\"b\""));
    let (total, pts) = store.track(sid, None, None, None, 1000).await.unwrap();
    assert_eq!(total, 150, "every seq once");
    let seqs: Vec<i64> = pts.iter().map(|p| p.seq).collect();
    assert_eq!(seqs, (0..150).collect::<Vec<_>>());
    for p in &pts {
        let writer = if p.seq < 100 { 1.0 } else { 2.0 };
        assert_eq!(
            p.y, writer,
            "seq {} from the writer that stored it first",
            p.seq
        );
    }
    store.close().await;
}
