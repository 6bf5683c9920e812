//! Element-wise activations over plain `f32` slices, in place and over every core. burn-flex's
//! SiLU costs about 13 ns per element on one core (several passes and temporaries): in the
//! autoencoder's decoder it took as long as the convolutions.

use rayon::prelude::*;

/// Elements per parallel task: small maps stay on one thread.
const CHUNK: usize = 1 << 15;

/// `x·σ(x)`.
pub fn silu_in_place(values: &mut [f32]) {
    values.par_chunks_mut(CHUNK).for_each(|c| {
        for v in c {
            *v /= 1.0 + (-*v).exp();
        }
    });
}

/// The exact (erf) GELU, `x·(1 + erf(x/√2))/2`, as burn's `gelu`.
pub fn gelu_in_place(values: &mut [f32]) {
    values.par_chunks_mut(CHUNK).for_each(|c| {
        for v in c {
            *v *= 0.5 * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    });
}

/// erf from the complementary error function's Chebyshev-style fit (Numerical Recipes' `erfcc`,
/// fractional error below 1.2e-7), in f64 and rounded once: within f32 rounding of libm's `erff`
/// (which burn uses) at a fraction of its cost.
fn erf(x: f32) -> f32 {
    let z = f64::from(x).abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    let e = 1.0 - erfc;
    (if x < 0.0 { -e } else { e }) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// erf against tabulated values (Abramowitz & Stegun, table 7.1).
    #[test]
    fn erf_matches_known_values() {
        let known: [(f32, f64); 8] = [
            (0.0, 0.0),
            (0.1, 0.112_462_916),
            (0.5, 0.520_499_878),
            (1.0, 0.842_700_793),
            (1.5, 0.966_105_146),
            (2.0, 0.995_322_265),
            (3.0, 0.999_977_910),
            (-0.7, -0.677_801_194),
        ];
        for (x, want) in known {
            assert!(
                (f64::from(erf(x)) - want).abs() < 2e-7,
                "erf({x}) = {} vs {want}",
                erf(x)
            );
        }
    }

    #[test]
    fn silu_formula() {
        let xs: Vec<f32> = (-40..=40).map(|i| i as f32 * 0.2).collect();
        let mut s = xs.clone();
        silu_in_place(&mut s);
        for (x, s) in xs.iter().zip(&s) {
            let sig = 1.0 / (1.0 + (-f64::from(*x)).exp());
            assert!(
                (f64::from(*s) - f64::from(*x) * sig).abs() < 1e-6,
                "silu({x})"
            );
        }
    }
}
