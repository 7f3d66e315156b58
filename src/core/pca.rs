//! Principal component analysis by eigen-decomposition of the covariance (paper, equations 9-11).
//!
//! The covariance is `S = (1/n) sum (x - mean)(x - mean)^T`; its eigenvectors, sorted by decreasing
//! eigenvalue, are the principal components. Each component's sign is fixed (largest-magnitude entry
//! positive) so that a fit is reproducible. Projection is `phi = x M` without centring, as the paper's
//! equation 11, unless the caller centres.

use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

/// A fitted PCA basis.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pca {
    /// Input dimension D.
    pub dim_in: usize,
    /// Latent dimension d.
    pub dim_out: usize,
    /// Mean of the training vectors (length D).
    pub mean: Vec<f64>,
    /// The basis M, D x d, row-major: `basis[r * d + c]` is entry (r, c); column c is the c-th
    /// principal component.
    pub basis: Vec<f64>,
    /// All D eigenvalues of the covariance, in decreasing order (negative round-off clamped to 0).
    pub eigenvalues: Vec<f64>,
    /// Fraction of the total variance explained by each of the d kept components.
    pub explained_variance_ratio: Vec<f64>,
}

/// Why a PCA could not be fitted.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PcaError {
    #[error("PCA needs at least 2 points, got {0}")]
    NotEnoughSamples(usize),
    #[error("latent dimension {latent} must be between 1 and the input dimension {input}")]
    BadLatentDim { latent: usize, input: usize },
    #[error("PCA input has a non-finite value at row {row}, column {col}")]
    NonFinite { row: usize, col: usize },
}

impl Pca {
    /// Fits the d leading components of the rows of `data` (n x D).
    pub fn fit(data: &DMatrix<f64>, d: usize) -> Result<Pca, PcaError> {
        let (n, dim) = data.shape();
        if n < 2 {
            return Err(PcaError::NotEnoughSamples(n));
        }
        if d == 0 || d > dim {
            return Err(PcaError::BadLatentDim {
                latent: d,
                input: dim,
            });
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            // nalgebra stores column-major.
            return Err(PcaError::NonFinite {
                row: i % n,
                col: i / n,
            });
        }
        let mean: Vec<f64> = (0..dim).map(|c| data.column(c).mean()).collect();
        let mut centred = data.clone();
        for (c, m) in mean.iter().enumerate() {
            centred.column_mut(c).add_scalar_mut(-m);
        }
        let cov = (centred.transpose() * &centred) / n as f64;
        let eig = SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&a, &b| {
            eig.eigenvalues[b]
                .total_cmp(&eig.eigenvalues[a])
                .then(a.cmp(&b))
        });
        let eigenvalues: Vec<f64> = order.iter().map(|&i| eig.eigenvalues[i].max(0.0)).collect();
        let total: f64 = eigenvalues.iter().sum();
        let mut basis = vec![0.0; dim * d];
        for (c, &i) in order.iter().take(d).enumerate() {
            let v = eig.eigenvectors.column(i);
            // Deterministic sign: the entry of largest magnitude (first on ties) is positive.
            let mut best = 0;
            for r in 1..dim {
                if v[r].abs() > v[best].abs() + 1e-12 {
                    best = r;
                }
            }
            let sign = if v[best] < 0.0 { -1.0 } else { 1.0 };
            for r in 0..dim {
                basis[r * d + c] = sign * v[r];
            }
        }
        let explained_variance_ratio = eigenvalues
            .iter()
            .take(d)
            .map(|l| if total > 0.0 { l / total } else { 0.0 })
            .collect();
        Ok(Pca {
            dim_in: dim,
            dim_out: d,
            mean,
            basis,
            eigenvalues,
            explained_variance_ratio,
        })
    }

    /// Projects `x` (length D) into `out` (length d): `out = (x - mean?) M`. No allocation.
    #[inline]
    pub fn project_into(&self, x: &[f64], centre: bool, out: &mut [f64]) {
        let d = self.dim_out;
        out[..d].iter_mut().for_each(|o| *o = 0.0);
        for (r, &xr) in x.iter().enumerate().take(self.dim_in) {
            let v = if centre { xr - self.mean[r] } else { xr };
            let row = &self.basis[r * d..(r + 1) * d];
            for c in 0..d {
                out[c] += v * row[c];
            }
        }
    }

    /// Projects every row of `data` (n x D) into an n x d matrix.
    pub fn project(&self, data: &DMatrix<f64>, centre: bool) -> DMatrix<f64> {
        let n = data.nrows();
        let mut out = DMatrix::zeros(n, self.dim_out);
        let mut x = vec![0.0; self.dim_in];
        let mut y = vec![0.0; self.dim_out];
        for r in 0..n {
            for c in 0..self.dim_in {
                x[c] = data[(r, c)];
            }
            self.project_into(&x, centre, &mut y);
            for c in 0..self.dim_out {
                out[(r, c)] = y[c];
            }
        }
        out
    }

    /// Total fraction of variance explained by the kept components.
    pub fn explained_variance(&self) -> f64 {
        self.explained_variance_ratio.iter().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Points x = a u + b v with u = (1, 1, 0)/sqrt 2, v = (0, 0, 1), a ~ N(0, 3^2), b ~ N(0, 1):
    /// the covariance has eigenvalues about 9 and 1 with eigenvectors u and v, and a third
    /// eigenvalue exactly 0 (the data is rank 2), so the first two components are u and v and they
    /// explain all of the variance.
    #[test]
    fn pca_of_a_known_covariance() {
        let mut rng = Rng::new(3);
        let n = 20_000;
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let data = DMatrix::from_fn(n, 3, |_, _| 0.0);
        let mut data = data;
        for r in 0..n {
            let a = rng.gauss(3.0);
            let b = rng.gauss(1.0);
            data[(r, 0)] = a * s + 5.0;
            data[(r, 1)] = a * s - 2.0;
            data[(r, 2)] = b;
        }
        let p = Pca::fit(&data, 2).unwrap();
        // Sample variances: standard error of a variance estimate is sigma^2 sqrt(2/n) = 0.09 for 9.
        assert!((p.eigenvalues[0] - 9.0).abs() < 0.5, "{:?}", p.eigenvalues);
        assert!((p.eigenvalues[1] - 1.0).abs() < 0.06, "{:?}", p.eigenvalues);
        assert!(p.eigenvalues[2].abs() < 1e-9);
        let u = [p.basis[0], p.basis[2], p.basis[4]];
        let v = [p.basis[1], p.basis[3], p.basis[5]];
        // The sample correlation of a and b has standard error 1/sqrt(n) = 0.007, which tilts the
        // eigenvectors by about cov(a, b) / (9 - 1) <= 3 * 3 * 0.007 / 8 = 0.008 at three sigma;
        // the components along u themselves move only to second order. The rank-2 structure is
        // exact: u and v have no component along (1, -1, 0).
        assert!(
            (u[0] - s).abs() < 1e-4 && (u[1] - s).abs() < 1e-4 && u[2].abs() < 0.01,
            "{u:?}"
        );
        assert!(v[0].abs() < 0.01 && (v[2] - 1.0).abs() < 1e-4, "{v:?}");
        assert!((u[0] - u[1]).abs() < 1e-9 && (v[0] - v[1]).abs() < 1e-9);
        assert!((p.explained_variance() - 1.0).abs() < 1e-9);
        assert!((p.mean[0] - 5.0).abs() < 0.1 && (p.mean[1] + 2.0).abs() < 0.1);
    }

    /// Four points x = p u + q v with u = (1, 1)/sqrt 2, v = (1, -1)/sqrt 2, p = +-sqrt 3 and
    /// q = +-1 in all four combinations: the population variances of p and q are exactly 3 and 1
    /// and they are uncorrelated, so the covariance is 3 u u^T + v v^T, with eigenpairs (3, u) and
    /// (1, v), and the first component explains 3/4 of the variance. Projecting (1, 1) on u gives
    /// sqrt 2.
    #[test]
    fn pca_of_four_points_matches_the_hand_eigenpairs() {
        let r3 = 3f64.sqrt();
        let pts = [(r3, 1.0), (r3, -1.0), (-r3, 1.0), (-r3, -1.0)];
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let data = DMatrix::from_fn(4, 2, |r, c| {
            let (p, q) = pts[r];
            if c == 0 { h * (p + q) } else { h * (p - q) }
        });
        let f = Pca::fit(&data, 1).unwrap();
        assert!((f.eigenvalues[0] - 3.0).abs() < 1e-12);
        assert!((f.eigenvalues[1] - 1.0).abs() < 1e-12);
        assert!((f.basis[0] - h).abs() < 1e-12 && (f.basis[1] - h).abs() < 1e-12);
        assert!((f.explained_variance_ratio[0] - 0.75).abs() < 1e-12);
        let mut out = [0.0];
        f.project_into(&[1.0, 1.0], false, &mut out);
        assert!((out[0] - 2.0 * h).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let one = DMatrix::from_element(1, 3, 1.0);
        assert_eq!(Pca::fit(&one, 2), Err(PcaError::NotEnoughSamples(1)));
        let m = DMatrix::from_element(5, 3, 1.0);
        assert!(matches!(
            Pca::fit(&m, 4),
            Err(PcaError::BadLatentDim { .. })
        ));
        let mut m = DMatrix::from_element(5, 3, 1.0);
        m[(2, 1)] = f64::NAN;
        assert_eq!(Pca::fit(&m, 2), Err(PcaError::NonFinite { row: 2, col: 1 }));
        // Constant data: every eigenvalue 0, no NaN in the ratios.
        let c = DMatrix::from_element(5, 3, 1.0);
        let p = Pca::fit(&c, 2).unwrap();
        assert!(p.explained_variance_ratio.iter().all(|x| *x == 0.0));
    }
}
