//! Speed of the foot-mounted ZUPT filter (`core::zupt`) on x-io's short walk (16,334 samples at
//! 400 Hz; `$POSETRACK_DATA`, default `../shared/data`): the causal `ZuptFilter::step` over the
//! whole recording, and `track_foot` (offline detector plus filter, with the track's vectors).
//! Criterion reports samples per second (`Throughput::Elements`).
//!
//! ```text
//! cargo bench --bench zupt
//! ```

use criterion::{Criterion, Throughput, criterion_group};
use posetrack::core::zupt::{ImuSample, ZuptFilter, ZuptParams, track_foot};
use posetrack::formats::xio::read_gait_tracking_csv;
use std::hint::black_box;
use std::path::PathBuf;

fn samples() -> Vec<ImuSample> {
    let dir = std::env::var_os("POSETRACK_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let path = dir.join("imu/xio_gait_tracking/short_walk.csv");
    let rec = read_gait_tracking_csv(&path, None)
        .unwrap_or_else(|e| panic!("{}: {e} (set POSETRACK_DATA)", path.display()));
    rec.inertial_samples().unwrap()
}

fn bench_zupt(c: &mut Criterion) {
    let s = samples();
    let params = ZuptParams::default();
    let mut group = c.benchmark_group("zupt");
    group.throughput(Throughput::Elements(s.len() as u64));
    group.sample_size(20);
    group.bench_function("step (causal), short walk", |b| {
        b.iter(|| {
            let mut f = ZuptFilter::new(params).unwrap();
            let mut sum = 0.0;
            for x in &s {
                sum += f.step(x.t, x.gyro, x.accel).unwrap().position.x;
            }
            black_box(sum)
        })
    });
    group.bench_function("track_foot, short walk", |b| {
        b.iter(|| black_box(track_foot(&s, &params).unwrap().final_displacement()))
    });
    group.finish();
}

criterion_group!(benches, bench_zupt);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
