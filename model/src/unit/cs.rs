//! Per-embodiment ("CS") layers: every embodiment id selects its own row of each parameter.

#![allow(non_snake_case)] // W and b are the official parameter names

use burn::module::{Module, Param};
use burn::nn::Initializer;
use burn::tensor::activation::{gelu, relu};
use burn::tensor::{Device, Int, Tensor};

/// Causal 1-D convolution with per-embodiment kernels `W [E, C_out, C_in, k]`, `b [E, C_out]`:
/// left padding `(k − 1)·dilation`, so output step `t'` sees inputs up to `t'·stride`.
#[derive(Module, Debug)]
pub struct CsConv {
    pub W: Param<Tensor<4>>,
    pub b: Param<Tensor<2>>,
    pub stride: usize,
    pub dilation: usize,
}

impl CsConv {
    pub fn init(
        e: usize,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        dilation: usize,
        device: &Device,
    ) -> CsConv {
        let bound = 1.0 / ((c_in * k) as f64).sqrt();
        let init = Initializer::Uniform {
            min: -bound,
            max: bound,
        };
        CsConv {
            W: init.init([e, c_out, c_in, k], device),
            b: init.init([e, c_out], device),
            stride,
            dilation,
        }
    }

    /// `x [B, L, C_in]`, `ids [B]` → `[B, ⌊(L − 1)/stride⌋ + 1, C_out]`.
    pub fn forward(&self, x: Tensor<3>, ids: Tensor<1, Int>) -> Tensor<3> {
        let [b, l, c_in] = x.dims();
        let [_, c_out, _, k] = self.W.dims();
        let pad = (k - 1) * self.dilation;
        let device = x.device();
        let x = Tensor::cat(vec![Tensor::zeros([b, pad, c_in], &device), x], 1); // (b, pad + l, c_in)
        let w = self.W.val().select(0, ids.clone()); // (b, c_out, c_in, k)
        let mut y = self.b.val().select(0, ids).unsqueeze_dim::<3>(1); // (b, 1, c_out)
        for j in 0..k {
            let tap = x.clone().narrow(1, j * self.dilation, l); // (b, l, c_in): x[t − (k−1−j)·d]
            let wj = w
                .clone()
                .narrow(3, j, 1)
                .reshape([b, c_out, c_in])
                .swap_dims(1, 2); // (b, c_in, c_out)
            y = y + tap.matmul(wj);
        }
        if self.stride > 1 {
            let keep: Vec<i64> = (0..l).step_by(self.stride).map(|t| t as i64).collect();
            y = y.select(1, Tensor::<1, Int>::from_ints(keep.as_slice(), &device));
        }
        y
    }
}

/// Per-embodiment linear map, `W [E, C_in, C_out]` (input-major), `b [E, C_out]`.
#[derive(Module, Debug)]
pub struct CsLinear {
    pub W: Param<Tensor<3>>,
    pub b: Param<Tensor<2>>,
}

impl CsLinear {
    pub fn init(e: usize, c_in: usize, c_out: usize, device: &Device) -> CsLinear {
        let bound = 1.0 / (c_in as f64).sqrt();
        let init = Initializer::Uniform {
            min: -bound,
            max: bound,
        };
        CsLinear {
            W: init.init([e, c_in, c_out], device),
            b: init.init([e, c_out], device),
        }
    }

    /// `x [B, N, C_in]` → `[B, N, C_out]`.
    pub fn forward(&self, x: Tensor<3>, ids: Tensor<1, Int>) -> Tensor<3> {
        let w = self.W.val().select(0, ids.clone());
        x.matmul(w) + self.b.val().select(0, ids).unsqueeze_dim::<3>(1)
    }
}

/// `layer2(ReLU(layer1(x)))`.
#[derive(Module, Debug)]
pub struct CsMlp {
    pub layer1: CsLinear,
    pub layer2: CsLinear,
}

impl CsMlp {
    pub fn forward(&self, x: Tensor<3>, ids: Tensor<1, Int>) -> Tensor<3> {
        self.layer2
            .forward(relu(self.layer1.forward(x, ids.clone())), ids)
    }
}

/// LayerNorm without affine, then the embodiment's own scale and shift (eps 1e-6).
#[derive(Module, Debug)]
pub struct CsLayerNorm {
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<2>>,
}

pub const CS_LN_EPS: f64 = 1e-6;

impl CsLayerNorm {
    pub fn init(e: usize, c: usize, device: &Device) -> CsLayerNorm {
        CsLayerNorm {
            weight: Initializer::Ones.init([e, c], device),
            bias: Initializer::Zeros.init([e, c], device),
        }
    }

    pub fn forward(&self, x: Tensor<3>, ids: Tensor<1, Int>) -> Tensor<3> {
        let mean = x.clone().mean_dim(2);
        let centred = x - mean;
        let var = centred.clone().square().mean_dim(2);
        let normed = centred / (var + CS_LN_EPS).sqrt();
        let w = self
            .weight
            .val()
            .select(0, ids.clone())
            .unsqueeze_dim::<3>(1);
        let b = self.bias.val().select(0, ids).unsqueeze_dim::<3>(1);
        normed * w + b
    }
}

/// `x + conv(GELU(norm(x)))` (dropout 0 in every official config).
#[derive(Module, Debug)]
pub struct CsResBlock {
    pub norm: CsLayerNorm,
    pub conv: CsConv,
}

impl CsResBlock {
    pub fn forward(&self, x: Tensor<3>, ids: Tensor<1, Int>) -> Tensor<3> {
        let h = gelu(self.norm.forward(x.clone(), ids.clone()));
        x + self.conv.forward(h, ids)
    }
}
