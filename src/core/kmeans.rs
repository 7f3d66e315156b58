//! k-means clustering with seeded restarts; the run of lowest inertia is kept. Two algorithms:
//!
//! - [`KMeansAlgorithm::Classic`]: k-means++ seeding (O(n k) per restart) and Lloyd's iterations
//!   until no centre moves more than an absolute `tol` (squared distance). The answers of every
//!   fit before issue 9, bit for bit; its assignment step runs on every core (each point's nearest
//!   centre does not depend on the split, and the centres are summed in point order).
//! - [`KMeansAlgorithm::Scalable`]: k-means|| seeding (Bahmani et al., "Scalable K-Means++", VLDB
//!   2012: oversampling `2k` per round, 5 rounds, the candidates weighted by the points nearest
//!   to them and reclustered by greedy weighted k-means++ as scikit-learn's), then Lloyd's iterations accelerated by
//!   Hamerly's bounds ("Making k-means even faster", SDM 2010), stopping when the sum of squared
//!   centre shifts is at most `tol` times the mean per-dimension variance of the points
//!   (scikit-learn's rule) or when no label changes. Deterministic for a seed whatever the number
//!   of threads: random draws are made per fixed chunk of points, and every reduction runs in
//!   point order.
//!
//! Assignment uses a nearest-centre search ([`NearestIndex`], or a two-nearest k-d tree for
//! Hamerly's bounds), so large k stays affordable.
//!
//! A cluster that loses all its points during Lloyd iterations is re-seeded at the point farthest
//! from its current centre (counted in [`KMeansFit::reseeded`]); if there are fewer distinct points
//! than clusters some may stay empty, and the caller decides what to do with them (the trainer
//! drops them and reports it).

use super::nn::NearestIndex;
use super::rng::Rng;
use serde::{Deserialize, Serialize};

/// Which k-means to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KMeansAlgorithm {
    /// k-means++ seeding and Lloyd to an absolute tolerance: the fits made before issue 9.
    Classic,
    /// k-means|| seeding and Hamerly-accelerated Lloyd to a relative tolerance.
    Scalable,
}

impl KMeansAlgorithm {
    /// The tolerance this algorithm is meant to run with: classic, 1e-12 (squared distance, the
    /// value training always used); scalable, 1e-4 of the mean per-dimension variance
    /// (scikit-learn's default).
    pub fn default_tol(self) -> f64 {
        match self {
            KMeansAlgorithm::Classic => 1e-12,
            KMeansAlgorithm::Scalable => 1e-4,
        }
    }

    /// The algorithm of fits stored before the choice existed.
    pub fn legacy() -> KMeansAlgorithm {
        KMeansAlgorithm::Classic
    }
}

impl std::fmt::Display for KMeansAlgorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            KMeansAlgorithm::Classic => "classic",
            KMeansAlgorithm::Scalable => "scalable",
        })
    }
}

impl std::str::FromStr for KMeansAlgorithm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "classic" => Ok(KMeansAlgorithm::Classic),
            "scalable" => Ok(KMeansAlgorithm::Scalable),
            _ => Err(format!(
                "unknown k-means algorithm {s:?} (classic or scalable)"
            )),
        }
    }
}

/// Parameters of a k-means fit.
#[derive(Clone, Debug, PartialEq)]
pub struct KMeansParams {
    /// Number of clusters, at least 1.
    pub k: usize,
    /// Independent seeded restarts; the lowest inertia wins.
    pub restarts: usize,
    /// Lloyd iterations per restart at most.
    pub max_iter: usize,
    /// Classic: stop when no centre moves more than this (squared distance) in an iteration.
    /// Scalable: stop when the sum of the squared centre shifts of an iteration is at most this
    /// times the mean per-dimension variance of the points.
    pub tol: f64,
    /// Seed of the whole fit.
    pub seed: u64,
    /// The algorithm.
    pub algorithm: KMeansAlgorithm,
    /// Threads for the assignment steps; 0 for `std::thread::available_parallelism`. The answer
    /// does not depend on it.
    pub threads: usize,
}

impl Default for KMeansParams {
    fn default() -> Self {
        KMeansParams {
            k: 8,
            restarts: 5,
            max_iter: 100,
            tol: 1e-12,
            seed: 0,
            algorithm: KMeansAlgorithm::Classic,
            threads: 0,
        }
    }
}

/// A fitted clustering.
#[derive(Clone, Debug, PartialEq)]
pub struct KMeansFit {
    /// Dimension of the points.
    pub d: usize,
    /// Centres, k x d row-major.
    pub centres: Vec<f64>,
    /// Cluster of every point.
    pub labels: Vec<usize>,
    /// Points per cluster.
    pub sizes: Vec<usize>,
    /// Sum of squared distances of points to their centres.
    pub inertia: f64,
    /// Lloyd iterations of the winning restart.
    pub iterations: usize,
    /// Empty clusters re-seeded during the winning restart.
    pub reseeded: usize,
}

/// Why a clustering could not be fitted.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum KMeansError {
    #[error("k-means needs k >= 1")]
    ZeroClusters,
    #[error("k-means with k = {k} needs at least k points, got {n}")]
    NotEnoughSamples { k: usize, n: usize },
    #[error("k-means input has a non-finite value at point {0}")]
    NonFinite(usize),
}

#[inline]
fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Points per unit of parallel work. Fixed, so that per-chunk random draws (k-means||) do not
/// depend on the number of threads.
const CHUNK: usize = 4096;

/// The number of threads `threads` asks for (0: all the machine offers).
fn thread_count(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
}

/// Maps `f` over `items` on up to `threads` scoped threads, each taking a contiguous run of
/// items; the results come back in item order.
fn par_map<T: Send, R: Send>(threads: usize, items: Vec<T>, f: impl Fn(T) -> R + Sync) -> Vec<R> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.into_iter().map(f).collect();
    }
    let per = items.len().div_ceil(threads);
    let mut groups: Vec<Vec<T>> = Vec::with_capacity(threads);
    let mut it = items.into_iter();
    loop {
        let g: Vec<T> = it.by_ref().take(per).collect();
        if g.is_empty() {
            break;
        }
        groups.push(g);
    }
    let f = &f;
    std::thread::scope(|s| {
        let handles: Vec<_> = groups
            .into_iter()
            .map(|g| s.spawn(move || g.into_iter().map(f).collect::<Vec<R>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("k-means worker panicked"))
            .collect()
    })
}

/// Clusters the rows of `points` (n x d, row-major).
pub fn kmeans(points: &[f64], d: usize, params: &KMeansParams) -> Result<KMeansFit, KMeansError> {
    kmeans_with_progress(points, d, params, &mut |_| {})
}

/// [`kmeans`], reporting the fraction of restarts done (0 to 1) after each restart.
pub fn kmeans_with_progress(
    points: &[f64],
    d: usize,
    params: &KMeansParams,
    progress: &mut dyn FnMut(f64),
) -> Result<KMeansFit, KMeansError> {
    let n = points.len() / d.max(1);
    if params.k == 0 {
        return Err(KMeansError::ZeroClusters);
    }
    if n < params.k {
        return Err(KMeansError::NotEnoughSamples { k: params.k, n });
    }
    if let Some(i) = points.iter().position(|v| !v.is_finite()) {
        return Err(KMeansError::NonFinite(i / d));
    }
    let threads = thread_count(params.threads);
    let mut rng = Rng::new(params.seed);
    let mut best: Option<KMeansFit> = None;
    let restarts = params.restarts.max(1);
    for r in 0..restarts {
        let fit = match params.algorithm {
            KMeansAlgorithm::Classic => lloyd(points, d, n, params, &mut rng, threads),
            KMeansAlgorithm::Scalable => {
                // Each restart draws from its own generator, seeded from the fit's.
                let mut restart_rng = Rng::new(rng.next_u64());
                scalable(points, d, n, params, &mut restart_rng, threads)
            }
        };
        if best.as_ref().is_none_or(|b| fit.inertia < b.inertia) {
            best = Some(fit);
        }
        progress((r + 1) as f64 / restarts as f64);
    }
    Ok(best.expect("at least one restart"))
}

/// k-means++ seeding (Arthur and Vassilvitskii): the first centre uniformly, each next one with
/// probability proportional to the squared distance to the nearest centre chosen so far.
fn seed_plus_plus(points: &[f64], d: usize, n: usize, k: usize, rng: &mut Rng) -> Vec<f64> {
    let mut centres = Vec::with_capacity(k * d);
    let first = rng.below(n);
    centres.extend_from_slice(&points[first * d..(first + 1) * d]);
    let mut d2: Vec<f64> = (0..n)
        .map(|i| dist2(&points[i * d..(i + 1) * d], &centres[0..d]))
        .collect();
    for c in 1..k {
        let total: f64 = d2.iter().sum();
        let pick = if total > 0.0 {
            let mut r = rng.uniform() * total;
            let mut chosen = n - 1;
            for (i, w) in d2.iter().enumerate() {
                if r < *w {
                    chosen = i;
                    break;
                }
                r -= w;
            }
            chosen
        } else {
            // Every point sits on a centre already: duplicates only, pick uniformly.
            rng.below(n)
        };
        centres.extend_from_slice(&points[pick * d..(pick + 1) * d]);
        let new = &centres[c * d..(c + 1) * d];
        for (i, w) in d2.iter_mut().enumerate() {
            let s = dist2(&points[i * d..(i + 1) * d], new);
            if s < *w {
                *w = s;
            }
        }
    }
    centres
}

/// Nearest centre and its squared distance for every point, in parallel.
fn assign_nearest(
    points: &[f64],
    d: usize,
    index: &NearestIndex,
    labels: &mut [usize],
    dists: &mut [f64],
    threads: usize,
) {
    let items: Vec<_> = points
        .chunks(CHUNK * d)
        .zip(labels.chunks_mut(CHUNK))
        .zip(dists.chunks_mut(CHUNK))
        .collect();
    par_map(threads, items, |((pts, labels), dists)| {
        for ((p, l), s) in pts.chunks_exact(d).zip(labels).zip(dists) {
            let (c, dd) = index.nearest(p).expect("k >= 1 centres");
            *l = c;
            *s = dd;
        }
    });
}

fn lloyd(
    points: &[f64],
    d: usize,
    n: usize,
    p: &KMeansParams,
    rng: &mut Rng,
    threads: usize,
) -> KMeansFit {
    let k = p.k;
    let mut centres = seed_plus_plus(points, d, n, k, rng);
    let mut labels = vec![0usize; n];
    let mut dists = vec![0.0; n];
    let mut sums = vec![0.0; k * d];
    let mut sizes = vec![0usize; k];
    let mut reseeded = 0;
    let mut iterations = 0;
    for it in 0..p.max_iter.max(1) {
        iterations = it + 1;
        let index = NearestIndex::new(&centres, d);
        assign_nearest(points, d, &index, &mut labels, &mut dists, threads);
        sums.iter_mut().for_each(|s| *s = 0.0);
        sizes.iter_mut().for_each(|s| *s = 0);
        for i in 0..n {
            let c = labels[i];
            sizes[c] += 1;
            for j in 0..d {
                sums[c * d + j] += points[i * d + j];
            }
        }
        reseeded += reseed_empty(points, d, &mut labels, &mut dists, &mut sums, &mut sizes);
        let mut shift: f64 = 0.0;
        for c in 0..k {
            if sizes[c] == 0 {
                continue;
            }
            for j in 0..d {
                let v = sums[c * d + j] / sizes[c] as f64;
                shift = shift.max((v - centres[c * d + j]).powi(2));
                centres[c * d + j] = v;
            }
        }
        if shift <= p.tol {
            break;
        }
    }
    // Final assignment against the final centres, so labels, sizes and inertia are consistent.
    let index = NearestIndex::new(&centres, d);
    assign_nearest(points, d, &index, &mut labels, &mut dists, threads);
    sizes.iter_mut().for_each(|s| *s = 0);
    let mut inertia = 0.0;
    for (&l, &s) in labels.iter().zip(&dists) {
        sizes[l] += 1;
        inertia += s;
    }
    KMeansFit {
        d,
        centres,
        labels,
        sizes,
        inertia,
        iterations,
        reseeded,
    }
}

/// Re-seeds empty clusters at the points farthest from their centres (`dists`, squared), taking
/// each such point out of a cluster that keeps at least one other point; `sums` and `sizes` are
/// the clusters' coordinate sums and counts. Returns how many clusters were re-seeded.
fn reseed_empty(
    points: &[f64],
    d: usize,
    labels: &mut [usize],
    dists: &mut [f64],
    sums: &mut [f64],
    sizes: &mut [usize],
) -> usize {
    let mut reseeded = 0;
    for c in 0..sizes.len() {
        if sizes[c] > 0 {
            continue;
        }
        let mut far = None;
        let mut far_d = 0.0;
        for i in 0..labels.len() {
            if sizes[labels[i]] > 1 && dists[i] > far_d {
                far_d = dists[i];
                far = Some(i);
            }
        }
        if let Some(i) = far {
            let old = labels[i];
            sizes[old] -= 1;
            for j in 0..d {
                sums[old * d + j] -= points[i * d + j];
                sums[c * d + j] = points[i * d + j];
            }
            sizes[c] = 1;
            labels[i] = c;
            dists[i] = 0.0;
            reseeded += 1;
        }
    }
    reseeded
}

// ----- The scalable path -----

/// k-means|| oversampling factor, in multiples of k (the paper's experiments use 0.1k to 10k;
/// 2k with 5 rounds matches k-means++ quality there).
const OVERSAMPLING: f64 = 2.0;
/// k-means|| rounds (the paper finds 5 enough).
const ROUNDS: usize = 5;

/// The generator of one chunk in one k-means|| round: a function of the round's seed and the
/// chunk only, never of which thread runs it.
fn chunk_rng(round_seed: u64, chunk: usize) -> Rng {
    Rng::new(round_seed ^ (chunk as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// k-means|| seeding: `k` centres (k x d row-major).
fn seed_parallel(
    points: &[f64],
    d: usize,
    n: usize,
    k: usize,
    rng: &mut Rng,
    threads: usize,
) -> Vec<f64> {
    let first = rng.below(n);
    let mut cands: Vec<usize> = vec![first];
    let c0 = &points[first * d..(first + 1) * d];
    let mut d2 = vec![0.0; n];
    {
        let items: Vec<_> = points.chunks(CHUNK * d).zip(d2.chunks_mut(CHUNK)).collect();
        par_map(threads, items, |(pts, d2)| {
            for (p, s) in pts.chunks_exact(d).zip(d2) {
                *s = dist2(p, c0);
            }
        });
    }
    let l = OVERSAMPLING * k as f64;
    for _ in 0..ROUNDS {
        let psi: f64 = d2.iter().sum();
        let round_seed = rng.next_u64();
        if psi <= 0.0 {
            break;
        }
        // Each point joins independently with probability min(1, l d2 / psi).
        let items: Vec<_> = d2.chunks(CHUNK).enumerate().collect();
        let picked: Vec<Vec<usize>> = par_map(threads, items, |(c, d2)| {
            let mut r = chunk_rng(round_seed, c);
            let mut out = Vec::new();
            for (j, &s) in d2.iter().enumerate() {
                if r.uniform() * psi < l * s {
                    out.push(c * CHUNK + j);
                }
            }
            out
        });
        let new: Vec<usize> = picked.into_iter().flatten().collect();
        if new.is_empty() {
            continue;
        }
        let mut coords = Vec::with_capacity(new.len() * d);
        for &i in &new {
            coords.extend_from_slice(&points[i * d..(i + 1) * d]);
        }
        let index = NearestIndex::new(&coords, d);
        let items: Vec<_> = points.chunks(CHUNK * d).zip(d2.chunks_mut(CHUNK)).collect();
        par_map(threads, items, |(pts, d2)| {
            for (p, s) in pts.chunks_exact(d).zip(d2) {
                if *s > 0.0 {
                    let (_, t) = index.nearest(p).expect("candidates");
                    if t < *s {
                        *s = t;
                    }
                }
            }
        });
        cands.extend(new);
    }
    if cands.len() <= k {
        // Too few distinct points were drawn (duplicates only, or tiny n): k-means++ on all.
        return seed_plus_plus(points, d, n, k, rng);
    }
    // Weight every candidate by the points nearest to it.
    let mut coords = Vec::with_capacity(cands.len() * d);
    for &i in &cands {
        coords.extend_from_slice(&points[i * d..(i + 1) * d]);
    }
    let index = NearestIndex::new(&coords, d);
    let mut labels = vec![0usize; n];
    let mut dists = vec![0.0; n];
    assign_nearest(points, d, &index, &mut labels, &mut dists, threads);
    let mut w = vec![0.0; cands.len()];
    for &c in &labels {
        w[c] += 1.0;
    }
    // Drop candidates nobody is nearest to (duplicates).
    let mut kept = Vec::with_capacity(coords.len());
    let mut kw = Vec::with_capacity(w.len());
    for (c, &wc) in w.iter().enumerate() {
        if wc > 0.0 {
            kept.extend_from_slice(&coords[c * d..(c + 1) * d]);
            kw.push(wc);
        }
    }
    if kw.len() <= k {
        return seed_plus_plus(points, d, n, k, rng);
    }
    weighted_plus_plus(&kept, &kw, d, k, rng)
}

/// Candidates per block of the weighted k-means++.
const BLOCK: usize = 32;

/// Orders `ids[lo..hi]` spatially (median splits on the widest dimension) and records the ranges
/// of at most [`BLOCK`] ids as blocks.
fn spatial_blocks(
    pts: &[f64],
    d: usize,
    ids: &mut [usize],
    lo: usize,
    out: &mut Vec<(usize, usize)>,
) {
    let m = ids.len();
    if m <= BLOCK {
        out.push((lo, lo + m));
        return;
    }
    let mut best = (0, -1.0);
    for j in 0..d {
        let (mut a, mut b) = (f64::INFINITY, f64::NEG_INFINITY);
        for &i in ids.iter() {
            let v = pts[i * d + j];
            a = a.min(v);
            b = b.max(v);
        }
        if b - a > best.1 {
            best = (j, b - a);
        }
    }
    let dim = best.0;
    let mid = m / 2;
    ids.select_nth_unstable_by(mid, |&x, &y| {
        pts[x * d + dim]
            .total_cmp(&pts[y * d + dim])
            .then(x.cmp(&y))
    });
    let (left, right) = ids.split_at_mut(mid);
    spatial_blocks(pts, d, left, lo, out);
    spatial_blocks(pts, d, right, lo + mid, out);
}

/// Blocks per group of the weighted k-means++ (a second level of bounding boxes).
const GROUP: usize = 32;

/// Squared distance from `q` to the box `[lo, hi]` (0 inside).
#[inline]
fn box_gap2(q: &[f64], lo: &[f64], hi: &[f64]) -> f64 {
    let mut gap = 0.0;
    for ((v, a), b) in q.iter().zip(lo).zip(hi) {
        let g = (a - v).max(v - b).max(0.0);
        gap += g * g;
    }
    gap
}

/// Greedy weighted k-means++ over `m` candidates (m x d, weights `w > 0`), as scikit-learn's
/// k-means++ (Arthur and Vassilvitskii's greedy variant): the first centre with probability
/// proportional to its weight; then, for each next centre, `2 + ln k` trials drawn with
/// probability proportional to weight times squared distance to the nearest chosen centre, and
/// the trial that lowers the weighted potential most is kept. The candidates are kept in spatial
/// blocks and groups of blocks with bounding boxes and their largest squared distance, so a trial
/// only visits the blocks it can bring closer, and a draw walks block sums: far below O(m) per
/// trial once the centres cover the set.
fn weighted_plus_plus(cand: &[f64], w: &[f64], d: usize, k: usize, rng: &mut Rng) -> Vec<f64> {
    let m = w.len();
    let mut ids: Vec<usize> = (0..m).collect();
    let mut blocks = Vec::new();
    spatial_blocks(cand, d, &mut ids, 0, &mut blocks);
    let mut pts = Vec::with_capacity(m * d);
    let mut wts = Vec::with_capacity(m);
    for &i in &ids {
        pts.extend_from_slice(&cand[i * d..(i + 1) * d]);
        wts.push(w[i]);
    }
    let nb = blocks.len();
    let ng = nb.div_ceil(GROUP);
    let mut lo = vec![f64::INFINITY; nb * d];
    let mut hi = vec![f64::NEG_INFINITY; nb * d];
    let mut glo = vec![f64::INFINITY; ng * d];
    let mut ghi = vec![f64::NEG_INFINITY; ng * d];
    for (b, &(a, e)) in blocks.iter().enumerate() {
        let g = b / GROUP;
        for i in a..e {
            for j in 0..d {
                let v = pts[i * d + j];
                lo[b * d + j] = lo[b * d + j].min(v);
                hi[b * d + j] = hi[b * d + j].max(v);
                glo[g * d + j] = glo[g * d + j].min(v);
                ghi[g * d + j] = ghi[g * d + j].max(v);
            }
        }
    }
    let mut d2 = vec![f64::INFINITY; m];
    let mut bsum = vec![0.0; nb];
    let mut bmax = vec![f64::INFINITY; nb];
    let mut gmax = vec![f64::INFINITY; ng];
    // How much adding `q` would lower the weighted potential.
    let reduction = |q: &[f64], d2: &[f64], bmax: &[f64], gmax: &[f64]| -> f64 {
        let mut red = 0.0;
        for g in 0..ng {
            if box_gap2(q, &glo[g * d..(g + 1) * d], &ghi[g * d..(g + 1) * d]) >= gmax[g] {
                continue;
            }
            for b in g * GROUP..((g + 1) * GROUP).min(nb) {
                if box_gap2(q, &lo[b * d..(b + 1) * d], &hi[b * d..(b + 1) * d]) >= bmax[b] {
                    continue;
                }
                let (a, e) = blocks[b];
                for i in a..e {
                    let t = dist2(&pts[i * d..(i + 1) * d], q);
                    if t < d2[i] {
                        red += wts[i] * (d2[i] - t);
                    }
                }
            }
        }
        red
    };
    let mut centres = Vec::with_capacity(k * d);
    // The first centre by weight alone.
    let total_w: f64 = wts.iter().sum();
    let mut r = rng.uniform() * total_w;
    let mut pick = m - 1;
    for (i, &wi) in wts.iter().enumerate() {
        if r < wi {
            pick = i;
            break;
        }
        r -= wi;
    }
    let trials = 2 + (k as f64).ln() as usize;
    for c in 0..k {
        if c > 0 {
            let total: f64 = bsum.iter().sum();
            pick = if total > 0.0 {
                let mut best = (usize::MAX, f64::NEG_INFINITY);
                for _ in 0..trials {
                    let t = draw(rng.uniform() * total, &bsum, &blocks, &wts, &d2);
                    let red = reduction(&pts[t * d..(t + 1) * d], &d2, &bmax, &gmax);
                    if red > best.1 {
                        best = (t, red);
                    }
                }
                best.0
            } else {
                rng.below(m)
            };
        }
        let new = pts[pick * d..(pick + 1) * d].to_vec();
        for g in 0..ng {
            if box_gap2(&new, &glo[g * d..(g + 1) * d], &ghi[g * d..(g + 1) * d]) >= gmax[g] {
                continue;
            }
            let bs = g * GROUP..((g + 1) * GROUP).min(nb);
            for b in bs.clone() {
                if box_gap2(&new, &lo[b * d..(b + 1) * d], &hi[b * d..(b + 1) * d]) >= bmax[b] {
                    continue;
                }
                let (a, e) = blocks[b];
                let (mut s, mut mx) = (0.0, 0.0f64);
                for i in a..e {
                    let t = dist2(&pts[i * d..(i + 1) * d], &new);
                    if t < d2[i] {
                        d2[i] = t;
                    }
                    s += wts[i] * d2[i];
                    mx = mx.max(d2[i]);
                }
                bsum[b] = s;
                bmax[b] = mx;
            }
            gmax[g] = bs.map(|b| bmax[b]).fold(0.0, f64::max);
        }
        centres.extend_from_slice(&new);
    }
    centres
}

/// The candidate where `r` (uniform in [0, total of `bsum`)) falls when walking the weighted
/// potentials `w d2` block by block; rounding at the end falls back to the last positive one.
fn draw(mut r: f64, bsum: &[f64], blocks: &[(usize, usize)], w: &[f64], d2: &[f64]) -> usize {
    let mut chosen = None;
    let mut last_positive = 0;
    for (b, &s) in bsum.iter().enumerate() {
        if s <= 0.0 {
            continue;
        }
        last_positive = b;
        if r < s {
            chosen = Some(b);
            break;
        }
        r -= s;
    }
    let (a, e) = blocks[chosen.unwrap_or(last_positive)];
    let mut last = a;
    for i in a..e {
        let t = w[i] * d2[i];
        if t <= 0.0 {
            continue;
        }
        last = i;
        if r < t {
            return i;
        }
        r -= t;
    }
    last
}

/// A static k-d tree answering the nearest and second-nearest point of a query (for Hamerly's
/// bounds, which need the distance to the second-closest centre).
struct Tree2 {
    d: usize,
    /// Points in tree order, row-major.
    pts: Vec<f64>,
    /// Original index of each point in tree order.
    ids: Vec<usize>,
    nodes: Vec<TNode>,
}

struct TNode {
    /// Split dimension; `usize::MAX` for a leaf.
    dim: usize,
    split: f64,
    /// Inner: the children; leaf: the range `[a, b)` of points.
    a: usize,
    b: usize,
}

const TREE_LEAF: usize = 8;

impl Tree2 {
    fn new(points: &[f64], d: usize) -> Tree2 {
        let n = points.len() / d;
        let mut ids: Vec<usize> = (0..n).collect();
        let mut nodes = Vec::new();
        Self::build(points, d, &mut ids, 0, &mut nodes);
        let mut pts = Vec::with_capacity(points.len());
        for &i in &ids {
            pts.extend_from_slice(&points[i * d..(i + 1) * d]);
        }
        Tree2 { d, pts, ids, nodes }
    }

    fn build(
        points: &[f64],
        d: usize,
        ids: &mut [usize],
        lo: usize,
        nodes: &mut Vec<TNode>,
    ) -> usize {
        let me = nodes.len();
        let m = ids.len();
        if m <= TREE_LEAF {
            nodes.push(TNode {
                dim: usize::MAX,
                split: 0.0,
                a: lo,
                b: lo + m,
            });
            return me;
        }
        let mut best = (0, -1.0);
        for j in 0..d {
            let (mut a, mut b) = (f64::INFINITY, f64::NEG_INFINITY);
            for &i in ids.iter() {
                let v = points[i * d + j];
                a = a.min(v);
                b = b.max(v);
            }
            if b - a > best.1 {
                best = (j, b - a);
            }
        }
        let dim = best.0;
        let mid = m / 2;
        ids.select_nth_unstable_by(mid, |&x, &y| {
            points[x * d + dim]
                .total_cmp(&points[y * d + dim])
                .then(x.cmp(&y))
        });
        let split = points[ids[mid] * d + dim];
        nodes.push(TNode {
            dim,
            split,
            a: 0,
            b: 0,
        });
        let (left, right) = ids.split_at_mut(mid);
        let a = Self::build(points, d, left, lo, nodes);
        let b = Self::build(points, d, right, lo + mid, nodes);
        nodes[me].a = a;
        nodes[me].b = b;
        me
    }

    /// (nearest original index, its squared distance, squared distance of the second nearest;
    /// infinity when there is only one point).
    #[inline]
    fn nearest2(&self, q: &[f64]) -> (usize, f64, f64) {
        let mut best = (usize::MAX, f64::INFINITY, f64::INFINITY);
        self.descend(0, q, &mut best);
        (self.ids[best.0], best.1, best.2)
    }

    fn descend(&self, node: usize, q: &[f64], best: &mut (usize, f64, f64)) {
        let nd = &self.nodes[node];
        if nd.dim == usize::MAX {
            let d = self.d;
            for i in nd.a..nd.b {
                let s = dist2(&self.pts[i * d..(i + 1) * d], q);
                if s < best.1 {
                    best.2 = best.1;
                    best.1 = s;
                    best.0 = i;
                } else if s < best.2 {
                    best.2 = s;
                }
            }
            return;
        }
        let diff = q[nd.dim] - nd.split;
        let (near, far) = if diff < 0.0 {
            (nd.a, nd.b)
        } else {
            (nd.b, nd.a)
        };
        self.descend(near, q, best);
        if diff * diff < best.2 {
            self.descend(far, q, best);
        }
    }
}

/// Mean over dimensions of the per-dimension variance of the points (population variance).
fn mean_variance(points: &[f64], d: usize, n: usize) -> f64 {
    let mut total = 0.0;
    for j in 0..d {
        let mean = points.iter().skip(j).step_by(d).sum::<f64>() / n as f64;
        let var = points
            .iter()
            .skip(j)
            .step_by(d)
            .map(|v| (v - mean) * (v - mean))
            .sum::<f64>()
            / n as f64;
        total += var;
    }
    total / d as f64
}

/// Hamerly's assignment step: for every point whose upper bound `u` (distance to its centre)
/// exceeds both its lower bound `l` (to the second-closest centre) and half the distance from its
/// centre to the nearest other centre, tighten `u`, and if that is not enough search the two
/// nearest centres. Returns how many labels changed.
fn hamerly_assign(
    points: &[f64],
    d: usize,
    centres: &[f64],
    labels: &mut [usize],
    upper: &mut [f64],
    lower: &mut [f64],
    threads: usize,
) -> usize {
    let tree = Tree2::new(centres, d);
    let k = centres.len() / d;
    // Half the distance from each centre to its nearest other centre.
    let half: Vec<f64> = if k > 1 {
        let items: Vec<_> = centres.chunks(CHUNK * d).collect();
        par_map(threads, items, |cs| {
            cs.chunks_exact(d)
                .map(|c| 0.5 * tree.nearest2(c).2.sqrt())
                .collect::<Vec<f64>>()
        })
        .into_iter()
        .flatten()
        .collect()
    } else {
        vec![f64::INFINITY; k]
    };
    let items: Vec<_> = points
        .chunks(CHUNK * d)
        .zip(labels.chunks_mut(CHUNK))
        .zip(upper.chunks_mut(CHUNK))
        .zip(lower.chunks_mut(CHUNK))
        .collect();
    par_map(threads, items, |(((pts, labels), upper), lower)| {
        let mut changed = 0;
        for (((p, a), u), l) in pts.chunks_exact(d).zip(labels).zip(upper).zip(lower) {
            let m = half[*a].max(*l);
            if *u <= m {
                continue;
            }
            *u = dist2(p, &centres[*a * d..(*a + 1) * d]).sqrt();
            if *u <= m {
                continue;
            }
            let (c, d1, d2) = tree.nearest2(p);
            if c != *a {
                changed += 1;
                *a = c;
            }
            *u = d1.sqrt();
            *l = d2.sqrt();
        }
        changed
    })
    .into_iter()
    .sum()
}

/// One restart of the scalable path: k-means|| seeding, then Hamerly-accelerated Lloyd.
fn scalable(
    points: &[f64],
    d: usize,
    n: usize,
    p: &KMeansParams,
    rng: &mut Rng,
    threads: usize,
) -> KMeansFit {
    let k = p.k;
    let mut centres = seed_parallel(points, d, n, k, rng, threads);
    let threshold = p.tol * mean_variance(points, d, n);
    let mut labels = vec![0usize; n];
    // Bounds start at "unknown": the first assignment searches every point.
    let mut upper = vec![f64::INFINITY; n];
    let mut lower = vec![0.0; n];
    hamerly_assign(
        points,
        d,
        &centres,
        &mut labels,
        &mut upper,
        &mut lower,
        threads,
    );
    let mut sums = vec![0.0; k * d];
    let mut sizes = vec![0usize; k];
    let mut delta = vec![0.0; k];
    let mut reseeded = 0;
    let mut iterations = 0;
    for it in 0..p.max_iter.max(1) {
        iterations = it + 1;
        sums.iter_mut().for_each(|s| *s = 0.0);
        sizes.iter_mut().for_each(|s| *s = 0);
        for i in 0..n {
            let c = labels[i];
            sizes[c] += 1;
            for j in 0..d {
                sums[c * d + j] += points[i * d + j];
            }
        }
        if sizes.contains(&0) {
            let mut dists: Vec<f64> = (0..n)
                .map(|i| {
                    dist2(
                        &points[i * d..(i + 1) * d],
                        &centres[labels[i] * d..(labels[i] + 1) * d],
                    )
                })
                .collect();
            let before: Vec<usize> = labels.clone();
            let r = reseed_empty(points, d, &mut labels, &mut dists, &mut sums, &mut sizes);
            if r > 0 {
                reseeded += r;
                for (((l, b), u), lw) in labels.iter().zip(&before).zip(&mut upper).zip(&mut lower)
                {
                    if l != b {
                        // The point is its new centre: distance 0; its second-closest is unknown.
                        *u = 0.0;
                        *lw = 0.0;
                    }
                }
            }
        }
        let mut shift = 0.0;
        for c in 0..k {
            if sizes[c] == 0 {
                delta[c] = 0.0;
                continue;
            }
            let mut s2 = 0.0;
            for j in 0..d {
                let v = sums[c * d + j] / sizes[c] as f64;
                s2 += (v - centres[c * d + j]) * (v - centres[c * d + j]);
                centres[c * d + j] = v;
            }
            shift += s2;
            delta[c] = s2.sqrt();
        }
        // Bounds follow the centres: the own centre moved at most delta[a] away, any other at
        // most the largest shift of the others closer.
        let (mut m1, mut arg1, mut m2) = (0.0, usize::MAX, 0.0);
        for (c, &v) in delta.iter().enumerate() {
            if v > m1 {
                m2 = m1;
                m1 = v;
                arg1 = c;
            } else if v > m2 {
                m2 = v;
            }
        }
        {
            let delta = &delta;
            let items: Vec<_> = labels
                .chunks(CHUNK)
                .zip(upper.chunks_mut(CHUNK))
                .zip(lower.chunks_mut(CHUNK))
                .collect();
            par_map(threads, items, |((labels, upper), lower)| {
                for ((a, u), l) in labels.iter().zip(upper).zip(lower) {
                    *u += delta[*a];
                    *l -= if *a == arg1 { m2 } else { m1 };
                }
            });
        }
        if shift <= threshold {
            break;
        }
        let changed = hamerly_assign(
            points,
            d,
            &centres,
            &mut labels,
            &mut upper,
            &mut lower,
            threads,
        );
        if changed == 0 {
            break;
        }
    }
    // Final assignment against the final centres, so labels, sizes and inertia are consistent.
    hamerly_assign(
        points,
        d,
        &centres,
        &mut labels,
        &mut upper,
        &mut lower,
        threads,
    );
    let mut dists = vec![0.0; n];
    {
        let centres = &centres;
        let items: Vec<_> = points
            .chunks(CHUNK * d)
            .zip(labels.chunks(CHUNK))
            .zip(dists.chunks_mut(CHUNK))
            .collect();
        par_map(threads, items, |((pts, labels), dists)| {
            for ((p, &a), s) in pts.chunks_exact(d).zip(labels).zip(dists) {
                *s = dist2(p, &centres[a * d..(a + 1) * d]);
            }
        });
    }
    sizes.iter_mut().for_each(|s| *s = 0);
    let mut inertia = 0.0;
    for (&l, &s) in labels.iter().zip(&dists) {
        sizes[l] += 1;
        inertia += s;
    }
    KMeansFit {
        d,
        centres,
        labels,
        sizes,
        inertia,
        iterations,
        reseeded,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Four blobs of 200 points, sigma 0.1, around centres 10 apart: any sensible clustering
    /// recovers them exactly, so each found centre is within 4 sigma / sqrt(200) * a few of a true
    /// one (0.05 is generous), every blob maps to one cluster, and the sizes are 200.
    #[test]
    fn kmeans_recovers_well_separated_blobs() {
        let truth = [
            [0.0, 0.0, 0.0],
            [10.0, 0.0, 0.0],
            [0.0, 10.0, 0.0],
            [0.0, 0.0, 10.0],
        ];
        let mut rng = Rng::new(5);
        let mut pts = Vec::new();
        for c in &truth {
            for _ in 0..200 {
                for v in c {
                    pts.push(v + rng.gauss(0.1));
                }
            }
        }
        let fit = kmeans(
            &pts,
            3,
            &KMeansParams {
                k: 4,
                seed: 1,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(fit.sizes.iter().sum::<usize>(), 800);
        for (b, c) in truth.iter().enumerate() {
            let label = fit.labels[b * 200];
            assert!(
                fit.labels[b * 200..(b + 1) * 200]
                    .iter()
                    .all(|&l| l == label)
            );
            assert_eq!(fit.sizes[label], 200);
            let centre = &fit.centres[label * 3..label * 3 + 3];
            assert!(dist2(centre, c).sqrt() < 0.05, "{centre:?} vs {c:?}");
        }
        // Inertia is about n d sigma^2 = 800 * 3 * 0.01 = 24.
        assert!((fit.inertia - 24.0).abs() < 3.0, "{}", fit.inertia);
    }

    #[test]
    fn same_seed_same_clustering() {
        let mut rng = Rng::new(2);
        let pts: Vec<f64> = (0..3000).map(|_| rng.gauss(1.0)).collect();
        let p = KMeansParams {
            k: 20,
            seed: 9,
            ..Default::default()
        };
        assert_eq!(kmeans(&pts, 3, &p).unwrap(), kmeans(&pts, 3, &p).unwrap());
    }

    #[test]
    fn more_clusters_than_distinct_points_leaves_empties_without_panicking() {
        // Six points, only two distinct: four of five clusters can never hold a point.
        let pts = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let fit = kmeans(
            &pts,
            2,
            &KMeansParams {
                k: 5,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(fit.sizes.iter().sum::<usize>(), 6);
        assert!(fit.sizes.iter().filter(|&&s| s > 0).count() <= 5);
        assert!(fit.inertia.abs() < 1e-12);
        assert!(fit.centres.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let p = KMeansParams {
            k: 3,
            ..Default::default()
        };
        assert_eq!(
            kmeans(&[0.0, 1.0], 1, &p),
            Err(KMeansError::NotEnoughSamples { k: 3, n: 2 })
        );
        assert_eq!(
            kmeans(&[0.0, 1.0, f64::NAN, 2.0], 1, &p),
            Err(KMeansError::NonFinite(2))
        );
    }

    /// The k-means of main before issue 9 (commit 5a1d664), copied verbatim but for the names:
    /// the classic path must reproduce it exactly.
    mod reference {
        use super::super::{KMeansError, KMeansFit, KMeansParams, dist2};
        use crate::core::nn::NearestIndex;
        use crate::core::rng::Rng;

        /// Clusters the rows of `points` (n x d, row-major).
        pub fn kmeans_ref(
            points: &[f64],
            d: usize,
            params: &KMeansParams,
        ) -> Result<KMeansFit, KMeansError> {
            kmeans_with_progress_ref(points, d, params, &mut |_| {})
        }

        /// [`kmeans`], reporting the fraction of restarts done (0 to 1) after each restart.
        fn kmeans_with_progress_ref(
            points: &[f64],
            d: usize,
            params: &KMeansParams,
            progress: &mut dyn FnMut(f64),
        ) -> Result<KMeansFit, KMeansError> {
            let n = points.len() / d.max(1);
            if params.k == 0 {
                return Err(KMeansError::ZeroClusters);
            }
            if n < params.k {
                return Err(KMeansError::NotEnoughSamples { k: params.k, n });
            }
            if let Some(i) = points.iter().position(|v| !v.is_finite()) {
                return Err(KMeansError::NonFinite(i / d));
            }
            let mut rng = Rng::new(params.seed);
            let mut best: Option<KMeansFit> = None;
            let restarts = params.restarts.max(1);
            for r in 0..restarts {
                let fit = lloyd_ref(points, d, n, params, &mut rng);
                if best.as_ref().is_none_or(|b| fit.inertia < b.inertia) {
                    best = Some(fit);
                }
                progress((r + 1) as f64 / restarts as f64);
            }
            Ok(best.expect("at least one restart"))
        }

        /// k-means++ seeding (Arthur and Vassilvitskii): the first centre uniformly, each next one with
        /// probability proportional to the squared distance to the nearest centre chosen so far.
        fn seed_plus_plus_ref(
            points: &[f64],
            d: usize,
            n: usize,
            k: usize,
            rng: &mut Rng,
        ) -> Vec<f64> {
            let mut centres = Vec::with_capacity(k * d);
            let first = rng.below(n);
            centres.extend_from_slice(&points[first * d..(first + 1) * d]);
            let mut d2: Vec<f64> = (0..n)
                .map(|i| dist2(&points[i * d..(i + 1) * d], &centres[0..d]))
                .collect();
            for c in 1..k {
                let total: f64 = d2.iter().sum();
                let pick = if total > 0.0 {
                    let mut r = rng.uniform() * total;
                    let mut chosen = n - 1;
                    for (i, w) in d2.iter().enumerate() {
                        if r < *w {
                            chosen = i;
                            break;
                        }
                        r -= w;
                    }
                    chosen
                } else {
                    // Every point sits on a centre already: duplicates only, pick uniformly.
                    rng.below(n)
                };
                centres.extend_from_slice(&points[pick * d..(pick + 1) * d]);
                let new = &centres[c * d..(c + 1) * d];
                for (i, w) in d2.iter_mut().enumerate() {
                    let s = dist2(&points[i * d..(i + 1) * d], new);
                    if s < *w {
                        *w = s;
                    }
                }
            }
            centres
        }

        fn lloyd_ref(
            points: &[f64],
            d: usize,
            n: usize,
            p: &KMeansParams,
            rng: &mut Rng,
        ) -> KMeansFit {
            let k = p.k;
            let mut centres = seed_plus_plus_ref(points, d, n, k, rng);
            let mut labels = vec![0usize; n];
            let mut dists = vec![0.0; n];
            let mut sums = vec![0.0; k * d];
            let mut sizes = vec![0usize; k];
            let mut reseeded = 0;
            let mut iterations = 0;
            for it in 0..p.max_iter.max(1) {
                iterations = it + 1;
                let index = NearestIndex::new(&centres, d);
                for i in 0..n {
                    let (c, s) = index
                        .nearest(&points[i * d..(i + 1) * d])
                        .expect("k >= 1 centres");
                    labels[i] = c;
                    dists[i] = s;
                }
                sums.iter_mut().for_each(|s| *s = 0.0);
                sizes.iter_mut().for_each(|s| *s = 0);
                for i in 0..n {
                    let c = labels[i];
                    sizes[c] += 1;
                    for j in 0..d {
                        sums[c * d + j] += points[i * d + j];
                    }
                }
                // Re-seed empty clusters at the points farthest from their centres, taking each such point
                // out of a cluster that keeps at least one other point.
                for c in 0..k {
                    if sizes[c] > 0 {
                        continue;
                    }
                    let mut far = None;
                    let mut far_d = 0.0;
                    for i in 0..n {
                        if sizes[labels[i]] > 1 && dists[i] > far_d {
                            far_d = dists[i];
                            far = Some(i);
                        }
                    }
                    if let Some(i) = far {
                        let old = labels[i];
                        sizes[old] -= 1;
                        for j in 0..d {
                            sums[old * d + j] -= points[i * d + j];
                            sums[c * d + j] = points[i * d + j];
                        }
                        sizes[c] = 1;
                        labels[i] = c;
                        dists[i] = 0.0;
                        reseeded += 1;
                    }
                }
                let mut shift: f64 = 0.0;
                for c in 0..k {
                    if sizes[c] == 0 {
                        continue;
                    }
                    for j in 0..d {
                        let v = sums[c * d + j] / sizes[c] as f64;
                        shift = shift.max((v - centres[c * d + j]).powi(2));
                        centres[c * d + j] = v;
                    }
                }
                if shift <= p.tol {
                    break;
                }
            }
            // Final assignment against the final centres, so labels, sizes and inertia are consistent.
            let index = NearestIndex::new(&centres, d);
            sizes.iter_mut().for_each(|s| *s = 0);
            let mut inertia = 0.0;
            for i in 0..n {
                let (c, s) = index
                    .nearest(&points[i * d..(i + 1) * d])
                    .expect("k >= 1 centres");
                labels[i] = c;
                sizes[c] += 1;
                inertia += s;
            }
            KMeansFit {
                d,
                centres,
                labels,
                sizes,
                inertia,
                iterations,
                reseeded,
            }
        }
    }

    fn gaussian(n: usize, d: usize, seed: u64) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        (0..n * d).map(|_| rng.gauss(1.0)).collect()
    }

    /// Blobs of `per` points, sigma 0.1, at the given centres.
    fn blobs(truth: &[Vec<f64>], per: usize, seed: u64) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        let mut pts = Vec::new();
        for c in truth {
            for _ in 0..per {
                for v in c {
                    pts.push(v + rng.gauss(0.1));
                }
            }
        }
        pts
    }

    fn scalable(k: usize, seed: u64) -> KMeansParams {
        KMeansParams {
            k,
            seed,
            algorithm: KMeansAlgorithm::Scalable,
            tol: KMeansAlgorithm::Scalable.default_tol(),
            ..Default::default()
        }
    }

    /// The classic path against main's implementation: a scanned case (k < 256), a k-d tree case
    /// (k >= 256, several chunks of points) and the duplicate-points case with empty clusters, on
    /// one thread and on several. Whole fits compared with `==` (every float bit for bit).
    #[test]
    fn the_classic_path_reproduces_mains_fits_exactly() {
        let cases = [
            (gaussian(3000, 3, 2), 3, 20, 5, 100),
            (gaussian(12_000, 3, 7), 3, 300, 2, 15),
            (gaussian(5000, 6, 8), 6, 40, 1, 100),
            (
                vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
                2,
                5,
                5,
                100,
            ),
        ];
        for (pts, d, k, restarts, max_iter) in cases {
            let p = KMeansParams {
                k,
                restarts,
                max_iter,
                seed: 3,
                ..Default::default()
            };
            let want = reference::kmeans_ref(&pts, d, &p).unwrap();
            for threads in [1, 2, 3] {
                let got = kmeans(
                    &pts,
                    d,
                    &KMeansParams {
                        threads,
                        ..p.clone()
                    },
                )
                .unwrap();
                assert_eq!(got, want, "k = {k}, {threads} threads");
            }
        }
    }

    /// k-means|| on one restart finds eight blobs 10 apart (sigma 0.1) for several seeds: every
    /// blob is one cluster of 400 points and the inertia is about n d sigma^2 = 3200 * 3 * 0.01.
    #[test]
    fn scalable_seeding_recovers_separated_blobs() {
        let truth: Vec<Vec<f64>> = (0..8)
            .map(|b| {
                vec![
                    10.0 * (b & 1) as f64,
                    10.0 * ((b >> 1) & 1) as f64,
                    10.0 * (b >> 2) as f64,
                ]
            })
            .collect();
        let pts = blobs(&truth, 400, 5);
        for seed in 0..5 {
            let fit = kmeans(
                &pts,
                3,
                &KMeansParams {
                    restarts: 1,
                    ..scalable(8, seed)
                },
            )
            .unwrap();
            for (b, c) in truth.iter().enumerate() {
                let label = fit.labels[b * 400];
                assert!(
                    fit.labels[b * 400..(b + 1) * 400]
                        .iter()
                        .all(|&l| l == label),
                    "seed {seed}"
                );
                assert_eq!(fit.sizes[label], 400, "seed {seed}");
                let centre = &fit.centres[label * 3..label * 3 + 3];
                assert!(dist2(centre, c).sqrt() < 0.05, "{centre:?} vs {c:?}");
            }
            assert!((fit.inertia - 96.0).abs() < 10.0, "{}", fit.inertia);
        }
    }

    /// Same seed, same fit; and the same fit on 1, 2 and 3 threads (several chunks of points,
    /// the k-d tree path, k-means|| draws per chunk).
    #[test]
    fn scalable_fits_are_deterministic_whatever_the_threads() {
        let pts = gaussian(20_000, 3, 11);
        let p = KMeansParams {
            restarts: 2,
            ..scalable(400, 4)
        };
        let one = kmeans(
            &pts,
            3,
            &KMeansParams {
                threads: 1,
                ..p.clone()
            },
        )
        .unwrap();
        assert_eq!(
            one,
            kmeans(
                &pts,
                3,
                &KMeansParams {
                    threads: 1,
                    ..p.clone()
                }
            )
            .unwrap()
        );
        for threads in [2, 3] {
            assert_eq!(
                one,
                kmeans(
                    &pts,
                    3,
                    &KMeansParams {
                        threads,
                        ..p.clone()
                    }
                )
                .unwrap()
            );
        }
        let other = kmeans(
            &pts,
            3,
            &KMeansParams {
                seed: 5,
                ..p.clone()
            },
        )
        .unwrap();
        assert_ne!(one.centres, other.centres);
    }

    /// A converged problem stops long before max_iter: well-separated blobs settle in a few
    /// iterations, and on unstructured points the relative tolerance ends it too.
    #[test]
    fn scalable_lloyd_stops_early_on_a_converged_problem() {
        let truth: Vec<Vec<f64>> = (0..4).map(|b| vec![10.0 * b as f64, 0.0]).collect();
        let pts = blobs(&truth, 300, 1);
        let fit = kmeans(
            &pts,
            2,
            &KMeansParams {
                restarts: 1,
                max_iter: 100,
                ..scalable(4, 0)
            },
        )
        .unwrap();
        assert!(fit.iterations <= 5, "{} iterations", fit.iterations);
        let pts = gaussian(20_000, 3, 3);
        let fit = kmeans(
            &pts,
            3,
            &KMeansParams {
                restarts: 1,
                max_iter: 300,
                ..scalable(200, 0)
            },
        )
        .unwrap();
        assert!(fit.iterations < 300, "{} iterations", fit.iterations);
    }

    /// Hamerly's bounds give Lloyd's answer: with the same seeding (the centres of a classic fit
    /// as the starting point is not reachable from outside, so compare the fixed point instead),
    /// every point of a scalable fit sits at its nearest centre.
    #[test]
    fn scalable_labels_are_nearest_centres() {
        let pts = gaussian(10_000, 3, 9);
        let fit = kmeans(
            &pts,
            3,
            &KMeansParams {
                restarts: 1,
                ..scalable(300, 2)
            },
        )
        .unwrap();
        let index = NearestIndex::new(&fit.centres, 3);
        let mut inertia = 0.0;
        for (i, p) in pts.chunks_exact(3).enumerate() {
            let (c, s) = index.nearest(p).unwrap();
            let own = dist2(p, &fit.centres[fit.labels[i] * 3..fit.labels[i] * 3 + 3]);
            assert!(
                own <= s * (1.0 + 1e-12) + 1e-300,
                "point {i}: {own} vs {s} at {c}"
            );
            inertia += own;
        }
        assert!((inertia - fit.inertia).abs() <= 1e-9 * inertia);
        assert_eq!(fit.sizes.iter().sum::<usize>(), 10_000);
    }

    /// The two-nearest tree against a brute-force scan.
    #[test]
    fn tree2_finds_the_two_nearest() {
        let cs = gaussian(700, 3, 1);
        let tree = Tree2::new(&cs, 3);
        for q in gaussian(500, 3, 2).chunks_exact(3) {
            let mut all: Vec<(f64, usize)> =
                cs.chunks_exact(3).map(|c| dist2(c, q)).zip(0..).collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let (i, d1, d2) = tree.nearest2(q);
            assert_eq!((i, d1, d2), (all[0].1, all[0].0, all[1].0));
        }
    }

    #[test]
    fn algorithm_names_round_trip() {
        for a in [KMeansAlgorithm::Classic, KMeansAlgorithm::Scalable] {
            assert_eq!(a.to_string().parse::<KMeansAlgorithm>(), Ok(a));
            assert_eq!(serde_json::to_string(&a).unwrap(), format!("\"{a}\""));
        }
        assert!("fast".parse::<KMeansAlgorithm>().is_err());
    }
}
