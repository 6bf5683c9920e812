//! Streaming mean and 95% confidence interval of per-video values.

use serde::{Deserialize, Serialize};

/// Running count, sum and sum of squares (Welford's update, so it stays accurate).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub count: u64,
    mean: f64,
    m2: f64,
    /// Values that were +inf (identical-video PSNR); kept out of the mean and counted.
    pub infinite: u64,
}

/// Aggregate of one metric over videos.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    pub count: u64,
    pub mean: f64,
    pub std: f64,
    /// Half-width of the 95% confidence interval of the mean (Student t).
    pub ci95: f64,
    pub infinite: u64,
}

impl Summary {
    pub fn add(&mut self, value: f64) {
        if value.is_infinite() && value > 0.0 {
            self.infinite += 1;
            return;
        }
        self.count += 1;
        let delta = value - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (value - self.mean);
    }

    /// Chan et al.'s parallel combination.
    pub fn merge(&mut self, other: &Summary) {
        let n = self.count + other.count;
        if n > 0 {
            let delta = other.mean - self.mean;
            let (na, nb) = (self.count as f64, other.count as f64);
            self.mean += delta * nb / n as f64;
            self.m2 += other.m2 + delta * delta * na * nb / n as f64;
        }
        self.count = n;
        self.infinite += other.infinite;
    }

    pub fn aggregate(&self) -> Aggregate {
        let n = self.count;
        let std = if n > 1 {
            (self.m2 / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        let ci95 = if n > 1 {
            t95(n - 1) * std / (n as f64).sqrt()
        } else {
            f64::NAN
        };
        let mean = if n == 0 && self.infinite > 0 {
            f64::INFINITY
        } else if n == 0 {
            f64::NAN
        } else {
            self.mean
        };
        Aggregate {
            count: n,
            mean,
            std,
            ci95,
            infinite: self.infinite,
        }
    }
}

/// Two-sided 95% quantile of Student's t with `dof` degrees of freedom.
fn t95(dof: u64) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match dof {
        0 => f64::NAN,
        1..=30 => TABLE[dof as usize - 1],
        // Cornish-Fisher expansion around the normal quantile; within 1e-3 beyond 30.
        _ => {
            let z: f64 = 1.959_964;
            let n = dof as f64;
            z + (z.powi(3) + z) / (4.0 * n)
                + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * n * n)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_ci_and_merge() {
        let xs = [1.0, 2.0, 4.0, 8.0, 16.0];
        let mut all = Summary::default();
        xs.iter().for_each(|&x| all.add(x));
        let a = all.aggregate();
        assert!((a.mean - 6.2).abs() < 1e-12);
        let var: f64 = xs.iter().map(|x| (x - 6.2f64).powi(2)).sum::<f64>() / 4.0;
        assert!((a.std - var.sqrt()).abs() < 1e-12);
        assert!((a.ci95 - 2.776 * var.sqrt() / 5f64.sqrt()).abs() < 1e-9);
        let mut p = Summary::default();
        let mut q = Summary::default();
        xs[..2].iter().for_each(|&x| p.add(x));
        xs[2..].iter().for_each(|&x| q.add(x));
        p.merge(&q);
        assert!((p.aggregate().mean - a.mean).abs() < 1e-12);
        assert!((p.aggregate().std - a.std).abs() < 1e-12);
        p.add(f64::INFINITY);
        assert_eq!(p.aggregate().infinite, 1);
        assert!((t95(31) - 2.040).abs() < 2e-3);
    }
}
