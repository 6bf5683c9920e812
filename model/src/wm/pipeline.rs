//! The world model as a whole: a checkpoint directory holding the DiT, the video autoencoder, the
//! UniT tokenizer (for the modes that use one) and the per-embodiment normalisers, and what the
//! service and the CLI ask of it (model info, action encoding). Rollouts are in `rollout.rs`.
//!
//! Checkpoint layout:
//!
//! ```text
//! config.json          WmConfig
//! model.safetensors    the DiT
//! normalizers.json     one Normalizer per served embodiment
//! autoencoder/         config.json + model.safetensors
//! tokenizer/           UniT checkpoint (modes unit and action-tokenizer)
//! unit_features.safetensors   `whiten` [W, W], the features' whitening map (whitened models)
//! ```

use std::path::Path;

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use wmunit_data::unified::{pad_actions, pad_state};
use wmunit_data::{Normalizer, Registry, UNIFIED_DIM};

use super::autoencoder::Autoencoder;
use super::condition::{CondMode, UnitFeatures};
use wmunit_kernels::dit::CpuDit;

use super::dit::{Dit, DitCondition, DitConfig};
use super::dit_cpu;
use super::error::WmError;
use super::flow::TimeSampling;
use super::readout::ReadoutTarget;
use super::rollout::ContextSource;
use super::sampler::SamplerConfig;
use crate::unit::{Presence, TokenizerInput, UnitTokenizer};

pub const CONFIG_FILE: &str = "config.json";
pub const MODEL_FILE: &str = "model.safetensors";
pub const NORMALIZERS_FILE: &str = "normalizers.json";
pub const AUTOENCODER_DIR: &str = "autoencoder";
pub const TOKENIZER_DIR: &str = "tokenizer";
pub const UNIT_FEATURES_FILE: &str = "unit_features.safetensors";

/// The checkpoint's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WmConfig {
    pub cond: CondMode,
    pub dit: DitConfig,
    /// Frame size the model generates (observations must have it).
    pub height: usize,
    pub width: usize,
    pub fps: f64,
    /// Actions per chunk; each chunk generates as many frames.
    pub horizon: usize,
    /// The default sampler (requests may change the number of steps).
    pub sampler: SamplerConfig,
    /// Default classifier-free guidance weight (1 = conditional field only).
    #[serde(default = "one")]
    pub guidance: f64,
    /// Guidance acts while τ is below this and the conditional field alone from there on
    /// (1 = at every step). Where the noise is high the model decides where things go, and
    /// there guidance sharpens the actions' say; at low noise it mostly costs detail (the
    /// objects of later chunks, docs/RESULTS.md).
    #[serde(default = "one")]
    pub guidance_until: f64,
    /// Training times τ.
    pub train_times: TimeSampling,
    /// Probability of dropping the condition in training (for guidance).
    #[serde(default = "dropout")]
    pub cond_dropout: f64,
    #[serde(default = "ten")]
    pub default_chunks: usize,
    #[serde(default = "max_chunks")]
    pub max_chunks: usize,
    /// How UniT features enter the DiT (modes with a tokenizer).
    #[serde(default)]
    pub unit_features: UnitFeatures,
    /// Context noise augmentation (GameNGen): in training the conditioning latent is noised to
    /// a level σ ~ U(0, `train_context_noise`) given to the DiT as its frame time 1 − σ; rollouts
    /// noise it to `context_noise` (0 = clean, as models trained without it).
    #[serde(default)]
    pub train_context_noise: f64,
    #[serde(default)]
    pub context_noise: f64,
    /// Where a rollout's later chunks take their context from.
    #[serde(default)]
    pub context: ContextSource,
    /// Training: the share of samples whose context is the latent of the `T`-frame group ending
    /// at the context frame (what a [`ContextSource::Latent`] rollout gives from its second chunk
    /// on) instead of that frame's lone latent. Recorded for the checkpoint's history.
    #[serde(default)]
    pub train_group_context: f64,
    /// Training loss weight on moving latent positions (`wm::train::moving_weights`); 0 = the
    /// plain flow-matching loss. Recorded for the checkpoint's history, unused by rollouts.
    #[serde(default)]
    pub train_moving_weight: f64,
    /// Training loss weight added on the latent positions the benchmark's object masks cover
    /// (the objects' visible pixels in any frame of the latent's group); 0 = none. Recorded for
    /// the checkpoint's history, unused by rollouts.
    #[serde(default)]
    pub train_object_weight: f64,
    /// Training loss weight of the condition readout (`wm::readout`, needs
    /// `dit.readout_dim > 0`); 0 = none. Recorded for the checkpoint's history.
    #[serde(default)]
    pub train_readout_weight: f64,
    /// What the readout predicts (its width is `dit.readout_dim`).
    #[serde(default)]
    pub train_readout_target: ReadoutTarget,
    /// Training: Gaussian noise of this standard deviation (normalised units) added to each
    /// action value of the embodiment's own dimensions before the condition is made; readout
    /// targets stay exact. An ablation of how exactly the condition must give the actions
    /// (`raw` given them as imprecisely as UniT's features do). 0 = exact. Recorded for the
    /// checkpoint's history.
    #[serde(default)]
    pub train_action_noise: f64,
    /// With `train_action_noise`: one draw per chunk and dimension, added to every action of
    /// the window (an error smooth in time, as a linear read of UniT's features makes), instead
    /// of one per action value (which a latent frame's 4 actions partly average away).
    #[serde(default)]
    pub train_action_noise_per_window: bool,
}

fn one() -> f64 {
    1.0
}
fn dropout() -> f64 {
    0.1
}
fn ten() -> usize {
    10
}
fn max_chunks() -> usize {
    64
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EmbodimentInfo {
    pub name: String,
    pub id: u32,
    pub state_dim: usize,
    pub action_dim: usize,
    pub state_names: Vec<String>,
    pub action_names: Vec<String>,
}

/// What a client needs to know to call the model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInfo {
    pub height: usize,
    pub width: usize,
    pub fps: f64,
    /// Actions per chunk.
    pub horizon: usize,
    /// New frames per chunk (= horizon).
    pub frames_per_chunk: usize,
    pub cond_mode: CondMode,
    pub embodiments: Vec<EmbodimentInfo>,
    pub default_steps: usize,
    pub default_chunks: usize,
    pub max_chunks: usize,
    pub default_guidance: f64,
    /// UniT features per chunk `[unit_queries, unit_dim]` and code levels (0 without tokenizer).
    pub unit_queries: usize,
    pub unit_dim: usize,
    pub code_levels: usize,
    pub backend: String,
    pub device: String,
}

/// UniT's view of one action chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionEncoding {
    /// `[queries, dim]` `before_quant` features.
    pub features: Vec<f32>,
    pub queries: usize,
    pub dim: usize,
    /// `[queries, levels]` residual-VQ code indices.
    pub indices: Vec<u32>,
    pub levels: usize,
}

pub struct WorldModel {
    pub config: WmConfig,
    /// Private so that it cannot change behind `dit_kernel`, its copy for the CPU kernel.
    dit: Dit,
    dit_kernel: Option<CpuDit>,
    pub autoencoder: Autoencoder,
    pub tokenizer: Option<UnitTokenizer>,
    pub normalizers: Vec<Normalizer>,
    info: ModelInfo,
    device: Device,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, WmError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| WmError::checkpoint(format!("{}: {e}", path.display())))?;
    serde_json::from_str(&text).map_err(|e| WmError::checkpoint(format!("{}: {e}", path.display())))
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WmError> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| WmError::checkpoint(format!("{}: {e}", path.display())))
}

impl WorldModel {
    /// Assembles a model, checking that its parts fit together.
    pub fn new(
        config: WmConfig,
        dit: Dit,
        autoencoder: Autoencoder,
        tokenizer: Option<UnitTokenizer>,
        normalizers: Vec<Normalizer>,
        device: &Device,
    ) -> Result<WorldModel, WmError> {
        let bad = |m: String| Err(WmError::checkpoint(m));
        config.dit.validate().map_err(WmError::checkpoint)?;
        let f = autoencoder.config.spatial_factor() * config.dit.patch;
        if config.height == 0
            || config.width == 0
            || !config.height.is_multiple_of(f)
            || !config.width.is_multiple_of(f)
        {
            return bad(format!(
                "frame size {}x{} must be a positive multiple of {f} (autoencoder factor × patch)",
                config.width, config.height
            ));
        }
        if config.dit.latent_channels != autoencoder.config.latent_channels {
            return bad(format!(
                "the DiT expects {} latent channels, the autoencoder makes {}",
                config.dit.latent_channels, autoencoder.config.latent_channels
            ));
        }
        for (name, sigma) in [
            ("train_context_noise", config.train_context_noise),
            ("context_noise", config.context_noise),
        ] {
            if !(0.0..1.0).contains(&sigma) {
                return bad(format!("{name} must be in [0, 1), got {sigma}"));
            }
        }
        if !(0.0..=1.0).contains(&config.train_group_context) {
            return bad(format!(
                "train_group_context must be a share in [0, 1], got {}",
                config.train_group_context
            ));
        }
        if !(config.train_moving_weight.is_finite() && config.train_moving_weight >= 0.0) {
            return bad(format!(
                "train_moving_weight must be a finite number ≥ 0, got {}",
                config.train_moving_weight
            ));
        }
        if !(config.train_object_weight.is_finite() && config.train_object_weight >= 0.0) {
            return bad(format!(
                "train_object_weight must be a finite number ≥ 0, got {}",
                config.train_object_weight
            ));
        }
        if !(config.train_readout_weight.is_finite() && config.train_readout_weight >= 0.0) {
            return bad(format!(
                "train_readout_weight must be a finite number ≥ 0, got {}",
                config.train_readout_weight
            ));
        }
        if !(config.train_action_noise.is_finite() && config.train_action_noise >= 0.0) {
            return bad(format!(
                "train_action_noise must be a finite number ≥ 0, got {}",
                config.train_action_noise
            ));
        }
        if config.train_readout_weight > 0.0 && config.dit.readout_dim == 0 {
            return bad("train_readout_weight needs a DiT with a readout (readout_dim > 0)".into());
        }
        for (name, shift) in [
            ("train_times.shift", config.train_times.shift()),
            ("sampler.shift", config.sampler.shift),
        ] {
            if !(shift.is_finite() && shift > 0.0) {
                return bad(format!("{name} must be a finite number > 0, got {shift}"));
            }
        }
        if config.horizon == 0 || config.sampler.steps == 0 || config.max_chunks == 0 {
            return bad("horizon, sampler steps and max_chunks must be positive".into());
        }
        autoencoder.config.validate().map_err(WmError::checkpoint)?;
        let frames_per_latent = autoencoder.temporal_factor();
        if !config.horizon.is_multiple_of(frames_per_latent) {
            return bad(format!(
                "horizon {} is not a multiple of the autoencoder's temporal factor {frames_per_latent}",
                config.horizon
            ));
        }
        let latent = autoencoder.config.latent_shape(config.height, config.width);
        let readout = config.train_readout_target.width(latent, frames_per_latent);
        if config.dit.readout_dim > 0 && config.dit.readout_dim != readout {
            return bad(format!(
                "the DiT's readout predicts {} values per frame, its target `{}` has {readout}",
                config.dit.readout_dim,
                config.train_readout_target.name()
            ));
        }
        let tokenizer_dim = tokenizer.as_ref().map_or(0, |t| t.config.vq_cfg.e_dim);
        match (config.cond.uses_tokenizer(), &tokenizer) {
            (true, None) => return bad(format!("mode `{}` needs {TOKENIZER_DIR}/", config.cond)),
            (false, Some(_)) => return bad(format!("mode `{}` takes no tokenizer", config.cond)),
            _ => {}
        }
        let feature_shape = tokenizer.as_ref().map(UnitTokenizer::feature_shape);
        let widths = config.cond.dit_widths(
            feature_shape,
            &config.unit_features,
            frames_per_latent,
            config.horizon,
        );
        if let Some((q, d)) = feature_shape {
            let u = &config.unit_features;
            if !(u.mean.is_empty() && u.std.is_empty())
                && (u.mean.len() != q * d
                    || u.std.len() != q * d
                    || u.std.iter().any(|&s| !(s > 0.0 && s.is_finite())))
            {
                return bad(format!(
                    "unit_features needs {} means and {} positive deviations ({q}×{d} features), has {} and {}",
                    q * d,
                    q * d,
                    u.mean.len(),
                    u.std.len()
                ));
            }
            let w = q * d;
            if !u.whiten.is_empty()
                && (u.mean.is_empty()
                    || u.whiten.len() != w * w
                    || u.whiten.iter().any(|x| !x.is_finite()))
            {
                return bad(format!(
                    "unit_features.whiten needs {} finite values ({w}×{w}) beside the statistics, has {}",
                    w * w,
                    u.whiten.len()
                ));
            }
            if u.adaln_only && !u.adaln {
                return bad(
                    "unit_features.adaln_only needs unit_features.adaln: without cross-attention \
                     the features must enter through AdaLN"
                        .to_string(),
                );
            }
        }
        if widths != (config.dit.context_dim, config.dit.frame_cond_dim) {
            return bad(format!(
                "mode `{}` needs DiT condition widths (context {}, per-frame {}), the config has ({}, {})",
                config.cond, widths.0, widths.1, config.dit.context_dim, config.dit.frame_cond_dim
            ));
        }
        if normalizers.is_empty() {
            return bad(format!("{NORMALIZERS_FILE} lists no embodiment"));
        }
        let registry = Registry::builtin();
        let mut embodiments = Vec::new();
        for n in &normalizers {
            let e = registry.get(&n.embodiment).map_err(WmError::checkpoint)?;
            if let Some(t) = &tokenizer
                && n.embodiment_id as usize >= t.config.num_embodiments()
            {
                return bad(format!(
                    "embodiment {} has id {}, the tokenizer knows {} ids",
                    n.embodiment,
                    n.embodiment_id,
                    t.config.num_embodiments()
                ));
            }
            embodiments.push(EmbodimentInfo {
                name: e.name.clone(),
                id: e.id,
                state_dim: e.state_dim(),
                action_dim: e.action_dim(),
                state_names: e.state_names(),
                action_names: e.action_names(),
            });
        }
        let info = ModelInfo {
            height: config.height,
            width: config.width,
            fps: config.fps,
            horizon: config.horizon,
            frames_per_chunk: config.horizon,
            cond_mode: config.cond,
            embodiments,
            default_steps: config.sampler.steps,
            default_chunks: config.default_chunks.min(config.max_chunks),
            max_chunks: config.max_chunks,
            default_guidance: config.guidance,
            unit_queries: tokenizer.as_ref().map_or(0, |t| t.config.query_num),
            unit_dim: tokenizer_dim,
            code_levels: tokenizer
                .as_ref()
                .map_or(0, |t| t.config.vq_cfg.stages.len().max(1)),
            backend: backend_name(device).into(),
            device: format!("{device:?}"),
        };
        let dit_kernel = dit.cpu_kernel();
        Ok(WorldModel {
            config,
            dit_kernel,
            dit,
            autoencoder,
            tokenizer,
            normalizers,
            info,
            device: device.clone(),
        })
    }

    pub fn load(dir: &Path, device: &Device) -> Result<WorldModel, WmError> {
        let mut config: WmConfig = read_json(&dir.join(CONFIG_FILE))?;
        read_whitening(dir, &mut config.unit_features)?;
        config.dit.validate().map_err(WmError::checkpoint)?;
        let mut dit = config.dit.init(device);
        let path = dir.join(MODEL_FILE);
        let result = dit
            .load_from(&mut SafetensorsStore::from_file(&path))
            .map_err(|e| WmError::checkpoint(format!("{}: {e}", path.display())))?;
        if !result.missing.is_empty() || !result.errors.is_empty() {
            return Err(WmError::checkpoint(format!(
                "{}: does not fit the config ({} tensors missing, {} errors; first: {:?})",
                path.display(),
                result.missing.len(),
                result.errors.len(),
                result.missing.first()
            )));
        }
        let autoencoder =
            Autoencoder::load(&dir.join(AUTOENCODER_DIR), device).map_err(WmError::checkpoint)?;
        let tok_dir = dir.join(TOKENIZER_DIR);
        let tokenizer = if config.cond.uses_tokenizer() {
            Some(
                UnitTokenizer::load(&tok_dir, device)
                    .map_err(|e| WmError::checkpoint(format!("{}: {e}", tok_dir.display())))?
                    .0,
            )
        } else {
            None
        };
        let normalizers: Vec<Normalizer> = read_json(&dir.join(NORMALIZERS_FILE))?;
        WorldModel::new(config, dit, autoencoder, tokenizer, normalizers, device)
    }

    pub fn dit(&self) -> &Dit {
        &self.dit
    }

    pub fn into_dit(self) -> Dit {
        self.dit
    }

    /// Whether the DiT runs on the fused CPU kernel (plain CPU device, f32) rather than burn's
    /// operations.
    pub fn dit_on_cpu_kernel(&self) -> bool {
        self.dit_kernel.is_some()
    }

    /// The DiT's velocity for latents `x [B, T, C, h, w]` at per-frame times `tau [B, T]`: the CPU
    /// kernel where it was built, burn's forward otherwise (equal within float rounding).
    pub fn dit_forward(&self, x: Tensor<5>, tau: Tensor<2>, cond: &DitCondition) -> Tensor<5> {
        if let Some(kernel) = &self.dit_kernel
            && let Some(v) = dit_cpu::forward(
                kernel,
                x.clone(),
                tau.clone(),
                cond,
                self.dit.config.frame_cond_fourier,
            )
        {
            return v;
        }
        self.dit.forward(x, tau, cond)
    }

    /// Writes the whole checkpoint into `dir` (each file through a temporary name).
    pub fn save(&self, dir: &Path) -> Result<(), WmError> {
        let io = |e: std::io::Error| WmError::checkpoint(format!("{}: {e}", dir.display()));
        std::fs::create_dir_all(dir).map_err(io)?;
        let tmp = dir.join(".model.safetensors.partial");
        self.dit
            .save_into(&mut SafetensorsStore::from_file(&tmp))
            .map_err(|e| WmError::checkpoint(format!("{}: {e}", tmp.display())))?;
        crate::canonical_safetensors::canonicalise(&tmp).map_err(io)?;
        std::fs::rename(&tmp, dir.join(MODEL_FILE)).map_err(io)?;
        write_whitening(dir, &self.config.unit_features)?;
        write_atomic(&dir.join(CONFIG_FILE), to_json(&self.config)?.as_bytes())?;
        write_atomic(
            &dir.join(NORMALIZERS_FILE),
            to_json(&self.normalizers)?.as_bytes(),
        )?;
        self.autoencoder
            .save(&dir.join(AUTOENCODER_DIR))
            .map_err(WmError::checkpoint)?;
        if let Some(t) = &self.tokenizer {
            t.save(&dir.join(TOKENIZER_DIR))
                .map_err(|e| WmError::checkpoint(e.to_string()))?;
        }
        Ok(())
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The normaliser of an embodiment given by name or numeric id.
    pub fn normalizer(&self, embodiment: &str) -> Result<&Normalizer, WmError> {
        let e = embodiment.trim();
        self.normalizers
            .iter()
            .find(|n| n.embodiment == e || e.parse::<u32>().is_ok_and(|id| id == n.embodiment_id))
            .ok_or_else(|| {
                let names: Vec<String> = self
                    .normalizers
                    .iter()
                    .map(|n| format!("{} ({})", n.embodiment, n.embodiment_id))
                    .collect();
                WmError::invalid(
                    "embodiment",
                    format!("one of {}, got `{embodiment}`", names.join(", ")),
                )
            })
    }

    /// Raw state `[state_dim]` and actions `[rows, action_dim]` → unified (normalised, padded)
    /// state `[UNIFIED_DIM]` and actions `[rows, UNIFIED_DIM]`.
    pub fn unify(
        &self,
        norm: &Normalizer,
        state: &[f32],
        actions: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>), WmError> {
        let info = self
            .info
            .embodiments
            .iter()
            .find(|e| e.id == norm.embodiment_id)
            .ok_or_else(|| WmError::Internal(format!("no info for {}", norm.embodiment)))?;
        check_values("state", state, info.state_dim, &norm.embodiment)?;
        check_values("actions", actions, info.action_dim, &norm.embodiment)?;
        let invalid = |field: &str| {
            let field = field.to_string();
            move |e: wmunit_data::DataError| WmError::invalid(field.clone(), e.to_string())
        };
        let state = pad_state(&norm.encode_state(state).map_err(invalid("state"))?).0;
        let mut enc = Vec::with_capacity(actions.len());
        for row in actions.chunks_exact(info.action_dim) {
            enc.extend(norm.encode_action(row).map_err(invalid("actions"))?);
        }
        let actions = pad_actions(&enc, norm.action_width())
            .map_err(invalid("actions"))?
            .0;
        Ok((state, actions))
    }

    /// UniT `before_quant` features and code indices of one chunk (`actions [horizon, action_dim]`
    /// in the embodiment's raw units; chunks shorter than the tokenizer's window are held at their
    /// last action).
    pub fn encode_actions(
        &self,
        embodiment: &str,
        state: &[f32],
        actions: &[f32],
    ) -> Result<ActionEncoding, WmError> {
        let tok = self.tokenizer.as_ref().ok_or_else(|| {
            WmError::invalid(
                "checkpoint",
                format!(
                    "a checkpoint with a UniT tokenizer; this one uses mode `{}`",
                    self.config.cond
                ),
            )
        })?;
        let norm = self.normalizer(embodiment)?;
        let (state, actions) = self.unify(norm, state, actions)?;
        let rows = actions.len() / UNIFIED_DIM;
        let th = tok.config.action_horizon;
        if rows == 0 || rows > th {
            return Err(WmError::invalid(
                "actions",
                format!("1 to {th} rows (the tokenizer's horizon), got {rows}"),
            ));
        }
        let mut padded = Vec::with_capacity(th * UNIFIED_DIM);
        for i in 0..th {
            let r = i.min(rows - 1);
            padded.extend_from_slice(&actions[r * UNIFIED_DIM..(r + 1) * UNIFIED_DIM]);
        }
        let d = &self.device;
        let input = TokenizerInput {
            actions: Tensor::from_data(TensorData::new(padded, [1, th, UNIFIED_DIM]), d),
            state: Tensor::from_data(TensorData::new(state, [1, 1, UNIFIED_DIM]), d),
            embodiment_id: Tensor::<1, Int>::from_ints([i64::from(norm.embodiment_id)], d),
            presence: Presence::action_only(1),
            obs_features: None,
            goal_features: None,
        };
        let out = tok
            .tokenize(&input)
            .map_err(|e| WmError::Internal(e.to_string()))?;
        let [_, queries, dim] = out.before_quant.dims();
        let levels = out.quantized.indices.dims()[2];
        let features = out
            .before_quant
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| WmError::Internal(format!("{e:?}")))?;
        let indices = out
            .quantized
            .indices
            .into_data()
            .try_into_vec_as::<i64>()
            .map_err(|e| WmError::Internal(format!("{e:?}")))?
            .into_iter()
            .map(|i| i as u32)
            .collect();
        Ok(ActionEncoding {
            features,
            queries,
            dim,
            indices,
            levels,
        })
    }
}

/// The burn backend behind a device, from its debug name (burn's `Device` names its backend).
fn backend_name(device: &Device) -> &'static str {
    let name = format!("{device:?}").to_lowercase();
    if name.contains("wgpu") {
        "burn-wgpu (GPU)"
    } else if name.contains("cuda") {
        "burn-cuda (GPU)"
    } else {
        "burn-flex (CPU)"
    }
}

/// Rows of `width` finite values.
fn check_values(field: &str, v: &[f32], width: usize, embodiment: &str) -> Result<(), WmError> {
    if v.is_empty() || width == 0 || !v.len().is_multiple_of(width) {
        return Err(WmError::invalid(
            field,
            format!(
                "rows of {width} values for {embodiment}, got {} values",
                v.len()
            ),
        ));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(WmError::invalid(
            field,
            format!("finite values, value {i} is {}", v[i]),
        ));
    }
    Ok(())
}

/// Reads `dir/unit_features.safetensors`' whitening map into `features`, if the file is there.
/// A config that also holds one inline (written before the file existed) is ambiguous.
fn read_whitening(dir: &Path, features: &mut UnitFeatures) -> Result<(), WmError> {
    let path = dir.join(UNIT_FEATURES_FILE);
    if !path.is_file() {
        return Ok(());
    }
    let bad = |m: String| WmError::checkpoint(format!("{}: {m}", path.display()));
    if !features.whiten.is_empty() {
        return Err(bad(format!(
            "{CONFIG_FILE} also holds unit_features.whiten; keep one of the two"
        )));
    }
    let bytes = std::fs::read(&path).map_err(|e| bad(e.to_string()))?;
    let file = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let t = file
        .tensor("whiten")
        .map_err(|_| bad("no tensor `whiten`".to_string()))?;
    let w = features.mean.len();
    if t.dtype() != safetensors::Dtype::F32 || t.shape() != [w, w] {
        return Err(bad(format!(
            "`whiten` is {:?} {:?}, expected F32 [{w}, {w}] for the {w} features' statistics",
            t.dtype(),
            t.shape()
        )));
    }
    features.whiten = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(())
}

/// Writes `features`' whitening map to `dir/unit_features.safetensors`, or removes a stale file
/// when there is none.
fn write_whitening(dir: &Path, features: &UnitFeatures) -> Result<(), WmError> {
    let path = dir.join(UNIT_FEATURES_FILE);
    let io = |e: String| WmError::checkpoint(format!("{}: {e}", path.display()));
    if features.whiten.is_empty() {
        return match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io(e.to_string())),
            _ => Ok(()),
        };
    }
    let w = features.mean.len();
    let bytes: Vec<u8> = features
        .whiten
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![w, w], &bytes)
        .map_err(|e| io(e.to_string()))?;
    let file = safetensors::serialize([("whiten", view)], None).map_err(|e| io(e.to_string()))?;
    write_atomic(&path, &file)
}

fn to_json<T: Serialize>(v: &T) -> Result<String, WmError> {
    serde_json::to_string_pretty(v)
        .map(|s| s + "\n")
        .map_err(|e| WmError::Internal(e.to_string()))
}
