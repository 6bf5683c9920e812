//! Nearest-neighbour 2× upsampling, `[B, C, H, W]` → `[B, C, 2H, 2W]`: a copy per plane on the
//! plain CPU device (`wmunit_kernels::upsample`), `expand` + `reshape` elsewhere.

use burn::tensor::Tensor;
use wmunit_kernels::upsample::upsample2_nearest;

use super::cpu;

pub fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    match cpu::values(&x) {
        Some(values) => cpu::tensor(upsample2_nearest(&values, h, w), [b, c, 2 * h, 2 * w], &x),
        None => x
            .reshape([b, c, h, 1, w, 1])
            .expand([b, c, h, 2, w, 2])
            .reshape([b, c, 2 * h, 2 * w]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn cpu_kernel_equals_expand_and_reshape() {
        let device = Device::flex();
        let x = Tensor::<4>::random([2, 3, 4, 5], Distribution::Default, &device);
        let reference = x
            .clone()
            .reshape([2, 3, 4, 1, 5, 1])
            .expand([2, 3, 4, 2, 5, 2])
            .reshape([2, 3, 8, 10]);
        let diff = (upsample2(x) - reference).abs().max().into_scalar::<f32>();
        assert_eq!(diff, 0.0);
    }
}
