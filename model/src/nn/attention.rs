//! Multi-head scaled dot-product attention, written once for the tokenizer's ViT layers and the
//! world model's self- and cross-attention: heads split from the last dimension, optional rotary
//! positions on queries and keys, burn's fused attention kernel, heads concatenated in order.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor};

use super::dropout::dropout;
use super::rope::Rope;
use burn::tensor::activation::softmax;

/// `softmax(q·kᵀ/√d_h)·v` per head. `q [B, Sq, D]`, `k`, `v [B, Sk, D]` → `[B, Sq, D]`.
pub fn multi_head(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    rope: Option<&Rope>,
) -> Tensor<3> {
    multi_head_with_dropout(q, k, v, heads, rope, 0.0)
}

/// [`multi_head`] with dropout on the attention probabilities while training (HF's
/// `attention_probs_dropout_prob`); the fused kernel takes no dropout, so that case is explicit.
pub fn multi_head_with_dropout(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    rope: Option<&Rope>,
    attention_dropout: f64,
) -> Tensor<3> {
    let [b, sq, d] = q.dims();
    let hd = d / heads;
    let split = |t: Tensor<3>| {
        let s = t.dims()[1];
        t.reshape([b, s, heads, hd]).swap_dims(1, 2) // (b, heads, s, hd)
    };
    let (mut q, mut k, v) = (split(q), split(k), split(v));
    if let Some(rope) = rope {
        q = rope.apply(q);
        k = rope.apply(k);
    }
    let out = if attention_dropout > 0.0 && q.device().is_autodiff() {
        let scores = q.matmul(k.swap_dims(2, 3)) / (hd as f64).sqrt();
        dropout(softmax(scores, 3), attention_dropout).matmul(v)
    } else {
        let options = AttentionModuleOptions {
            scale: None,
            softcap: None,
            is_causal: false,
        };
        attention(q, k, v, None, None, options)
    };
    out.swap_dims(1, 2).reshape([b, sq, d])
}

/// Attention with its four projections: self-attention when `context` is `None`, otherwise
/// cross-attention from `x` to `context` (which may have another width).
#[derive(Module, Debug)]
pub struct Attention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub out: Linear,
    pub heads: usize,
}

impl Attention {
    pub fn init(dim: usize, context_dim: usize, heads: usize, device: &Device) -> Attention {
        assert!(
            dim.is_multiple_of(heads),
            "width {dim} is not divisible by {heads} heads"
        );
        let lin = |i, o| LinearConfig::new(i, o).init(device);
        Attention {
            q: lin(dim, dim),
            k: lin(context_dim, dim),
            v: lin(context_dim, dim),
            out: lin(dim, dim),
            heads,
        }
    }

    pub fn forward(
        &self,
        x: Tensor<3>,
        context: Option<Tensor<3>>,
        rope: Option<&Rope>,
    ) -> Tensor<3> {
        let c = context.unwrap_or_else(|| x.clone());
        let a = multi_head(
            self.q.forward(x),
            self.k.forward(c.clone()),
            self.v.forward(c),
            self.heads,
            rope,
        );
        self.out.forward(a)
    }
}
