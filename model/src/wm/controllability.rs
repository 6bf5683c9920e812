//! What measuring action following needs from the engine: counterfactual actions that keep a
//! chunk's start pose, and held-out flow-matching losses per chunk at a fixed τ and fixed noise
//! (the action loss gap compares them with the chunk's own actions and with swapped ones; if
//! the gap is zero, nothing at sampling time can make the model follow its actions), and chunks
//! regenerated from their own truth noised part-way (how much of what the autoencoder keeps the
//! DiT keeps when it only finishes a sample).

use burn::tensor::{Tensor, TensorData};

use super::condition::ChunkBatch;
use super::dit::DitCondition;
use super::error::WmError;
use super::flow::{interpolate, target_velocity};
use super::pipeline::WorldModel;
use super::rollout::frame_times_from;

/// Another episode's motion re-based on this episode's start: `a′_t = s₀ + a_j,t − s_j,0`, for
/// embodiments whose actions are the next state (same layout as the state). `rows` holds the
/// other episode's actions (or states) `[n, dim]`; `start` and `other_start` are `[dim]`.
pub fn rebase(rows: &[f32], other_start: &[f32], start: &[f32]) -> Result<Vec<f32>, WmError> {
    let dim = start.len();
    if dim == 0 || other_start.len() != dim || !rows.len().is_multiple_of(dim) {
        return Err(WmError::invalid(
            "actions",
            format!(
                "rows of the state's {dim} values to re-base (start {}, other start {}, {} values)",
                start.len(),
                other_start.len(),
                rows.len()
            ),
        ));
    }
    Ok(rows
        .chunks_exact(dim)
        .flat_map(|r| {
            r.iter()
                .zip(other_start)
                .zip(start)
                .map(|((a, s_j), s)| s + a - s_j)
        })
        .collect())
}

impl WorldModel {
    /// Flow-matching loss of each chunk: `latents [B, 1 + L, C, h, w]` clean (frame 0 alone, then
    /// the chunk's groups, as training sees them), `noise [B, L, C, h, w]`, one `tau` for all,
    /// the condition always kept (no dropout).
    pub fn chunk_losses(
        &self,
        latents: Tensor<5>,
        chunks: &ChunkBatch,
        tau: f64,
        noise: Tensor<5>,
    ) -> Result<Vec<f64>, WmError> {
        let (b, l) = chunk_batch_dims(&latents, chunks, &noise)?;
        let device = self.device().clone();
        let (cond, x0) = self.chunk_condition(&latents, chunks, "chunk-loss-context-noise")?;
        let sigma = self.config.context_noise;
        let future = latents.narrow(1, 1, l);
        let taus = Tensor::<1>::from_data(TensorData::new(vec![tau as f32; b], [b]), &device);
        let noisy = interpolate(future.clone(), noise.clone(), taus);
        let v = self
            .dit_forward(
                Tensor::cat(vec![x0, noisy], 1),
                frame_times_from(&vec![1.0 - sigma; b], &vec![tau; b], l, &device),
                &cond,
            )
            .narrow(1, 1, l);
        let err = (v - target_velocity(future, noise))
            .square()
            .reshape([b as i32, -1])
            .mean_dim(1);
        let v = err
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| WmError::Internal(format!("{e:?}")))?;
        Ok(v.into_iter().map(f64::from).collect())
    }

    /// Each chunk's future latents regenerated from its truth noised to `tau0`: `latents
    /// [B, 1 + L, C, h, w]` clean as in [`WorldModel::chunk_losses`], the future interpolated
    /// to `τ₀·X + (1 − τ₀)·noise` and integrated to τ = 1 by the checkpoint's sampler with the
    /// chunks' own conditions (no guidance). `tau0 = 1` returns the truth; `tau0 = 0` a sample
    /// from pure noise, as a rollout's first chunk draws it. Returns `[B, L, C, h, w]`.
    pub fn regenerate_chunks(
        &self,
        latents: Tensor<5>,
        chunks: &ChunkBatch,
        tau0: f64,
        noise: Tensor<5>,
    ) -> Result<Tensor<5>, WmError> {
        let (b, l) = chunk_batch_dims(&latents, chunks, &noise)?;
        if !(0.0..=1.0).contains(&tau0) {
            return Err(WmError::invalid(
                "tau0",
                format!("a time in 0..=1, got {tau0}"),
            ));
        }
        let device = self.device().clone();
        let (cond, x0) = self.chunk_condition(&latents, chunks, "regenerate-context-noise")?;
        let sigma = self.config.context_noise;
        let future = latents.narrow(1, 1, l);
        let taus = Tensor::<1>::from_data(TensorData::new(vec![tau0 as f32; b], [b]), &device);
        let start = interpolate(future, noise, taus);
        let velocity = |x: Tensor<5>, tau: f64| {
            self.dit_forward(
                Tensor::cat(vec![x0.clone(), x], 1),
                frame_times_from(&vec![1.0 - sigma; b], &vec![tau; b], l, &device),
                &cond,
            )
            .narrow(1, 1, l)
        };
        Ok(self.config.sampler.sample_from(start, tau0, velocity))
    }

    /// The chunks' condition (always kept) and their conditioning latent as rollouts give it:
    /// noised to the checkpoint's sampling level with fixed draws named `draws`, so every call
    /// with the same latents (own and swapped actions alike) sees the same context.
    fn chunk_condition(
        &self,
        latents: &Tensor<5>,
        chunks: &ChunkBatch,
        draws: &str,
    ) -> Result<(DitCondition, Tensor<5>), WmError> {
        let device = self.device().clone();
        let cond = self.config.cond.condition(
            self.tokenizer.as_ref(),
            &self.config.unit_features,
            chunks,
            &vec![true; chunks.len()],
            &device,
        )?;
        let mut x0 = latents.clone().narrow(1, 0, 1);
        let sigma = self.config.context_noise;
        if sigma > 0.0 {
            let mut rng = wmunit_data::rng::Rng::derive(0, draws, 0);
            let shape = x0.dims();
            let n: usize = shape.iter().product();
            let eps: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
            let eps = Tensor::<5>::from_data(TensorData::new(eps, shape), &device);
            x0 = x0 * (1.0 - sigma) + eps * sigma;
        }
        Ok((cond, x0))
    }
}

/// `(B, L)` of chunks' latents `[B, 1 + L, …]` with one condition per chunk and noise
/// `[B, L, …]`; anything else is the caller's bug.
fn chunk_batch_dims(
    latents: &Tensor<5>,
    chunks: &ChunkBatch,
    noise: &Tensor<5>,
) -> Result<(usize, usize), WmError> {
    let [b, t, ..] = latents.dims();
    let l = t.saturating_sub(1);
    if chunks.len() != b || noise.dims()[0] != b || noise.dims()[1] != l {
        return Err(WmError::Internal(format!(
            "{} chunks, latents {:?}, noise {:?}",
            chunks.len(),
            latents.dims(),
            noise.dims()
        )));
    }
    Ok((b, l))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rebase_keeps_the_start_and_moves_like_the_other() {
        let got = rebase(&[2.0, 5.0, 3.0, 7.0], &[1.0, 4.0], &[10.0, 20.0]).unwrap();
        assert_eq!(got, vec![11.0, 21.0, 12.0, 23.0]);
        // Re-basing an episode on its own start changes nothing.
        assert_eq!(
            rebase(&[2.0, 5.0], &[1.0, 4.0], &[1.0, 4.0]).unwrap(),
            vec![2.0, 5.0]
        );
        let e = rebase(&[1.0, 2.0, 3.0], &[0.0, 0.0], &[0.0, 0.0]).unwrap_err();
        assert!(e.to_string().contains("actions"), "{e}");
    }
}
