//! Group normalisation followed by SiLU in one pass per group, over every core: the pair that
//! precedes each convolution of the autoencoder. burn-flex runs it as about ten whole-tensor
//! operations, each a pass over memory with its own temporary.

use rayon::prelude::*;

use crate::activation::silu;

/// `values` as `[N, C, S]` (`S = spatial` positions per channel), normalised per (sample, group
/// of `C/groups` channels) with the biased variance, then `γ_c·x̂ + β_c` (`affine`: per-channel
/// `γ`, `β`) and SiLU.
pub fn group_norm_silu_in_place(
    values: &mut [f32],
    channels: usize,
    spatial: usize,
    groups: usize,
    epsilon: f64,
    affine: Option<(&[f32], &[f32])>,
) {
    assert!(
        groups > 0 && channels.is_multiple_of(groups),
        "{channels} channels in {groups} groups"
    );
    assert!(
        spatial > 0 && values.len().is_multiple_of(channels * spatial),
        "{} values are not [N, {channels}, {spatial}]",
        values.len()
    );
    if let Some((gamma, beta)) = affine {
        assert!(
            gamma.len() == channels && beta.len() == channels,
            "γ, β of {channels}"
        );
    }
    let per_group = channels / groups;
    values
        .par_chunks_mut(per_group * spatial)
        .enumerate()
        .for_each(|(i, group)| {
            let len = group.len() as f64;
            let mean = group.iter().map(|&v| f64::from(v)).sum::<f64>() / len;
            let var = group
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / len;
            let inv = 1.0 / (var + epsilon).sqrt();
            let first_channel = (i % groups) * per_group;
            for (c, plane) in group.chunks_exact_mut(spatial).enumerate() {
                let (g, b) = match affine {
                    Some((gamma, beta)) => (gamma[first_channel + c], beta[first_channel + c]),
                    None => (1.0, 0.0),
                };
                // x̂·γ + β = x·scale + shift.
                let scale = (inv * f64::from(g)) as f32;
                let shift = (f64::from(b) - mean * inv * f64::from(g)) as f32;
                for v in plane {
                    *v = silu(*v * scale + shift);
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the definition, computed naively in f64.
    #[test]
    fn normalises_each_group_then_applies_silu() {
        let (n, c, s, groups) = (2, 6, 5, 3);
        let x: Vec<f32> = (0..n * c * s)
            .map(|i| ((i * 37 % 23) as f32 - 9.0) * 0.3)
            .collect();
        let gamma: Vec<f32> = (0..c).map(|i| 0.5 + i as f32 * 0.1).collect();
        let beta: Vec<f32> = (0..c).map(|i| i as f32 * 0.05 - 0.1).collect();
        let mut ours = x.clone();
        group_norm_silu_in_place(&mut ours, c, s, groups, 1e-5, Some((&gamma, &beta)));
        let per = c / groups;
        for b in 0..n {
            for g in 0..groups {
                let idx: Vec<usize> = (g * per..(g + 1) * per)
                    .flat_map(|ch| (0..s).map(move |p| (b * c + ch) * s + p))
                    .collect();
                let vals: Vec<f64> = idx.iter().map(|&i| f64::from(x[i])).collect();
                let mean = vals.iter().sum::<f64>() / vals.len() as f64;
                let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64;
                for &i in &idx {
                    let ch = i / s % c;
                    let y = (f64::from(x[i]) - mean) / (var + 1e-5).sqrt() * f64::from(gamma[ch])
                        + f64::from(beta[ch]);
                    let want = y / (1.0 + (-y).exp());
                    assert!(
                        (f64::from(ours[i]) - want).abs() < 1e-5,
                        "{i}: {} vs {want}",
                        ours[i]
                    );
                }
            }
        }
    }
}
