//! Flow matching as WM-UniT trains it: `X^τ = τ·X + (1 − τ)·ε` (τ = 1 is data, τ = 0 noise),
//! the network predicts the velocity `X − ε`, and τ is drawn logit-normal (optionally shifted
//! towards noise, as Cosmos does with shift 5) or uniform.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use wmunit_data::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TimeSampling {
    /// `τ = 1 − σ'`, `σ = sigmoid(m + s·n)`, `n ~ N(0, 1)`, then the shift.
    LogitNormal { mean: f64, std: f64, shift: f64 },
    /// `τ ~ U(0, 1)`, then the shift.
    Uniform { shift: f64 },
}

/// Shifts a noise level `σ = 1 − τ` towards noise: `σ' = sσ / (1 + (s − 1)σ)` (SD3 / Cosmos).
pub fn shift_tau(tau: f64, shift: f64) -> f64 {
    let sigma = 1.0 - tau;
    1.0 - shift * sigma / (1.0 + (shift - 1.0) * sigma)
}

impl TimeSampling {
    /// The same distribution with another shift.
    pub fn with_shift(self, shift: f64) -> TimeSampling {
        match self {
            TimeSampling::LogitNormal { mean, std, .. } => {
                TimeSampling::LogitNormal { mean, std, shift }
            }
            TimeSampling::Uniform { .. } => TimeSampling::Uniform { shift },
        }
    }

    pub fn shift(&self) -> f64 {
        match *self {
            TimeSampling::LogitNormal { shift, .. } | TimeSampling::Uniform { shift } => shift,
        }
    }

    /// One training time from a standard normal draw `n` and a uniform draw `u`.
    pub fn sample(&self, n: f64, u: f64) -> f64 {
        match *self {
            TimeSampling::LogitNormal { mean, std, shift } => {
                let sigma = 1.0 / (1.0 + (-(mean + std * n)).exp());
                shift_tau(1.0 - sigma, shift)
            }
            TimeSampling::Uniform { shift } => shift_tau(u, shift),
        }
    }

    pub fn sample_batch(&self, rng: &mut Rng, batch: usize) -> Vec<f64> {
        (0..batch)
            .map(|_| self.sample(rng.normal(), rng.uniform()))
            .collect()
    }
}

/// `X^τ = τ·X + (1 − τ)·ε` with one τ per batch row (`tau [B]` broadcast over the rest).
pub fn interpolate<const D: usize>(x: Tensor<D>, noise: Tensor<D>, tau: Tensor<1>) -> Tensor<D> {
    let b = x.dims()[0];
    let mut shape = [1usize; D];
    shape[0] = b;
    let t = tau.reshape(shape);
    x * t.clone() + noise * (t.neg() + 1.0)
}

/// The regression target: `X − ε`.
pub fn target_velocity<const D: usize>(x: Tensor<D>, noise: Tensor<D>) -> Tensor<D> {
    x - noise
}
