//! The HF `ViTLayer` (transformers 4.51) with its parameter names, pre-norm:
//! `h = x + W_o·MHA(LN_before(x))`, `out = h + W_2·GELU(W_1·LN_after(h))`.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::gelu;

use super::dropout::dropout;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// The ViT hyper-parameters of one encoder (HF `ViTConfig` names and defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    pub hidden_size: usize,
    #[serde(default = "default_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "default_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "default_intermediate")]
    pub intermediate_size: usize,
    #[serde(default)]
    pub hidden_dropout_prob: f64,
    #[serde(default)]
    pub attention_probs_dropout_prob: f64,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
}

fn default_layers() -> usize {
    12
}
fn default_heads() -> usize {
    12
}
fn default_intermediate() -> usize {
    3072
}
fn default_eps() -> f64 {
    1e-12
}

#[derive(Module, Debug)]
pub struct SelfAttention {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub heads: usize,
    #[module(skip)]
    pub attention_dropout: f64,
}

#[derive(Module, Debug)]
pub struct Dense {
    pub dense: Linear,
}

#[derive(Module, Debug)]
pub struct Attention {
    pub attention: SelfAttention,
    pub output: Dense,
}

#[derive(Module, Debug)]
pub struct VitLayer {
    pub layernorm_before: LayerNorm,
    pub attention: Attention,
    pub layernorm_after: LayerNorm,
    pub intermediate: Dense,
    pub output: Dense,
    #[module(skip)]
    pub hidden_dropout: f64,
}

/// `encoder.layer.{i}` of an HF ViT.
#[derive(Module, Debug)]
pub struct VitEncoder {
    pub layer: Vec<VitLayer>,
}

fn linear(i: usize, o: usize, device: &Device) -> Linear {
    LinearConfig::new(i, o).init(device)
}

impl VitConfig {
    pub fn layer(&self, device: &Device) -> VitLayer {
        let (h, i) = (self.hidden_size, self.intermediate_size);
        let norm = || {
            LayerNormConfig::new(h)
                .with_epsilon(self.layer_norm_eps)
                .init(device)
        };
        VitLayer {
            layernorm_before: norm(),
            attention: Attention {
                attention: SelfAttention {
                    query: linear(h, h, device),
                    key: linear(h, h, device),
                    value: linear(h, h, device),
                    heads: self.num_attention_heads,
                    attention_dropout: self.attention_probs_dropout_prob,
                },
                output: Dense {
                    dense: linear(h, h, device),
                },
            },
            layernorm_after: norm(),
            intermediate: Dense {
                dense: linear(h, i, device),
            },
            output: Dense {
                dense: linear(i, h, device),
            },
            hidden_dropout: self.hidden_dropout_prob,
        }
    }

    pub fn encoder(&self, device: &Device) -> VitEncoder {
        VitEncoder {
            layer: (0..self.num_hidden_layers)
                .map(|_| self.layer(device))
                .collect(),
        }
    }
}

impl SelfAttention {
    /// Multi-head self-attention without mask, scale `head_dim^-1/2`; heads concatenated in
    /// order before the output projection.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let (q, k) = (self.query.forward(x.clone()), self.key.forward(x.clone()));
        let v = self.value.forward(x);
        super::attention::multi_head_with_dropout(q, k, v, self.heads, None, self.attention_dropout)
    }
}

impl VitLayer {
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let a = self
            .attention
            .attention
            .forward(self.layernorm_before.forward(x.clone()));
        let p = self.hidden_dropout;
        let h = x + dropout(self.attention.output.dense.forward(a), p);
        let m = gelu(
            self.intermediate
                .dense
                .forward(self.layernorm_after.forward(h.clone())),
        );
        h + dropout(self.output.dense.forward(m), p)
    }
}

impl VitEncoder {
    pub fn forward(&self, mut x: Tensor<3>) -> Tensor<3> {
        for layer in &self.layer {
            x = layer.forward(x);
        }
        x
    }
}
