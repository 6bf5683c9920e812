//! (e) Action decoder: an M-Former reads `[queries | state features | sep | quantized + pos]`,
//! then a per-embodiment conv ResNet, linear upsampling in time to the horizon, and a causal
//! projection to the action width.

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor};

use super::config::ActionDecoderConfig;
use super::cs::{CsConv, CsLayerNorm, CsResBlock};
use crate::nn::MFormer;

#[derive(Module, Debug)]
pub struct Upsample {
    pub norm: CsLayerNorm,
    pub proj_conv: CsConv,
}

#[derive(Module, Debug)]
pub struct ResnetDecoder {
    pub input_norm: CsLayerNorm,
    pub layers: Vec<CsResBlock>,
    pub upsample_layer: Upsample,
    pub horizon: usize,
}

#[derive(Module, Debug)]
pub struct ActionDecoder {
    pub m_former: MFormer,
    pub resnet_decoder: ResnetDecoder,
}

impl ActionDecoderConfig {
    pub fn init(&self, device: &Device) -> ActionDecoder {
        let (e, h, k) = (
            self.max_num_embodiments,
            self.hidden_size,
            self.conv_kernel_size,
        );
        let q = self.query_num;
        ActionDecoder {
            m_former: self
                .m_former_cfg
                .init(self.m_former_cfg.max_seq_len.unwrap_or(2 * q + 2), device),
            resnet_decoder: ResnetDecoder {
                input_norm: CsLayerNorm::init(e, h, device),
                layers: (1..self.num_conv_layers)
                    .map(|_| CsResBlock {
                        norm: CsLayerNorm::init(e, h, device),
                        conv: CsConv::init(e, h, h, k, 1, 1, device),
                    })
                    .collect(),
                upsample_layer: Upsample {
                    norm: CsLayerNorm::init(e, h, device),
                    proj_conv: CsConv::init(e, h, self.action_dim, k, 1, 1, device),
                },
                horizon: self.action_horizon,
            },
        }
    }
}

/// Linear interpolation along time (`align_corners = False`), `[B, L, C]` → `[B, T, C]`.
pub fn interpolate_time(x: Tensor<3>, t: usize) -> Tensor<3> {
    let [b, l, c] = x.dims();
    if l == t {
        return x;
    }
    let device = x.device();
    let (mut i0, mut i1, mut w) = (Vec::new(), Vec::new(), Vec::new());
    for out in 0..t {
        let src = ((out as f64 + 0.5) * l as f64 / t as f64 - 0.5).max(0.0);
        let lo = (src.floor() as usize).min(l - 1);
        i0.push(lo as i64);
        i1.push((lo + 1).min(l - 1) as i64);
        w.push((src - lo as f64) as f32);
    }
    let a = x
        .clone()
        .select(1, Tensor::<1, Int>::from_ints(i0.as_slice(), &device));
    let bb = x.select(1, Tensor::<1, Int>::from_ints(i1.as_slice(), &device));
    let w = Tensor::<1>::from_floats(w.as_slice(), &device)
        .reshape([1, t, 1])
        .expand([b, t, c]);
    a.clone() + (bb - a) * w
}

impl ActionDecoder {
    /// `goal_embeds [B, Q, H]` (quantized, projected, + pos), `state_features [B, 1, H]`
    /// → actions `[B, T, A]`.
    pub fn forward(
        &self,
        goal_embeds: Tensor<3>,
        state_features: Tensor<3>,
        ids: Tensor<1, Int>,
    ) -> Tensor<3> {
        let r = &self.resnet_decoder;
        let y = self.m_former.forward(state_features, goal_embeds);
        let mut y = r.input_norm.forward(y, ids.clone());
        for layer in &r.layers {
            y = layer.forward(y, ids.clone());
        }
        let y = r.upsample_layer.norm.forward(y, ids.clone());
        r.upsample_layer
            .proj_conv
            .forward(interpolate_time(y, r.horizon), ids)
    }
}

/// Smooth-L1 (β = 0.5) over unmasked elements, per sample `sum / max(mask.sum, 1)`, `[B]`.
pub fn masked_smooth_l1(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let beta = 0.5;
    let d = (pred - target).abs();
    let quadratic = d.clone().square() * (0.5 / beta);
    let linear = d.clone() - 0.5 * beta;
    let small = d.lower_elem(beta).float();
    let l = (quadratic * small.clone() + linear * (small.neg() + 1.0)) * mask.clone();
    let [b, t, a] = l.dims();
    let sum = l.reshape([b, t * a]).sum_dim(1).reshape([b]);
    let count = mask
        .reshape([b, t * a])
        .sum_dim(1)
        .reshape([b])
        .clamp_min(1.0);
    sum / count
}
