//! The official tokenizer `config.json` (`model_type: gr00t_tokenizer`), any size. Keys the
//! official code does not read are accepted and ignored.

use serde::{Deserialize, Serialize};

use crate::nn::{MFormerConfig, VitConfig};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnitConfig {
    #[serde(default = "model_type")]
    pub model_type: String,
    pub action_horizon: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub query_num: usize,
    pub hidden_size: usize,
    #[serde(default)]
    pub backbone_cfg: BackboneConfig,
    pub vision_branch_cfg: VisionBranchConfig,
    pub action_encoder_cfg: ActionEncoderConfig,
    pub fusion_cfg: FusionConfig,
    pub vq_cfg: VqConfig,
    pub vision_decoder_cfg: VisionDecoderConfig,
    pub action_decoder_cfg: ActionDecoderConfig,
    #[serde(default)]
    pub reconstruction_loss_weights: LossWeights,
    #[serde(default)]
    pub unified_embodiment_id: Option<i64>,
    #[serde(default = "one")]
    pub default_pv: u8,
    #[serde(default = "one")]
    pub default_pa: u8,
}

fn model_type() -> String {
    "gr00t_tokenizer".into()
}
fn one() -> u8 {
    1
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    #[serde(default)]
    pub vision_model_type: Option<String>,
    #[serde(default)]
    pub dinov2_path: Option<String>,
    #[serde(default)]
    pub dinov2_layer_index: Option<i64>,
    /// Square input size of the backbone (this project's own configs).
    #[serde(default)]
    pub image_size: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionBranchConfig {
    pub hidden_size: usize,
    pub query_num: usize,
    pub m_former_cfg: MFormerConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionEncoderConfig {
    pub action_dim: usize,
    pub state_dim: usize,
    pub action_horizon: usize,
    pub hidden_size: usize,
    pub query_num: usize,
    pub max_num_embodiments: usize,
    pub num_conv_layers: usize,
    pub conv_kernel_size: usize,
    pub conv_stride: usize,
    #[serde(default)]
    pub use_dilation: bool,
    #[serde(default)]
    pub dropout: f64,
    #[serde(default)]
    pub downsample_target_len: Option<usize>,
    pub m_former_cfg: MFormerConfig,
}

impl ActionEncoderConfig {
    /// Time steps after the strided stem: `downsample_target_len`, else `H / stride`.
    pub fn expected_len(&self) -> usize {
        self.downsample_target_len
            .unwrap_or(self.action_horizon / self.conv_stride)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    #[serde(default)]
    pub num_layers: Option<usize>,
    #[serde(default)]
    pub m_former_cfg: Option<MFormerConfig>,
}

impl FusionConfig {
    /// The fusion M-Former: `m_former_cfg` when given, else the official code's built-in
    /// defaults (layers = `num_layers` (4), heads = max(1, H/64), intermediate 4H, dropout 0.1).
    pub fn m_former(&self, hidden: usize, query_num: usize) -> MFormerConfig {
        let mut cfg = self.m_former_cfg.clone().unwrap_or_else(|| MFormerConfig {
            vit: VitConfig {
                hidden_size: hidden,
                num_hidden_layers: self.num_layers.unwrap_or(4),
                num_attention_heads: (hidden / 64).max(1),
                intermediate_size: 4 * hidden,
                hidden_dropout_prob: 0.1,
                attention_probs_dropout_prob: 0.1,
                layer_norm_eps: 1e-12,
            },
            query_num,
            input_hidden_size: hidden,
            max_seq_len: None,
            legacy: None,
        });
        cfg.query_num = query_num;
        cfg.vit.hidden_size = hidden;
        cfg.input_hidden_size = hidden;
        cfg
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VqConfig {
    pub e_dim: usize,
    #[serde(default)]
    pub n_e: Option<usize>,
    #[serde(default)]
    pub stages: Vec<VqStage>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VqStage {
    pub n_e: usize,
    pub e_dim: usize,
    pub beta: f64,
    /// Dead-code restart while training (official `VQStageConfig` defaults; see
    /// [`super::code_restart`]).
    #[serde(default = "yes")]
    pub code_restart: bool,
    #[serde(default = "restart_interval")]
    pub restart_interval: usize,
    #[serde(default = "max_restart_steps")]
    pub max_restart_steps: usize,
}

fn yes() -> bool {
    true
}

fn restart_interval() -> usize {
    100
}

fn max_restart_steps() -> usize {
    50_000
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionDecoderConfig {
    #[serde(flatten)]
    pub vit: VitConfig,
    pub num_patches: usize,
    pub query_num: usize,
    pub input_hidden_size: usize,
    #[serde(default)]
    pub is_io_hidden_states: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionDecoderConfig {
    pub action_dim: usize,
    pub action_horizon: usize,
    pub hidden_size: usize,
    pub query_num: usize,
    pub num_conv_layers: usize,
    pub conv_kernel_size: usize,
    pub max_num_embodiments: usize,
    #[serde(default)]
    pub dropout: f64,
    pub m_former_cfg: MFormerConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    #[serde(default = "w1")]
    pub vision: f64,
    #[serde(default = "w1")]
    pub action: f64,
    /// Required by the official code (a config without it fails there); 0.25 here, the class's
    /// declared default.
    #[serde(default = "w_vq")]
    pub vq_commitment: f64,
}

fn w1() -> f64 {
    1.0
}
fn w_vq() -> f64 {
    0.25
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            vision: 1.0,
            action: 1.0,
            vq_commitment: 0.25,
        }
    }
}

impl UnitConfig {
    /// The tabletop benchmark's tokenizer (`model/configs/unit_tabletop.json`): the official
    /// architecture at hidden 128 over the shipped AlexNet trunk, 12 embodiment slots.
    pub fn tabletop() -> UnitConfig {
        // The file is part of the crate and parsed by a test, so this cannot fail at run time.
        UnitConfig::from_json(include_str!("../../configs/unit_tabletop.json"))
            .unwrap_or_else(|e| panic!("unit_tabletop.json: {e}"))
    }

    /// The official architecture's sizes (`model/configs/unit_official_size.json`: 1024 hidden,
    /// 30 embodiment slots, over DINOv2-L's 256 × 1024 patch features), for benchmarks.
    pub fn official_size() -> UnitConfig {
        // Part of the crate and checked by a test (the official parameter count).
        UnitConfig::from_json(include_str!("../../configs/unit_official_size.json"))
            .unwrap_or_else(|e| panic!("unit_official_size.json: {e}"))
    }

    pub fn from_json(text: &str) -> Result<UnitConfig, serde_json::Error> {
        serde_json::from_str(text)
    }

    pub fn num_embodiments(&self) -> usize {
        self.action_encoder_cfg.max_num_embodiments
    }

    /// Stages of the residual VQ (the top-level `n_e`/`beta` only when `stages` is empty).
    pub fn vq_stages(&self) -> Vec<VqStage> {
        if self.vq_cfg.stages.is_empty() {
            vec![VqStage {
                n_e: self.vq_cfg.n_e.unwrap_or(128),
                e_dim: self.vq_cfg.e_dim,
                beta: 0.25,
                code_restart: yes(),
                restart_interval: restart_interval(),
                max_restart_steps: max_restart_steps(),
            }]
        } else {
            self.vq_cfg.stages.clone()
        }
    }

    /// Checks the sizes that must agree across sub-configs.
    pub fn validate(&self) -> Result<(), String> {
        let h = self.hidden_size;
        let a = &self.action_encoder_cfg;
        let checks = [
            (a.hidden_size == h, "action_encoder_cfg.hidden_size"),
            (
                a.m_former_cfg.vit.hidden_size == h,
                "action_encoder_cfg.m_former_cfg.hidden_size",
            ),
            (
                self.vision_branch_cfg.m_former_cfg.vit.hidden_size == h,
                "vision_branch_cfg.m_former_cfg.hidden_size",
            ),
            (
                self.action_decoder_cfg.m_former_cfg.vit.hidden_size == h,
                "action_decoder_cfg.m_former_cfg.hidden_size",
            ),
            (
                self.vision_decoder_cfg.vit.hidden_size == h,
                "vision_decoder_cfg.hidden_size",
            ),
            (
                a.action_horizon == self.action_horizon,
                "action_encoder_cfg.action_horizon",
            ),
            (
                a.conv_stride > 0 && a.conv_kernel_size > 0,
                "action_encoder_cfg.conv_stride/conv_kernel_size",
            ),
            (
                self.vq_stages()
                    .iter()
                    .all(|s| s.e_dim == self.vq_cfg.e_dim),
                "vq_cfg.stages[].e_dim",
            ),
            (
                a.m_former_cfg.vit.num_attention_heads > 0
                    && h.is_multiple_of(a.m_former_cfg.vit.num_attention_heads),
                "action_encoder_cfg.m_former_cfg.num_attention_heads",
            ),
        ];
        for (ok, what) in checks {
            if !ok {
                return Err(format!(
                    "config.json: `{what}` is inconsistent with hidden_size {h} / the other sub-configs"
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_and_official_configs_parse() {
        let t = UnitConfig::tabletop();
        assert_eq!(
            (t.hidden_size, t.num_embodiments(), t.vq_stages().len()),
            (128, 12, 2)
        );
        t.validate().unwrap();
        // The fusion default derivation of the official code when m_former_cfg is absent.
        let f = FusionConfig {
            num_layers: Some(4),
            m_former_cfg: None,
        }
        .m_former(1024, 8);
        assert_eq!(
            (
                f.vit.num_attention_heads,
                f.vit.intermediate_size,
                f.vit.num_hidden_layers
            ),
            (16, 4096, 4)
        );
    }
}
