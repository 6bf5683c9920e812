//! `silu(norm(x))` for a `GroupNorm`, the pair before each of the autoencoder's convolutions: one
//! pass per group on the plain CPU device (`wmunit_kernels::group_norm`), burn's two modules
//! elsewhere.

use burn::nn::GroupNorm;
use burn::tensor::Tensor;
use wmunit_kernels::group_norm::group_norm_silu_in_place;

use super::{cpu, silu};

/// `silu(norm.forward(x))` for `x [N, C, H, W]`.
pub fn group_norm_silu(norm: &GroupNorm, x: Tensor<4>) -> Tensor<4> {
    let read = |p: &Option<burn::module::Param<Tensor<1>>>| {
        p.as_ref()
            .map(|p| p.val().into_data().try_into_vec::<f32>().ok())
    };
    let affine = match (norm.affine, read(&norm.gamma), read(&norm.beta)) {
        (false, _, _) => Some(None),
        (true, Some(Some(g)), Some(Some(b))) => Some(Some((g, b))),
        _ => None, // burn reports a malformed module
    };
    let [_, c, h, w] = x.dims();
    match (cpu::values(&x), affine) {
        (Some(mut values), Some(affine)) if c == norm.num_channels => {
            let affine = affine.as_ref().map(|(g, b)| (g.as_slice(), b.as_slice()));
            group_norm_silu_in_place(&mut values, c, h * w, norm.num_groups, norm.epsilon, affine);
            cpu::tensor(values, x.dims(), &x)
        }
        _ => silu(norm.forward(x)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::GroupNormConfig;
    use burn::tensor::activation;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_burns_group_norm_then_silu() {
        let device = Device::flex();
        for affine in [true, false] {
            let mut norm = GroupNormConfig::new(4, 12)
                .with_affine(affine)
                .init(&device);
            if affine {
                // Non-trivial γ, β so the affine part is checked.
                norm.gamma = norm
                    .gamma
                    .map(|g| g.map(|t| t.random_like(Distribution::Normal(1.0, 0.5))));
                norm.beta = norm
                    .beta
                    .map(|b| b.map(|t| t.random_like(Distribution::Normal(0.0, 0.5))));
            }
            let x = Tensor::<4>::random([3, 12, 5, 7], Distribution::Normal(0.5, 2.0), &device);
            let ours = group_norm_silu(&norm, x.clone());
            let reference = activation::silu(norm.forward(x));
            let diff = (ours - reference).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "affine {affine}: {diff}");
        }
    }
}
