//! A tiny randomly initialised checkpoint of any mode, for tests of everything that serves or
//! drives a world model (the service, the CLI) without a trained one. Frames 32×32, chunks of 4.

use std::path::Path;

use burn::tensor::Device;
use wmunit_data::lerobot::FeatureStats;
use wmunit_data::{Normalizer, Registry};

use super::autoencoder::AutoencoderConfig;
use super::condition::{CondMode, UnitFeatures};
use super::dit::DitConfig;
use super::error::WmError;
use super::flow::TimeSampling;
use super::pipeline::{WmConfig, WorldModel};
use super::sampler::{Method, SamplerConfig};
use crate::unit::{UnitConfig, UnitTokenizer};

/// The tabletop tokenizer's architecture shrunk to widths of 32 (visual features 16-d, 4 patches).
pub fn tiny_unit_config() -> UnitConfig {
    fn shrink(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(map) => {
                for (k, x) in map.iter_mut() {
                    let small = match (k.as_str(), x.as_u64()) {
                        ("hidden_size", _) => Some(32),
                        ("intermediate_size", _) => Some(64),
                        ("num_attention_heads", _) => Some(2),
                        ("num_hidden_layers", _) => Some(1),
                        ("query_num", _) => Some(4),
                        ("n_e", _) => Some(16),
                        ("e_dim", _) => Some(8),
                        ("num_patches", _) => Some(4),
                        ("input_hidden_size", Some(256)) => Some(16),
                        ("input_hidden_size", Some(_)) => Some(32),
                        _ => None,
                    };
                    match small {
                        Some(n) => *x = serde_json::Value::from(n),
                        None => shrink(x),
                    }
                }
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(shrink),
            _ => {}
        }
    }
    let mut v = serde_json::to_value(UnitConfig::tabletop()).unwrap_or_default();
    shrink(&mut v);
    serde_json::from_value(v).unwrap_or_else(|e| unreachable!("tiny UniT config: {e}"))
}

/// Identity-like normalisers (mean 0, std 1) for the two tabletop embodiments.
pub fn tiny_normalizers() -> Result<Vec<Normalizer>, WmError> {
    let registry = Registry::builtin();
    ["tabletop_human", "tabletop_humanoid"]
        .iter()
        .map(|name| {
            let e = registry.get(name).map_err(WmError::checkpoint)?;
            let stats = |n: usize| FeatureStats {
                min: vec![-1.0; n],
                max: vec![1.0; n],
                mean: vec![0.0; n],
                std: vec![1.0; n],
                count: None,
                quantiles: Default::default(),
                image_layout: false,
            };
            Normalizer::from_stats(
                e,
                Some(&stats(e.state_dim())),
                Some(&stats(e.action_dim())),
                None,
            )
            .map_err(WmError::checkpoint)
        })
        .collect()
}

/// The tiny model's config for `cond` (condition widths follow the tiny tokenizer).
pub fn tiny_config(cond: CondMode) -> WmConfig {
    tiny_config_with(cond, 1)
}

/// The tiny model's config for `cond` over an autoencoder of `temporal_factor`.
pub fn tiny_config_with(cond: CondMode, temporal_factor: usize) -> WmConfig {
    let unit = tiny_unit_config();
    let (context_dim, frame_cond_dim) = cond.dit_widths(
        cond.uses_tokenizer()
            .then_some((unit.query_num, unit.vq_cfg.e_dim)),
        &UnitFeatures::default(),
        temporal_factor,
        4,
    );
    WmConfig {
        cond,
        dit: DitConfig {
            latent_channels: 4,
            patch: 2,
            hidden: 32,
            depth: 2,
            heads: 2,
            mlp_ratio: 2,
            context_dim,
            frame_cond_dim,
            rope_theta: 10_000.0,
            context_input: false,
            position_input: false,
            readout_dim: 0,
            cond_bottleneck: 0,
            frame_cond_fourier: 0,
            cond_map: 0,
        },
        height: 32,
        width: 32,
        fps: 10.0,
        horizon: 4,
        sampler: SamplerConfig {
            method: Method::Euler,
            steps: 2,
            shift: 1.0,
        },
        guidance: 1.0,
        guidance_until: 1.0,
        train_times: TimeSampling::LogitNormal {
            mean: 0.0,
            std: 1.0,
            shift: 1.0,
        },
        cond_dropout: 0.1,
        default_chunks: 3,
        max_chunks: 8,
        unit_features: Default::default(),
        train_context_noise: 0.0,
        context_noise: 0.0,
        context: Default::default(),
        train_group_context: 0.0,
        train_moving_weight: 0.0,
        train_object_weight: 0.0,
        train_readout_weight: 0.0,
        train_readout_target: Default::default(),
        train_action_noise: 0.0,
        train_action_noise_per_window: false,
    }
}

/// A tiny random model of `cond` on `device`. The DiT's zero-initialised output layers are
/// re-drawn so that the untrained model still depends on its inputs (tests can tell conditions
/// apart).
pub fn tiny_model(cond: CondMode, device: &Device) -> Result<WorldModel, WmError> {
    tiny_model_with(cond, 1, device)
}

/// [`tiny_model`] over an autoencoder of `temporal_factor` frames per latent frame.
pub fn tiny_model_with(
    cond: CondMode,
    temporal_factor: usize,
    device: &Device,
) -> Result<WorldModel, WmError> {
    let config = tiny_config_with(cond, temporal_factor);
    let mut dit = config.dit.init(device);
    let d = config.dit.hidden;
    let lin = |i, o| burn::nn::LinearConfig::new(i, o).init(device);
    dit.patch_out = lin(d, config.dit.patch_dim());
    dit.modulation_out = lin(d, 2 * d);
    for b in &mut dit.blocks {
        b.modulation = lin(d, 6 * d);
    }
    let autoencoder = AutoencoderConfig {
        channels: vec![8, 8, 16],
        latent_channels: 4,
        temporal_factor,
        ..AutoencoderConfig::default()
    }
    .init(device);
    let tokenizer = if cond.uses_tokenizer() {
        Some(
            UnitTokenizer::init(&tiny_unit_config(), 16, 4, device)
                .map_err(|e| WmError::Internal(e.to_string()))?,
        )
    } else {
        None
    };
    WorldModel::new(
        config,
        dit,
        autoencoder,
        tokenizer,
        tiny_normalizers()?,
        device,
    )
}

/// Writes a tiny random checkpoint of `cond` to `dir` (burn's parameter initialisation is seeded
/// from `seed`, so equal seeds give equal checkpoints).
pub fn write_tiny_checkpoint(dir: &Path, cond: CondMode, seed: u64) -> Result<(), WmError> {
    let device = Device::flex();
    device.seed(seed);
    tiny_model(cond, &device)?.save(dir)
}
