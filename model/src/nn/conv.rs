//! 2-D convolution that takes the CPU kernel (`wmunit_kernels::CpuConv`: im2col + one GEMM over
//! every core) on the plain CPU device, and burn's `Conv2d` everywhere else: on an autodiff
//! device (training needs burn's backward), on other devices, and for configurations the kernel
//! does not cover (groups, dilation, `Same` padding). burn-flex's convolution runs one
//! single-threaded GEMM per tile of 512 positions, which leaves a core idle on the
//! autoencoder's small maps and made decoding as slow as the DiT (see docs/RESULTS.md, Speed).

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use wmunit_kernels::CpuConv;

use super::cpu;

/// `conv.forward(x)`, on the CPU kernel where it applies.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let pads = match conv.padding {
        PaddingConfig2d::Valid => [(0, 0), (0, 0)],
        PaddingConfig2d::Explicit(top, left, bottom, right) => [(top, bottom), (left, right)],
        PaddingConfig2d::Same => return conv.forward(x),
    };
    if conv.groups != 1 || conv.dilation != [1, 1] {
        return conv.forward(x);
    }
    let Some(input) = cpu::values(&x) else {
        return conv.forward(x);
    };
    let [n, cin, h, w] = x.dims();
    let [cout, _, kh, kw] = conv.weight.dims();
    let read = |t: Tensor<1>| t.into_data().try_into_vec::<f32>();
    let (Ok(weight), Ok(bias)) = (
        read(conv.weight.val().reshape([cout * cin * kh * kw])),
        conv.bias
            .as_ref()
            .map_or_else(|| Ok(vec![0.0; cout]), |b| read(b.val())),
    ) else {
        return conv.forward(x); // weights not in f32: burn handles other element types
    };
    let kernel = CpuConv::new(
        weight,
        bias,
        cout,
        cin,
        [1, kh, kw],
        [1, conv.stride[0], conv.stride[1]],
    );
    let (out, [_, oh, ow]) =
        kernel.forward(&input, n, [1, h, w], [(0, 0), pads[0], pads[1]], false);
    cpu::tensor(out, [n, cout, oh, ow], &x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    /// Equal to burn's convolution for the autoencoder's kinds: 3×3 padded, strided, 1×1, no bias.
    #[test]
    fn equals_burns_conv2d() {
        let device = Device::flex();
        let cases = [
            (
                Conv2dConfig::new([5, 7], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)),
                9,
                11,
            ),
            (
                Conv2dConfig::new([4, 6], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)),
                8,
                8,
            ),
            (Conv2dConfig::new([6, 3], [1, 1]), 5, 4),
            (
                Conv2dConfig::new([3, 4], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(0, 1, 2, 1))
                    .with_bias(false),
                6,
                7,
            ),
        ];
        for (config, h, w) in cases {
            let conv = config.init(&device);
            let cin = conv.weight.dims()[1];
            let x = Tensor::<4>::random([2, cin, h, w], Distribution::Normal(0.0, 1.0), &device);
            let ours = conv2d(&conv, x.clone());
            let reference = conv.forward(x);
            assert_eq!(ours.dims(), reference.dims(), "{config:?}");
            let diff = (ours - reference).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "{config:?}: {diff}");
        }
    }
}
