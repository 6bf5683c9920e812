//! Where the plain CPU device's kernels (`wmunit_kernels`) replace burn's operations: inference
//! on burn's CPU backend, in f32. Training (an autodiff device, which needs burn's backward) and
//! other devices keep burn's operations.

use burn::tensor::{Device, Tensor, TensorData};
use wmunit_kernels::is_cpu;

/// Whether operations on `device` take the CPU kernels: the plain CPU device, not autodiff.
pub(crate) fn takes_kernels(device: &Device) -> bool {
    !device.is_autodiff() && is_cpu(device)
}

/// The values of `x` when its operation should take the CPU kernel, else `None`.
pub(crate) fn values<const D: usize>(x: &Tensor<D>) -> Option<Vec<f32>> {
    if !takes_kernels(&x.device()) {
        return None;
    }
    x.clone().into_data().try_into_vec::<f32>().ok()
}

/// A tensor on `like`'s device from a kernel's output.
pub(crate) fn tensor<const D: usize, const E: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    like: &Tensor<E>,
) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), &like.device())
}
