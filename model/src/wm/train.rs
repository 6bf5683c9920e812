//! The world model's training objective and weight averaging.
//!
//! Flow matching on a chunk: the conditioning frame's latent stays clean (τ = 1) and is left out
//! of the loss; the latent frames after it are noised to `X^τ = τ·X + (1 − τ)·ε` and the DiT
//! regresses the velocity `X − ε`.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};

use super::dit::{Dit, DitCondition};
use super::flow::{interpolate, target_velocity};
use super::rollout::frame_times_from;

/// `‖v(X^τ, τ) − (X − ε)‖²` averaged over the generated frames. `latents [B, 1 + L, C, h, w]`
/// are clean, `noise [B, L, C, h, w]`, one `tau` per sample.
pub fn flow_matching_loss(
    dit: &Dit,
    latents: Tensor<5>,
    cond: &DitCondition,
    tau: &[f64],
    noise: Tensor<5>,
) -> Tensor<1> {
    // Every sample has as many elements, so the mean of the per-sample means is the mean.
    flow_matching_losses(dit, latents, cond, tau, noise).mean()
}

/// [`flow_matching_loss`] per sample: `[B]`.
pub fn flow_matching_losses(
    dit: &Dit,
    latents: Tensor<5>,
    cond: &DitCondition,
    tau: &[f64],
    noise: Tensor<5>,
) -> Tensor<1> {
    flow_matching_losses_with(
        dit,
        latents,
        cond,
        tau,
        noise,
        None,
        &PositionWeights::default(),
    )
}

/// The conditioning latent noised to its own time per sample (context noise augmentation):
/// `X₀^τ₀ = τ₀·X₀ + (1 − τ₀)·ε₀` with `noise [B, 1, C, h, w]`.
pub struct ContextNoise {
    pub tau: Vec<f64>,
    pub noise: Tensor<5>,
}

/// Per-position weights of the flow-matching error: `w = 1 + λ·m + o`, where `m` is
/// `|X_k − X_0|` averaged over channels and divided by its mean over the sample's positions (so
/// `m` averages 1 whatever the latent scale; [`moving_weights`]) and `o` is a weight given from
/// outside, e.g. λ_o on the latent positions that the benchmark's object masks cover. Where a few
/// percent of the positions move, copying the context is the cheapest way to lower the plain
/// loss; the weights make the moving positions (and the objects) count more.
#[derive(Debug, Clone, Default)]
pub struct PositionWeights {
    /// λ; 0 = no moving term.
    pub moving: f64,
    /// `o`, `[B, L, 1, h, w]` (the generated frames' positions), added to the weight.
    pub objects: Option<Tensor<5>>,
}

impl PositionWeights {
    /// The moving term alone.
    pub fn moving(lambda: f64) -> PositionWeights {
        PositionWeights {
            moving: lambda,
            objects: None,
        }
    }
}

/// [`flow_matching_losses`] with an optionally noised conditioning latent and per-position
/// weights ([`PositionWeights`]). The weighted error is divided by the weights' mean, so no
/// weights is the plain loss and the loss stays comparable across weights.
pub fn flow_matching_losses_with(
    dit: &Dit,
    latents: Tensor<5>,
    cond: &DitCondition,
    tau: &[f64],
    noise: Tensor<5>,
    context: Option<&ContextNoise>,
    weights: &PositionWeights,
) -> Tensor<1> {
    let [b, t, ..] = latents.dims();
    let hz = t - 1;
    let device = latents.device();
    let x0 = latents.clone().narrow(1, 0, 1);
    let moving = (weights.moving > 0.0).then(|| moving_weights(&latents, weights.moving));
    let weight = match (moving, weights.objects.clone()) {
        (None, None) => None,
        (Some(m), None) => Some(m),
        (None, Some(o)) => Some(o.detach() + 1.0),
        (Some(m), Some(o)) => Some(m + o.detach()),
    };
    let (x0, context_tau) = match context {
        Some(c) => {
            let t0: Vec<f32> = c.tau.iter().map(|&x| x as f32).collect();
            let t0 = Tensor::<1>::from_data(TensorData::new(t0, [b]), &device);
            (interpolate(x0, c.noise.clone(), t0), c.tau.clone())
        }
        None => (x0, vec![1.0; b]),
    };
    let future = latents.narrow(1, 1, hz);
    let taus: Vec<f32> = tau.iter().map(|&x| x as f32).collect();
    let tau_rows = Tensor::<1>::from_data(TensorData::new(taus, [b]), &device);
    let noisy = interpolate(future.clone(), noise.clone(), tau_rows);
    let v = dit
        .forward(
            Tensor::cat(vec![x0, noisy], 1),
            frame_times_from(&context_tau, tau, hz, &device),
            cond,
        )
        .narrow(1, 1, hz);
    let err = (v - target_velocity(future, noise)).square();
    match weight {
        None => err.reshape([b as i32, -1]).mean_dim(1).reshape([b]),
        Some(w) => {
            let [_, l, c, h, wd] = err.dims();
            let w = w.expand([b, l, c, h, wd]).reshape([b as i32, -1]);
            let num = (err.reshape([b as i32, -1]) * w.clone()).mean_dim(1);
            (num / w.mean_dim(1)).reshape([b])
        }
    }
}

/// `1 + λ·m` per generated latent position, `[B, L, 1, h, w]`: `m = |X_k − X_0|` (channel mean)
/// over its per-sample mean. No gradient flows through it (the latents are data).
pub fn moving_weights(latents: &Tensor<5>, lambda: f64) -> Tensor<5> {
    let [b, t, ..] = latents.dims();
    let x0 = latents.clone().narrow(1, 0, 1);
    let future = latents.clone().narrow(1, 1, t - 1);
    let d = (future - x0).abs().mean_dim(2); // [B, L, 1, h, w]
    let dims = d.dims();
    let mean = d.clone().reshape([b as i32, -1]).mean_dim(1); // [B, 1]
    let m = d / (mean.reshape([b, 1, 1, 1, 1]).expand(dims) + 1e-6);
    (m * lambda + 1.0).detach()
}

/// Exponential moving average of a module's float parameters: `ema ← d·ema + (1 − d)·model`.
pub fn ema_update<M: Module>(ema: M, model: &M, decay: f64) -> M {
    struct Collect(Vec<Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.val().reshape([-1]));
        }
    }
    struct Blend {
        source: std::vec::IntoIter<Tensor<1>>,
        decay: f64,
    }
    impl ModuleMapper for Blend {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (decay, source) = (self.decay, self.source.next());
            param.map(|t| match source {
                Some(s) => {
                    let shape = t.shape();
                    t * decay + s.reshape(shape) * (1.0 - decay)
                }
                None => t,
            })
        }
    }
    let mut collect = Collect(Vec::new());
    model.visit(&mut collect);
    ema.map(&mut Blend {
        source: collect.0.into_iter(),
        decay,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wm::tiny::tiny_model;
    use crate::wm::{CondMode, WorldModel};
    use burn::tensor::{Device, Distribution};

    /// A tiny raw model, 2 samples of 1 + 4 random 4×4×4 latent frames, their noise and a zero
    /// per-frame condition.
    fn fixture(device: &Device) -> (WorldModel, Tensor<5>, Tensor<5>, DitCondition) {
        let m = tiny_model(CondMode::Raw, device).unwrap();
        let latents = Tensor::<5>::random([2, 5, 4, 4, 4], Distribution::Normal(0.0, 1.0), device);
        let noise = Tensor::<5>::random([2, 4, 4, 4, 4], Distribution::Normal(0.0, 1.0), device);
        let cond = DitCondition {
            context: None,
            per_frame: Some(Tensor::zeros([2, 5, 256], device)),
        };
        (m, latents, noise, cond)
    }

    #[test]
    fn loss_is_finite_and_ema_moves_towards_the_model() {
        let device = Device::flex();
        let (m, latents, noise, cond) = fixture(&device);
        let loss = flow_matching_loss(m.dit(), latents.clone(), &cond, &[0.2, 0.9], noise.clone())
            .into_scalar::<f32>();
        assert!(loss.is_finite() && loss > 0.0, "{loss}");
        // A context left at τ₀ = 1 is the clean context; a noised one changes the loss.
        let context = |t0: f64| ContextNoise {
            tau: vec![t0; 2],
            noise: Tensor::random([2, 1, 4, 4, 4], Distribution::Normal(0.0, 1.0), &device),
        };
        let with = |t0: f64| {
            flow_matching_losses_with(
                m.dit(),
                latents.clone(),
                &cond,
                &[0.2, 0.9],
                noise.clone(),
                Some(&context(t0)),
                &PositionWeights::default(),
            )
            .mean()
            .into_scalar::<f32>()
        };
        assert!((with(1.0) - loss).abs() < 1e-6);
        assert!((with(0.5) - loss).abs() > 1e-6);

        let a = m.dit().patch_in.weight.val();
        let zero = m.dit().clone().map(&mut Zero);
        let half = ema_update(zero, m.dit(), 0.5);
        let got = half.patch_in.weight.val();
        let diff = (got - a * 0.5).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-7, "{diff}");
    }

    /// The per-sample losses of the fixture at τ 0.3 / 0.7 with `weights`.
    fn weighted(
        m: &WorldModel,
        latents: &Tensor<5>,
        noise: &Tensor<5>,
        cond: &DitCondition,
        weights: &PositionWeights,
    ) -> Vec<f32> {
        let losses = flow_matching_losses_with(
            m.dit(),
            latents.clone(),
            cond,
            &[0.3, 0.7],
            noise.clone(),
            None,
            weights,
        );
        losses.into_data().try_into_vec().unwrap()
    }

    #[test]
    fn moving_weights_favour_the_positions_that_change() {
        let device = Device::flex();
        // Sample 0: one position of a 4×4 grid changes in the future frames; sample 1: none.
        let mut data = vec![0.5f32; 2 * 3 * 2 * 4 * 4];
        for f in 1..3 {
            for c in 0..2 {
                data[((f * 2) + c) * 16 + 5] = 2.5;
            }
        }
        let latents = Tensor::<5>::from_data(TensorData::new(data, [2, 3, 2, 4, 4]), &device);
        let w = moving_weights(&latents, 3.0);
        assert_eq!(w.dims(), [2, 2, 1, 4, 4]);
        let w: Vec<f32> = w.into_data().try_into_vec().unwrap();
        // m averages 1, so the moving position gets 1 + 3·16 and the others 1.
        assert!((w[5] - 49.0).abs() < 1e-3, "{}", w[5]);
        assert!((w[16 + 5] - 49.0).abs() < 1e-3 && (w[0] - 1.0).abs() < 1e-6);
        // Nothing moves: every weight is 1.
        assert!(w[32..].iter().all(|&x| (x - 1.0).abs() < 1e-6));

        let (m, latents, noise, cond) = fixture(&device);
        let loss = |lambda: f64| {
            weighted(
                &m,
                &latents,
                &noise,
                &cond,
                &PositionWeights::moving(lambda),
            )
        };
        let plain =
            flow_matching_losses(m.dit(), latents.clone(), &cond, &[0.3, 0.7], noise.clone());
        let plain: Vec<f32> = plain.into_data().try_into_vec().unwrap();
        assert_eq!(loss(0.0), plain);
        let weighted = loss(4.0);
        assert!(weighted.iter().all(|x| x.is_finite()));
        assert!(
            (weighted[0] - plain[0]).abs() > 1e-6,
            "{weighted:?} {plain:?}"
        );
    }

    #[test]
    fn object_weights_add_to_the_moving_ones() {
        let device = Device::flex();
        let (m, latents, noise, cond) = fixture(&device);
        let [b, t, _, h, w] = latents.dims();
        let loss = |weights: PositionWeights| weighted(&m, &latents, &noise, &cond, &weights);
        let objects = |o: Tensor<5>, moving: f64| PositionWeights {
            moving,
            objects: Some(o),
        };
        let zeros = Tensor::<5>::zeros([b, t - 1, 1, h, w], &device);
        let plain = loss(PositionWeights::default());
        // No object anywhere, or the same weight everywhere, leaves the loss as it was.
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(&loss(objects(zeros.clone(), 0.0)), &plain));
        assert!(close(&loss(objects(zeros.clone() + 3.0, 0.0)), &plain));
        assert!(close(
            &loss(objects(zeros.clone(), 2.0)),
            &loss(PositionWeights::moving(2.0))
        ));
        // An object at one position of every generated frame changes each sample's loss.
        let mut one = vec![0.0f32; b * (t - 1) * h * w];
        for frame in one.chunks_exact_mut(h * w) {
            frame[5] = 8.0;
        }
        let one = Tensor::<5>::from_data(TensorData::new(one, [b, t - 1, 1, h, w]), &device);
        let weighted = loss(objects(one, 2.0));
        let moving = loss(PositionWeights::moving(2.0));
        assert!(
            weighted
                .iter()
                .zip(&moving)
                .all(|(x, y)| (x - y).abs() > 1e-6),
            "{weighted:?} {moving:?}"
        );
    }

    struct Zero;
    impl ModuleMapper for Zero {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| t.zeros_like())
        }
    }
}
