//! k-means clustering (Lloyd's algorithm) with k-means++ seeding and seeded restarts; the run of
//! lowest inertia is kept. Assignment uses [`NearestIndex`], so large k stays affordable.
//!
//! A cluster that loses all its points during Lloyd iterations is re-seeded at the point farthest
//! from its current centre (counted in [`KMeansFit::reseeded`]); if there are fewer distinct points
//! than clusters some may stay empty, and the caller decides what to do with them (the trainer
//! drops them and reports it).

use super::nn::NearestIndex;
use super::rng::Rng;

/// Parameters of a k-means fit.
#[derive(Clone, Debug, PartialEq)]
pub struct KMeansParams {
    /// Number of clusters, at least 1.
    pub k: usize,
    /// Independent seeded restarts; the lowest inertia wins.
    pub restarts: usize,
    /// Lloyd iterations per restart at most.
    pub max_iter: usize,
    /// Stop when no centre moves more than this (squared distance) in an iteration.
    pub tol: f64,
    /// Seed of the whole fit.
    pub seed: u64,
}

impl Default for KMeansParams {
    fn default() -> Self {
        KMeansParams {
            k: 8,
            restarts: 5,
            max_iter: 100,
            tol: 1e-12,
            seed: 0,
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
    let mut rng = Rng::new(params.seed);
    let mut best: Option<KMeansFit> = None;
    let restarts = params.restarts.max(1);
    for r in 0..restarts {
        let fit = lloyd(points, d, n, params, &mut rng);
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

fn lloyd(points: &[f64], d: usize, n: usize, p: &KMeansParams, rng: &mut Rng) -> KMeansFit {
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
}
