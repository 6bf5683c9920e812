//! The condition readout: a training-only linear head on each generated frame's condition
//! embedding `MLP(c_t)` (the vector added to the frame's time embedding), trained beside the
//! flow loss to predict something the condition determines.
//!
//! The flow loss reaches the condition MLP only through every block's modulation, a weak and
//! noisy signal for a wide input such as UniT's features, and the `unit` model learns to follow
//! its actions at a quarter of `raw`'s loss gap although a linear probe reads the chunk's end
//! pose from those features at R² ≈ 0.9 (docs/RESULTS.md). The readout gives the MLP a direct
//! signal to keep the frame's motion explicit in the embedding the DiT reads. With a
//! condition bottleneck ([`super::dit::DitConfig::cond_bottleneck`]) the head reads the
//! bottleneck instead, which then becomes the only way the condition reaches the DiT. Rollouts
//! never use the head.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use wmunit_data::UNIFIED_DIM;

use super::condition::ChunkBatch;
use super::dit::{Dit, DitCondition};
use super::error::WmError;

/// What the readout predicts for generated latent frame `j` (covering frames
/// `(j−1)g … jg−1` of the chunk).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReadoutTarget {
    /// The frame's own `g` actions (normalised, unified layout): what UniT's action decoder
    /// reconstructs from the same features, per frame as `raw` receives them.
    #[default]
    Actions,
    /// The latent frame's change from the clean context latent, `X_j − X_0`.
    LatentChange,
}

impl ReadoutTarget {
    pub fn parse(name: &str) -> Result<ReadoutTarget, WmError> {
        match name {
            "actions" => Ok(ReadoutTarget::Actions),
            "latent-change" => Ok(ReadoutTarget::LatentChange),
            _ => Err(WmError::invalid(
                "readout target",
                format!("actions or latent-change, got `{name}`"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ReadoutTarget::Actions => "actions",
            ReadoutTarget::LatentChange => "latent-change",
        }
    }

    /// The head's width for latents of `(channels, height, width)` and `g` frames per latent
    /// frame.
    pub fn width(self, latent: (usize, usize, usize), g: usize) -> usize {
        match self {
            ReadoutTarget::Actions => g * UNIFIED_DIM,
            ReadoutTarget::LatentChange => latent.0 * latent.1 * latent.2,
        }
    }

    /// The targets `[B, L, width]` of a batch's `L` generated latent frames, with the weight
    /// of each element: for actions 1 on the embodiment's own dimensions and 0 on the padding
    /// (so the loss means the same for a 5- and an 8-dimensional action, and is not 96% a
    /// lesson in predicting zeros), when the chunks carry their mask; otherwise 1 everywhere.
    pub fn targets(
        self,
        latents: &Tensor<5>,
        chunks: &ChunkBatch,
        device: &Device,
    ) -> (Tensor<3>, Tensor<3>) {
        match self {
            ReadoutTarget::Actions => {
                let (b, h, g) = (chunks.len(), chunks.horizon, chunks.frames_per_latent);
                let shape = [b, h / g, g * UNIFIED_DIM];
                let values = chunks.actions.clone();
                let weights = match chunks.action_mask() {
                    Some(m) => m.iter().map(|&k| if k { 1.0 } else { 0.0 }).collect(),
                    None => vec![1.0; values.len()],
                };
                (
                    Tensor::from_data(TensorData::new(values, shape), device),
                    Tensor::from_data(TensorData::new(weights, shape), device),
                )
            }
            ReadoutTarget::LatentChange => {
                let [b, t, c, h, w] = latents.dims();
                let x0 = latents.clone().narrow(1, 0, 1);
                let change =
                    (latents.clone().narrow(1, 1, t - 1) - x0).reshape([b, t - 1, c * h * w]);
                let weights = change.ones_like();
                (change, weights)
            }
        }
    }
}

/// The readout's squared error per sample against `targets [B, L, R]` for the `L` generated
/// frames (the context frame, which has no condition, is left out), averaged over the elements
/// of weight 1 in `weights [B, L, R]` (0 leaves an element out), then over the samples whose
/// condition was kept (`keep`: a dropped condition says nothing to predict from). `None` for a
/// DiT without a readout or a condition without per-frame vectors.
pub fn readout_loss(
    dit: &Dit,
    cond: &DitCondition,
    targets: Tensor<3>,
    weights: Tensor<3>,
    keep: &[bool],
) -> Result<Option<Tensor<1>>, WmError> {
    let Some(predicted) = dit.readout(cond) else {
        return Ok(None);
    };
    let [b, l, r] = targets.dims();
    let [pb, pt, pr] = predicted.dims();
    if (pb, pt, pr) != (b, l + 1, r) || keep.len() != b || weights.dims() != [b, l, r] {
        return Err(WmError::Internal(format!(
            "readout predicts [{pb}, {pt}, {pr}] for targets [{b}, 1 + {l}, {r}], weights {:?} and {} keep flags",
            weights.dims(),
            keep.len()
        )));
    }
    let kept = keep.iter().filter(|&&k| k).count();
    let device = targets.device();
    let err = (predicted.narrow(1, 1, l) - targets).square() * weights.clone();
    let counted = weights
        .reshape([b as i32, -1])
        .sum_dim(1)
        .reshape([b])
        .clamp_min(1.0);
    let per_sample = err.reshape([b as i32, -1]).sum_dim(1).reshape([b]) / counted;
    let share: Vec<f32> = keep
        .iter()
        .map(|&k| if k { 1.0 / kept.max(1) as f32 } else { 0.0 })
        .collect();
    let share = Tensor::<1>::from_data(TensorData::new(share, [b]), &device);
    Ok(Some((per_sample * share).sum()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wm::CondMode;
    use burn::tensor::Distribution;

    /// The loss is the mean squared error of the head's prediction over the kept samples'
    /// generated frames, and its gradient reaches the condition MLP (the point of it); a DiT
    /// without a readout has none.
    #[test]
    fn readout_loss_scores_the_kept_frames_and_trains_the_condition_mlp() {
        let device = Device::flex().autodiff();
        let mut config = crate::wm::tiny::tiny_config(CondMode::Raw).dit;
        let cond = DitCondition {
            context: None,
            per_frame: Some(Tensor::random(
                [3, 3, config.frame_cond_dim],
                Distribution::Normal(0.0, 1.0),
                &device,
            )),
        };
        let targets = Tensor::<3>::random([3, 2, 8], Distribution::Normal(0.0, 1.0), &device);
        // Elements 5..8 of every frame are padding: weight 0.
        let w: Vec<f32> = (0..3 * 2 * 8)
            .map(|i| if i % 8 < 5 { 1.0 } else { 0.0 })
            .collect();
        let weights = Tensor::<3>::from_data(TensorData::new(w, [3, 2, 8]), &device);
        let keep = [true, false, true];
        let none = readout_loss(
            &config.init(&device),
            &cond,
            targets.clone(),
            weights.clone(),
            &keep,
        )
        .unwrap();
        assert!(none.is_none());
        config.readout_dim = 8;
        let dit = config.init(&device);
        let loss = readout_loss(&dit, &cond, targets.clone(), weights.clone(), &keep)
            .unwrap()
            .unwrap();
        let predicted: Vec<f32> = dit
            .readout(&cond)
            .unwrap()
            .into_data()
            .try_into_vec()
            .unwrap();
        let y: Vec<f32> = targets.clone().into_data().try_into_vec().unwrap();
        let mut want = 0.0f64;
        for s in [0, 2] {
            for k in 0..2 {
                for i in 0..5 {
                    let e = predicted[(s * 3 + k + 1) * 8 + i] - y[(s * 2 + k) * 8 + i];
                    want += f64::from(e).powi(2) / 10.0 / 2.0;
                }
            }
        }
        let got = f64::from(loss.clone().into_scalar::<f32>());
        assert!((got - want).abs() < 1e-4, "{got} against {want}");
        let grads = loss.backward();
        let mlp = dit.frame_embed.as_ref().unwrap();
        let g = mlp.fc1.weight.grad(&grads).unwrap();
        assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
        // A head that does not fit the targets is an error, not a silent broadcast.
        config.readout_dim = 10;
        let err = readout_loss(&config.init(&device), &cond, targets, weights, &keep).unwrap_err();
        assert!(err.to_string().contains("readout predicts"), "{err}");
    }

    /// Generated latent frame j's action target is the chunk's actions (j−1)g … jg−1, weighted
    /// by the chunk's action mask when it has one; its latent-change target is X_j − X_0.
    #[test]
    fn targets_are_each_frames_own_actions_or_latent_change() {
        let device = Device::flex();
        let (h, g) = (8, 4);
        let mut chunks = ChunkBatch::new(h, g);
        let actions: Vec<f32> = (0..h * UNIFIED_DIM).map(|i| i as f32).collect();
        chunks.push(&actions, &[0.0; UNIFIED_DIM], 0);
        let latents = Tensor::<5>::random([1, 3, 2, 2, 2], Distribution::Normal(0.0, 1.0), &device);
        let (a, w) = ReadoutTarget::Actions.targets(&latents, &chunks, &device);
        assert_eq!(a.dims(), [1, 2, ReadoutTarget::Actions.width((2, 2, 2), g)]);
        let a: Vec<f32> = a.into_data().try_into_vec().unwrap();
        assert_eq!(
            a[g * UNIFIED_DIM],
            (g * UNIFIED_DIM) as f32,
            "frame 2 starts at action g"
        );
        let w: Vec<f32> = w.into_data().try_into_vec().unwrap();
        assert!(w.iter().all(|&x| x == 1.0), "no mask: every element counts");
        // With the mask of a 5-dimensional embodiment, only its dimensions count.
        let mut masked = ChunkBatch::new(h, g);
        let mask: Vec<bool> = (0..h * UNIFIED_DIM).map(|i| i % UNIFIED_DIM < 5).collect();
        masked.push_masked(&actions, &mask, &[0.0; UNIFIED_DIM], 0);
        let (_, w) = ReadoutTarget::Actions.targets(&latents, &masked, &device);
        let w: Vec<f32> = w.into_data().try_into_vec().unwrap();
        assert_eq!(w.iter().sum::<f32>(), (h * 5) as f32);
        assert_eq!((w[UNIFIED_DIM + 4], w[UNIFIED_DIM + 5]), (1.0, 0.0));
        let (c, w) = ReadoutTarget::LatentChange.targets(&latents, &chunks, &device);
        assert_eq!(c.dims(), [1, 2, 8]);
        assert_eq!(w.sum().into_scalar::<f32>(), 16.0);
        let c: Vec<f32> = c.into_data().try_into_vec().unwrap();
        let x: Vec<f32> = latents.into_data().try_into_vec().unwrap();
        assert!((c[8 + 3] - (x[16 + 3] - x[3])).abs() < 1e-6);
        assert_eq!(
            ReadoutTarget::parse("latent-change").unwrap(),
            ReadoutTarget::LatentChange
        );
        assert!(ReadoutTarget::parse("pixels").is_err());
    }

    /// A bottleneck set to a reduced-rank fit makes the readout predict the fit's values, and
    /// a fit of the wrong shape, or a DiT without a bottleneck, is an error naming it.
    #[test]
    fn a_fitted_bottleneck_makes_the_readout_predict_the_fit() {
        use crate::wm::ridge::Ridge;
        use wmunit_data::rng::Rng;

        let device = Device::flex();
        let mut config = crate::wm::tiny::tiny_config(CondMode::Raw).dit;
        config.readout_dim = 6;
        config.cond_bottleneck = 2;
        let d = config.frame_cond_dim;
        let mut rng = Rng::new(3);
        let rows: Vec<Vec<f32>> = (0..200)
            .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
            .collect();
        let targets: Vec<Vec<f32>> = rows
            .iter()
            .map(|x| {
                let (s, t) = (x[0] + x[1], x[2] - 1.0);
                vec![s, t, s - t, 2.0 * s, 0.0, -t]
            })
            .collect();
        let fit = Ridge::fit(&rows, &targets, None, 1e-6).unwrap();
        let dit = config
            .init(&device)
            .with_bottleneck_fit(&fit.reduced(&rows, None, 2).unwrap())
            .unwrap();
        let flat: Vec<f32> = rows[..5].concat();
        let cond = DitCondition {
            context: None,
            per_frame: Some(Tensor::from_data(TensorData::new(flat, [1, 5, d]), &device)),
        };
        let predicted: Vec<f32> = dit
            .readout(&cond)
            .unwrap()
            .into_data()
            .try_into_vec()
            .unwrap();
        for (i, (row, target)) in rows.iter().zip(&targets).take(5).enumerate() {
            for c in 0..6 {
                let got = f64::from(predicted[i * 6 + c]);
                assert!(
                    (got - f64::from(target[c])).abs() < 1e-3,
                    "row {i}, output {c}: {got}"
                );
                assert!((got - fit.predict(row)[c]).abs() < 1e-3);
            }
        }
        let rank_one = fit.reduced(&rows, None, 1).unwrap();
        let err = config
            .init(&device)
            .with_bottleneck_fit(&rank_one)
            .unwrap_err();
        assert!(err.to_string().contains("bottleneck fit"), "{err}");
        config.cond_bottleneck = 0;
        let err = config
            .init(&device)
            .with_bottleneck_fit(&fit.reduced(&rows, None, 2).unwrap())
            .unwrap_err();
        assert!(err.to_string().contains("condition bottleneck"), "{err}");
    }
}
