//! The video autoencoder: frames to a latent grid and back, causal in time. Spatial factor
//! `patch · 2^levels` (8× with the default three levels and no patch); temporal factor `T`
//! (`temporal_factor`, 1 by default): a video of `1 + k·T` frames becomes `1 + k` latent frames, as in Cosmos' and Wan's
//! causal video VAEs — the first (conditioning) frame alone, then one latent per group of `T`
//! frames, which depends on that group only.
//!
//! Encoder: `unshuffle(patch) → conv_in → [res → down]×L → res×mid_blocks` per frame; for `T > 1` the group's `T` feature maps,
//! stacked on channels, go through `time_down` (a lone frame is its group repeated `T` times, the
//! causal replicate padding of those VAEs); then `norm·SiLU → conv_out`. The decoder mirrors it:
//! `conv_in`, `time_up` into `T` per-frame maps, then `res×mid_blocks → [up → res]×L → norm·SiLU →
//! conv_out → shuffle(patch)` per frame. A patch `p > 1` moves each `p×p` pixel cell onto
//! channels (space-to-depth) before the first convolution and back after the last, so every
//! convolution runs at `1/p²` of the pixels with wide channels: a matmul-shaped network that
//! trains several times faster on a CPU than one convolving full-resolution maps. `time_down` starts as the mean over the group and `time_up` as a copy to every
//! frame, so a `T > 1` model initialised from a per-frame one (`Autoencoder::load_trunk`) starts
//! where that model is. Frames are in [-1, 1]; latents are scaled by `latent_scale` (their std on
//! the training data) so the diffusion model sees unit-variance latents.

use std::path::Path;

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::store::{ModuleSnapshot, PathFilter, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::nn::{conv2d, group_norm_silu, upsample2};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AutoencoderConfig {
    /// Channels per level; one 2× downsampling per entry.
    pub channels: Vec<usize>,
    pub latent_channels: usize,
    /// Multiplies encoder outputs (and divides decoder inputs); set from data after training.
    #[serde(default = "one")]
    pub latent_scale: f64,
    /// Frames per latent frame after the first (1: every frame coded on its own).
    #[serde(default = "one_frame")]
    pub temporal_factor: usize,
    /// Pixel cell moved onto channels at the input and back at the output (1: none).
    #[serde(default = "one_frame")]
    pub patch: usize,
    /// Residual blocks at the latent resolution, in the encoder and in the decoder.
    #[serde(default = "one_frame")]
    pub mid_blocks: usize,
    /// Channels at the latent resolution when there are no levels (`channels` empty).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<usize>,
}

fn one() -> f64 {
    1.0
}

fn one_frame() -> usize {
    1
}

impl Default for AutoencoderConfig {
    fn default() -> Self {
        AutoencoderConfig {
            channels: vec![32, 64, 128],
            latent_channels: 8,
            latent_scale: 1.0,
            temporal_factor: 1,
            patch: 1,
            mid_blocks: 1,
            width: None,
        }
    }
}

/// Largest accepted temporal factor.
pub const MAX_TEMPORAL_FACTOR: usize = 16;

impl AutoencoderConfig {
    pub fn spatial_factor(&self) -> usize {
        self.patch << self.channels.len()
    }

    /// `(C, h, w)` of the latent of a `height × width` frame (sides multiples of the spatial
    /// factor; [`Autoencoder::check_frame_size`] says so for user input).
    pub fn latent_shape(&self, height: usize, width: usize) -> (usize, usize, usize) {
        let f = self.spatial_factor();
        (self.latent_channels, height / f, width / f)
    }

    /// Channels of the first level (the input convolution's output).
    fn first_width(&self) -> usize {
        self.channels.first().copied().or(self.width).unwrap_or(0)
    }

    /// Channels at the latent resolution.
    fn last_width(&self) -> usize {
        self.channels.last().copied().or(self.width).unwrap_or(0)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.channels.contains(&0) || self.latent_channels == 0 || self.last_width() == 0 {
            return Err(format!(
                "channels {:?}, width {:?} and latent_channels {} must be positive, with at \
                 least one level or a width",
                self.channels, self.width, self.latent_channels
            ));
        }
        if self.width.is_some() && !self.channels.is_empty() {
            return Err(format!(
                "width {:?} is only for a model without levels; channels are {:?}",
                self.width, self.channels
            ));
        }
        if !(1..=16).contains(&self.patch) || !(1..=16).contains(&self.mid_blocks) {
            return Err(format!(
                "patch ({}) and mid_blocks ({}) must be 1 to 16",
                self.patch, self.mid_blocks
            ));
        }
        if self.spatial_factor() > 64 {
            return Err(format!(
                "spatial factor patch·2^levels = {} is above 64",
                self.spatial_factor()
            ));
        }
        if !(1..=MAX_TEMPORAL_FACTOR).contains(&self.temporal_factor) {
            return Err(format!(
                "temporal_factor must be 1 to {MAX_TEMPORAL_FACTOR}, got {}",
                self.temporal_factor
            ));
        }
        Ok(())
    }
}

/// Whether a parameter path is in the temporal layers, whose shapes depend on the grouping.
fn is_temporal(path: &str) -> bool {
    path.contains("time_down") || path.contains("time_up")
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
        let h = conv2d(&self.conv1, group_norm_silu(&self.norm1, x.clone()));
        let h = conv2d(&self.conv2, group_norm_silu(&self.norm2, h));
        let skip = match &self.skip {
            Some(s) => conv2d(s, x),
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
    /// Residual blocks after `mid` (`mid_blocks − 1`).
    pub mid_extra: Vec<ResBlock>,
    /// `T·C → C` over a group's stacked feature maps (`T > 1` only).
    pub time_down: Option<Conv2d>,
    pub norm_out: GroupNorm,
    pub conv_out: Conv2d,
}

#[derive(Module, Debug)]
pub struct Decoder {
    pub conv_in: Conv2d,
    /// `C → T·C`: one feature map per frame of the group (`T > 1` only).
    pub time_up: Option<Conv2d>,
    pub mid: ResBlock,
    /// Residual blocks after `mid` (`mid_blocks − 1`).
    pub mid_extra: Vec<ResBlock>,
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

/// A 3×3 convolution between `T` stacked maps of `c` channels and one (`down`) or back: only the
/// centre tap is set, to the mean over the group (`down`) or a copy to each frame (up).
fn time_conv(c: usize, t: usize, down: bool, device: &Device) -> Conv2d {
    let (i, o) = if down { (t * c, c) } else { (c, t * c) };
    let mut conv = conv3(i, o, 1, device);
    let mut w = vec![0.0f32; o * i * 9];
    for f in 0..t {
        for ch in 0..c {
            let (oc, ic, v) = if down {
                (ch, f * c + ch, 1.0 / t as f32)
            } else {
                (f * c + ch, ch, 1.0)
            };
            w[(oc * i + ic) * 9 + 4] = v;
        }
    }
    conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(w, [o, i, 3, 3]), device));
    conv.bias = conv
        .bias
        .map(|_| Param::from_tensor(Tensor::zeros([o], device)));
    conv
}

impl AutoencoderConfig {
    pub fn init(&self, device: &Device) -> Autoencoder {
        let t = self.temporal_factor;
        let ch = &self.channels;
        let (first, last) = (self.first_width(), self.last_width());
        let pixels = 3 * self.patch * self.patch;
        let extra = |device: &Device| {
            (1..self.mid_blocks)
                .map(|_| ResBlock::new(last, last, device))
                .collect::<Vec<_>>()
        };
        let mut blocks = Vec::new();
        let mut downs = Vec::new();
        let mut prev = first;
        for &c in ch {
            blocks.push(ResBlock::new(prev, c, device));
            downs.push(conv3(c, c, 2, device));
            prev = c;
        }
        let encoder = Encoder {
            conv_in: conv3(pixels, first, 1, device),
            blocks,
            downs,
            mid: ResBlock::new(last, last, device),
            mid_extra: extra(device),
            time_down: (t > 1).then(|| time_conv(last, t, true, device)),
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
            time_up: (t > 1).then(|| time_conv(last, t, false, device)),
            mid: ResBlock::new(last, last, device),
            mid_extra: extra(device),
            ups,
            blocks: dblocks,
            norm_out: norm(first, device),
            conv_out: conv3(first, pixels, 1, device),
        };
        Autoencoder {
            encoder,
            decoder,
            config: self.clone(),
        }
    }
}

impl Autoencoder {
    /// Frames per latent frame after the first.
    pub fn temporal_factor(&self) -> usize {
        self.config.temporal_factor
    }

    /// The per-frame encoder trunk: `[N, 3, H, W]` → `[N, C, h, w]` features.
    fn encode_trunk(&self, x: Tensor<4>) -> Tensor<4> {
        let e = &self.encoder;
        let mut h = conv2d(&e.conv_in, space_to_depth(x, self.config.patch));
        for (block, down) in e.blocks.iter().zip(&e.downs) {
            h = conv2d(down, block.forward(h));
        }
        e.mid_extra
            .iter()
            .fold(e.mid.forward(h), |h, b| b.forward(h))
    }

    /// Features `[N, C, h, w]` (one map per latent) → scaled latents.
    fn encode_head(&self, h: Tensor<4>) -> Tensor<4> {
        let e = &self.encoder;
        conv2d(&e.conv_out, group_norm_silu(&e.norm_out, h)) * self.config.latent_scale
    }

    /// Single frames `[N, 3, H, W]` in [-1, 1] → scaled latents `[N, C, H/f, W/f]`, each frame
    /// alone (how a conditioning frame is encoded).
    pub fn encode_frames(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.encode_trunk(x);
        let t = self.temporal_factor();
        let h = match &self.encoder.time_down {
            Some(down) => conv2d(down, Tensor::cat(vec![h; t], 1)),
            None => h,
        };
        self.encode_head(h)
    }

    /// Groups of `T` consecutive frames `[N·T, 3, H, W]` (frame-major within a group) → one
    /// latent per group `[N, C, H/f, W/f]`.
    pub fn encode_groups(&self, x: Tensor<4>) -> Tensor<4> {
        let t = self.temporal_factor();
        let [n, ..] = x.dims();
        debug_assert!(n.is_multiple_of(t));
        let h = self.encode_trunk(x);
        let h = match &self.encoder.time_down {
            Some(down) => {
                let [_, c, lh, lw] = h.dims();
                conv2d(down, h.reshape([n / t, t * c, lh, lw]))
            }
            None => h,
        };
        self.encode_head(h)
    }

    /// The latent of every group of `T` consecutive frames of `x [L, 3, H, W]` (`L ≥ T`):
    /// `[L − T + 1, C, h, w]`, row `i` coding frames `i .. i + T`. The trunk runs once per frame.
    pub fn encode_windows(&self, x: Tensor<4>) -> Tensor<4> {
        let t = self.temporal_factor();
        let [l, ..] = x.dims();
        assert!(l >= t, "{l} frames, groups of {t}");
        let h = self.encode_trunk(x);
        let h = match &self.encoder.time_down {
            Some(down) => {
                let windows = l - t + 1;
                let stacked = (0..t).map(|j| h.clone().narrow(0, j, windows)).collect();
                conv2d(down, Tensor::cat(stacked, 1))
            }
            None => h,
        };
        self.encode_head(h)
    }

    /// Scaled latents `[N, C, h, w]` → `T` frames each, `[N·T, 3, h·f, w·f]` (about [-1, 1]).
    pub fn decode_frames(&self, z: Tensor<4>) -> Tensor<4> {
        let d = &self.decoder;
        let mut h = conv2d(&d.conv_in, z / self.config.latent_scale);
        if let Some(up) = &d.time_up {
            let t = self.temporal_factor();
            let [n, c, lh, lw] = h.dims();
            h = conv2d(up, h).reshape([n * t, c, lh, lw]);
        }
        let mut h = d
            .mid_extra
            .iter()
            .fold(d.mid.forward(h), |h, b| b.forward(h));
        for (up, block) in d.ups.iter().zip(&d.blocks) {
            h = block.forward(conv2d(up, upsample2(h)));
        }
        let cells = conv2d(&d.conv_out, group_norm_silu(&d.norm_out, h));
        depth_to_space(cells, self.config.patch)
    }

    /// Video `[B, 1 + k·T, 3, H, W]` → `[B, 1 + k, C, h, w]`: the first frame alone, then one
    /// latent per group of `T` frames (causal: no latent depends on a later frame).
    pub fn encode(&self, video: Tensor<5>) -> Tensor<5> {
        let [b, frames, c, h, w] = video.dims();
        let t = self.temporal_factor();
        assert!(
            frames >= 1 && (frames - 1).is_multiple_of(t),
            "a video of 1 + k·{t} frames, got {frames}"
        );
        let k = (frames - 1) / t;
        let first = self.encode_frames(video.clone().narrow(1, 0, 1).reshape([b, c, h, w]));
        let [_, zc, zh, zw] = first.dims();
        let first = first.reshape([b, 1, zc, zh, zw]);
        if k == 0 {
            return first;
        }
        let rest = self
            .encode_groups(video.narrow(1, 1, k * t).reshape([b * k * t, c, h, w]))
            .reshape([b, k, zc, zh, zw]);
        Tensor::cat(vec![first, rest], 1)
    }

    /// Latents `[B, L, C, h, w]` of groups → frames `[B, L·T, 3, H, W]`.
    pub fn decode(&self, latents: Tensor<5>) -> Tensor<5> {
        let [b, l, c, h, w] = latents.dims();
        let x = self.decode_frames(latents.reshape([b * l, c, h, w]));
        let [n, xc, xh, xw] = x.dims();
        x.reshape([b, n / b, xc, xh, xw])
    }

    /// `L1 + MSE` of the reconstruction of frames `x [N·T, 3, H, W]` coded as groups of `T`,
    /// each pixel weighted by `weights [N·T, 1, H, W]` where given (e.g. up on the pixels that
    /// move, which are a few percent of a tabletop frame and otherwise lose to the background).
    pub fn reconstruction_loss(&self, x: Tensor<4>, weights: Option<Tensor<4>>) -> Tensor<1> {
        let r = self.decode_frames(self.encode_groups(x.clone()));
        weighted_l1_mse(r - x, weights)
    }

    /// The same for single frames `[N, 3, H, W]`, each coded alone (a conditioning frame) and
    /// compared with every one of the `T` frames decoded from it.
    pub fn single_frame_loss(&self, x: Tensor<4>, weights: Option<Tensor<4>>) -> Tensor<1> {
        let t = self.temporal_factor();
        let repeat = |x: Tensor<4>| {
            let [n, c, h, w] = x.dims();
            x.reshape([n, 1, c, h, w])
                .expand([n, t, c, h, w])
                .reshape([n * t, c, h, w])
        };
        let r = self.decode_frames(self.encode_frames(x.clone()));
        weighted_l1_mse(r - repeat(x), weights.map(repeat))
    }
}

/// `mean(w·|d|) + mean(w·d²)` over every element (`w` broadcast over channels; 1 without it).
fn weighted_l1_mse(d: Tensor<4>, weights: Option<Tensor<4>>) -> Tensor<1> {
    let (abs, sq) = (d.clone().abs(), d.square());
    match weights {
        Some(w) => {
            let w = w.expand(abs.dims());
            (abs * w.clone()).mean() + (sq * w).mean()
        }
        None => abs.mean() + sq.mean(),
    }
}

/// `[N, C, H, W]` → `[N, C·p², H/p, W/p]`: each `p×p` cell's pixels onto channels, channel-major
/// (`c·p² + dy·p + dx`).
fn space_to_depth(x: Tensor<4>, p: usize) -> Tensor<4> {
    if p == 1 {
        return x;
    }
    let [n, c, h, w] = x.dims();
    x.reshape([n, c, h / p, p, w / p, p]) // (n, c, y, dy, x, dx)
        .permute([0, 1, 3, 5, 2, 4]) // (n, c, dy, dx, y, x)
        .reshape([n, c * p * p, h / p, w / p])
}

/// The inverse of [`space_to_depth`].
fn depth_to_space(x: Tensor<4>, p: usize) -> Tensor<4> {
    if p == 1 {
        return x;
    }
    let [n, cp, h, w] = x.dims();
    let c = cp / (p * p);
    x.reshape([n, c, p, p, h, w]) // (n, c, dy, dx, y, x)
        .permute([0, 1, 4, 2, 5, 3]) // (n, c, y, dy, x, dx)
        .reshape([n, c, h * p, w * p])
}

impl Autoencoder {
    /// Checks that frames of `height × width` (with `channels` colour channels) fit this model.
    pub fn check_frame_size(
        &self,
        width: usize,
        height: usize,
        channels: usize,
    ) -> Result<(), String> {
        let f = self.config.spatial_factor();
        if channels != 3 {
            return Err(format!("frames must be RGB (3 channels), got {channels}"));
        }
        if width == 0 || height == 0 || !width.is_multiple_of(f) || !height.is_multiple_of(f) {
            return Err(format!(
                "frames of {width}x{height} (width x height) do not fit: both sides must be \
                 positive multiples of the spatial factor {f}"
            ));
        }
        Ok(())
    }

    /// Checks that a video of `frames` frames can be coded (the first alone, then groups of `T`).
    pub fn check_frame_count(&self, frames: usize) -> Result<(), String> {
        let t = self.temporal_factor();
        if frames == 0 || !(frames - 1).is_multiple_of(t) {
            return Err(format!(
                "{frames} frames cannot be coded: this model codes the first frame alone, then \
                 groups of {t} (1 + k·{t} frames, e.g. {} or {})",
                1 + t,
                1 + 2 * t
            ));
        }
        Ok(())
    }
}

/// A checkpoint problem, naming the directory.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct CheckpointError {
    pub path: std::path::PathBuf,
    pub message: String,
}

impl AutoencoderConfig {
    /// `dir/config.json`, parsed and validated.
    pub fn read(dir: &Path) -> Result<AutoencoderConfig, CheckpointError> {
        let err = |m: String| CheckpointError {
            path: dir.to_path_buf(),
            message: format!("config.json: {m}"),
        };
        let text =
            std::fs::read_to_string(dir.join("config.json")).map_err(|e| err(e.to_string()))?;
        let config: AutoencoderConfig =
            serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        config.validate().map_err(err)?;
        Ok(config)
    }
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
        crate::canonical_safetensors::canonicalise(&tmp).map_err(|e| err(e.to_string()))?;
        std::fs::rename(&tmp, dir.join("model.safetensors")).map_err(|e| err(e.to_string()))?;
        let config = serde_json::to_string_pretty(&self.config).map_err(|e| err(e.to_string()))?;
        std::fs::write(dir.join("config.json"), config + "\n").map_err(|e| err(e.to_string()))
    }

    pub fn load(dir: &Path, device: &Device) -> Result<Autoencoder, CheckpointError> {
        let err = |m: String| CheckpointError {
            path: dir.to_path_buf(),
            message: m,
        };
        if !dir.is_dir() {
            return Err(err(
                "not an autoencoder checkpoint directory (expected config.json and \
                 model.safetensors in it)"
                    .into(),
            ));
        }
        let config = AutoencoderConfig::read(dir)?;
        let weights = dir.join("model.safetensors");
        if !weights.is_file() {
            return Err(err(
                "model.safetensors: missing (the weights of config.json)".into(),
            ));
        }
        let mut model = config.init(device);
        let result = model
            .load_from(&mut SafetensorsStore::from_file(weights))
            .map_err(|e| err(format!("model.safetensors: {e}")))?;
        if !result.missing.is_empty() || !result.errors.is_empty() {
            return Err(err(format!(
                "weights do not fit: {} missing, {} errors",
                result.missing.len(),
                result.errors.len()
            )));
        }
        Ok(model)
    }

    /// A new model of `config` whose shared layers (everything but `time_down`/`time_up`) come
    /// from the checkpoint in `dir`, e.g. a `T > 1` autoencoder started from a per-frame one, or
    /// one of another `T` (its temporal layers, of another shape, are left at their start: the
    /// mean over the group and the copy to every frame). With the same `T` they are loaded too.
    /// The checkpoint's channels must equal `config`'s.
    pub fn load_trunk(
        dir: &Path,
        config: &AutoencoderConfig,
        device: &Device,
    ) -> Result<Autoencoder, CheckpointError> {
        let err = |m: String| CheckpointError {
            path: dir.to_path_buf(),
            message: m,
        };
        config.validate().map_err(err)?;
        let source = Autoencoder::load(dir, device)?;
        let trunk = |c: &AutoencoderConfig| {
            (
                c.channels.clone(),
                c.latent_channels,
                c.patch,
                c.mid_blocks,
                c.width,
            )
        };
        if trunk(&source.config) != trunk(config) {
            return Err(err(format!(
                "channels {:?} with {} latent channels, the new model has {:?} with {}",
                source.config.channels,
                source.config.latent_channels,
                config.channels,
                config.latent_channels
            )));
        }
        let mut model = config.init(device);
        let mut store =
            SafetensorsStore::from_file(dir.join("model.safetensors")).allow_partial(true);
        if source.config.temporal_factor != config.temporal_factor {
            store = store.filter(PathFilter::new().with_predicate(|path, _| !is_temporal(path)));
        }
        let result = model
            .load_from(&mut store)
            .map_err(|e| err(e.to_string()))?;
        let foreign = result
            .missing
            .iter()
            .map(|(path, _)| path)
            .chain(&result.unused)
            .find(|p| !is_temporal(p));
        if let Some(p) = foreign {
            return Err(err(format!("weights do not fit: {p}")));
        }
        if !result.errors.is_empty() {
            return Err(err(format!(
                "weights do not fit: {} errors (a different temporal layer?)",
                result.errors.len()
            )));
        }
        Ok(model)
    }

    /// The same model with `latent_channels` (more than its own) latent channels: the
    /// encoder's new output channels start at a fresh initialisation and the decoder's weights
    /// on them at zero, so the wider model reconstructs exactly as this one until training
    /// gives the new channels a use (the gradient reaches the decoder's zero weights first).
    pub fn widen_latent(
        self,
        latent_channels: usize,
        device: &Device,
    ) -> Result<Autoencoder, String> {
        let old = self.config.latent_channels;
        if latent_channels <= old {
            return Err(format!(
                "widening to {latent_channels} latent channels: the model has {old} already"
            ));
        }
        let extra = latent_channels - old;
        let Autoencoder {
            mut encoder,
            mut decoder,
            mut config,
        } = self;
        let last = config.last_width();
        let fresh = conv3(last, extra, 1, device);
        let out = encoder.conv_out;
        encoder.conv_out = Conv2d {
            weight: Param::from_tensor(
                Tensor::cat(vec![out.weight.val(), fresh.weight.val()], 0).detach(),
            ),
            bias: out
                .bias
                .zip(fresh.bias)
                .map(|(a, b)| Param::from_tensor(Tensor::cat(vec![a.val(), b.val()], 0).detach())),
            ..out
        };
        let into = decoder.conv_in;
        decoder.conv_in = Conv2d {
            weight: Param::from_tensor(
                Tensor::cat(
                    vec![
                        into.weight.val(),
                        Tensor::zeros([last, extra, 3, 3], device),
                    ],
                    1,
                )
                .detach(),
            ),
            ..into
        };
        config.latent_channels = latent_channels;
        Ok(Autoencoder {
            encoder,
            decoder,
            config,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_and_causality() {
        let device = Device::flex();
        let ae = small(1).init(&device);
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

    fn small(temporal_factor: usize) -> AutoencoderConfig {
        AutoencoderConfig {
            channels: vec![8, 8, 16],
            latent_channels: 4,
            temporal_factor,
            ..AutoencoderConfig::default()
        }
    }

    fn max_abs(a: Tensor<5>, b: Tensor<5>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn temporal_groups_are_causal_and_start_from_a_per_frame_model() {
        let device = Device::flex();
        let per_frame = small(1).init(&device);
        let dir = std::env::temp_dir().join(format!("wmunit-ae-t4-{}", std::process::id()));
        per_frame.save(&dir).unwrap();
        let ae = Autoencoder::load_trunk(&dir, &small(4), &device).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let video = Tensor::<5>::random(
            [2, 9, 3, 32, 32],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        // 1 + 2·4 frames → 1 + 2 latents; each latent decodes to 4 frames.
        let z = ae.encode(video.clone());
        assert_eq!(z.dims(), [2, 3, 4, 4, 4]);
        assert_eq!(
            ae.decode(z.clone().narrow(1, 1, 2)).dims(),
            [2, 8, 3, 32, 32]
        );
        // Causal: changing the second group changes neither the first frame's latent nor the
        // first group's, and does change its own.
        let changed = Tensor::cat(
            vec![
                video.clone().narrow(1, 0, 5),
                video.clone().narrow(1, 5, 4) * 0.5,
            ],
            1,
        );
        let z2 = ae.encode(changed);
        assert!(max_abs(z.clone().narrow(1, 0, 2), z2.clone().narrow(1, 0, 2)) < 1e-5);
        assert!(max_abs(z.clone().narrow(1, 2, 1), z2.narrow(1, 2, 1)) > 1e-3);
        // Every window of 4 frames at once: windows 1 and 5 are the two groups above.
        let frames = video.clone().narrow(0, 0, 1).reshape([9, 3, 32, 32]);
        let windows = ae.encode_windows(frames);
        assert_eq!(windows.dims(), [6, 4, 4, 4]);
        let [_, _, c, h, w] = z.dims();
        for (window, group) in [(1, 1), (5, 2)] {
            let a = windows
                .clone()
                .narrow(0, window, 1)
                .reshape([1, 1, c, h, w]);
            let b = z.clone().narrow(0, 0, 1).narrow(1, group, 1);
            assert!(max_abs(a, b) < 1e-5);
        }
        // Initialised from the per-frame model: a lone frame gets that model's latent, a group
        // the mean of its frames' features (before the output head), and decoding copies the
        // per-frame model's decoded frame to all 4.
        let first = video.clone().narrow(1, 0, 1);
        assert!(max_abs(ae.encode(first.clone()), per_frame.encode(first.clone())) < 1e-5);
        let lone = per_frame.encode(first);
        let four = ae.decode(lone.clone());
        let once = per_frame.decode(lone);
        for f in 0..4 {
            assert!(max_abs(four.clone().narrow(1, f, 1), once.clone()) < 1e-5);
        }
        // A checkpoint with other channels is refused, naming the mismatch.
        per_frame.save(&dir).unwrap();
        let mut other = small(4);
        other.channels = vec![8, 16, 16];
        let e = Autoencoder::load_trunk(&dir, &other, &device).unwrap_err();
        assert!(e.to_string().contains("channels"), "{e}");
        // A T = 2 model from this T = 4 one: the trunk is loaded (a lone frame codes as the
        // per-frame model started from the same checkpoint does), the temporal layers, of
        // another shape, start as the mean and the copy.
        ae.save(&dir).unwrap();
        let two = Autoencoder::load_trunk(&dir, &small(2), &device).unwrap();
        let one = Autoencoder::load_trunk(&dir, &small(1), &device).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let first = video.clone().narrow(1, 0, 1);
        assert!(max_abs(two.encode(first.clone()), one.encode(first.clone())) < 1e-5);
        assert!(
            max_abs(
                two.encode(first.clone()),
                small(2).init(&device).encode(first)
            ) > 1e-3
        );
        assert_eq!(two.encode(video.narrow(1, 0, 5)).dims(), [2, 3, 4, 4, 4]);
    }

    #[test]
    fn widening_the_latent_keeps_the_reconstruction_and_trains_the_new_channels() {
        // On an autodiff device, so the same model also takes a training step below.
        let device = Device::flex().autodiff();
        let ae = small(4).init(&device);
        let video = Tensor::<5>::random(
            [1, 5, 3, 32, 32],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let z = ae.encode(video.clone());
        let before = ae.decode(z.clone());
        let wide = ae.clone().widen_latent(6, &device).unwrap();
        assert_eq!(wide.config.latent_channels, 6);
        let zw = wide.encode(video.clone());
        assert_eq!(zw.dims(), [1, 2, 6, 4, 4]);
        // The old channels are the old latents; the new ones carry something (fresh weights).
        assert!(max_abs(zw.clone().narrow(2, 0, 4), z) < 1e-6);
        assert!(zw.clone().narrow(2, 4, 2).abs().max().into_scalar::<f32>() > 1e-4);
        let d = max_abs(wide.decode(zw), before);
        assert!(d < 1e-5, "{d}");
        // One training step moves the decoder's weights on the new channels off zero.
        let frames = video.narrow(1, 1, 4).reshape([4, 3, 32, 32]);
        let loss = wide.reconstruction_loss(frames, None);
        let grads = loss.backward();
        let g = wide.decoder.conv_in.weight.grad(&grads).unwrap();
        let [o, _, kh, kw] = g.dims();
        let new = g
            .slice([0..o, 4..6, 0..kh, 0..kw])
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(
            new > 0.0,
            "no gradient on the new channels' decoder weights"
        );
        // Not wider: refused, naming both counts.
        let e = ae.widen_latent(4, &device).unwrap_err();
        assert!(e.contains('4') && e.contains("already"), "{e}");
    }

    #[test]
    fn patch_models_code_cells_on_channels_and_old_configs_still_load() {
        let device = Device::flex();
        let x = Tensor::<4>::random([2, 3, 8, 12], burn::tensor::Distribution::Default, &device);
        let cells = space_to_depth(x.clone(), 4);
        assert_eq!(cells.dims(), [2, 48, 2, 3]);
        // Channel c·16 + dy·4 + dx of cell (y, x) is pixel (4y + dy, 4x + dx) of channel c.
        let v = |t: Tensor<4>, i: [usize; 4]| {
            t.slice([
                i[0]..i[0] + 1,
                i[1]..i[1] + 1,
                i[2]..i[2] + 1,
                i[3]..i[3] + 1,
            ])
            .into_scalar::<f32>()
        };
        assert_eq!(
            v(cells.clone(), [1, 2 * 16 + 3 * 4 + 1, 1, 2]),
            v(x.clone(), [1, 2, 7, 9])
        );
        assert_eq!(max_abs4(depth_to_space(cells, 4), x), 0.0);

        let config = AutoencoderConfig {
            channels: vec![],
            width: Some(16),
            patch: 4,
            mid_blocks: 2,
            latent_channels: 4,
            temporal_factor: 4,
            ..AutoencoderConfig::default()
        };
        assert_eq!(config.spatial_factor(), 4);
        let ae = config.init(&device);
        assert_eq!(ae.encoder.mid_extra.len(), 1);
        let video = Tensor::<5>::random(
            [1, 5, 3, 16, 8],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let z = ae.encode(video.clone());
        assert_eq!(z.dims(), [1, 2, 4, 4, 2]);
        assert_eq!(ae.decode(z).dims(), [1, 8, 3, 16, 8]);
        // The CPU kernels (plain device) and burn's ops (autodiff device) agree.
        let trained = config.init(&device.clone().autodiff()).valid();
        let frames = video.narrow(1, 1, 4).reshape([4, 3, 16, 8]);
        let a = trained.decode_frames(trained.encode_groups(frames.clone()));
        let on_burn = {
            let ad = device.clone().autodiff();
            let copy = Autoencoder::load(&save_tmp(&trained, "patch"), &ad).unwrap();
            copy.decode_frames(copy.encode_groups(Tensor::from_data(frames.into_data(), &ad)))
        };
        assert!(max_abs4(a, Tensor::from_data(on_burn.into_data(), &device)) < 1e-4);

        // A checkpoint config written before patch models existed reads as before.
        let old: AutoencoderConfig = serde_json::from_str(
            r#"{"channels":[32,64,128],"latent_channels":8,"latent_scale":0.5,"temporal_factor":4}"#,
        )
        .unwrap();
        assert_eq!((old.patch, old.mid_blocks, old.width), (1, 1, None));
        assert_eq!(old.spatial_factor(), 8);
        let bad = AutoencoderConfig {
            width: None,
            ..config.clone()
        };
        assert!(bad.validate().unwrap_err().contains("width"));
    }

    #[test]
    fn loading_names_the_missing_file() {
        let device = Device::flex();
        let dir = std::env::temp_dir().join(format!("wmunit-ae-missing-{}", std::process::id()));
        let e = Autoencoder::load(&dir, &device).unwrap_err().to_string();
        assert!(e.contains("config.json and model.safetensors"), "{e}");
        small(1).init(&device).save(&dir).unwrap();
        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        let e = Autoencoder::load(&dir, &device).unwrap_err().to_string();
        assert!(e.contains("model.safetensors: missing"), "{e}");
        std::fs::remove_file(dir.join("config.json")).unwrap();
        let e = Autoencoder::load(&dir, &device).unwrap_err().to_string();
        assert!(e.contains("config.json"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn max_abs4(a: Tensor<4>, b: Tensor<4>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    fn save_tmp(ae: &Autoencoder, name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("wmunit-ae-{name}-{}", std::process::id()));
        ae.save(&dir).unwrap();
        dir
    }

    fn alone_input(device: &Device) -> Tensor<5> {
        Tensor::<5>::ones([1, 1, 3, 32, 32], device) * 0.25
    }
}
