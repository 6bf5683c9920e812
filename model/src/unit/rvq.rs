//! (d) Residual VQ with one codebook per stage. Per stage: nearest code by Euclidean distance
//! (torch `cdist`'s matrix-product form, ties to the lowest index), straight-through estimate,
//! loss `β·mean((sg(e) − r)²) + mean((e − sg(r))²)` (the formula the official stages run).

use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig};
use burn::tensor::{Device, Int, Tensor};

use super::config::VqStage;

#[derive(Module, Debug)]
pub struct VqLayer {
    pub embedding: Embedding,
    pub beta: f64,
}

#[derive(Module, Debug)]
pub struct Rvq {
    pub layers: Vec<VqLayer>,
}

#[derive(Debug, Clone)]
pub struct Quantized {
    /// `[B, Q, D]`: the sum of the stages' codes (straight-through).
    pub quantized: Tensor<3>,
    /// `[B, Q, stages]`
    pub indices: Tensor<3, Int>,
    /// Scalar VQ loss summed over stages.
    pub loss: Tensor<1>,
    /// Each stage's input rows `[B·Q, D]`, detached: what a dead-code restart samples from.
    pub stage_inputs: Vec<Tensor<2>>,
}

pub fn init(stages: &[VqStage], device: &Device) -> Rvq {
    Rvq {
        layers: stages
            .iter()
            .map(|s| VqLayer {
                embedding: EmbeddingConfig::new(s.n_e, s.e_dim).init(device),
                beta: s.beta,
            })
            .collect(),
    }
}

impl VqLayer {
    /// Nearest codes of `flat [N, D]`: `[N]` indices.
    fn nearest(&self, flat: Tensor<2>) -> Tensor<1, Int> {
        let codes = self.embedding.weight.val(); // (K, D)
        let xx = flat.clone().square().sum_dim(1); // (N, 1)
        let cc = codes.clone().square().sum_dim(1).swap_dims(0, 1); // (1, K)
        let d2 = (xx + cc - flat.matmul(codes.transpose()) * 2.0).clamp_min(0.0);
        d2.sqrt().argmin(1).squeeze_dim(1)
    }
}

impl Rvq {
    pub fn forward(&self, z: Tensor<3>) -> Quantized {
        let [b, q, d] = z.dims();
        let device = z.device();
        let mut r = z;
        let mut quantized = Tensor::<3>::zeros([b, q, d], &device);
        let mut loss = Tensor::<1>::zeros([1], &device);
        let mut indices = Vec::new();
        let mut stage_inputs = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let flat = r.clone().reshape([b * q, d]);
            stage_inputs.push(flat.clone().detach());
            let idx = layer.nearest(flat);
            let e = layer
                .embedding
                .weight
                .val()
                .select(0, idx.clone())
                .reshape([b, q, d]);
            let commit = (e.clone().detach() - r.clone()).square().mean() * layer.beta;
            let codebook = (e.clone() - r.clone().detach()).square().mean();
            loss = loss + commit + codebook;
            let zq = r.clone() + (e - r.clone()).detach();
            quantized = quantized + zq.clone();
            r = r - zq.detach();
            indices.push(idx.reshape([b, q, 1]));
        }
        Quantized {
            quantized,
            indices: Tensor::cat(indices, 2),
            loss,
            stage_inputs,
        }
    }

    /// The sum of each stage's code rows for `indices [B, Q, stages]`.
    pub fn lookup(&self, indices: Tensor<3, Int>) -> Tensor<3> {
        let [b, q, _] = indices.dims();
        let mut out: Option<Tensor<3>> = None;
        for (s, layer) in self.layers.iter().enumerate() {
            let idx = indices.clone().narrow(2, s, 1).reshape([b * q]);
            let d = layer.embedding.weight.dims()[1];
            let e = layer
                .embedding
                .weight
                .val()
                .select(0, idx)
                .reshape([b, q, d]);
            out = Some(match out {
                Some(o) => o + e,
                None => e,
            });
        }
        out.unwrap_or_else(|| Tensor::zeros([b, q, 0], &indices.device()))
    }

    pub fn codebook_sizes(&self) -> Vec<usize> {
        self.layers
            .iter()
            .map(|l| l.embedding.weight.dims()[0])
            .collect()
    }
}
