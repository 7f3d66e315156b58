//! Linear least squares for the per-cluster translation maps (paper, equation 15), solved by SVD
//! rather than through `(X^T X)^{-1}`: the explicit inverse squares the condition number and fails
//! outright on rank-deficient clusters, while the SVD gives the minimum-norm solution and the rank.
//! Optional ridge regularisation augments the system with `sqrt(lambda) I` rows.

use nalgebra::DMatrix;

/// Singular values below `RANK_TOL * sigma_max * max(rows, cols)` count as zero.
pub const RANK_TOL: f64 = 1e-10;

/// A fitted multi-output linear map `Y ~ X W`.
#[derive(Clone, Debug, PartialEq)]
pub struct LstsqFit {
    /// Weights, p x m (p inputs, m outputs).
    pub weights: DMatrix<f64>,
    /// Numerical rank of the design (of the augmented design with ridge).
    pub rank: usize,
    /// Root mean square residual per output on the given rows (0 when there are none).
    pub residual_rms: Vec<f64>,
}

/// Solves `min |X W - Y|^2 + lambda |D W|^2` where `D` is the identity except for columns listed in
/// `unpenalised` (an intercept, typically). `X` is N x p, `Y` is N x m. With `N = 0` or an all-zero
/// design the weights are zero and the rank 0. Never panics on rank deficiency and never returns NaN
/// for finite input.
pub fn solve(x: &DMatrix<f64>, y: &DMatrix<f64>, ridge: f64, unpenalised: &[usize]) -> LstsqFit {
    let (n, p) = x.shape();
    let m = y.ncols();
    assert_eq!(y.nrows(), n, "X and Y must have the same rows");
    if n == 0 || p == 0 {
        return LstsqFit {
            weights: DMatrix::zeros(p, m),
            rank: 0,
            residual_rms: vec![0.0; m],
        };
    }
    let (a, b) = if ridge > 0.0 {
        let s = ridge.sqrt();
        let mut a = DMatrix::zeros(n + p, p);
        a.rows_mut(0, n).copy_from(x);
        let mut b = DMatrix::zeros(n + p, m);
        b.rows_mut(0, n).copy_from(y);
        for j in 0..p {
            if !unpenalised.contains(&j) {
                a[(n + j, j)] = s;
            }
        }
        (a, b)
    } else {
        (x.clone(), y.clone())
    };
    let svd = a.clone().svd(true, true);
    let smax = svd.singular_values.max();
    let eps = RANK_TOL * smax * (a.nrows().max(p) as f64);
    let rank = svd.singular_values.iter().filter(|&&s| s > eps).count();
    let weights = if smax > 0.0 {
        svd.solve(&b, eps).unwrap_or_else(|_| DMatrix::zeros(p, m))
    } else {
        DMatrix::zeros(p, m)
    };
    let resid = x * &weights - y;
    let residual_rms = (0..m)
        .map(|j| (resid.column(j).norm_squared() / n as f64).sqrt())
        .collect();
    LstsqFit {
        weights,
        rank,
        residual_rms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Y = X W exactly for a random well-conditioned X (50 x 3) and a chosen W (3 x 3): least
    /// squares must give W back to round-off, with rank 3 and zero residual.
    #[test]
    fn least_squares_recovers_an_exact_linear_map() {
        let mut rng = Rng::new(4);
        let x = DMatrix::from_fn(50, 3, |_, _| rng.gauss(1.0));
        let w = DMatrix::from_row_slice(3, 3, &[1.5, -2.0, 0.25, 0.0, 3.0, -1.0, 4.0, 0.5, 2.0]);
        let y = &x * &w;
        let fit = solve(&x, &y, 0.0, &[]);
        assert_eq!(fit.rank, 3);
        assert!((fit.weights - w).abs().max() < 1e-12);
        assert!(fit.residual_rms.iter().all(|r| *r < 1e-12));
    }

    /// A rank-1 design (second column twice the first) has no unique solution; the SVD gives the
    /// minimum-norm one. For x2 = 2 x1 and y = 5 x1, the solutions are w1 + 2 w2 = 5, and the
    /// minimum-norm one is (1, 2).
    #[test]
    fn rank_deficient_designs_give_the_minimum_norm_solution() {
        let x = DMatrix::from_row_slice(3, 2, &[1.0, 2.0, 2.0, 4.0, -1.0, -2.0]);
        let y = DMatrix::from_row_slice(3, 1, &[5.0, 10.0, -5.0]);
        let fit = solve(&x, &y, 0.0, &[]);
        assert_eq!(fit.rank, 1);
        assert!((fit.weights[(0, 0)] - 1.0).abs() < 1e-12);
        assert!((fit.weights[(1, 0)] - 2.0).abs() < 1e-12);
        // A single point in a 3-D design, and no points at all.
        let one = solve(
            &DMatrix::from_row_slice(1, 3, &[1.0, 0.0, 0.0]),
            &DMatrix::from_row_slice(1, 1, &[2.0]),
            0.0,
            &[],
        );
        assert_eq!(one.rank, 1);
        assert!((one.weights[(0, 0)] - 2.0).abs() < 1e-12);
        let none = solve(&DMatrix::zeros(0, 3), &DMatrix::zeros(0, 3), 0.0, &[]);
        assert_eq!(none.rank, 0);
        assert!(none.weights.iter().all(|v| *v == 0.0));
        let zeros = solve(
            &DMatrix::zeros(4, 3),
            &DMatrix::from_element(4, 1, 1.0),
            0.0,
            &[],
        );
        assert!(zeros.weights.iter().all(|v| *v == 0.0));
    }

    /// Ridge on a 1-D problem: w = sum(x y) / (sum(x^2) + lambda). With x = (1, 2), y = (2, 4) and
    /// lambda = 5: w = 10 / 10 = 1. An unpenalised intercept column is left alone.
    #[test]
    fn ridge_shrinks_as_derived() {
        let x = DMatrix::from_row_slice(2, 1, &[1.0, 2.0]);
        let y = DMatrix::from_row_slice(2, 1, &[2.0, 4.0]);
        let fit = solve(&x, &y, 5.0, &[]);
        assert!((fit.weights[(0, 0)] - 1.0).abs() < 1e-12);
        let x = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 2.0, 1.0]);
        let y = DMatrix::from_row_slice(2, 1, &[3.0, 5.0]); // y = 2 x + 1 exactly
        let fit = solve(&x, &y, 1e-12, &[1]);
        assert!((fit.weights[(0, 0)] - 2.0).abs() < 1e-9);
        assert!((fit.weights[(1, 0)] - 1.0).abs() < 1e-9);
    }
}
