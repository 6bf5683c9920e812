//! The M-Former: learnable query tokens read a condition and a target sequence through a ViT
//! encoder; the output is the query slots. Used by UniT's vision branch, action branch, fusion
//! and action decoder.
//!
//! Sequence: `[queries (Q) | proj(cond) (Nc) | sep | proj(target) (Nt)] + pos[:L] + type[0]`
//! (the official checkpoints run with `legacy = True`: token type row 0 on every token).

use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor};
use serde::{Deserialize, Serialize};

use super::vit::{VitConfig, VitEncoder};

/// An M-Former's configuration: the ViT config plus its own fields (official `m_former_cfg`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MFormerConfig {
    #[serde(flatten)]
    pub vit: VitConfig,
    pub query_num: usize,
    pub input_hidden_size: usize,
    /// Rows of the position table; the tokenizer derives it per use when absent.
    #[serde(default)]
    pub max_seq_len: Option<usize>,
    /// Use token type 1 for the target tokens (never set by the official configs).
    #[serde(default)]
    pub legacy: Option<bool>,
}

#[derive(Module, Debug)]
pub struct Embeddings {
    pub latent_motion_token: Param<Tensor<3>>,
    pub sep_token: Param<Tensor<3>>,
    pub projection: Linear,
    pub position_embeddings: Param<Tensor<3>>,
    pub token_type_embeddings: Param<Tensor<2>>,
}

#[derive(Module, Debug)]
pub struct MFormer {
    pub embeddings: Embeddings,
    pub encoder: VitEncoder,
    pub layernorm: LayerNorm,
    pub query_num: usize,
    pub legacy: bool,
}

impl MFormerConfig {
    pub fn init(&self, max_seq_len: usize, device: &Device) -> MFormer {
        let h = self.vit.hidden_size;
        let normal = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        MFormer {
            embeddings: Embeddings {
                latent_motion_token: normal.init([1, self.query_num, h], device),
                sep_token: normal.init([1, 1, h], device),
                projection: LinearConfig::new(self.input_hidden_size, h).init(device),
                position_embeddings: normal.init([1, max_seq_len, h], device),
                token_type_embeddings: normal.init([2, h], device),
            },
            encoder: self.vit.encoder(device),
            layernorm: LayerNormConfig::new(h)
                .with_epsilon(self.vit.layer_norm_eps)
                .init(device),
            query_num: self.query_num,
            legacy: self.legacy.unwrap_or(true),
        }
    }
}

impl MFormer {
    /// `cond [B, Nc, H_in]`, `target [B, Nt, H_in]` → the query slots `[B, Q, H]`.
    pub fn forward(&self, cond: Tensor<3>, target: Tensor<3>) -> Tensor<3> {
        let e = &self.embeddings;
        let [b, nc, _] = cond.dims();
        let nt = target.dims()[1];
        let q = self.query_num;
        let h = e.latent_motion_token.dims()[2];
        let c = e.projection.forward(cond);
        let g = e.projection.forward(target);
        let x = Tensor::cat(
            vec![
                e.latent_motion_token.val().expand([b, q, h]),
                c,
                e.sep_token.val().expand([b, 1, h]),
                g,
            ],
            1,
        ); // (b, L, h)
        let len = q + nc + 1 + nt;
        let max = e.position_embeddings.dims()[1];
        assert!(
            len <= max,
            "M-Former sequence of {len} tokens exceeds its {max} positions"
        );
        let x = x + e.position_embeddings.val().narrow(1, 0, len);
        let device = x.device();
        let types = if self.legacy {
            Tensor::<1, Int>::zeros([len], &device)
        } else {
            Tensor::cat(
                vec![
                    Tensor::<1, Int>::zeros([q + nc + 1], &device),
                    Tensor::<1, Int>::ones([nt], &device),
                ],
                0,
            )
        };
        let x = x + e
            .token_type_embeddings
            .val()
            .select(0, types)
            .unsqueeze_dim(0);
        // HF's embedding dropout (hidden_dropout_prob), as the official M-Former applies it.
        let p = self.encoder.layer.first().map_or(0.0, |l| l.hidden_dropout);
        let x = super::dropout::dropout(x, p);
        let x = self.layernorm.forward(self.encoder.forward(x));
        x.narrow(1, 0, q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn config(p: f64) -> MFormerConfig {
        serde_json::from_value(serde_json::json!({
            "hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2,
            "intermediate_size": 32, "hidden_dropout_prob": p, "attention_probs_dropout_prob": p,
            "query_num": 2, "input_hidden_size": 8
        }))
        .unwrap()
    }

    #[test]
    fn dropout_acts_only_while_training() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let m = config(0.1).init(16, &device);
            let c = Tensor::<3>::random([2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
            let t = Tensor::<3>::random([2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
            let a = m.forward(c.clone(), t.clone());
            let b = m.forward(c, t);
            let diff = (a - b).abs().max().into_scalar::<f32>();
            if device.is_autodiff() {
                assert!(
                    diff > 1e-4,
                    "dropout 0.1 in training changes the output: {diff}"
                );
            } else {
                assert_eq!(diff, 0.0, "inference is deterministic");
            }
        }
    }
}
