//! The video autoencoder: frames to a latent grid and back. Each frame is coded on its own
//! (temporal factor 1), so it is causal in time and one conditioning frame encodes alone.
//! Spatial factor `2^levels` (8× with the default three levels).
//!
//! Encoder: `conv_in → [res → down]×L → res → norm·SiLU → conv_out`; the decoder mirrors it with
//! nearest-neighbour upsampling. Frames are in [-1, 1]; latents are scaled by `latent_scale`
//! (their std on the training data) so the diffusion model sees unit-variance latents.

use std::path::Path;

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AutoencoderConfig {
    /// Channels per level; one 2× downsampling per entry.
    pub channels: Vec<usize>,
    pub latent_channels: usize,
    /// Multiplies encoder outputs (and divides decoder inputs); set from data after training.
    #[serde(default = "one")]
    pub latent_scale: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for AutoencoderConfig {
    fn default() -> Self {
        AutoencoderConfig {
            channels: vec![32, 64, 128],
            latent_channels: 8,
            latent_scale: 1.0,
        }
    }
}

impl AutoencoderConfig {
    pub fn spatial_factor(&self) -> usize {
        1 << self.channels.len()
    }
}

fn conv3(i: usize, o: usize, stride: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([i, o], [3, 3])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device)
}

fn norm(c: usize, device: &Device) -> GroupNorm {
    GroupNormConfig::new(8.min(c), c).init(device)
}

#[derive(Module, Debug)]
pub struct ResBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv2d,
    pub norm2: GroupNorm,
    pub conv2: Conv2d,
    pub skip: Option<Conv2d>,
}

impl ResBlock {
    fn new(i: usize, o: usize, device: &Device) -> ResBlock {
        ResBlock {
            norm1: norm(i, device),
            conv1: conv3(i, o, 1, device),
            norm2: norm(o, device),
            conv2: conv3(o, o, 1, device),
            skip: (i != o).then(|| Conv2dConfig::new([i, o], [1, 1]).init(device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.conv1.forward(silu(self.norm1.forward(x.clone())));
        let h = self.conv2.forward(silu(self.norm2.forward(h)));
        let skip = match &self.skip {
            Some(s) => s.forward(x),
            None => x,
        };
        skip + h
    }
}

#[derive(Module, Debug)]
pub struct Encoder {
    pub conv_in: Conv2d,
    pub blocks: Vec<ResBlock>,
    pub downs: Vec<Conv2d>,
    pub mid: ResBlock,
    pub norm_out: GroupNorm,
    pub conv_out: Conv2d,
}

#[derive(Module, Debug)]
pub struct Decoder {
    pub conv_in: Conv2d,
    pub mid: ResBlock,
    pub ups: Vec<Conv2d>,
    pub blocks: Vec<ResBlock>,
    pub norm_out: GroupNorm,
    pub conv_out: Conv2d,
}

#[derive(Module, Debug)]
pub struct Autoencoder {
    pub encoder: Encoder,
    pub decoder: Decoder,
    #[module(skip)]
    pub config: AutoencoderConfig,
}

/// Nearest-neighbour 2× upsampling, `[B, C, H, W]` → `[B, C, 2H, 2W]`.
fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1])
        .expand([b, c, h, 2, w, 2])
        .reshape([b, c, 2 * h, 2 * w])
}

impl AutoencoderConfig {
    pub fn init(&self, device: &Device) -> Autoencoder {
        let ch = &self.channels;
        let last = *ch.last().unwrap_or(&32);
        let first = *ch.first().unwrap_or(&32);
        let mut blocks = Vec::new();
        let mut downs = Vec::new();
        let mut prev = first;
        for &c in ch {
            blocks.push(ResBlock::new(prev, c, device));
            downs.push(conv3(c, c, 2, device));
            prev = c;
        }
        let encoder = Encoder {
            conv_in: conv3(3, first, 1, device),
            blocks,
            downs,
            mid: ResBlock::new(last, last, device),
            norm_out: norm(last, device),
            conv_out: conv3(last, self.latent_channels, 1, device),
        };
        let mut ups = Vec::new();
        let mut dblocks = Vec::new();
        let mut prev = last;
        for &c in ch.iter().rev() {
            ups.push(conv3(prev, prev, 1, device));
            dblocks.push(ResBlock::new(prev, c, device));
            prev = c;
        }
        let decoder = Decoder {
            conv_in: conv3(self.latent_channels, last, 1, device),
            mid: ResBlock::new(last, last, device),
            ups,
            blocks: dblocks,
            norm_out: norm(first, device),
            conv_out: conv3(first, 3, 1, device),
        };
        Autoencoder {
            encoder,
            decoder,
            config: self.clone(),
        }
    }
}

impl Autoencoder {
    /// Frames `[N, 3, H, W]` in [-1, 1] → scaled latents `[N, C, H/f, W/f]`.
    pub fn encode_frames(&self, x: Tensor<4>) -> Tensor<4> {
        let e = &self.encoder;
        let mut h = e.conv_in.forward(x);
        for (block, down) in e.blocks.iter().zip(&e.downs) {
            h = down.forward(block.forward(h));
        }
        let h = e.mid.forward(h);
        e.conv_out.forward(silu(e.norm_out.forward(h))) * self.config.latent_scale
    }

    /// Scaled latents `[N, C, h, w]` → frames `[N, 3, h·f, w·f]` (about [-1, 1]).
    pub fn decode_frames(&self, z: Tensor<4>) -> Tensor<4> {
        let d = &self.decoder;
        let mut h = d
            .mid
            .forward(d.conv_in.forward(z / self.config.latent_scale));
        for (up, block) in d.ups.iter().zip(&d.blocks) {
            h = block.forward(up.forward(upsample2(h)));
        }
        d.conv_out.forward(silu(d.norm_out.forward(h)))
    }

    /// Video `[B, T, 3, H, W]` → `[B, T, C, h, w]`, frame by frame (causal).
    pub fn encode(&self, video: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = video.dims();
        let z = self.encode_frames(video.reshape([b * t, c, h, w]));
        let [_, zc, zh, zw] = z.dims();
        z.reshape([b, t, zc, zh, zw])
    }

    pub fn decode(&self, latents: Tensor<5>) -> Tensor<5> {
        let [b, t, c, h, w] = latents.dims();
        let x = self.decode_frames(latents.reshape([b * t, c, h, w]));
        let [_, xc, xh, xw] = x.dims();
        x.reshape([b, t, xc, xh, xw])
    }

    /// `L1 + MSE` of the reconstruction of frames `[N, 3, H, W]`.
    pub fn reconstruction_loss(&self, x: Tensor<4>) -> Tensor<1> {
        let r = self.decode_frames(self.encode_frames(x.clone()));
        let d = r - x;
        d.clone().abs().mean() + d.square().mean()
    }
}

/// A checkpoint problem, naming the directory.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct CheckpointError {
    pub path: std::path::PathBuf,
    pub message: String,
}

impl Autoencoder {
    /// Writes `dir/config.json` and `dir/model.safetensors` (burn parameter names).
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        let err = |m: String| CheckpointError {
            path: dir.to_path_buf(),
            message: m,
        };
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
        let tmp = dir.join(".model.safetensors.partial");
        self.save_into(&mut SafetensorsStore::from_file(&tmp))
            .map_err(|e| err(e.to_string()))?;
        std::fs::rename(&tmp, dir.join("model.safetensors")).map_err(|e| err(e.to_string()))?;
        let config = serde_json::to_string_pretty(&self.config).map_err(|e| err(e.to_string()))?;
        std::fs::write(dir.join("config.json"), config + "\n").map_err(|e| err(e.to_string()))
    }

    pub fn load(dir: &Path, device: &Device) -> Result<Autoencoder, CheckpointError> {
        let err = |m: String| CheckpointError {
            path: dir.to_path_buf(),
            message: m,
        };
        let text = std::fs::read_to_string(dir.join("config.json"))
            .map_err(|e| err(format!("config.json: {e}")))?;
        let config: AutoencoderConfig =
            serde_json::from_str(&text).map_err(|e| err(format!("config.json: {e}")))?;
        let mut model = config.init(device);
        let result = model
            .load_from(&mut SafetensorsStore::from_file(
                dir.join("model.safetensors"),
            ))
            .map_err(|e| err(e.to_string()))?;
        if !result.missing.is_empty() || !result.errors.is_empty() {
            return Err(err(format!(
                "weights do not fit: {} missing, {} errors",
                result.missing.len(),
                result.errors.len()
            )));
        }
        Ok(model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_and_causality() {
        let device = Device::flex();
        let ae = AutoencoderConfig {
            channels: vec![8, 8, 16],
            latent_channels: 4,
            latent_scale: 1.0,
        }
        .init(&device);
        let video = Tensor::<5>::random(
            [1, 3, 3, 32, 32],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let z = ae.encode(video.clone());
        assert_eq!(z.dims(), [1, 3, 4, 4, 4]);
        assert_eq!(ae.decode(z.clone()).dims(), [1, 3, 3, 32, 32]);
        // The first frame's latent does not depend on later frames.
        let alone = ae.encode(video.narrow(1, 0, 1));
        let diff = (alone - z.narrow(1, 0, 1)).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "{diff}");
        // Save and load give the same model.
        let dir = std::env::temp_dir().join(format!("wmunit-ae-test-{}", std::process::id()));
        ae.save(&dir).unwrap();
        let back = Autoencoder::load(&dir, &device).unwrap();
        let a = ae.encode(alone_input(&device));
        let b = back.encode(alone_input(&device));
        assert_eq!(a.into_data(), b.into_data());
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn alone_input(device: &Device) -> Tensor<5> {
        Tensor::<5>::ones([1, 1, 3, 32, 32], device) * 0.25
    }
}
