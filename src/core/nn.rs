//! Nearest-centre search: a static k-d tree over a small set of low-dimensional points (the cluster
//! centres), with a linear scan for small sets where a tree does not pay. Used by k-means assignment
//! and by the tracker's per-step cluster choice (equation 17). Queries allocate nothing.

use serde::{Deserialize, Serialize};

/// Below this many points a linear scan beats the tree (no branches to mispredict, sequential
/// memory). Measured with the tracker benchmark: at 67 centres (the protocol-L model) the tree is
/// about 15 % faster than a scan, so the threshold sits below that.
const SCAN_BELOW: usize = 32;
/// Points per leaf: scanning a handful of points is cheaper than descending another level.
const LEAF_SIZE: usize = 8;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Node {
    /// For an inner node the split dimension; `usize::MAX` marks a leaf.
    dim: usize,
    split: f64,
    /// Inner: indices of the children. Leaf: range `[lo, hi)` into the permuted points.
    a: u32,
    b: u32,
}

/// A nearest-neighbour index over `n` points of dimension `d`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NearestIndex {
    d: usize,
    n: usize,
    /// Points in tree order, row-major.
    points: Vec<f64>,
    /// Original index of each point in tree order.
    ids: Vec<u32>,
    nodes: Vec<Node>,
}

impl NearestIndex {
    /// Builds the index over the rows of `points` (row-major, `n * d` values).
    pub fn new(points: &[f64], d: usize) -> NearestIndex {
        assert!(
            d > 0 && points.len().is_multiple_of(d),
            "points must be n x d"
        );
        let n = points.len() / d;
        let mut ids: Vec<u32> = (0..n as u32).collect();
        let mut nodes = Vec::new();
        if n >= SCAN_BELOW {
            build(points, d, &mut ids, 0, n, &mut nodes);
        }
        let mut permuted = Vec::with_capacity(points.len());
        for &i in &ids {
            permuted.extend_from_slice(&points[i as usize * d..(i as usize + 1) * d]);
        }
        NearestIndex {
            d,
            n,
            points: permuted,
            ids,
            nodes,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when the index holds no points.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The nearest point to `q` (length d): its original index and squared Euclidean distance.
    /// Ties go to the lowest original index, as a plain scan would choose. `None` when empty.
    #[inline]
    pub fn nearest(&self, q: &[f64]) -> Option<(usize, f64)> {
        if self.n == 0 {
            return None;
        }
        let mut best = (u32::MAX, f64::INFINITY);
        if self.nodes.is_empty() {
            self.scan(0, self.n, q, &mut best);
        } else {
            self.descend(0, q, &mut best);
        }
        Some((best.0 as usize, best.1))
    }

    #[inline]
    fn scan(&self, lo: usize, hi: usize, q: &[f64], best: &mut (u32, f64)) {
        let d = self.d;
        let pts = &self.points[lo * d..hi * d];
        let ids = &self.ids[lo..hi];
        if d == 3 {
            // The common case (d = 3, the paper's): fixed-size rows the compiler keeps in registers.
            let (q0, q1, q2) = (q[0], q[1], q[2]);
            for (p, &id) in pts.chunks_exact(3).zip(ids) {
                let (a, b, c) = (p[0] - q0, p[1] - q1, p[2] - q2);
                let s = a * a + b * b + c * c;
                if s < best.1 || (s == best.1 && id < best.0) {
                    *best = (id, s);
                }
            }
            return;
        }
        for (p, &id) in pts.chunks_exact(d).zip(ids) {
            let s: f64 = p.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum();
            if s < best.1 || (s == best.1 && id < best.0) {
                *best = (id, s);
            }
        }
    }

    fn descend(&self, node: usize, q: &[f64], best: &mut (u32, f64)) {
        let nd = &self.nodes[node];
        if nd.dim == usize::MAX {
            self.scan(nd.a as usize, nd.b as usize, q, best);
            return;
        }
        let diff = q[nd.dim] - nd.split;
        let (near, far) = if diff <= 0.0 {
            (nd.a, nd.b)
        } else {
            (nd.b, nd.a)
        };
        self.descend(near as usize, q, best);
        // `<=` so that an equally distant point on the other side can still win a tie.
        if diff * diff <= best.1 {
            self.descend(far as usize, q, best);
        }
    }
}

fn build(
    points: &[f64],
    d: usize,
    ids: &mut [u32],
    lo: usize,
    hi: usize,
    nodes: &mut Vec<Node>,
) -> u32 {
    let me = nodes.len();
    nodes.push(Node {
        dim: usize::MAX,
        split: 0.0,
        a: lo as u32,
        b: hi as u32,
    });
    if hi - lo <= LEAF_SIZE {
        return me as u32;
    }
    // Split on the dimension of largest spread, at the median.
    let slice = &mut ids[lo..hi];
    let mut dim = 0;
    let mut spread = -1.0;
    for k in 0..d {
        let (mut mn, mut mx) = (f64::INFINITY, f64::NEG_INFINITY);
        for &i in slice.iter() {
            let v = points[i as usize * d + k];
            mn = mn.min(v);
            mx = mx.max(v);
        }
        if mx - mn > spread {
            spread = mx - mn;
            dim = k;
        }
    }
    let mid = slice.len() / 2;
    slice.select_nth_unstable_by(mid, |&x, &y| {
        points[x as usize * d + dim].total_cmp(&points[y as usize * d + dim])
    });
    let split = points[slice[mid] as usize * d + dim];
    let a = build(points, d, ids, lo, lo + mid, nodes);
    let b = build(points, d, ids, lo + mid, hi, nodes);
    nodes[me] = Node { dim, split, a, b };
    me as u32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    fn brute(points: &[f64], d: usize, q: &[f64]) -> (usize, f64) {
        let mut best = (usize::MAX, f64::INFINITY);
        for (i, p) in points.chunks(d).enumerate() {
            let s: f64 = p.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum();
            if s < best.1 {
                best = (i, s);
            }
        }
        best
    }

    /// The tree and a plain scan agree on every query, for sizes on both sides of the scan
    /// threshold, in 2 to 4 dimensions, including exact duplicates and queries on a point.
    #[test]
    fn tree_agrees_with_a_plain_scan() {
        let mut rng = Rng::new(11);
        for &(n, d) in &[
            (5usize, 3usize),
            (SCAN_BELOW - 1, 3),
            (SCAN_BELOW, 3),
            (300, 2),
            (2000, 3),
            (700, 4),
        ] {
            let mut pts: Vec<f64> = (0..n * d).map(|_| rng.gauss(1.0)).collect();
            // A duplicate point: ties must go to the lower index.
            if n > 10 {
                let dup: Vec<f64> = pts[3 * d..4 * d].to_vec();
                pts[7 * d..8 * d].copy_from_slice(&dup);
            }
            let idx = NearestIndex::new(&pts, d);
            for j in 0..500 {
                let q: Vec<f64> = if j % 10 == 0 {
                    pts[(j % n) * d..(j % n + 1) * d].to_vec()
                } else {
                    (0..d).map(|_| rng.gauss(1.3)).collect()
                };
                let (i, s) = idx.nearest(&q).unwrap();
                let (bi, bs) = brute(&pts, d, &q);
                assert_eq!((i, s), (bi, bs), "n={n} d={d}");
            }
        }
        assert!(
            NearestIndex::new(&[], 3)
                .nearest(&[0.0, 0.0, 0.0])
                .is_none()
        );
    }
}
