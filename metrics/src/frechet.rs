//! Fréchet distance between two Gaussians fitted to feature sets (the distance behind FVD):
//! `d² = ‖μa − μb‖² + tr(Σa) + tr(Σb) − 2 tr √(Σa Σb)`.
//!
//! Features are kept as sufficient statistics ([`FeatureStats`]: count, f64 sums and outer-product
//! sums), so shards of a large evaluation merge exactly into what one pass gives.
//!
//! The trace term uses `tr √(Σa Σb) = Σ √μᵢ` over the eigenvalues of the symmetric PSD matrix
//! `Fᵀ Σb F`, where `Σa = F Fᵀ` is a Cholesky factor, or, when `Σa` is rank-deficient (fewer videos
//! than feature dimensions, the usual case for FVD on small sets), the factor `V_r Λ_r^½` from its
//! eigendecomposition restricted to the non-zero spectrum. Unlike a general matrix square root of
//! the non-symmetric product, this stays exact and real on singular covariances.

use crate::error::{Result, invalid};
use faer::{Mat, Side};
use serde::{Deserialize, Serialize};

/// Which covariance estimate to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Covariance {
    /// `Σ = (X − μ)ᵀ(X − μ) / N`, as StyleGAN-V's FVD.
    #[default]
    Biased,
    /// `Σ = (X − μ)ᵀ(X − μ) / (N − 1)`, as `np.cov` (the original FVD code and most others).
    Unbiased,
}

impl Covariance {
    pub fn name(self) -> &'static str {
        match self {
            Covariance::Biased => "biased",
            Covariance::Unbiased => "unbiased",
        }
    }
}

/// Below this many samples per set the estimate is unstable (a warning, not an error).
pub const STABLE_MIN_SAMPLES: u64 = 256;

/// Fixed-point scale of the sums: 2^64. A product of two f32 values is exact in f64, and its
/// conversion to an integer multiple of 2^-64 is deterministic, so integer sums are associative:
/// statistics merged from shards in any order are bit-identical to one pass over all videos.
const SCALE: f64 = 18_446_744_073_709_551_616.0;
/// Largest |value| accepted, so that sums of up to 2^40 products cannot overflow i128.
const MAX_ABS: f64 = 1.0e5;

/// Count, sum and sum of outer products of a set of feature vectors, as exact fixed-point sums.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub dim: usize,
    pub count: u64,
    /// Σ x, in units of 2^-64.
    pub sum: Vec<i128>,
    /// Upper triangle (row-major, diagonal included) of Σ x xᵀ, in units of 2^-64.
    pub outer: Vec<i128>,
}

fn fixed(v: f64) -> i128 {
    (v * SCALE) as i128
}

impl FeatureStats {
    pub fn new(dim: usize) -> FeatureStats {
        FeatureStats {
            dim,
            count: 0,
            sum: vec![0; dim],
            outer: vec![0; dim * (dim + 1) / 2],
        }
    }

    /// Adds one feature vector; rejects wrong widths, non-finite and absurdly large values.
    pub fn add(&mut self, x: &[f32]) -> Result<()> {
        if x.len() != self.dim {
            return Err(invalid(format!(
                "feature vector has {} values, expected {}",
                x.len(),
                self.dim
            )));
        }
        if let Some(i) = x
            .iter()
            .position(|v| !(v.is_finite() && f64::from(v.abs()) <= MAX_ABS))
        {
            return Err(invalid(format!(
                "feature value {i} is {} (expected a finite value of magnitude <= {MAX_ABS})",
                x[i]
            )));
        }
        let x: Vec<f64> = x.iter().map(|&v| f64::from(v)).collect();
        let mut k = 0;
        for i in 0..self.dim {
            self.sum[i] += fixed(x[i]);
            for &xj in &x[i..] {
                self.outer[k] += fixed(x[i] * xj);
                k += 1;
            }
        }
        self.count += 1;
        Ok(())
    }

    /// Combines the statistics of two disjoint sets.
    pub fn merge(&mut self, other: &FeatureStats) -> Result<()> {
        if other.dim != self.dim
            || other.sum.len() != self.sum.len()
            || other.outer.len() != self.outer.len()
        {
            return Err(invalid(format!(
                "cannot merge feature statistics of width {} into width {}",
                other.dim, self.dim
            )));
        }
        self.count += other.count;
        self.sum
            .iter_mut()
            .zip(&other.sum)
            .for_each(|(a, b)| *a += b);
        self.outer
            .iter_mut()
            .zip(&other.outer)
            .for_each(|(a, b)| *a += b);
        Ok(())
    }

    pub fn mean(&self) -> Vec<f64> {
        self.sum
            .iter()
            .map(|&s| s as f64 / SCALE / self.count as f64)
            .collect()
    }

    /// Covariance matrix (row-major) under the given convention.
    pub fn covariance(&self, convention: Covariance) -> Result<Vec<f64>> {
        if self.count < 2 {
            return Err(invalid(format!(
                "a covariance needs at least 2 samples, got {}",
                self.count
            )));
        }
        let n = self.count as f64;
        let mean = self.mean();
        let denom = match convention {
            Covariance::Biased => n,
            Covariance::Unbiased => n - 1.0,
        };
        let d = self.dim;
        let mut cov = vec![0.0; d * d];
        let mut k = 0;
        for i in 0..d {
            for j in i..d {
                let c = (self.outer[k] as f64 / SCALE - n * mean[i] * mean[j]) / denom;
                cov[i * d + j] = c;
                cov[j * d + i] = c;
                k += 1;
            }
        }
        Ok(cov)
    }
}

/// Fréchet distance between the Gaussians of two feature sets.
pub fn frechet_distance(a: &FeatureStats, b: &FeatureStats, convention: Covariance) -> Result<f64> {
    if a.dim != b.dim {
        return Err(invalid(format!(
            "feature widths differ: {} and {}",
            a.dim, b.dim
        )));
    }
    let (ma, mb) = (a.mean(), b.mean());
    let (ca, cb) = (a.covariance(convention)?, b.covariance(convention)?);
    Ok(frechet_from_moments(&ma, &ca, &mb, &cb))
}

/// Fréchet distance from means and row-major covariance matrices.
pub fn frechet_from_moments(mu_a: &[f64], cov_a: &[f64], mu_b: &[f64], cov_b: &[f64]) -> f64 {
    let d = mu_a.len();
    let mean_term: f64 = mu_a.iter().zip(mu_b).map(|(x, y)| (x - y) * (x - y)).sum();
    let trace = |c: &[f64]| (0..d).map(|i| c[i * d + i]).sum::<f64>();
    let sa = Mat::<f64>::from_fn(d, d, |i, j| 0.5 * (cov_a[i * d + j] + cov_a[j * d + i]));
    let sb = Mat::<f64>::from_fn(d, d, |i, j| 0.5 * (cov_b[i * d + j] + cov_b[j * d + i]));
    mean_term + trace(cov_a) + trace(cov_b) - 2.0 * trace_sqrt_product(&sa, &sb)
}

/// `tr √(A B)` for symmetric PSD `A`, `B`: `Σ √μᵢ` over the eigenvalues `μ` of `Fᵀ B F` for any
/// factor `A = F Fᵀ` (they are the eigenvalues of `A B`). Full-rank `A` (enough samples) uses its
/// Cholesky factor; a rank-deficient `A` uses `V_r Λ_r^½` from its eigendecomposition, keeping only
/// the numerically non-zero eigenvalues.
fn trace_sqrt_product(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let factor = match a.llt(Side::Lower) {
        Ok(llt) if well_conditioned(llt.L()) => llt.L().to_owned(),
        _ => match spectral_factor(a) {
            Some(f) => f,
            None => return f64::NAN,
        },
    };
    if factor.ncols() == 0 {
        return 0.0;
    }
    let m = factor.transpose() * b * &factor;
    let m = Mat::<f64>::from_fn(m.nrows(), m.ncols(), |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
    let Ok(mu) = m.self_adjoint_eigenvalues(Side::Lower) else {
        return f64::NAN;
    };
    mu.iter().map(|&v| v.max(0.0).sqrt()).sum()
}

/// A Cholesky factor is trusted when no pivot is tiny next to the largest (else the matrix is
/// numerically rank-deficient and the spectral factor is used).
fn well_conditioned(l: faer::MatRef<'_, f64>) -> bool {
    let d: Vec<f64> = (0..l.nrows()).map(|i| l[(i, i)]).collect();
    let max = d.iter().copied().fold(0.0f64, f64::max);
    d.iter().all(|&v| v.is_finite() && v > max * 1e-6)
}

/// `V_r Λ_r^½` (d × r) over the eigenvalues above round-off.
fn spectral_factor(a: &Mat<f64>) -> Option<Mat<f64>> {
    let d = a.nrows();
    let eig = a.self_adjoint_eigen(Side::Lower).ok()?;
    let vals = eig.S().column_vector();
    let vecs = eig.U();
    let max = (0..d).map(|i| vals[i]).fold(0.0f64, f64::max);
    let cutoff = max * d as f64 * f64::EPSILON;
    let keep: Vec<usize> = (0..d).filter(|&i| vals[i] > cutoff).collect();
    Some(Mat::<f64>::from_fn(d, keep.len(), |i, k| {
        vecs[(i, keep[k])] * vals[keep[k]].sqrt()
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_gaussians_have_closed_form() {
        // For diagonal covariances d² = Σ (μa−μb)² + (√σa − √σb)².
        let mu_a: [f64; 3] = [0.0, 1.0, 2.0];
        let mu_b: [f64; 3] = [1.0, 1.0, 0.0];
        let va: [f64; 3] = [4.0, 1.0, 0.0];
        let vb: [f64; 3] = [1.0, 9.0, 0.0];
        let diag = |v: &[f64; 3]| {
            let mut m = vec![0.0; 9];
            for i in 0..3 {
                m[i * 3 + i] = v[i];
            }
            m
        };
        let expected: f64 = (0..3)
            .map(|i| (mu_a[i] - mu_b[i]).powi(2) + (va[i].sqrt() - vb[i].sqrt()).powi(2))
            .sum();
        let got = frechet_from_moments(&mu_a, &diag(&va), &mu_b, &diag(&vb));
        assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
    }

    #[test]
    fn merged_stats_equal_one_pass() {
        let xs: Vec<Vec<f32>> = (0..7)
            .map(|i| {
                (0..4)
                    .map(|j| ((i * 5 + j * 3) % 7) as f32 * 0.377 - 1.1)
                    .collect()
            })
            .collect();
        let mut all = FeatureStats::new(4);
        let mut p1 = FeatureStats::new(4);
        let mut p2 = FeatureStats::new(4);
        for (i, x) in xs.iter().enumerate() {
            all.add(x).unwrap();
            if i % 2 == 0 {
                p1.add(x).unwrap()
            } else {
                p2.add(x).unwrap()
            }
        }
        p2.merge(&p1).unwrap();
        assert_eq!(p2, all);
        assert!(all.add(&[1.0, f32::NAN, 0.0, 0.0]).is_err());
        assert!(FeatureStats::new(4).covariance(Covariance::Biased).is_err());
    }
}
