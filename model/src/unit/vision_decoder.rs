//! (e) Vision decoder, the forward-dynamics model: from the observation's patch features and the
//! quantized tokens, predict the goal frame's patch features (cosine loss).
//!
//! `E = patch(obs) + pool(flatten(m)) + pos`, 12 ViT layers, LN, `pred = decoder(E)`.

use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::config::VisionDecoderConfig;
use crate::nn::VitEncoder;

#[derive(Module, Debug)]
pub struct LmdEmbeddings {
    pub patch_embeddings: Linear,
    pub query_pooling_layer: Linear,
    pub position_embeddings: Param<Tensor<3>>,
}

#[derive(Module, Debug)]
pub struct LmdTransformer {
    pub embeddings: LmdEmbeddings,
    pub encoder: VitEncoder,
    pub layernorm: LayerNorm,
}

#[derive(Module, Debug)]
pub struct VisionDecoder {
    pub transformer: LmdTransformer,
    pub decoder: Linear,
}

impl VisionDecoderConfig {
    pub fn init(&self, feature_dim: usize, device: &Device) -> VisionDecoder {
        let h = self.vit.hidden_size;
        VisionDecoder {
            transformer: LmdTransformer {
                embeddings: LmdEmbeddings {
                    patch_embeddings: LinearConfig::new(feature_dim, h).init(device),
                    query_pooling_layer: LinearConfig::new(
                        self.query_num * self.input_hidden_size,
                        h,
                    )
                    .init(device),
                    position_embeddings: Initializer::Normal {
                        mean: 0.0,
                        std: 0.02,
                    }
                    .init([1, self.num_patches, h], device),
                },
                encoder: self.vit.encoder(device),
                layernorm: LayerNormConfig::new(h)
                    .with_epsilon(self.vit.layer_norm_eps)
                    .init(device),
            },
            decoder: LinearConfig::new(h, feature_dim).init(device),
        }
    }
}

impl VisionDecoder {
    /// `obs [B, N, C]`, `m [B, Q, H]` → predicted goal features `[B, N, C]`.
    pub fn forward(&self, obs: Tensor<3>, m: Tensor<3>) -> Tensor<3> {
        let e = &self.transformer.embeddings;
        let [b, q, h] = m.dims();
        let x = e.patch_embeddings.forward(obs);
        let pooled = e.query_pooling_layer.forward(m.reshape([b, 1, q * h])); // (b, 1, h): query-major flatten
        let n = x.dims()[1];
        let x = x + pooled + e.position_embeddings.val().narrow(1, 0, n);
        let x = self
            .transformer
            .layernorm
            .forward(self.transformer.encoder.forward(x));
        self.decoder.forward(x)
    }
}

/// `1 − mean_patches(cos(pred, target))` per sample, torch's eps 1e-8 on each norm.
pub fn cosine_loss(pred: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    let dot = (pred.clone() * target.clone()).sum_dim(2);
    let np = pred.square().sum_dim(2).sqrt().clamp_min(1e-8);
    let nt = target.square().sum_dim(2).sqrt().clamp_min(1e-8);
    let cos = dot / (np * nt); // (b, n, 1)
    let [b, n, _] = cos.dims();
    (cos.reshape([b, n]).mean_dim(1).neg() + 1.0).reshape([b])
}
