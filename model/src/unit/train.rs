//! Cross-reconstruction training objective with the official multi-scenario rows: encoders run
//! once on the batch, then every row is repeated as "both" (pv = pa = 1), "vision only" and
//! "action only", and every row must reconstruct both the goal frame's features and the actions.

use burn::tensor::{Int, Tensor};

use super::UnitError;
use super::action_decoder::masked_smooth_l1;
use super::fusion::Presence;
use super::tokenizer::{TokenizerInput, TokenizerLosses, UnitTokenizer};
use super::vision_decoder::cosine_loss;

/// Per-scenario diagnostics (means over that scenario's rows).
#[derive(Debug, Clone)]
pub struct ScenarioLosses {
    pub all: TokenizerLosses,
    /// (vision, action) reconstruction losses of the both / vision-only / action-only rows.
    pub both: (f32, f32),
    pub vision_only: (f32, f32),
    pub action_only: (f32, f32),
}

fn tile<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::cat(vec![x.clone(), x.clone(), x], 0)
}

fn tile_int(x: Tensor<1, Int>) -> Tensor<1, Int> {
    Tensor::cat(vec![x.clone(), x.clone(), x], 0)
}

fn part(x: &Tensor<1>, i: usize, b: usize) -> f32 {
    x.clone().narrow(0, i * b, b).mean().into_scalar::<f32>()
}

/// The training loss of one batch (`input.presence` is ignored: the rows define it).
pub fn multi_scenario_losses(
    model: &UnitTokenizer,
    input: &TokenizerInput,
    action_mask: Tensor<3>,
) -> Result<ScenarioLosses, UnitError> {
    let b = input.actions.dims()[0];
    let checked = TokenizerInput {
        presence: Presence {
            pv: vec![1.0; b],
            pa: vec![1.0; b],
        },
        ..input.clone()
    };
    model.check(&checked)?;
    let (Some(obs), Some(goal)) = (input.obs_features.clone(), input.goal_features.clone()) else {
        return Err(UnitError::Input(
            "`obs/goal features`: training needs both".into(),
        ));
    };
    let ids = model.ids(input.embodiment_id.clone());
    let action =
        model
            .action_branch
            .forward(input.actions.clone(), input.state.clone(), ids.clone());
    let visual = model.vision_branch.forward(obs.clone(), goal.clone());
    let presence = Presence {
        pv: [vec![1.0; b], vec![1.0; b], vec![0.0; b]].concat(),
        pa: [vec![1.0; b], vec![0.0; b], vec![1.0; b]].concat(),
    };
    let unit = model.fusion.forward(
        Some(tile(visual)),
        Some(tile(action.action_tokens)),
        &presence,
    );
    let quantized = model.vq.forward(model.vq_down_resampler.forward(unit));
    let up = model.project(quantized.quantized);
    let ids3 = tile_int(ids);
    let vision_pred = model.vision_decoder.forward(tile(obs), up.clone());
    let action_pred = model.decode_from(up, tile(action.state_features), ids3);
    let vision_rows = cosine_loss(vision_pred.clone(), tile(goal));
    let action_rows = masked_smooth_l1(
        action_pred.clone(),
        tile(input.actions.clone()),
        tile(action_mask),
    );
    let w = &model.config.reconstruction_loss_weights;
    let (vision, action_loss, vq) = (
        vision_rows.clone().mean(),
        action_rows.clone().mean(),
        quantized.loss,
    );
    let total =
        vision.clone() * w.vision + action_loss.clone() * w.action + vq.clone() * w.vq_commitment;
    let scenario = |i| (part(&vision_rows, i, b), part(&action_rows, i, b));
    Ok(ScenarioLosses {
        both: scenario(0),
        vision_only: scenario(1),
        action_only: scenario(2),
        all: TokenizerLosses {
            vision,
            action: action_loss,
            vq,
            total,
            vision_pred,
            action_pred,
            indices: quantized.indices,
            stage_inputs: quantized.stage_inputs,
        },
    })
}
