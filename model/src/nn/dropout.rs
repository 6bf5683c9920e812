//! Dropout as the official (HF) blocks apply it: only while training, which here means on an
//! autodiff device — inference, parity tests and serving run on a plain device and are
//! untouched. Kept values are scaled by `1/(1 − p)`.

use burn::tensor::{Distribution, Tensor};

pub fn dropout<const D: usize>(x: Tensor<D>, p: f64) -> Tensor<D> {
    if p <= 0.0 || !x.device().is_autodiff() {
        return x;
    }
    let keep = 1.0 - p;
    let mask = x.random_like(Distribution::Bernoulli(keep));
    x * mask / keep
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn only_on_the_training_device() {
        let plain = Device::flex();
        let x = Tensor::<2>::ones([64, 64], &plain);
        assert_eq!(dropout(x.clone(), 0.5).into_data(), x.into_data());
        let train = plain.autodiff();
        let y = dropout(Tensor::<2>::ones([64, 64], &train), 0.25);
        let v = y.into_data().try_into_vec_as::<f32>().unwrap();
        let zeros = v.iter().filter(|&&z| z == 0.0).count() as f64 / v.len() as f64;
        assert!((zeros - 0.25).abs() < 0.05, "dropped {zeros}");
        assert!(v.iter().all(|&z| z == 0.0 || (z - 1.0 / 0.75).abs() < 1e-6));
    }
}
