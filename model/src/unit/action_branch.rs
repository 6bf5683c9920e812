//! (a) Action branch: a per-embodiment causal conv ResNet over the action chunk, a
//! per-embodiment state MLP, and the action M-Former reading `[queries | state | sep | conv]`.

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor};

use super::config::ActionEncoderConfig;
use super::cs::{CsConv, CsLayerNorm, CsLinear, CsMlp, CsResBlock};
use crate::nn::MFormer;

#[derive(Module, Debug)]
pub struct ConvEncoder {
    pub stem_conv: CsConv,
    pub stem_norm: CsLayerNorm,
    pub layers: Vec<CsResBlock>,
    pub final_norm: CsLayerNorm,
}

#[derive(Module, Debug)]
pub struct ActionBranch {
    pub action_conv_encoder: ConvEncoder,
    pub state_encoder: CsMlp,
    pub m_former: MFormer,
}

/// What the action branch produces.
#[derive(Debug, Clone)]
pub struct ActionBranchOutput {
    /// `[B, T/stride, H]`: the conv ResNet's output.
    pub action_features: Tensor<3>,
    /// `[B, 1, H]`: also the action decoder's condition.
    pub state_features: Tensor<3>,
    /// `[B, Q, H]`: the M-Former's query slots.
    pub action_tokens: Tensor<3>,
}

impl ActionEncoderConfig {
    pub fn init(&self, device: &Device) -> ActionBranch {
        let (e, h, k) = (
            self.max_num_embodiments,
            self.hidden_size,
            self.conv_kernel_size,
        );
        let layers = (1..self.num_conv_layers)
            .map(|i| {
                let dilation = if self.use_dilation { 1 << (i - 1) } else { 1 };
                CsResBlock {
                    norm: CsLayerNorm::init(e, h, device),
                    conv: CsConv::init(e, h, h, k, 1, dilation, device),
                }
            })
            .collect();
        let max_seq_len = self.query_num + 2 + self.expected_len();
        ActionBranch {
            action_conv_encoder: ConvEncoder {
                stem_conv: CsConv::init(e, self.action_dim, h, k, self.conv_stride, 1, device),
                stem_norm: CsLayerNorm::init(e, h, device),
                layers,
                final_norm: CsLayerNorm::init(e, h, device),
            },
            state_encoder: CsMlp {
                layer1: CsLinear::init(e, self.state_dim, h, device),
                layer2: CsLinear::init(e, h, h, device),
            },
            m_former: self
                .m_former_cfg
                .init(self.m_former_cfg.max_seq_len.unwrap_or(max_seq_len), device),
        }
    }
}

impl ConvEncoder {
    /// `actions [B, T, A]` → `[B, ⌈T/stride⌉, H]`.
    pub fn forward(&self, actions: Tensor<3>, ids: Tensor<1, Int>) -> Tensor<3> {
        let mut x = self
            .stem_norm
            .forward(self.stem_conv.forward(actions, ids.clone()), ids.clone());
        for layer in &self.layers {
            x = layer.forward(x, ids.clone());
        }
        self.final_norm.forward(x, ids)
    }
}

impl ActionBranch {
    /// `actions [B, T, A]`, `state [B, 1, S]`, embodiment `ids [B]`.
    pub fn forward(
        &self,
        actions: Tensor<3>,
        state: Tensor<3>,
        ids: Tensor<1, Int>,
    ) -> ActionBranchOutput {
        let action_features = self.action_conv_encoder.forward(actions, ids.clone());
        let state_features = self.state_encoder.forward(state, ids);
        let action_tokens = self
            .m_former
            .forward(state_features.clone(), action_features.clone());
        ActionBranchOutput {
            action_features,
            state_features,
            action_tokens,
        }
    }
}
