//! The UniT tokenizer: action branch, vision branch, fusion, `vq_down_resampler`, residual VQ,
//! `bridge_projector` + `pos_embed`, and the two decoders, with the official parameter names.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor};

use super::UnitError;
use super::action_branch::{ActionBranch, ActionBranchOutput};
use super::action_decoder::{ActionDecoder, masked_smooth_l1};
use super::config::UnitConfig;
use super::fusion::{Fusion, Presence};
use super::rvq::{Quantized, Rvq};
use super::vision_branch::VisionBranch;
use super::vision_decoder::{VisionDecoder, cosine_loss};

#[derive(Module, Debug)]
pub struct UnitTokenizer {
    pub vision_branch: VisionBranch,
    pub action_branch: ActionBranch,
    pub fusion: Fusion,
    pub vq_down_resampler: Linear,
    pub vq: Rvq,
    pub bridge_projector: Linear,
    pub pos_embed: Param<Tensor<2>>,
    pub vision_decoder: VisionDecoder,
    pub action_decoder: ActionDecoder,
    #[module(skip)]
    pub config: UnitConfig,
}

/// One batch for the tokenizer. Actions and state are normalised and padded to the unified
/// widths; visual features come from the backbone (only needed where `pv = 1`).
#[derive(Debug, Clone)]
pub struct TokenizerInput {
    /// `[B, T, A]`
    pub actions: Tensor<3>,
    /// `[B, 1, S]`
    pub state: Tensor<3>,
    /// `[B]`
    pub embodiment_id: Tensor<1, Int>,
    pub presence: Presence,
    /// `[B, N, C]` patch features of o_t and o_{t+k}.
    pub obs_features: Option<Tensor<3>>,
    pub goal_features: Option<Tensor<3>>,
}

#[derive(Debug, Clone)]
pub struct TokenizerOutput {
    pub action: ActionBranchOutput,
    pub visual_tokens: Option<Tensor<3>>,
    /// `[B, Q, H]`: the fused, presence-routed tokens.
    pub unit_tokens: Tensor<3>,
    /// `[B, Q, D]`: what the world model consumes (action-only route).
    pub before_quant: Tensor<3>,
    pub quantized: Quantized,
}

/// Reconstruction losses (means over the batch) and their weighted total.
#[derive(Debug, Clone)]
pub struct TokenizerLosses {
    pub vision: Tensor<1>,
    pub action: Tensor<1>,
    pub vq: Tensor<1>,
    pub total: Tensor<1>,
    /// `[B, N, C]` and `[B, T, A]` predictions.
    pub vision_pred: Tensor<3>,
    pub action_pred: Tensor<3>,
    /// `[B, Q, stages]` codes the rows chose (for codebook-usage reports).
    pub indices: Tensor<3, Int>,
    /// Each VQ stage's input rows (for the dead-code restart).
    pub stage_inputs: Vec<Tensor<2>>,
}

impl UnitTokenizer {
    /// A randomly initialised tokenizer; `feature_dim` and `num_patches` describe the visual
    /// backbone's patch features.
    pub fn init(
        config: &UnitConfig,
        feature_dim: usize,
        num_patches: usize,
        device: &Device,
    ) -> Result<UnitTokenizer, UnitError> {
        config.validate().map_err(UnitError::Config)?;
        let a = &config.action_encoder_cfg;
        let conv_len = a.action_horizon.div_ceil(a.conv_stride);
        if conv_len != a.expected_len() {
            return Err(UnitError::Config(format!(
                "the strided conv gives {conv_len} steps but downsample_target_len is {} (pooling to another length is not supported)",
                a.expected_len()
            )));
        }
        let h = config.hidden_size;
        let d = config.vq_cfg.e_dim;
        let mut vision_cfg = config.vision_branch_cfg.clone();
        vision_cfg.m_former_cfg.input_hidden_size = feature_dim;
        let mut vdec = config.vision_decoder_cfg.clone();
        vdec.num_patches = vdec.num_patches.max(num_patches);
        Ok(UnitTokenizer {
            vision_branch: vision_cfg.init(num_patches, device),
            action_branch: a.init(device),
            fusion: super::fusion::init(
                &config.fusion_cfg.m_former(h, config.query_num),
                h,
                device,
            ),
            vq_down_resampler: LinearConfig::new(h, d).init(device),
            vq: super::rvq::init(&config.vq_stages(), device),
            bridge_projector: LinearConfig::new(d, h).init(device),
            pos_embed: Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init([config.query_num, h], device),
            vision_decoder: vdec.init(feature_dim, device),
            action_decoder: config.action_decoder_cfg.init(device),
            config: config.clone(),
        })
    }

    pub(crate) fn ids(&self, ids: Tensor<1, Int>) -> Tensor<1, Int> {
        match self.config.unified_embodiment_id {
            Some(u) => ids.zeros_like() + u,
            None => ids,
        }
    }

    pub(crate) fn check(&self, input: &TokenizerInput) -> Result<(), UnitError> {
        let c = &self.config;
        let [b, t, a] = input.actions.dims();
        let bad = |field: &str, want: String, got: String| {
            Err(UnitError::Input(format!(
                "`{field}`: expected {want}, got {got}"
            )))
        };
        if t != c.action_horizon || a != c.action_dim {
            return bad(
                "actions",
                format!("[B, {}, {}]", c.action_horizon, c.action_dim),
                format!("{:?}", [b, t, a]),
            );
        }
        if input.state.dims() != [b, 1, c.state_dim] {
            return bad(
                "state",
                format!("[{b}, 1, {}]", c.state_dim),
                format!("{:?}", input.state.dims()),
            );
        }
        if input.embodiment_id.dims() != [b] {
            return bad(
                "embodiment_id",
                format!("[{b}]"),
                format!("{:?}", input.embodiment_id.dims()),
            );
        }
        let ids = input
            .embodiment_id
            .clone()
            .into_data()
            .try_into_vec_as::<i64>()
            .unwrap_or_default();
        let e = c.num_embodiments() as i64;
        if let Some(id) = ids.iter().find(|&&i| i < 0 || i >= e) {
            return bad("embodiment_id", format!("ids in 0..{e}"), id.to_string());
        }
        let p = &input.presence;
        if p.pv.len() != b
            || p.pa.len() != b
            || p.pv.iter().chain(&p.pa).any(|&x| x != 0.0 && x != 1.0)
        {
            return bad(
                "pv/pa",
                format!("{b} flags of 0 or 1 each"),
                format!("{:?} / {:?}", p.pv, p.pa),
            );
        }
        if p.needs_visual() {
            let (Some(o), Some(g)) = (&input.obs_features, &input.goal_features) else {
                return bad(
                    "obs/goal features",
                    "visual features where pv = 1".into(),
                    "none".into(),
                );
            };
            let want = self
                .vision_branch
                .m_former
                .embeddings
                .projection
                .weight
                .dims()[0];
            if o.dims()[0] != b || o.dims() != g.dims() || o.dims()[2] != want {
                return bad(
                    "obs/goal features",
                    format!("[{b}, N, {want}] each"),
                    format!("{:?} / {:?}", o.dims(), g.dims()),
                );
            }
        }
        Ok(())
    }

    /// Tokens for any presence combination.
    pub fn tokenize(&self, input: &TokenizerInput) -> Result<TokenizerOutput, UnitError> {
        self.check(input)?;
        let ids = self.ids(input.embodiment_id.clone());
        let action = self
            .action_branch
            .forward(input.actions.clone(), input.state.clone(), ids);
        let visual_tokens = match (&input.obs_features, &input.goal_features) {
            (Some(o), Some(g)) if input.presence.needs_visual() => {
                Some(self.vision_branch.forward(o.clone(), g.clone()))
            }
            _ => None,
        };
        let unit_tokens = self.fusion.forward(
            visual_tokens.clone(),
            Some(action.action_tokens.clone()),
            &input.presence,
        );
        let before_quant = self.vq_down_resampler.forward(unit_tokens.clone());
        let quantized = self.vq.forward(before_quant.clone());
        Ok(TokenizerOutput {
            action,
            visual_tokens,
            unit_tokens,
            before_quant,
            quantized,
        })
    }

    /// `(Q, D)` of the features [`Self::encode_actions`] returns per chunk.
    pub fn feature_shape(&self) -> (usize, usize) {
        (self.config.query_num, self.config.vq_cfg.e_dim)
    }

    /// The action-only route's pre-quantisation features `[B, Q, D]`: what WM-UniT conditions on.
    pub fn encode_actions(
        &self,
        actions: Tensor<3>,
        state: Tensor<3>,
        embodiment_id: Tensor<1, Int>,
    ) -> Result<Tensor<3>, UnitError> {
        let b = actions.dims()[0];
        let input = TokenizerInput {
            actions,
            state,
            embodiment_id,
            presence: Presence::action_only(b),
            obs_features: None,
            goal_features: None,
        };
        Ok(self.tokenize(&input)?.before_quant)
    }

    /// `quantized [B, Q, D]` → `bridge_projector(quantized)`, the decoders' input (no pos).
    pub fn project(&self, quantized: Tensor<3>) -> Tensor<3> {
        self.bridge_projector.forward(quantized)
    }

    pub(crate) fn decode_from(
        &self,
        up: Tensor<3>,
        state_features: Tensor<3>,
        ids: Tensor<1, Int>,
    ) -> Tensor<3> {
        let goal = up + self.pos_embed.val().unsqueeze_dim(0);
        self.action_decoder.forward(goal, state_features, ids)
    }

    /// Actions `[B, T, A]` from code indices `[B, Q, stages]` and the state `[B, 1, S]`.
    pub fn decode_actions(
        &self,
        codes: Tensor<3, Int>,
        state: Tensor<3>,
        embodiment_id: Tensor<1, Int>,
    ) -> Result<Tensor<3>, UnitError> {
        let [b, q, s] = codes.dims();
        let sizes = self.vq.codebook_sizes();
        if q != self.config.query_num || s != sizes.len() {
            return Err(UnitError::Input(format!(
                "`codes`: expected [B, {}, {}], got {:?}",
                self.config.query_num,
                sizes.len(),
                [b, q, s]
            )));
        }
        let flat = codes
            .clone()
            .into_data()
            .try_into_vec_as::<i64>()
            .unwrap_or_default();
        for (i, &c) in flat.iter().enumerate() {
            let n = sizes[i % s] as i64;
            if c < 0 || c >= n {
                return Err(UnitError::Input(format!(
                    "`codes`: stage {} code {c} is outside 0..{n}",
                    i % s
                )));
            }
        }
        let ids = self.ids(embodiment_id);
        let state_features = self.action_branch.state_encoder.forward(state, ids.clone());
        Ok(self.decode_from(self.project(self.vq.lookup(codes)), state_features, ids))
    }

    /// Both reconstructions and the losses for one batch (eval semantics: the presence flags as
    /// given). `action_mask [B, T, A]` is 1 on real action dimensions.
    pub fn losses(
        &self,
        input: &TokenizerInput,
        action_mask: Tensor<3>,
    ) -> Result<TokenizerLosses, UnitError> {
        let (Some(obs), Some(goal)) = (&input.obs_features, &input.goal_features) else {
            return Err(UnitError::Input(
                "`obs/goal features`: the vision reconstruction needs both".into(),
            ));
        };
        let out = self.tokenize(input)?;
        let ids = self.ids(input.embodiment_id.clone());
        let up = self.project(out.quantized.quantized.clone());
        let vision_pred = self.vision_decoder.forward(obs.clone(), up.clone());
        let action_pred = self.decode_from(up, out.action.state_features.clone(), ids);
        let vision = cosine_loss(vision_pred.clone(), goal.clone()).mean();
        let action =
            masked_smooth_l1(action_pred.clone(), input.actions.clone(), action_mask).mean();
        let w = &self.config.reconstruction_loss_weights;
        let vq = out.quantized.loss;
        let (indices, stage_inputs) = (out.quantized.indices, out.quantized.stage_inputs);
        let total =
            vision.clone() * w.vision + action.clone() * w.action + vq.clone() * w.vq_commitment;
        Ok(TokenizerLosses {
            vision,
            action,
            vq,
            total,
            vision_pred,
            action_pred,
            indices,
            stage_inputs,
        })
    }
}
