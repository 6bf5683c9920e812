//! The three ways the DiT sees an action chunk, chosen by the checkpoint's `cond`:
//!
//! - `unit`: UniT's action-branch `before_quant` features `[Q, D]`, attended to by cross-attention
//!   (WM-UniT);
//! - `raw`: the padded actions of each latent frame (`T` of them with a temporal factor `T`) with
//!   the chunk's state, through an MLP added to the frame's time embedding (Cosmos' action
//!   conditioning; the paper's Raw Action baseline);
//! - `action-tokenizer`: like `unit`, from a tokenizer trained without visual anchoring (WM-Action).
//!
//! Classifier-free guidance drops the condition by zeroing its input (`keep[i] = false`).
//!
//! On a constructed task whose future depends only on the action (`model/tests/
//! condition_pathway.rs`, 1500 steps of a tiny DiT), cross-attention alone on UniT's features
//! learns nothing (ΔPSNR 0.0 dB, standardised or not), while the raw-action mode, which drives
//! AdaLN, reaches 2.3–9.4 dB depending on the seed. [`UnitFeatures`] therefore standardises the
//! features with statistics measured on the training set and can add them, flattened, to every
//! generated frame's AdaLN embedding beside the cross-attention (6.4 dB on the same task). With
//! `per_frame` each generated latent frame reads them through its own weights, as `raw` gives each
//! frame its own actions (IRASim's and Cosmos' per-frame conditioning): one window's features
//! describe the whole chunk, and an embedding shared by the frames cannot say which part of the
//! motion is a frame's own.

use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use wmunit_data::UNIFIED_DIM;

use super::dit::DitCondition;
use super::error::WmError;
use crate::unit::UnitTokenizer;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CondMode {
    Unit,
    Raw,
    ActionTokenizer,
}

impl CondMode {
    pub const ALL: [CondMode; 3] = [CondMode::Unit, CondMode::Raw, CondMode::ActionTokenizer];

    pub fn name(self) -> &'static str {
        match self {
            CondMode::Unit => "unit",
            CondMode::Raw => "raw",
            CondMode::ActionTokenizer => "action-tokenizer",
        }
    }

    pub fn parse(name: &str) -> Result<CondMode, WmError> {
        CondMode::ALL
            .into_iter()
            .find(|m| m.name() == name)
            .ok_or_else(|| {
                WmError::invalid(
                    "cond",
                    format!("one of unit, raw, action-tokenizer, got `{name}`"),
                )
            })
    }

    pub fn uses_tokenizer(self) -> bool {
        self != CondMode::Raw
    }

    /// `(context_dim, frame_cond_dim)` of the DiT for this mode, given the tokenizer's output
    /// (`queries × dim` features; `None` for `raw`), how its features enter, the autoencoder's
    /// frames per latent frame and the chunk's horizon.
    pub fn dit_widths(
        self,
        tokenizer: Option<(usize, usize)>,
        features: &UnitFeatures,
        frames_per_latent: usize,
        horizon: usize,
    ) -> (usize, usize) {
        match (self, tokenizer) {
            (CondMode::Raw, _) | (_, None) => (0, (frames_per_latent + 1) * UNIFIED_DIM),
            (_, Some((q, d))) => (
                if features.adaln_only { 0 } else { d },
                features.frame_cond_width(q * d, horizon / frames_per_latent),
            ),
        }
    }

    /// The DiT condition for a batch of chunks generating `1 + horizon / frames_per_latent`
    /// latent frames; `features` says how UniT features enter (ignored by `raw`).
    pub fn condition(
        self,
        tokenizer: Option<&UnitTokenizer>,
        features: &UnitFeatures,
        chunks: &ChunkBatch,
        keep: &[bool],
        device: &Device,
    ) -> Result<DitCondition, WmError> {
        let b = chunks.len();
        let (h, u, g) = (chunks.horizon, UNIFIED_DIM, chunks.frames_per_latent);
        if keep.len() != b {
            return Err(WmError::Internal(format!(
                "{} keep flags for {b} chunks",
                keep.len()
            )));
        }
        let mask = |row: usize| if keep[row] { 1.0 } else { 0.0 };
        match self {
            CondMode::Raw => {
                // Latent frame 0 (the clean conditioning frame) gets no action; latent frame j
                // gets the actions of the frames it codes, a_{(j−1)g} … a_{jg−1}.
                let lat = h / g;
                let mut v = Vec::with_capacity(b * (lat + 1) * g * u);
                for row in 0..b {
                    v.extend(std::iter::repeat_n(0.0, g * u));
                    let from = row * h * u;
                    let a = &chunks.actions[from..from + h * u];
                    v.extend(a.iter().map(|x| x * mask(row)));
                }
                let actions = Tensor::from_data(TensorData::new(v, [b, lat + 1, g * u]), device);
                let state = frame_states(chunks, keep, lat + 1, device);
                Ok(DitCondition {
                    context: None,
                    per_frame: Some(Tensor::cat(vec![actions, state], 2)),
                })
            }
            _ => {
                let tok = tokenizer.ok_or_else(|| {
                    WmError::checkpoint(format!("mode `{}` needs a tokenizer", self.name()))
                })?;
                let tdev = tok.pos_embed.val().device();
                let raw = raw_features(tok, chunks)?;
                let [_, q, d] = raw.dims();
                let scaled = features.standardise(raw)?;
                let kept: Vec<f32> = (0..b).map(mask).collect();
                let kept = Tensor::<3>::from_data(TensorData::new(kept, [b, 1, 1]), &tdev);
                let context = Tensor::from_data((scaled * kept).into_data(), device);
                // Latent frame 0 (the clean conditioning frame) gets nothing, as in `raw`.
                let per_frame = features.adaln.then(|| {
                    let flat = context.clone().reshape([b, 1, q * d]);
                    let frames = h / g;
                    let embedding = if features.per_frame {
                        // Frame j ≥ 1: the features in block j − 1 of `frames` blocks, zeros elsewhere.
                        let zeros = flat.zeros_like();
                        let rows = (0..=frames).map(|j| {
                            let blocks = (1..=frames)
                                .map(|k| if k == j { flat.clone() } else { zeros.clone() });
                            Tensor::cat(blocks.collect(), 2)
                        });
                        Tensor::cat(rows.collect(), 1)
                    } else {
                        let mut parts = vec![flat.zeros_like()];
                        parts.extend(std::iter::repeat_n(flat, frames));
                        Tensor::cat(parts, 1)
                    };
                    if !features.state {
                        return embedding;
                    }
                    // Every frame, the context frame too (as in `raw`), gets the chunk's state.
                    let state = frame_states(chunks, keep, frames + 1, device);
                    Tensor::cat(vec![embedding, state], 2)
                });
                Ok(DitCondition {
                    context: (!features.adaln_only).then_some(context),
                    per_frame,
                })
            }
        }
    }
}

/// Each chunk's state as the DiT reads it ([`ChunkBatch::dit_state`]) repeated for its `frames`
/// latent frames, `[B, frames, UNIFIED_DIM]`, zero where the condition is dropped
/// (`keep[i] = false`).
fn frame_states(chunks: &ChunkBatch, keep: &[bool], frames: usize, device: &Device) -> Tensor<3> {
    let u = UNIFIED_DIM;
    let states = chunks.dit_state();
    let v: Vec<f32> = keep
        .iter()
        .enumerate()
        .flat_map(|(row, &k)| {
            let s = &states[row * u..(row + 1) * u];
            let m = if k { 1.0 } else { 0.0 };
            (0..frames).flat_map(move |_| s.iter().map(move |x| x * m))
        })
        .collect();
    Tensor::from_data(TensorData::new(v, [chunks.len(), frames, u]), device)
}

/// UniT's `before_quant` features `[B, Q, D]` of a batch of chunks. The tokenizer reads windows
/// of its own horizon: a shorter chunk is held at its last action, as the data loader clamps
/// windows at an episode's end.
pub fn raw_features(tok: &UnitTokenizer, chunks: &ChunkBatch) -> Result<Tensor<3>, WmError> {
    let (b, h, u) = (chunks.len(), chunks.horizon, UNIFIED_DIM);
    let tdev = tok.pos_embed.val().device();
    let th = tok.config.action_horizon;
    let mut a = Vec::with_capacity(b * th * u);
    for row in 0..b {
        for i in 0..th {
            let r = row * h + i.min(h - 1);
            a.extend_from_slice(&chunks.actions[r * u..(r + 1) * u]);
        }
    }
    let actions = Tensor::from_data(TensorData::new(a, [b, th, u]), &tdev);
    let state = Tensor::from_data(TensorData::new(chunks.state.clone(), [b, 1, u]), &tdev);
    let ids: Vec<i64> = chunks
        .embodiment_ids
        .iter()
        .map(|&i| i64::from(i))
        .collect();
    let ids = Tensor::<1, Int>::from_ints(ids.as_slice(), &tdev);
    tok.encode_actions(actions, state, ids)
        .map_err(|e| WmError::Internal(e.to_string()))
}

impl std::fmt::Display for CondMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How UniT's `before_quant` features `[Q, D]` condition the DiT: standardised per element with
/// the training set's mean and standard deviation (empty = as they are, for checkpoints made
/// before), and with `adaln` also flattened into every generated frame's AdaLN embedding, beside
/// the cross-attention — through weights shared by the frames, or with `per_frame` each frame's
/// own.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UnitFeatures {
    /// `[Q·D]`.
    #[serde(default)]
    pub mean: Vec<f32>,
    /// `[Q·D]`, each positive.
    #[serde(default)]
    pub std: Vec<f32>,
    #[serde(default)]
    pub adaln: bool,
    /// With `adaln`: a generated latent frame's embedding input is `frames` blocks of `Q·D`, the
    /// features in the frame's own block, so the first layer holds one weight matrix per frame.
    #[serde(default)]
    pub per_frame: bool,
    /// With `adaln`: the chunk's state (normalised, unified layout) beside the features in every
    /// frame's embedding input. UniT's action decoder reads the state beside the tokens, so the
    /// tokens need not carry the absolute pose; the DiT then gets what the decoder gets.
    #[serde(default)]
    pub state: bool,
    /// `[Q·D, Q·D]` row-major (empty = none), kept in the checkpoint's
    /// `unit_features.safetensors` rather than config.json (its 65 536 values for UniT's 256
    /// features made the config 1.3 MB of numbers; checkpoints written with it inline still
    /// load): a whitening map applied after the
    /// standardisation, `z ↦ M z` with `M = V (Λ + εI)^-½ Vᵀ` from the standardised features'
    /// correlation `V Λ Vᵀ` on the training set (ZCA; [`UnitFeatures::whitened`]). UniT's 256
    /// values are strongly correlated, and gradient descent reads correlated inputs slowly: a
    /// ridge probe reads every action of a window from the features and the state at held-out
    /// R² ≈ 0.95, while a linear readout trained beside the flow loss was still at ≈ 0.66 after
    /// 4000 steps (docs/RESULTS.md). Whitened, the inputs are decorrelated with unit variance.
    #[serde(default, skip_serializing)]
    pub whiten: Vec<f32>,
    /// With `adaln`: the features enter only through the AdaLN embedding, with no
    /// cross-attention to them, so the DiT reads UniT the way `raw` reads its actions.
    #[serde(default)]
    pub adaln_only: bool,
}

/// The whitening's ε, relative to the mean eigenvalue of the correlation (1): directions with
/// less than 1% of the average variance are left small instead of blown up to unit variance.
pub const WHITEN_SHRINK: f64 = 1e-2;

impl UnitFeatures {
    /// Statistics of `rows` feature sets, each `[Q·D]` (a floor on the deviation keeps a constant
    /// element from being blown up).
    pub fn measure(rows: &[Vec<f32>], adaln: bool) -> Result<UnitFeatures, WmError> {
        let n = rows.len();
        let width = rows.first().map_or(0, Vec::len);
        if n < 2 || rows.iter().any(|r| r.len() != width) {
            return Err(WmError::Internal(format!(
                "feature statistics need at least 2 equally long rows, got {n}"
            )));
        }
        let mut mean = vec![0.0f64; width];
        for r in rows {
            for (m, &x) in mean.iter_mut().zip(r) {
                *m += f64::from(x) / n as f64;
            }
        }
        let mut var = vec![0.0f64; width];
        for r in rows {
            for ((v, &x), m) in var.iter_mut().zip(r).zip(&mean) {
                *v += (f64::from(x) - m).powi(2) / (n - 1) as f64;
            }
        }
        let largest = var.iter().cloned().fold(0.0, f64::max).sqrt();
        let floor = (largest * 1e-3).max(1e-8);
        Ok(UnitFeatures {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std: var.iter().map(|v| v.sqrt().max(floor) as f32).collect(),
            adaln,
            per_frame: false,
            state: false,
            whiten: Vec::new(),
            adaln_only: false,
        })
    }

    /// These statistics with the ZCA whitening of `rows` (the rows they were measured on)
    /// added: afterwards the standardised features of `rows` have, up to the shrinkage
    /// [`WHITEN_SHRINK`], the identity as their covariance.
    pub fn whitened(mut self, rows: &[Vec<f32>]) -> Result<UnitFeatures, WmError> {
        let w = self.mean.len();
        let n = rows.len();
        if n < 2 || self.std.len() != w || rows.iter().any(|r| r.len() != w) {
            return Err(WmError::Internal(format!(
                "whitening needs at least 2 rows of the {w} measured features, got {n}"
            )));
        }
        let z = |r: &Vec<f32>, i: usize| f64::from((r[i] - self.mean[i]) / self.std[i]);
        let mut c = faer::Mat::<f64>::zeros(w, w);
        for r in rows {
            let zr: Vec<f64> = (0..w).map(|i| z(r, i)).collect();
            for i in 0..w {
                for j in 0..=i {
                    c[(i, j)] += zr[i] * zr[j] / (n - 1) as f64;
                }
            }
        }
        for i in 0..w {
            for j in 0..i {
                c[(j, i)] = c[(i, j)];
            }
        }
        let eig = c
            .self_adjoint_eigen(faer::Side::Lower)
            .map_err(|e| WmError::Internal(format!("feature correlation: {e:?}")))?;
        let (vals, vecs) = (eig.S().column_vector(), eig.U());
        let mean = (0..w).map(|k| vals[k].max(0.0)).sum::<f64>() / w as f64;
        let eps = WHITEN_SHRINK * mean.max(1e-12);
        let scale: Vec<f64> = (0..w)
            .map(|k| 1.0 / (vals[k].max(0.0) + eps).sqrt())
            .collect();
        let mut m = vec![0.0f32; w * w];
        for i in 0..w {
            for j in 0..w {
                let v: f64 = (0..w).map(|k| vecs[(i, k)] * scale[k] * vecs[(j, k)]).sum();
                m[i * w + j] = v as f32;
            }
        }
        self.whiten = m;
        Ok(self)
    }

    /// The DiT's per-frame condition width for `width = Q·D` features and `frames` generated
    /// latent frames per chunk.
    pub fn frame_cond_width(&self, width: usize, frames: usize) -> usize {
        let state = if self.state { UNIFIED_DIM } else { 0 };
        match (self.adaln, self.per_frame) {
            (false, _) => 0,
            (true, false) => width + state,
            (true, true) => frames * width + state,
        }
    }

    /// `features [B, Q, D]` standardised (unchanged without statistics).
    pub fn standardise(&self, features: Tensor<3>) -> Result<Tensor<3>, WmError> {
        if self.mean.is_empty() {
            return Ok(features);
        }
        let [_, q, d] = features.dims();
        if self.mean.len() != q * d || self.std.len() != q * d {
            return Err(WmError::checkpoint(format!(
                "unit_features has {} means and {} deviations for {q}×{d} tokenizer features",
                self.mean.len(),
                self.std.len()
            )));
        }
        let device = features.device();
        let mean = Tensor::<3>::from_data(TensorData::new(self.mean.clone(), [1, q, d]), &device);
        let std = Tensor::<3>::from_data(TensorData::new(self.std.clone(), [1, q, d]), &device);
        let z = (features - mean) / std;
        if self.whiten.is_empty() {
            return Ok(z);
        }
        let w = q * d;
        if self.whiten.len() != w * w {
            return Err(WmError::checkpoint(format!(
                "unit_features.whiten has {} values for {q}×{d} tokenizer features ({} expected)",
                self.whiten.len(),
                w * w
            )));
        }
        // Row-major M: z' = z Mᵀ for row vectors.
        let m = Tensor::<2>::from_data(TensorData::new(self.whiten.clone(), [w, w]), &device);
        let b = z.dims()[0];
        Ok(z.reshape([b, w]).matmul(m.transpose()).reshape([b, q, d]))
    }
}

/// Action chunks in the unified layout: normalised, padded to `UNIFIED_DIM`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChunkBatch {
    /// `[B, horizon, UNIFIED_DIM]`
    pub actions: Vec<f32>,
    /// `[B, UNIFIED_DIM]`
    pub state: Vec<f32>,
    /// `[B, UNIFIED_DIM]`: the state of the body in the scene, which the DiT reads where it reads
    /// a state; empty when that is every chunk's own `state` (always, but in rollouts driven by
    /// another embodiment's actions: the tokenizer then reads the actions' own state, the DiT
    /// the scene's). Push every chunk of a batch with one or none.
    pub scene_state: Vec<f32>,
    pub embodiment_ids: Vec<u32>,
    /// `[B, horizon, UNIFIED_DIM]`, true on the embodiment's own (unpadded) dimensions; empty
    /// when the chunks were pushed without it (rollouts, which never need it).
    pub action_mask: Vec<bool>,
    pub horizon: usize,
    /// The autoencoder's frames per latent frame (divides `horizon`).
    pub frames_per_latent: usize,
}

impl ChunkBatch {
    pub fn new(horizon: usize, frames_per_latent: usize) -> ChunkBatch {
        debug_assert!(frames_per_latent > 0 && horizon.is_multiple_of(frames_per_latent));
        ChunkBatch {
            horizon,
            frames_per_latent,
            ..ChunkBatch::default()
        }
    }

    pub fn len(&self) -> usize {
        self.embodiment_ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.embodiment_ids.is_empty()
    }

    /// Appends one chunk: `actions [horizon, UNIFIED_DIM]`, `state [UNIFIED_DIM]`.
    pub fn push(&mut self, actions: &[f32], state: &[f32], embodiment_id: u32) {
        debug_assert_eq!(actions.len(), self.horizon * UNIFIED_DIM);
        debug_assert_eq!(state.len(), UNIFIED_DIM);
        self.actions.extend_from_slice(actions);
        self.state.extend_from_slice(state);
        self.embodiment_ids.push(embodiment_id);
    }

    /// [`ChunkBatch::push`] with the state of the body in the scene (`[UNIFIED_DIM]`), when the
    /// actions are another embodiment's.
    pub fn push_scene(
        &mut self,
        actions: &[f32],
        state: &[f32],
        scene_state: &[f32],
        embodiment_id: u32,
    ) {
        debug_assert_eq!(scene_state.len(), UNIFIED_DIM);
        debug_assert_eq!(self.scene_state.len(), self.state.len());
        self.push(actions, state, embodiment_id);
        self.scene_state.extend_from_slice(scene_state);
    }

    /// The state the DiT reads: the scene's where given, else each chunk's own.
    pub fn dit_state(&self) -> &[f32] {
        if !self.is_empty() && self.scene_state.len() == self.state.len() {
            &self.scene_state
        } else {
            &self.state
        }
    }

    /// [`ChunkBatch::push`] with the chunk's action mask `[horizon, UNIFIED_DIM]` (what the
    /// data layer's padding returns). Push every chunk of a batch this way or none.
    pub fn push_masked(
        &mut self,
        actions: &[f32],
        mask: &[bool],
        state: &[f32],
        embodiment_id: u32,
    ) {
        debug_assert_eq!(mask.len(), actions.len());
        debug_assert_eq!(self.action_mask.len(), self.actions.len());
        self.push(actions, state, embodiment_id);
        self.action_mask.extend_from_slice(mask);
    }

    /// The action mask, when every chunk was pushed with one.
    pub fn action_mask(&self) -> Option<&[bool]> {
        (!self.is_empty() && self.action_mask.len() == self.actions.len())
            .then_some(self.action_mask.as_slice())
    }

    /// The chunks at `rows`, in that order (a data-parallel rank's share of a batch).
    pub fn select(&self, rows: &[usize]) -> ChunkBatch {
        let per = self.horizon * UNIFIED_DIM;
        ChunkBatch {
            actions: crate::distributed::select(&self.actions, per, rows),
            state: crate::distributed::select(&self.state, UNIFIED_DIM, rows),
            scene_state: if self.scene_state.is_empty() {
                Vec::new()
            } else {
                crate::distributed::select(&self.scene_state, UNIFIED_DIM, rows)
            },
            embodiment_ids: crate::distributed::select(&self.embodiment_ids, 1, rows),
            action_mask: match self.action_mask() {
                Some(m) => crate::distributed::select(m, per, rows),
                None => Vec::new(),
            },
            horizon: self.horizon,
            frames_per_latent: self.frames_per_latent,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::unit::UnitTokenizer;
    use crate::wm::tiny::tiny_unit_config;
    use wmunit_data::rng::Rng;

    /// Whitened features of the measuring rows have the identity as their covariance (up to
    /// the shrinkage), where standardised ones keep their correlation; a whitening of the wrong
    /// size is an error naming it.
    #[test]
    fn whitening_decorrelates_the_measured_features() {
        let device = Device::flex();
        let (n, w) = (400, 6);
        let mut rng = Rng::new(9);
        // Six features from two latent factors and some noise: strongly correlated.
        let rows: Vec<Vec<f32>> = (0..n)
            .map(|_| {
                let (a, b) = (rng.normal(), rng.normal());
                (0..w)
                    .map(|i| {
                        let i = i as f64;
                        ((2.0 + 0.2 * i) * a + 0.5 * i * b + 1.5 * rng.normal() + i) as f32
                    })
                    .collect()
            })
            .collect();
        let plain = UnitFeatures::measure(&rows, true).unwrap();
        let white = plain.clone().whitened(&rows).unwrap();
        assert_eq!(white.whiten.len(), w * w);
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let x = Tensor::<3>::from_data(TensorData::new(flat, [n, 2, 3]), &device);
        let cov = |f: &UnitFeatures| -> Vec<f64> {
            let z: Vec<f32> = f
                .standardise(x.clone())
                .unwrap()
                .into_data()
                .try_into_vec_as()
                .unwrap();
            let mut c = vec![0.0; w * w];
            for r in z.chunks_exact(w) {
                for i in 0..w {
                    for j in 0..w {
                        c[i * w + j] += f64::from(r[i] * r[j]) / (n - 1) as f64;
                    }
                }
            }
            c
        };
        let (cp, cw) = (cov(&plain), cov(&white));
        assert!(
            cp[1] > 0.5,
            "standardised features stay correlated: {}",
            cp[1]
        );
        for i in 0..w {
            for j in 0..w {
                let want = if i == j { 1.0 } else { 0.0 };
                // The shrinkage leaves the weakest directions a little below unit variance.
                assert!(
                    (cw[i * w + j] - want).abs() < 0.1,
                    "({i}, {j}): {}",
                    cw[i * w + j]
                );
            }
        }
        let bad = UnitFeatures {
            whiten: vec![1.0; 5],
            ..white
        };
        let err = bad.standardise(x).unwrap_err();
        assert!(err.to_string().contains("whiten"), "{err}");
    }

    /// `raw`: latent frame 0 gets no actions, frame j the actions of the frames it codes,
    /// (j−1)g … jg−1; every frame gets the state after them; a dropped row gets zeros.
    #[test]
    fn raw_frames_get_their_own_actions_and_the_state() {
        let device = Device::flex();
        let (horizon, g, u) = (8, 4, UNIFIED_DIM);
        let mut chunks = ChunkBatch::new(horizon, g);
        for row in 0..2 {
            let a: Vec<f32> = (0..horizon * u)
                .map(|i| (row * 10_000 + i) as f32)
                .collect();
            let s: Vec<f32> = (0..u).map(|i| -((row * 1000 + i) as f32)).collect();
            chunks.push(&a, &s, 0);
        }
        let c = CondMode::Raw
            .condition(
                None,
                &UnitFeatures::default(),
                &chunks,
                &[true, false],
                &device,
            )
            .unwrap();
        let width = (g + 1) * u;
        let f = c.per_frame.unwrap();
        assert_eq!(f.dims(), [2, 3, width]);
        let v: Vec<f32> = f.into_data().try_into_vec_as().unwrap();
        for j in 0..3 {
            let frame = &v[j * width..(j + 1) * width];
            let want: Vec<f32> = (0..g * u)
                .map(|i| {
                    if j == 0 {
                        0.0
                    } else {
                        ((j - 1) * g * u + i) as f32
                    }
                })
                .chain(chunks.state[..u].iter().copied())
                .collect();
            assert_eq!(frame, want.as_slice(), "frame {j}");
        }
        assert!(v[3 * width..].iter().all(|&x| x == 0.0), "a dropped row");
    }

    /// With `per_frame` generated latent frame j reads the features in block j − 1 only; shared,
    /// every generated frame reads them whole; the context frame reads nothing either way.
    #[test]
    fn per_frame_features_sit_in_each_frames_own_block() {
        let device = Device::flex();
        device.seed(3);
        let tok = UnitTokenizer::init(&tiny_unit_config(), 16, 4, &device).unwrap();
        let (horizon, g) = (8, 4);
        let mut chunks = ChunkBatch::new(horizon, g);
        let mut rng = Rng::new(5);
        for _ in 0..2 {
            let a: Vec<f32> = (0..horizon * UNIFIED_DIM)
                .map(|_| rng.normal() as f32)
                .collect();
            let s: Vec<f32> = (0..UNIFIED_DIM).map(|_| rng.normal() as f32).collect();
            chunks.push(&a, &s, 0);
        }
        let (q, d) = tok.feature_shape();
        let w = q * d;
        let flat: Vec<f32> = raw_features(&tok, &chunks)
            .unwrap()
            .into_data()
            .try_into_vec_as()
            .unwrap();
        for per_frame in [false, true] {
            let features = UnitFeatures {
                adaln: true,
                per_frame,
                ..UnitFeatures::default()
            };
            // The state, when asked for, follows the features in every frame.
            let with_state = UnitFeatures {
                state: true,
                ..features.clone()
            };
            let c = CondMode::Unit
                .condition(Some(&tok), &with_state, &chunks, &[true, false], &device)
                .unwrap();
            let f = c.per_frame.unwrap();
            let width = CondMode::Unit
                .dit_widths(Some((q, d)), &with_state, g, horizon)
                .1;
            assert_eq!(f.dims(), [2, 3, width]);
            let v: Vec<f32> = f.into_data().try_into_vec_as().unwrap();
            for j in 0..3 {
                let tail = |row: usize| {
                    &v[(row * 3 + j + 1) * width - UNIFIED_DIM..(row * 3 + j + 1) * width]
                };
                assert_eq!(tail(0), &chunks.state[..UNIFIED_DIM], "frame {j}");
                assert!(
                    tail(1).iter().all(|&x| x == 0.0),
                    "a dropped row keeps no state"
                );
            }
            let width = CondMode::Unit
                .dit_widths(Some((q, d)), &features, g, horizon)
                .1;
            assert_eq!(width, if per_frame { 2 * w } else { w });
            let c = CondMode::Unit
                .condition(Some(&tok), &features, &chunks, &[true, true], &device)
                .unwrap();
            let f = c.per_frame.unwrap();
            assert_eq!(f.dims(), [2, 3, width]);
            let v: Vec<f32> = f.into_data().try_into_vec_as().unwrap();
            for row in 0..2 {
                let own = &flat[row * w..(row + 1) * w];
                for j in 0..3 {
                    let frame = &v[(row * 3 + j) * width..(row * 3 + j + 1) * width];
                    let expected: Vec<f32> = match (j, per_frame) {
                        (0, _) => vec![0.0; width],
                        (_, false) => own.to_vec(),
                        (_, true) => (1..=2)
                            .flat_map(|k| if k == j { own.to_vec() } else { vec![0.0; w] })
                            .collect(),
                    };
                    assert_eq!(
                        frame,
                        expected.as_slice(),
                        "row {row} frame {j} per_frame {per_frame}"
                    );
                }
            }
        }
    }

    /// A cross-embodiment chunk: the tokenizer reads the actions' own state (its features are
    /// those of the chunk without a scene) and the DiT's state input is the scene's, in `unit`
    /// and `raw` alike; a batch pushed without scenes reads each chunk's own state.
    #[test]
    fn the_dit_reads_the_scene_state_and_the_tokenizer_the_actions_own() {
        let device = Device::flex();
        device.seed(5);
        let tok = UnitTokenizer::init(&tiny_unit_config(), 16, 4, &device).unwrap();
        let (horizon, g) = (8, 4);
        let mut rng = Rng::new(7);
        let a: Vec<f32> = (0..horizon * UNIFIED_DIM)
            .map(|_| rng.normal() as f32)
            .collect();
        let own: Vec<f32> = (0..UNIFIED_DIM).map(|_| rng.normal() as f32).collect();
        let scene: Vec<f32> = (0..UNIFIED_DIM).map(|_| rng.normal() as f32).collect();
        let mut plain = ChunkBatch::new(horizon, g);
        plain.push(&a, &own, 1);
        let mut cross = ChunkBatch::new(horizon, g);
        cross.push_scene(&a, &own, &scene, 1);
        assert_eq!(plain.dit_state(), own.as_slice());
        assert_eq!(cross.dit_state(), scene.as_slice());
        assert_eq!(cross.select(&[0]), cross, "select keeps the scene");
        let features = UnitFeatures {
            adaln: true,
            per_frame: true,
            state: true,
            ..UnitFeatures::default()
        };
        let flat = |t: Tensor<3>| -> Vec<f32> { t.into_data().try_into_vec_as().unwrap() };
        for mode in [CondMode::Unit, CondMode::Raw] {
            let cond = |c: &ChunkBatch| {
                mode.condition(Some(&tok), &features, c, &[true], &device)
                    .unwrap()
            };
            let (p, c) = (cond(&plain), cond(&cross));
            if mode == CondMode::Unit {
                assert_eq!(flat(p.context.unwrap()), flat(c.context.unwrap()));
            }
            let (p, c) = (flat(p.per_frame.unwrap()), flat(c.per_frame.unwrap()));
            let width = p.len() / (horizon / g + 1);
            for j in 0..=horizon / g {
                let frame = |v: &[f32]| v[j * width..(j + 1) * width].to_vec();
                let (pf, cf) = (frame(&p), frame(&c));
                let cut = width - UNIFIED_DIM;
                assert_eq!(pf[..cut], cf[..cut], "{mode} frame {j}: the actions' part");
                assert_eq!(&pf[cut..], own.as_slice(), "{mode} frame {j}");
                assert_eq!(&cf[cut..], scene.as_slice(), "{mode} frame {j}");
            }
        }
    }

    /// `adaln_only` drops the cross-attention context and its DiT width, and leaves the AdaLN
    /// input as it was.
    #[test]
    fn adaln_only_features_have_no_context() {
        let device = Device::flex();
        device.seed(4);
        let tok = UnitTokenizer::init(&tiny_unit_config(), 16, 4, &device).unwrap();
        let (horizon, g) = (8, 4);
        let mut chunks = ChunkBatch::new(horizon, g);
        let mut rng = Rng::new(6);
        let a: Vec<f32> = (0..horizon * UNIFIED_DIM)
            .map(|_| rng.normal() as f32)
            .collect();
        chunks.push(&a, &[0.5; UNIFIED_DIM], 0);
        let both = UnitFeatures {
            adaln: true,
            per_frame: true,
            state: true,
            ..UnitFeatures::default()
        };
        let only = UnitFeatures {
            adaln_only: true,
            ..both.clone()
        };
        let shape = Some(tok.feature_shape());
        let (cw, fw) = CondMode::Unit.dit_widths(shape, &both, g, horizon);
        assert_eq!(cw, tok.feature_shape().1);
        assert_eq!(CondMode::Unit.dit_widths(shape, &only, g, horizon), (0, fw));
        let cond = |f: &UnitFeatures| {
            CondMode::Unit
                .condition(Some(&tok), f, &chunks, &[true], &device)
                .unwrap()
        };
        let (with, without) = (cond(&both), cond(&only));
        assert!(with.context.is_some() && without.context.is_none());
        let flat = |c: DitCondition| -> Vec<f32> {
            c.per_frame.unwrap().into_data().try_into_vec_as().unwrap()
        };
        assert_eq!(flat(with), flat(without));
    }
}
