//! SiLU and GELU that run as one parallel pass over the values on the plain CPU device
//! (`wmunit_kernels::activation`), and as burn's activations elsewhere (autodiff, GPU).

use burn::tensor::Tensor;
use burn::tensor::activation;
use wmunit_kernels::activation::{gelu_in_place, silu_in_place};

use super::cpu;

fn on_cpu<const D: usize>(
    x: Tensor<D>,
    kernel: fn(&mut [f32]),
    fallback: fn(Tensor<D>) -> Tensor<D>,
) -> Tensor<D> {
    match cpu::values(&x) {
        Some(mut values) => {
            kernel(&mut values);
            cpu::tensor(values, x.dims(), &x)
        }
        None => fallback(x),
    }
}

/// `x·σ(x)`.
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    on_cpu(x, silu_in_place, activation::silu)
}

/// Exact (erf) GELU.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    on_cpu(x, gelu_in_place, activation::gelu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equal_to_burns_activations() {
        let device = Device::flex();
        let x = Tensor::<3>::random([3, 70, 41], Distribution::Normal(0.0, 3.0), &device);
        let diff = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
        let s = diff(silu(x.clone()), activation::silu(x.clone()));
        let g = diff(gelu(x.clone()), activation::gelu(x.clone()));
        assert!(s < 1e-5 && g < 1e-5, "silu {s}, gelu {g}");
        // The autodiff device keeps burn's (differentiable) activations.
        let train = device.autodiff();
        let y = Tensor::<3>::random([2, 3, 4], Distribution::Default, &train).require_grad();
        let grad = silu(y.clone()).sum().backward();
        assert!(y.grad(&grad).is_some());
    }
}
