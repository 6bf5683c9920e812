//! Element-wise activations over plain `f32` slices, in place and over every core, on an `exp`
//! that vectorises. burn-flex's SiLU costs about 13 ns per element on one core (several passes and
//! temporaries), and libm's `exp`/`erf` calls keep the loops scalar.

use rayon::prelude::*;

/// Elements per parallel task: small maps stay on one thread.
const CHUNK: usize = 1 << 15;

/// `x·σ(x)`.
pub fn silu_in_place(values: &mut [f32]) {
    values.par_chunks_mut(CHUNK).for_each(|c| {
        for v in c {
            *v = silu(*v);
        }
    });
}

/// The exact (erf) GELU, `x·(1 + erf(x/√2))/2`, as burn's `gelu`.
pub fn gelu_in_place(values: &mut [f32]) {
    values.par_chunks_mut(CHUNK).for_each(|c| {
        for v in c {
            *v = gelu(*v);
        }
    });
}

/// The exact GELU for one value.
#[inline]
pub fn gelu(x: f32) -> f32 {
    x * 0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// `x·σ(x)` for one value.
#[inline]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + exp(-x))
}

/// eˣ in f32 (relative error below 2e-7 over the range where it is finite), written without
/// calls so that loops over it vectorise: `2ᵏ·eʳ` with `k = round(x/ln 2)`, `|r| ≤ ln 2 / 2`, and a
/// degree-7 Taylor polynomial for `eʳ`. Inputs are clamped to ±87 (results stay normal floats).
#[inline]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 87.0);
    let k = (x * std::f32::consts::LOG2_E).round();
    // r = x − k·ln 2 in two parts (Cody–Waite), so r keeps its low bits.
    let r = (x - k * 0.693_145_75) - k * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    p * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

/// erf to 1.5e-7 absolute (Abramowitz & Stegun 7.1.26), odd-extended.
#[inline]
fn erf(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_72 + t * (1.421_413_8 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let e = 1.0 - poly * exp(-z * z);
    e.copysign(x)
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
                (f64::from(erf(x)) - want).abs() < 3e-7,
                "erf({x}) = {} vs {want}",
                erf(x)
            );
        }
    }

    #[test]
    fn exp_is_accurate_to_f32_rounding() {
        for i in -8700..=8700 {
            let x = i as f32 * 0.01;
            let want = f64::from(x).exp();
            let rel = (f64::from(exp(x)) - want).abs() / want;
            assert!(rel < 3e-7, "exp({x}): {} vs {want}, relative {rel}", exp(x));
        }
        assert_eq!(exp(-200.0), exp(-87.0));
        assert!(exp(200.0).is_finite());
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
