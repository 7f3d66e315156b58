//! Protocol 2's alignment of asynchronous device samples: each device's orientations arrive on
//! their own timestamps, and the [`Aligner`] resamples them onto one uniform grid (spherical
//! interpolation, [`crate::core::sync::resample_quat_at`]) as soon as every device has a sample
//! at or past a grid time, so that the tracker sees one synchronised frame per grid time, as it
//! does offline (`formats::assemble`). Also the check of a device's first timestamps against the
//! declared unit ([`UnitProbe`]) and the bounded history of grid frames a calibration reads
//! ([`History`]).
//!
//! Not here: parsing, the AHRS, calibration and the tracker (`service::gateway_v2`). Everything
//! is bounded: a device's buffer holds at most [`AlignConfig::max_buffered`] samples (a push
//! beyond is refused, naming the devices being waited for), the grid never waits for a device
//! more than [`AlignConfig::max_wait_s`] of the other devices' time, and jumps in time skip the
//! grid forward in one step, never one grid time at a time.

use crate::core::sync::{TimeUnit, guess_time_unit, median_interval, resample_quat_at};
use std::collections::VecDeque;

/// How the grid is made and how long it waits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignConfig {
    /// Grid step, seconds.
    pub dt: f64,
    /// A grid time between two samples of a device further apart than this gets no frame (a
    /// lost packet longer than this is a gap, left out as offline; a shorter one is bridged).
    pub max_gap_s: f64,
    /// A grid time waits for a device at most until another device's samples are this far
    /// past it; then it is left out (the device is late or lost).
    pub max_wait_s: f64,
    /// Samples a device may have buffered while waiting for the others.
    pub max_buffered: usize,
}

/// Lost packets up to this long are bridged by interpolation, longer ones are gaps: as
/// `formats::assemble`'s default, which bridges one or two lost packets at 50 Hz (40 - 60 ms).
pub const MAX_GAP_S: f64 = 0.1;
/// How long the grid waits for a late device, seconds of the other devices' time. A gateway
/// sends each device's samples within a fraction of a second (batches of 10 at 100 Hz are
/// 0.1 s); a device a whole second behind the others is lost for those grid times.
pub const MAX_WAIT_S: f64 = 1.0;
/// Most samples one device may have waiting: 2 s at 1 kHz, 20 s at 100 Hz (40 bytes each, so at
/// most 80 KiB per device). With [`MAX_WAIT_S`] the grid trims buffers long before at the rates
/// units run at; a device filling it is waiting for one that has sent nothing.
pub const MAX_BUFFERED: usize = 2048;

/// Why a sample was not taken.
#[derive(Clone, Debug, PartialEq)]
pub enum PushError {
    /// Not after the device's previous sample.
    NotIncreasing { t: f64, prev: f64 },
    /// The device's buffer is full; the devices the grid is waiting for.
    Full { waiting_for: Vec<usize> },
}

/// One device's samples not yet behind the grid.
#[derive(Default)]
struct DeviceBuf {
    t: VecDeque<f64>,
    q: VecDeque<[f64; 4]>,
}

impl DeviceBuf {
    fn last(&self) -> Option<f64> {
        self.t.back().copied()
    }
    /// Drops the samples before the last one at or before `g` (the next grid time's bracket
    /// starts at or after it).
    fn trim(&mut self, g: f64) {
        while self.t.len() >= 2 && self.t[1] <= g {
            self.t.pop_front();
            self.q.pop_front();
        }
    }
    /// The orientation at `g`, or `None` inside a gap or outside the samples.
    fn at(&mut self, g: f64, max_gap_s: f64) -> Option<[f64; 4]> {
        let t = self.t.make_contiguous();
        let q = self.q.make_contiguous();
        resample_quat_at(t, q, &[g], max_gap_s)[0]
    }
    /// The first sample time at or after `g`.
    fn first_at_or_after(&self, g: f64) -> Option<f64> {
        self.t.iter().copied().find(|&t| t >= g)
    }
}

/// Per-device orientations in, synchronised grid frames out (see the module comment).
pub struct Aligner {
    cfg: AlignConfig,
    bufs: Vec<DeviceBuf>,
    /// The grid: `t0 + k dt`, `k` the next grid time to emit. `None` until every device has a
    /// sample (then `t0` is the latest first sample, as offline).
    t0: Option<f64>,
    k: u64,
}

impl Aligner {
    pub fn new(devices: usize, cfg: AlignConfig) -> Aligner {
        Aligner {
            cfg,
            bufs: (0..devices).map(|_| DeviceBuf::default()).collect(),
            t0: None,
            k: 0,
        }
    }

    /// An aligner whose next grid time follows `t_last` (a stream resumed after a restart of
    /// the service, its last stored frame at `t_last`).
    pub fn after(devices: usize, cfg: AlignConfig, t_last: f64) -> Aligner {
        let mut a = Aligner::new(devices, cfg);
        a.t0 = Some(t_last);
        a.k = 1;
        a
    }

    /// The next grid time, once the grid has started.
    pub fn next_time(&self) -> Option<f64> {
        self.t0.map(|t0| self.time(t0, self.k))
    }

    fn time(&self, t0: f64, k: u64) -> f64 {
        // As `core::sync::Grid::time`, so that grid times are the same numbers offline.
        t0 + k as f64 * self.cfg.dt
    }

    /// The first grid index whose time is at or after `x` (and after the current one).
    fn index_at_or_after(&self, t0: f64, x: f64) -> u64 {
        let f = ((x - t0) / self.cfg.dt).ceil();
        let mut k = if f.is_finite() && f > 0.0 {
            f as u64
        } else {
            0
        };
        // The quotient's rounding may overshoot by one grid time.
        while k > self.k + 1 && self.time(t0, k - 1) >= x {
            k -= 1;
        }
        k.max(self.k + 1)
    }

    /// Buffered samples of a device.
    pub fn buffered(&self, device: usize) -> usize {
        self.bufs[device].t.len()
    }

    /// Takes a sample of `device` at `t` seconds (`q` a unit quaternion `[w, x, y, z]`).
    pub fn push(&mut self, device: usize, t: f64, q: [f64; 4]) -> Result<(), PushError> {
        let b = &self.bufs[device];
        if let Some(prev) = b.last()
            && t <= prev
        {
            return Err(PushError::NotIncreasing { t, prev });
        }
        if b.t.len() >= self.cfg.max_buffered {
            let n = self.bufs.len();
            let waiting_for = match self.next_time() {
                // Before the grid starts: the devices that have sent nothing yet.
                None => (0..n).filter(|&d| self.bufs[d].t.is_empty()).collect(),
                Some(g) => (0..n)
                    .filter(|&d| self.bufs[d].last().is_none_or(|l| l < g))
                    .collect(),
            };
            return Err(PushError::Full { waiting_for });
        }
        let b = &mut self.bufs[device];
        b.t.push_back(t);
        b.q.push_back(q);
        Ok(())
    }

    /// The next synchronised frame, `(grid time, one orientation per device)`, when every
    /// device has data at or past it. Grid times inside a device's gap, or given up waiting for
    /// a late device, are skipped (no frame: the tracker sees the longer interval, as offline).
    pub fn next_frame(&mut self) -> Option<(f64, Vec<[f64; 4]>)> {
        if self.t0.is_none() {
            let mut start = f64::NEG_INFINITY;
            for b in &self.bufs {
                start = start.max(*b.t.front()?);
            }
            self.t0 = Some(start);
            self.k = 0;
        }
        let t0 = self.t0?;
        loop {
            let g = self.time(t0, self.k);
            let (mut slowest, mut leader) = (f64::INFINITY, f64::NEG_INFINITY);
            for b in &self.bufs {
                let l = b.last().unwrap_or(f64::NEG_INFINITY);
                slowest = slowest.min(l);
                leader = leader.max(l);
            }
            if slowest < g {
                if leader - g <= self.cfg.max_wait_s {
                    return None;
                }
                // Given up on the late device for the grid times until the wait is back.
                self.k = self.index_at_or_after(t0, leader - self.cfg.max_wait_s);
                self.bufs.iter_mut().for_each(|b| b.trim(g));
                continue;
            }
            let mut values = Vec::with_capacity(self.bufs.len());
            let mut resume_at: Option<f64> = None;
            for b in &mut self.bufs {
                match b.at(g, self.cfg.max_gap_s) {
                    Some(q) => values.push(q),
                    None => {
                        // Inside a gap (or before the device's first sample): nothing until its
                        // next sample.
                        let next = b.first_at_or_after(g).unwrap_or(g);
                        resume_at = Some(resume_at.map_or(next, |r: f64| r.max(next)));
                    }
                }
            }
            self.bufs.iter_mut().for_each(|b| b.trim(g));
            match resume_at {
                None => {
                    self.k += 1;
                    return Some((g, values));
                }
                Some(r) => self.k = self.index_at_or_after(t0, r),
            }
        }
    }
}

/// Samples a device's timestamps are judged by before its first sample is used: 8 samples, 7
/// intervals, so that one or two lost packets do not move the median.
pub const PROBE_SAMPLES: usize = 8;

/// Holds a device's first [`PROBE_SAMPLES`] samples until their intervals say which unit the
/// timestamps are in, then releases them (or refuses them all when that is not the declared
/// unit). `T` is whatever the stream keeps per sample.
pub struct UnitProbe<T> {
    /// The declared unit's timestamps, as sent, and what came with them.
    held: Vec<(f64, T)>,
    passed: bool,
}

impl<T> Default for UnitProbe<T> {
    fn default() -> UnitProbe<T> {
        UnitProbe {
            held: Vec::new(),
            passed: false,
        }
    }
}

/// What a probe says about a new sample.
pub enum Probed<T> {
    /// Still judging: held.
    Held,
    /// The unit is right: these samples (the held ones and the new one), in order, go on.
    Release(Vec<(f64, T)>),
    /// The unit is wrong: why, in words.
    WrongUnit(String),
}

impl<T> UnitProbe<T> {
    /// Whether the unit has been confirmed (samples go straight on).
    pub fn passed(&self) -> bool {
        self.passed
    }

    /// Takes a sample with the raw timestamp `t` (in `declared` units) of device `name`.
    pub fn push(&mut self, t: f64, item: T, declared: TimeUnit, name: &str) -> Probed<T> {
        if self.passed {
            return Probed::Release(vec![(t, item)]);
        }
        self.held.push((t, item));
        if self.held.len() < PROBE_SAMPLES {
            return Probed::Held;
        }
        let ts: Vec<f64> = self.held.iter().map(|(t, _)| *t).collect();
        match unit_problem(&ts, declared, name) {
            Some(why) => {
                self.held.clear();
                Probed::WrongUnit(why)
            }
            None => {
                self.passed = true;
                Probed::Release(std::mem::take(&mut self.held))
            }
        }
    }
}

/// Rates body-worn units run at, as intervals in seconds: 1 - 2,000 Hz (as
/// [`guess_time_unit`]).
const INTERVALS_S: std::ops::RangeInclusive<f64> = 5e-4..=1.0;

/// Why timestamps `t` (sorted, raw) cannot be in `declared` units, or `None` when they can be:
/// their median interval, read in that unit, must be that of a rate between 1 and 2,000 Hz.
pub fn unit_problem(t: &[f64], declared: TimeUnit, name: &str) -> Option<String> {
    let m = median_interval(t)?;
    if INTERVALS_S.contains(&(m * declared.seconds())) {
        return None;
    }
    let as_declared = format!(
        "read as {} that is one sample every {} s ({:.3} Hz)",
        declared.name(),
        m * declared.seconds(),
        1.0 / (m * declared.seconds())
    );
    Some(match guess_time_unit(t) {
        Some(u) => format!(
            "the timestamps of device {name:?} step by {m} (median of its first {} intervals), \
             which are {} at {:.0} Hz, not the declared time_unit {:?} ({as_declared}); open \
             the stream again with \"time_unit\": {:?}",
            t.len() - 1,
            unit_words(u),
            1.0 / (m * u.seconds()),
            declared.name(),
            u.name()
        ),
        None => format!(
            "the timestamps of device {name:?} step by {m} (median of its first {} intervals), \
             which fits no time unit at 1-2000 Hz ({as_declared})",
            t.len() - 1
        ),
    })
}

fn unit_words(u: TimeUnit) -> &'static str {
    match u {
        TimeUnit::Seconds => "seconds",
        TimeUnit::Milliseconds => "milliseconds",
        TimeUnit::Microseconds => "microseconds",
        TimeUnit::Nanoseconds => "nanoseconds",
    }
}

/// Recent grid frames of raw (uncalibrated) orientations, for a calibration: at most
/// `max_frames`, and nothing older than `keep_s` before the newest unless `pin` says so (a
/// calibration in progress keeps its standing interval).
pub struct History {
    frames: VecDeque<(f64, Vec<[f64; 4]>)>,
    max_frames: usize,
    keep_s: f64,
}

/// Seconds of grid frames kept for a `calibrate` whose standing interval lies in the past.
pub const HISTORY_S: f64 = 15.0;
/// Most grid frames kept: 80 s at 100 Hz, enough for the longest standing interval and the
/// walk after it at any rate up to 200 Hz (7 devices: 230 bytes a frame, under 2 MiB).
pub const MAX_HISTORY_FRAMES: usize = 8192;

impl History {
    pub fn new(max_frames: usize, keep_s: f64) -> History {
        History {
            frames: VecDeque::new(),
            max_frames,
            keep_s,
        }
    }

    /// Adds a frame; drops what is older than `keep_s` (or than `pin`, whichever is older) and
    /// beyond `max_frames`.
    pub fn push(&mut self, t: f64, q: Vec<[f64; 4]>, pin: Option<f64>) {
        self.frames.push_back((t, q));
        let keep_from = match pin {
            Some(p) => p.min(t - self.keep_s),
            None => t - self.keep_s,
        };
        while self.frames.len() > self.max_frames
            || self.frames.front().is_some_and(|f| f.0 < keep_from)
        {
            self.frames.pop_front();
        }
    }

    /// The oldest frame's time.
    pub fn oldest(&self) -> Option<f64> {
        self.frames.front().map(|f| f.0)
    }

    /// The frames with `start <= t <= end`.
    pub fn between(&self, start: f64, end: f64) -> impl Iterator<Item = &(f64, Vec<[f64; 4]>)> {
        self.frames
            .iter()
            .filter(move |f| f.0 >= start && f.0 <= end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn about_z(a: f64) -> [f64; 4] {
        [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()]
    }

    fn cfg(dt: f64) -> AlignConfig {
        AlignConfig {
            dt,
            max_gap_s: MAX_GAP_S,
            max_wait_s: MAX_WAIT_S,
            max_buffered: 64,
        }
    }

    /// Two devices turning at 1 rad/s, one 5 ms behind the other, both at 50 Hz, on a 50 Hz
    /// grid: frames start at the later first sample, every orientation is the turn's at the
    /// grid time (slerp is exact for a constant turn), and a frame comes only once both have
    /// data past its time.
    #[test]
    fn asynchronous_devices_meet_on_the_grid() {
        let mut a = Aligner::new(2, cfg(0.02));
        let mut frames = Vec::new();
        for i in 0..50 {
            let t = i as f64 * 0.02;
            a.push(0, t, about_z(t)).unwrap();
            while let Some(f) = a.next_frame() {
                frames.push(f);
            }
            a.push(1, t + 0.005, about_z(t + 0.005)).unwrap();
            while let Some(f) = a.next_frame() {
                frames.push(f);
            }
        }
        // Grid from 0.005; the last grid time both reach is 0.985 (device 0 ends at 0.98 <
        // 0.985, so 0.965 is the last).
        assert_eq!(frames.len(), 49);
        for (g, q) in &frames {
            for v in q {
                let w = about_z(*g);
                assert!((0..4).all(|k| (v[k] - w[k]).abs() < 1e-12), "{g}");
            }
        }
        assert!((frames[0].0 - 0.005).abs() < 1e-15);
    }

    /// A lost packet (40 ms between samples) is bridged; a lost 0.3 s is a gap whose grid
    /// times get no frame, and the grid goes on after it.
    #[test]
    fn lost_packets_are_bridged_and_long_gaps_left_out() {
        let mut a = Aligner::new(2, cfg(0.02));
        let mut times = Vec::new();
        for i in 0..100 {
            let t = i as f64 * 0.02;
            a.push(0, t, about_z(t)).unwrap();
            if i != 10 && !(30..45).contains(&i) {
                a.push(1, t, about_z(t)).unwrap();
            }
            while let Some((g, _)) = a.next_frame() {
                times.push(g);
            }
        }
        // Device 1's samples 29 and 45 are 0.32 s apart: grid times 30..44 are left out; the
        // lost sample 10 is bridged.
        assert_eq!(times.len(), 100 - 15);
        assert!(times.iter().any(|&g| (g - 0.2).abs() < 1e-9));
        assert!(!times.iter().any(|&g| g > 0.59 && g < 0.89));
    }

    /// A device that stops sending holds the grid back at most `max_wait_s`; a jump of a day
    /// skips the grid forward at once.
    #[test]
    fn a_silent_device_is_waited_for_a_bounded_time() {
        let mut a = Aligner::new(
            2,
            AlignConfig {
                max_buffered: MAX_BUFFERED,
                ..cfg(0.01)
            },
        );
        a.push(0, 0.0, about_z(0.0)).unwrap();
        a.push(1, 0.0, about_z(0.0)).unwrap();
        assert!(a.next_frame().is_some());
        for i in 1..=150 {
            a.push(0, i as f64 * 0.01, about_z(0.0)).unwrap();
            assert!(a.next_frame().is_none());
        }
        // The grid gave up on the first 0.5 s past the wait.
        assert!(a.next_time().unwrap() >= 0.5 - 1e-9);
        assert!(a.buffered(0) <= 102, "{}", a.buffered(0));
        a.push(1, 86_400.0, about_z(0.0)).unwrap();
        a.push(0, 86_400.0, about_z(0.0)).unwrap();
        let (g, _) = a.next_frame().unwrap();
        assert!((g - 86_400.0).abs() < 1e-6, "{g}");
    }

    #[test]
    fn buffers_are_capped_and_times_must_increase() {
        let mut a = Aligner::new(2, cfg(0.01));
        for i in 0..64 {
            a.push(0, i as f64 * 1e-4, about_z(0.0)).unwrap();
        }
        assert_eq!(
            a.push(0, 1.0, about_z(0.0)),
            Err(PushError::Full {
                waiting_for: vec![1]
            })
        );
        assert!(matches!(
            a.push(0, 0.0, about_z(0.0)),
            Err(PushError::NotIncreasing { .. })
        ));
    }

    /// x-IMU3 microsecond timestamps at 50 Hz declared as seconds are refused, naming the unit
    /// they are in; the same declared as microseconds pass.
    #[test]
    fn the_probe_tells_the_unit_from_the_intervals() {
        let mut p = UnitProbe::default();
        let mut out = None;
        for i in 0..PROBE_SAMPLES {
            out = Some(p.push(
                917_418_209.0 + i as f64 * 20_000.0,
                (),
                TimeUnit::Seconds,
                "x",
            ));
        }
        let Some(Probed::WrongUnit(why)) = out else {
            panic!("refused")
        };
        assert!(
            why.contains("microseconds") && why.contains("\"us\""),
            "{why}"
        );
        let mut p = UnitProbe::default();
        for i in 0..PROBE_SAMPLES - 1 {
            assert!(matches!(
                p.push(i as f64 * 20_000.0, i, TimeUnit::Microseconds, "x"),
                Probed::Held
            ));
        }
        let Probed::Release(v) = p.push(1e6, 7, TimeUnit::Microseconds, "x") else {
            panic!("released")
        };
        assert_eq!(v.len(), PROBE_SAMPLES);
        assert!(p.passed());
    }

    #[test]
    fn history_keeps_its_window_and_a_pinned_start() {
        let mut h = History::new(1000, 1.0);
        for i in 0..300 {
            h.push(i as f64 * 0.01, vec![], None);
        }
        // Nothing older than a second before the newest (2.99 s), up to the rounding of the
        // times.
        let oldest = h.oldest().unwrap();
        assert!((1.99 - 1e-9..=2.0 + 1e-9).contains(&oldest), "{oldest}");
        for i in 300..600 {
            h.push(i as f64 * 0.01, vec![], Some(2.5));
        }
        assert!((h.oldest().unwrap() - 2.5).abs() < 1e-9);
        assert_eq!(h.between(2.5, 2.6).count(), 11);
    }
}
