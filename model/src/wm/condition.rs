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
//! generated frame's AdaLN embedding beside the cross-attention (6.4 dB on the same task).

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
    /// (`queries × dim` features; `None` for `raw`), whether its features also go to AdaLN, and
    /// the autoencoder's frames per latent frame.
    pub fn dit_widths(
        self,
        tokenizer: Option<(usize, usize)>,
        adaln: bool,
        frames_per_latent: usize,
    ) -> (usize, usize) {
        match (self, tokenizer) {
            (CondMode::Raw, _) | (_, None) => (0, (frames_per_latent + 1) * UNIFIED_DIM),
            (_, Some((q, d))) => (d, if adaln { q * d } else { 0 }),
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
                let width = (g + 1) * u;
                let mut v = Vec::with_capacity(b * (lat + 1) * width);
                for row in 0..b {
                    let state = &chunks.state[row * u..(row + 1) * u];
                    for j in 0..=lat {
                        if j == 0 {
                            v.extend(std::iter::repeat_n(0.0, g * u));
                        } else {
                            let from = (row * h + (j - 1) * g) * u;
                            let a = &chunks.actions[from..from + g * u];
                            v.extend(a.iter().map(|x| x * mask(row)));
                        }
                        v.extend(state.iter().map(|x| x * mask(row)));
                    }
                }
                let per_frame = Tensor::from_data(TensorData::new(v, [b, lat + 1, width]), device);
                Ok(DitCondition {
                    context: None,
                    per_frame: Some(per_frame),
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
                let keep: Vec<f32> = (0..b).map(mask).collect();
                let keep = Tensor::<3>::from_data(TensorData::new(keep, [b, 1, 1]), &tdev);
                let context = Tensor::from_data((scaled * keep).into_data(), device);
                // Latent frame 0 (the clean conditioning frame) gets nothing, as in `raw`.
                let per_frame = features.adaln.then(|| {
                    let flat = context.clone().reshape([b, 1, q * d]);
                    let frames = h / g;
                    let mut parts = vec![flat.zeros_like()];
                    parts.extend(std::iter::repeat_n(flat, frames));
                    Tensor::cat(parts, 1)
                });
                Ok(DitCondition {
                    context: Some(context),
                    per_frame,
                })
            }
        }
    }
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
/// the cross-attention.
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
}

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
        })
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
        Ok((features - mean) / std)
    }
}

/// Action chunks in the unified layout: normalised, padded to `UNIFIED_DIM`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChunkBatch {
    /// `[B, horizon, UNIFIED_DIM]`
    pub actions: Vec<f32>,
    /// `[B, UNIFIED_DIM]`
    pub state: Vec<f32>,
    pub embodiment_ids: Vec<u32>,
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

    /// The chunks at `rows`, in that order (a data-parallel rank's share of a batch).
    pub fn select(&self, rows: &[usize]) -> ChunkBatch {
        let per = self.horizon * UNIFIED_DIM;
        ChunkBatch {
            actions: crate::distributed::select(&self.actions, per, rows),
            state: crate::distributed::select(&self.state, UNIFIED_DIM, rows),
            embodiment_ids: crate::distributed::select(&self.embodiment_ids, 1, rows),
            horizon: self.horizon,
            frames_per_latent: self.frames_per_latent,
        }
    }
}
