//! Layer normalisation of one row with the DiT's AdaLN modulation fused in:
//! `LN(x)·(1 + γ) + β`, over a row at a time (the callers split rows across cores).

use crate::reduce::lane_sum;

#[derive(Debug, Clone)]
pub struct LayerNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    epsilon: f64,
}

impl LayerNorm {
    /// `gamma` and `beta` (zeros when absent) of the row width.
    pub fn new(gamma: Vec<f32>, beta: Option<Vec<f32>>, epsilon: f64) -> LayerNorm {
        let beta = beta.unwrap_or_else(|| vec![0.0; gamma.len()]);
        assert_eq!(beta.len(), gamma.len(), "β and γ widths");
        LayerNorm {
            gamma,
            beta,
            epsilon,
        }
    }

    /// `out = (γ·x̂ + b)·(1 + scale) + shift` with `x̂` normalised by the row's mean and biased
    /// variance; without a modulation, plain `γ·x̂ + b`.
    pub fn forward(&self, x: &[f32], modulation: Option<(&[f32], &[f32])>, out: &mut [f32]) {
        let d = self.gamma.len();
        assert!(x.len() == d && out.len() == d, "rows of width {d}");
        // Two passes (mean, then squared deviations): exact enough when |mean| ≫ std.
        let mean = (lane_sum(x, |v| v) / d as f64) as f32;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / d as f64;
        let inv = (1.0 / (var + self.epsilon).sqrt()) as f32;
        for ((o, &v), (&g, &b)) in out.iter_mut().zip(x).zip(self.gamma.iter().zip(&self.beta)) {
            *o = (v - mean) * inv * g + b;
        }
        if let Some((shift, scale)) = modulation {
            assert!(
                shift.len() == d && scale.len() == d,
                "modulation of width {d}"
            );
            for ((o, &sh), &sc) in out.iter_mut().zip(shift).zip(scale) {
                *o = *o * (1.0 + sc) + sh;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalises_then_modulates() {
        let d = 21;
        let x: Vec<f32> = (0..d).map(|i| 3.0 + (i as f32 * 0.9).sin() * 2.0).collect();
        let gamma: Vec<f32> = (0..d).map(|i| 1.0 + i as f32 * 0.01).collect();
        let beta: Vec<f32> = (0..d).map(|i| i as f32 * -0.02).collect();
        let (shift, scale): (Vec<f32>, Vec<f32>) = (0..d)
            .map(|i| (i as f32 * 0.1, 0.5 - i as f32 * 0.03))
            .unzip();
        let ln = LayerNorm::new(gamma.clone(), Some(beta.clone()), 1e-6);
        let mut out = vec![0.0; d];
        ln.forward(&x, Some((&shift, &scale)), &mut out);
        let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / d as f64;
        let var = x
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / d as f64;
        for i in 0..d {
            let n = (f64::from(x[i]) - mean) / (var + 1e-6).sqrt();
            let want = (n * f64::from(gamma[i]) + f64::from(beta[i])) * (1.0 + f64::from(scale[i]))
                + f64::from(shift[i]);
            assert!((f64::from(out[i]) - want).abs() < 1e-5, "{i}");
        }
    }
}
