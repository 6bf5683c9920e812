//! The latent video diffusion transformer. Latents `[B, T, C, h, w]` are cut into `p×p` patches,
//! one token per (frame, patch), with 3-D rotary positions over (t, y, x). Each block is
//!
//! ```text
//! x += g₁ · SelfAttn(modulate(LN(x), β₁, γ₁))       (AdaLN-Zero, per frame)
//! x += CrossAttn(LN(x), MLP(condition tokens))       (modes with condition tokens)
//! x += g₂ · MLP(modulate(LN(x), β₂, γ₂))
//! ```
//!
//! where `(β, γ, g)` come from the frame's embedding `e_t = MLP(sin(τ_t)) [+ MLP(raw_t)]`.
//! Times are per frame, so the clean conditioning frame carries τ = 1 while the others carry the
//! sample's noise level. The modulation and output layers start at zero (AdaLN-Zero): an
//! untrained model predicts zero velocity.

use burn::module::{Module, ModuleMapper, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::error::WmError;
use super::ridge::ReducedRank;
use crate::nn::{Attention, Rope, gelu, silu};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DitConfig {
    pub latent_channels: usize,
    /// Spatial patch size (tokens per frame: `(h/p)·(w/p)`).
    pub patch: usize,
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    #[serde(default = "four")]
    pub mlp_ratio: usize,
    /// Width of the cross-attention condition tokens; 0 = no cross-attention.
    pub context_dim: usize,
    /// Width of the per-frame condition vectors added to the time embedding; 0 = none.
    pub frame_cond_dim: usize,
    #[serde(default = "theta")]
    pub rope_theta: f64,
    /// Every frame's tokens also get the context frame's patch at the same place, through its
    /// own linear map (channel concatenation of the context, as DIAMOND stacks its past frames):
    /// copying what does not move becomes a local map instead of something attention must learn.
    /// Frame 0 of the input is the context.
    #[serde(default)]
    pub context_input: bool,
    /// Every token also gets its absolute (frame, row, column) position: fixed sinusoidal
    /// features through a zero-initialised linear map. RoPE alone only tells attention relative
    /// offsets, so on a plain table a token cannot know where the arm that the actions place
    /// should be drawn, nor a frame which of the chunk's actions is its own; Cosmos adds
    /// absolute embeddings beside its RoPE for the same reason. Zero-initialised, so adding it
    /// to a trained checkpoint (`train wm --init`) starts from the same function.
    #[serde(default)]
    pub position_input: bool,
    /// Width of the condition readout (0 = none): a linear head on each frame's condition
    /// embedding `MLP(c_t)`, trained to predict that frame's latent change from the context
    /// (`wm::train::readout_losses`). Training only; rollouts never read it. The flow loss
    /// reaches the condition MLP through every block's modulation, a weak and noisy signal for
    /// a wide input such as UniT's 1024 features; the readout gives it a direct one that says
    /// what of the condition shows in the video.
    #[serde(default)]
    pub readout_dim: usize,
    /// Width of the condition bottleneck (0 = none): the per-frame condition passes through a
    /// linear map to this many values before the condition MLP, and the readout, if any, reads
    /// them instead of the embedding. Trained with the readout, the DiT then sees a wide input
    /// such as UniT's 1024 features only through the few directions that predict the frame's
    /// actions, as `raw` sees its actions. The kernel folds the map into the MLP's first layer.
    #[serde(default)]
    pub cond_bottleneck: usize,
    /// Octaves of sinusoidal features of the per-frame condition (0 = its values only): each
    /// value `c` is read with `sin(2^k·π·c)` and `cos(2^k·π·c) − 1`, k < this, beside it, so the
    /// condition MLP can resolve small differences of pose, which a ReLU-like MLP of the plain
    /// values learns slowly (spectral bias; NeRF's positional encoding). Added to a trained
    /// checkpoint ([`Dit::with_fourier`]) the new features start unread.
    #[serde(default)]
    pub frame_cond_fourier: usize,
    /// Width of the condition map (0 = none): every token also gets
    /// `W·((A·pos_i + a) ⊙ (B·c_t + b))`, a product of its absolute position's features and its
    /// frame's condition embedding. AdaLN gives every token of a frame the same shift and scale,
    /// so where the actions put the effector must be worked out by the blocks from those and
    /// RoPE; the product is a learned kernel between a token's place and the condition (with
    /// sinusoidal position features, `cos ω(i − p)` is exactly such a product), so a token can
    /// read "the effector is here" directly. `W` starts at zero, so adding the map to a trained
    /// checkpoint (`train wm --init --cond-map K`) starts from the same function.
    #[serde(default)]
    pub cond_map: usize,
}

fn four() -> usize {
    4
}
fn theta() -> f64 {
    10_000.0
}

pub use wmunit_kernels::dit::{POSITION_FEATURES, TIME_FEATURES};

/// The layer norms' ε.
pub const NORM_EPS: f64 = 1e-6;

#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    fn new(i: usize, h: usize, o: usize, device: &Device) -> Mlp {
        Mlp {
            fc1: LinearConfig::new(i, h).init(device),
            fc2: LinearConfig::new(h, o).init(device),
        }
    }
    fn gelu(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(gelu(self.fc1.forward(x)))
    }
    fn silu(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(silu(self.fc1.forward(x)))
    }
}

#[derive(Module, Debug)]
pub struct DitBlock {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub norm_cross: Option<LayerNorm>,
    pub cross: Option<Attention>,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    /// `e_t → (β₁, γ₁, g₁, β₂, γ₂, g₂)`, zero-initialised.
    pub modulation: Linear,
}

/// The condition map ([`DitConfig::cond_map`]): `W·((A·pos + a) ⊙ (B·e + b))`.
#[derive(Module, Debug)]
pub struct CondMap {
    /// `A`: the tokens' position features ([`POSITION_FEATURES`]) → the map's width.
    pub position: Linear,
    /// `B`: a frame's condition embedding → the map's width.
    pub condition: Linear,
    /// `W`: the map's width → the tokens, zero-initialised.
    pub out: Linear,
}

impl CondMap {
    /// `[B, t·hp·wp, D]`: each token's term from its position features `pos [t·hp·wp, P]`
    /// ([`position_features`]) and its frame's condition embedding `e [B, t, D]`.
    fn forward(&self, pos: Tensor<2>, e: Tensor<3>, [t, hp, wp]: [usize; 3]) -> Tensor<3> {
        let [b, _, _] = e.dims();
        let hw = hp * wp;
        let k = self.position.weight.dims()[1];
        let at = self.position.forward(pos).reshape([1, t, hw, k]);
        let by = self.condition.forward(e).unsqueeze_dim::<4>(2);
        self.out.forward((at * by).reshape([b, t * hw, k]))
    }
}

/// The tokens' position features `[t·hp·wp, P]` for a grid of `t` frames of `hp × wp` tokens.
fn position_features([t, hp, wp]: [usize; 3], device: &Device) -> Tensor<2> {
    let features = wmunit_kernels::dit::position_features(t, hp, wp);
    Tensor::from_data(
        TensorData::new(features, [t * hp * wp, POSITION_FEATURES]),
        device,
    )
}

#[derive(Module, Debug)]
pub struct Dit {
    pub patch_in: Linear,
    /// The context frame's patches → every frame's tokens ([`DitConfig::context_input`]).
    pub context_in: Option<Linear>,
    /// Absolute token positions → every token ([`DitConfig::position_input`]).
    pub position_in: Option<Linear>,
    pub time_embed: Mlp,
    /// The per-frame condition → the bottleneck ([`DitConfig::cond_bottleneck`]).
    pub bottleneck: Option<Linear>,
    pub frame_embed: Option<Mlp>,
    /// The bottleneck, or without one the frame condition embedding → the readout target
    /// ([`DitConfig::readout_dim`]).
    pub readout: Option<Linear>,
    /// Condition embedding × token position → every token ([`DitConfig::cond_map`]).
    pub cond_map: Option<CondMap>,
    pub context_embed: Option<Mlp>,
    pub blocks: Vec<DitBlock>,
    pub norm_out: LayerNorm,
    pub modulation_out: Linear,
    pub patch_out: Linear,
    #[module(skip)]
    pub config: DitConfig,
}

/// What the network is conditioned on besides the noisy latents and the times.
#[derive(Debug, Clone, Default)]
pub struct DitCondition {
    /// `[B, N, context_dim]`, attended to by every block.
    pub context: Option<Tensor<3>>,
    /// `[B, T, frame_cond_dim]`, added to each frame's time embedding.
    pub per_frame: Option<Tensor<3>>,
}

fn zero_linear(i: usize, o: usize, device: &Device) -> Linear {
    LinearConfig::new(i, o)
        .with_initializer(Initializer::Zeros)
        .init(device)
}

fn norm(d: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(d).with_epsilon(NORM_EPS).init(device)
}

impl DitConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.patch == 0 || self.hidden == 0 || self.depth == 0 || self.heads == 0 {
            return Err("patch, hidden, depth and heads must be positive".into());
        }
        if !self.hidden.is_multiple_of(self.heads) || !(self.hidden / self.heads).is_multiple_of(2)
        {
            return Err(format!(
                "hidden {} must split into {} heads of even width",
                self.hidden, self.heads
            ));
        }
        if self.cond_bottleneck > 0 && self.frame_cond_dim == 0 {
            return Err(format!(
                "a condition bottleneck of {} needs a per-frame condition (frame_cond_dim 0)",
                self.cond_bottleneck
            ));
        }
        if self.cond_map > 0 && self.frame_cond_dim == 0 {
            return Err(format!(
                "a condition map of {} needs a per-frame condition (frame_cond_dim 0)",
                self.cond_map
            ));
        }
        Ok(())
    }

    /// The condition MLP's input width: the bottleneck's, or the per-frame condition's.
    fn frame_embed_input(&self) -> usize {
        if self.cond_bottleneck > 0 {
            self.cond_bottleneck
        } else {
            self.frame_cond_input()
        }
    }

    /// Width of the per-frame condition as the network's first layer reads it: its values and
    /// their [`DitConfig::frame_cond_fourier`] features.
    pub fn frame_cond_input(&self) -> usize {
        self.frame_cond_dim * (1 + 2 * self.frame_cond_fourier)
    }

    pub fn patch_dim(&self) -> usize {
        self.latent_channels * self.patch * self.patch
    }

    /// A fresh block: its modulation at zero, so its gated branches start closed (AdaLN-Zero).
    fn block(&self, device: &Device) -> DitBlock {
        let d = self.hidden;
        DitBlock {
            norm1: norm(d, device),
            attn: Attention::init(d, d, self.heads, device),
            norm_cross: (self.context_dim > 0).then(|| norm(d, device)),
            cross: (self.context_dim > 0).then(|| Attention::init(d, d, self.heads, device)),
            norm2: norm(d, device),
            mlp: Mlp::new(d, d * self.mlp_ratio, d, device),
            modulation: zero_linear(d, 6 * d, device),
        }
    }

    pub fn init(&self, device: &Device) -> Dit {
        let d = self.hidden;
        Dit {
            patch_in: LinearConfig::new(self.patch_dim(), d).init(device),
            context_in: self
                .context_input
                .then(|| LinearConfig::new(self.patch_dim(), d).init(device)),
            position_in: self
                .position_input
                .then(|| zero_linear(POSITION_FEATURES, d, device)),
            time_embed: Mlp::new(TIME_FEATURES, d, d, device),
            bottleneck: (self.frame_cond_dim > 0 && self.cond_bottleneck > 0).then(|| {
                LinearConfig::new(self.frame_cond_input(), self.cond_bottleneck).init(device)
            }),
            frame_embed: (self.frame_cond_dim > 0)
                .then(|| Mlp::new(self.frame_embed_input(), d, d, device)),
            readout: (self.frame_cond_dim > 0 && self.readout_dim > 0).then(|| {
                let from = if self.cond_bottleneck > 0 {
                    self.cond_bottleneck
                } else {
                    d
                };
                LinearConfig::new(from, self.readout_dim).init(device)
            }),
            cond_map: (self.frame_cond_dim > 0 && self.cond_map > 0).then(|| CondMap {
                position: LinearConfig::new(POSITION_FEATURES, self.cond_map).init(device),
                condition: LinearConfig::new(d, self.cond_map).init(device),
                out: zero_linear(self.cond_map, d, device),
            }),
            context_embed: (self.context_dim > 0).then(|| Mlp::new(self.context_dim, d, d, device)),
            blocks: (0..self.depth).map(|_| self.block(device)).collect(),
            norm_out: norm(d, device),
            modulation_out: zero_linear(d, 2 * d, device),
            patch_out: zero_linear(d, self.patch_dim(), device),
            config: self.clone(),
        }
    }

    /// Multiply-accumulates of one forward pass in the linear layers and attention products
    /// (the DiT's matmuls), for `b` samples of `t` frames of `h×w` latents with `n` condition tokens.
    pub fn forward_macs(&self, b: usize, t: usize, h: usize, w: usize, n: usize) -> u64 {
        let d = self.hidden as u64;
        let s = (t * (h / self.patch) * (w / self.patch)) as u64;
        let (n, t) = (n as u64, t as u64);
        let r = self.mlp_ratio as u64;
        let mut per_block = s * (4 * d * d + 2 * r * d * d) + 2 * s * s * d + t * 6 * d * d;
        if self.context_dim > 0 {
            per_block += s * 2 * d * d + 2 * n * d * d + 2 * s * n * d;
        }
        let context_in = if self.context_input {
            (h / self.patch * (w / self.patch)) as u64 * self.patch_dim() as u64 * d
        } else {
            0
        };
        let position_in = if self.position_input {
            s * POSITION_FEATURES as u64 * d
        } else {
            0
        };
        let cond_map = if self.cond_map > 0 && self.frame_cond_dim > 0 {
            let k = self.cond_map as u64;
            s * (POSITION_FEATURES as u64 + d) * k + t * d * k
        } else {
            0
        };
        let io = context_in
            + position_in
            + cond_map
            + s * 2 * self.patch_dim() as u64 * d
            + t * (TIME_FEATURES as u64 * d + 3 * d * d)
            + n * (self.context_dim as u64 * d + d * d);
        b as u64 * (self.depth as u64 * per_block + io)
    }
}

/// `[N]` times → `[N, 256]` sinusoidal features of `1000·τ` (cos half, then sin half).
fn time_features(tau: Tensor<1>) -> Tensor<2> {
    let half = TIME_FEATURES / 2;
    let freqs = wmunit_kernels::dit::time_frequencies(half);
    let freqs = Tensor::<2>::from_data(TensorData::new(freqs, [1, half]), &tau.device());
    let args = tau.unsqueeze_dim::<2>(1) * 1000.0 * freqs;
    Tensor::cat(vec![args.clone().cos(), args.sin()], 1)
}

/// `x [B, T·hw, D]` modulated per frame: `x·(1 + γ) + β` with `β, γ [B, T, D]`.
fn modulate(x: Tensor<3>, shift: Tensor<3>, scale: Tensor<3>) -> Tensor<3> {
    let [b, s, d] = x.dims();
    let t = shift.dims()[1];
    let x = x.reshape([b, t, s / t, d]);
    let y = x * (scale.unsqueeze_dim::<4>(2) + 1.0) + shift.unsqueeze_dim::<4>(2);
    y.reshape([b, s, d])
}

/// `x [B, T·hw, D]` times a per-frame gate `[B, T, D]`.
fn gate(x: Tensor<3>, g: Tensor<3>) -> Tensor<3> {
    let [b, s, d] = x.dims();
    let t = g.dims()[1];
    (x.reshape([b, t, s / t, d]) * g.unsqueeze_dim::<4>(2)).reshape([b, s, d])
}

/// `[B, T, C, h, w]` → `[B, T·(h/p)·(w/p), C·p·p]`, tokens in (t, y, x) order.
pub fn patchify(x: Tensor<5>, p: usize) -> Tensor<3> {
    let [b, t, c, h, w] = x.dims();
    let (hp, wp) = (h / p, w / p);
    x.reshape([b, t, c, hp, p, wp, p])
        .permute([0, 1, 3, 5, 2, 4, 6])
        .reshape([b, t * hp * wp, c * p * p])
}

/// `x [B, T, W]` with its sinusoidal features after it: `[x, sin(π·x), cos(π·x) − 1,
/// sin(2π·x), cos(2π·x) − 1, …]`, `octaves` pairs ([`DitConfig::frame_cond_fourier`]); `x`
/// itself for 0. Every feature is 0 where the value is 0, so a padded dimension of the unified
/// layout adds nothing (with `cos` alone its constant 1s would be hundreds of copies of a bias,
/// which AdamW moves hundreds of times as fast as one).
pub fn fourier_features(x: Tensor<3>, octaves: usize) -> Tensor<3> {
    if octaves == 0 {
        return x;
    }
    let mut parts = vec![x.clone()];
    for k in 0..octaves {
        let scaled = x.clone() * (std::f64::consts::PI * (1u64 << k) as f64);
        parts.push(scaled.clone().sin());
        parts.push(scaled.cos() - 1.0);
    }
    Tensor::cat(parts, 2)
}

/// The inverse of [`patchify`].
pub fn unpatchify(x: Tensor<3>, p: usize, t: usize, c: usize, h: usize, w: usize) -> Tensor<5> {
    let b = x.dims()[0];
    let (hp, wp) = (h / p, w / p);
    x.reshape([b, t, hp, wp, c, p, p])
        .permute([0, 1, 4, 2, 5, 3, 6])
        .reshape([b, t, c, h, w])
}

impl DitBlock {
    fn forward(
        &self,
        x: Tensor<3>,
        e: Tensor<3>,
        context: Option<Tensor<3>>,
        rope: &Rope,
    ) -> Tensor<3> {
        let m = self.modulation.forward(e).chunk(6, 2);
        let [sh1, sc1, g1, sh2, sc2, g2]: [Tensor<3>; 6] = m
            .try_into()
            .unwrap_or_else(|_| unreachable!("chunk(6) of a 6·d axis"));
        let a = self.attn.forward(
            modulate(self.norm1.forward(x.clone()), sh1, sc1),
            None,
            Some(rope),
        );
        let mut x = x + gate(a, g1);
        if let (Some(n), Some(cross), Some(c)) = (&self.norm_cross, &self.cross, context) {
            x = x.clone() + cross.forward(n.forward(x), Some(c), None);
        }
        let h = self
            .mlp
            .gelu(modulate(self.norm2.forward(x.clone()), sh2, sc2));
        x + gate(h, g2)
    }
}

impl Dit {
    /// The same network with its per-frame condition read through one weight matrix per frame:
    /// the input grows from `W` to `frames` blocks of `W` (a frame's condition in its own block,
    /// [`super::condition::UnitFeatures::per_frame`]) and each block starts as a copy of the
    /// shared weights, so the function is unchanged until training tells the frames apart.
    pub fn split_frame_embed(mut self, frames: usize) -> Dit {
        if let Some(layer) = self.condition_input_layer() {
            let w = layer.weight.val();
            let device = w.device();
            let w = Tensor::<2>::from_data(w.into_data(), &device);
            layer.weight = Param::from_tensor(Tensor::cat(vec![w; frames], 0));
            self.config.frame_cond_dim *= frames;
        }
        self
    }

    /// The same `raw` network for an autoencoder grouping `to` frames per latent frame instead
    /// of `from`: the per-frame condition `[a_0 … a_{from−1}, s]` (`slot` values each, the
    /// state last) becomes `[a_0 … a_{to−1}, s]`. New action slot `i` reads every old slot
    /// `k` it overlaps in time, weighted by the share of `k` it covers, so a new frame's
    /// actions held over the old frame's span give the old embedding: from 4 to 2, `(a, b)`
    /// embeds as `(a, a, b, b)` did; from 2 to 4, `(a, a, b, b)` as `(a, b)` did.
    pub fn regroup_frame_actions(
        mut self,
        from: usize,
        to: usize,
        slot: usize,
    ) -> Result<Dit, WmError> {
        let want = (from + 1) * slot;
        let layer = match (&self.bottleneck, &mut self.frame_embed) {
            (None, Some(mlp)) if self.config.frame_cond_dim == want && from > 0 && to > 0 => {
                &mut mlp.fc1
            }
            _ => {
                return Err(WmError::invalid(
                    "regrouped condition",
                    format!(
                        "a per-frame condition of {from} actions and a state, {want} values, read without a bottleneck; the DiT reads {}",
                        self.config.frame_cond_dim
                    ),
                ));
            }
        };
        let w = layer.weight.val();
        let device = w.device();
        let [_, d] = w.dims();
        let old = |k: usize| w.clone().narrow(0, k * slot, slot);
        let mut rows: Vec<Tensor<2>> = (0..to)
            .map(|i| {
                // Slot i spans [i·from, (i+1)·from) and slot k [k·to, (k+1)·to), in 1/(from·to).
                (0..from).fold(Tensor::zeros([slot, d], &device), |acc, k| {
                    let overlap =
                        ((i + 1) * from).min((k + 1) * to) as i64 - (i * from).max(k * to) as i64;
                    if overlap > 0 {
                        acc + old(k) * (overlap as f32 / to as f32)
                    } else {
                        acc
                    }
                })
            })
            .collect();
        rows.push(old(from));
        layer.weight = Param::from_tensor(Tensor::cat(rows, 0).detach());
        self.config.frame_cond_dim = (to + 1) * slot;
        Ok(self)
    }

    /// The same network for latents of `latent_channels` channels, more than its own (an
    /// autoencoder widened by `train autoencoder --latent-channels`): the input maps read the
    /// new channels through zero weights and the output predicts zero velocity on them, so it
    /// starts as the old network on the old channels. A patch's features are channel-major
    /// ([`patchify`]), so the new channels' features follow the old ones'.
    pub fn widen_latent(mut self, latent_channels: usize) -> Result<Dit, WmError> {
        let old = self.config.latent_channels;
        if latent_channels <= old {
            return Err(WmError::invalid(
                "widened latent channels",
                format!("more than the DiT's {old}, got {latent_channels}"),
            ));
        }
        let p2 = self.config.patch * self.config.patch;
        let extra = (latent_channels - old) * p2;
        let d = self.config.hidden;
        let widen_input = |layer: &mut Linear| {
            let w = layer.weight.val();
            let zeros = Tensor::<2>::zeros([extra, d], &w.device());
            layer.weight = Param::from_tensor(Tensor::cat(vec![w, zeros], 0).detach());
        };
        widen_input(&mut self.patch_in);
        if let Some(ci) = &mut self.context_in {
            widen_input(ci);
        }
        let out = &mut self.patch_out;
        let w = out.weight.val();
        let device = w.device();
        out.weight = Param::from_tensor(
            Tensor::cat(vec![w, Tensor::zeros([d, extra], &device)], 1).detach(),
        );
        out.bias = out.bias.take().map(|b| {
            Param::from_tensor(
                Tensor::cat(vec![b.val(), Tensor::zeros([extra], &device)], 0).detach(),
            )
        });
        self.config.latent_channels = latent_channels;
        Ok(self)
    }

    /// The same network `depth` blocks deep, more than its own. New block `j` is a copy of
    /// trained block `j − depth₀` (modulo the old depth), the stack copied on top of itself as
    /// progressive stacking grows a network, with its AdaLN-Zero gates and its ungated
    /// cross-attention's output projection zeroed: the network starts as the old one, and each
    /// new branch is already a trained function, so the gates' gradient has a consistent sign.
    /// Fresh blocks would start as the identity too, but their gates hardly open: a fresh
    /// branch's output is noise to the loss, and its weights learn nothing while its gate is 0.
    pub fn deepen(mut self, depth: usize) -> Result<Dit, WmError> {
        let old = self.config.depth;
        if depth <= old {
            return Err(WmError::invalid(
                "deepened depth",
                format!("more than the DiT's {old} blocks, got {depth}"),
            ));
        }
        let device = self.patch_out.weight.device();
        let d = self.config.hidden;
        // The modulation's outputs are (β₁, γ₁, g₁, β₂, γ₂, g₂), d each: the gates are 2 and 5.
        let open: Vec<f32> = (0..6 * d)
            .map(|i| if matches!(i / d, 2 | 5) { 0.0 } else { 1.0 })
            .collect();
        let open = Tensor::<1>::from_data(TensorData::new(open, [6 * d]), &device);
        // A clone shares its parameters' ids, which the optimiser's state is keyed by.
        struct FreshIds;
        impl ModuleMapper for FreshIds {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                Param::from_tensor(p.val().detach())
            }
        }
        for j in old..depth {
            let mut block = self.blocks[(j - old) % old].clone().map(&mut FreshIds);
            let m = &mut block.modulation;
            m.weight =
                Param::from_tensor((m.weight.val() * open.clone().unsqueeze_dim::<2>(0)).detach());
            m.bias = m
                .bias
                .take()
                .map(|b| Param::from_tensor((b.val() * open.clone()).detach()));
            if let Some(cross) = &mut block.cross {
                cross.out = zero_linear(d, d, &device);
            }
            self.blocks.push(block);
        }
        self.config.depth = depth;
        Ok(self)
    }

    /// The same network with every block's cross-attention output projection zeroed, so the
    /// blocks start as if there were no cross-attention, as AdaLN-Zero starts the gated
    /// self-attention and MLP. The cross-attention is the one residual branch with no gate: at a
    /// random start it adds a random function of the condition to every token of every block.
    /// The projection still receives gradients, so it grows where the condition helps.
    pub fn with_zero_cross_attention(mut self) -> Result<Dit, WmError> {
        if self.config.context_dim == 0 {
            return Err(WmError::invalid(
                "cross-attention zero start",
                "a DiT with cross-attention (context_dim > 0), this one has none",
            ));
        }
        let d = self.config.hidden;
        for block in &mut self.blocks {
            if let Some(cross) = &mut block.cross {
                let device = cross.out.weight.device();
                cross.out = zero_linear(d, d, &device);
            }
        }
        Ok(self)
    }

    /// The same network with its condition bottleneck and readout set to a fitted rank-K map
    /// ([`super::ridge::Ridge::reduced`] of the readout's targets from the per-frame
    /// condition): the bottleneck becomes `x·A + a`, the readout `Bᵀ` without bias, so the
    /// readout predicts the fit's values from the first step and the condition MLP reads the
    /// fit's K-value code of them.
    pub fn with_bottleneck_fit(mut self, fit: &ReducedRank) -> Result<Dit, WmError> {
        let cfg = &self.config;
        if cfg.frame_cond_fourier > 0 {
            return Err(WmError::invalid(
                "bottleneck fit",
                "a DiT reading the plain values of its condition (the fit is linear in them)",
            ));
        }
        let expected = (cfg.frame_cond_dim, cfg.cond_bottleneck, cfg.readout_dim);
        let (Some(bottleneck), Some(readout)) = (&mut self.bottleneck, &mut self.readout) else {
            return Err(WmError::invalid(
                "bottleneck fit",
                "a DiT with a condition bottleneck and a readout",
            ));
        };
        if (fit.inputs, fit.rank, fit.outputs) != expected {
            return Err(WmError::invalid(
                "bottleneck fit",
                format!(
                    "a map of {} inputs through rank {} to {} outputs, got {} → {} → {}",
                    expected.0, expected.1, expected.2, fit.inputs, fit.rank, fit.outputs
                ),
            ));
        }
        let (d, k, m) = (fit.inputs, fit.rank, fit.outputs);
        let device = bottleneck.weight.val().device();
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        bottleneck.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(f32s(&fit.map[..d * k]), [d, k]),
            &device,
        ));
        let bias = Tensor::from_data(TensorData::new(f32s(&fit.map[d * k..]), [k]), &device);
        bottleneck.bias = Some(Param::from_tensor(bias));
        let transposed: Vec<f64> = (0..k)
            .flat_map(|j| (0..m).map(move |c| (j, c)))
            .map(|(j, c)| fit.basis[c * k + j])
            .collect();
        readout.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(f32s(&transposed), [k, m]),
            &device,
        ));
        readout.bias = Some(Param::from_tensor(Tensor::zeros([m], &device)));
        Ok(self)
    }

    /// Each frame's condition through the bottleneck, `[B, T, cond_bottleneck]`; the condition
    /// itself without one.
    fn bottlenecked(&self, per_frame: &Tensor<3>) -> Tensor<3> {
        let features = fourier_features(per_frame.clone(), self.config.frame_cond_fourier);
        match &self.bottleneck {
            Some(b) => b.forward(features),
            None => features,
        }
    }

    /// The layer that reads the per-frame condition: the bottleneck, or the condition MLP's first.
    fn condition_input_layer(&mut self) -> Option<&mut Linear> {
        match (&mut self.bottleneck, &mut self.frame_embed) {
            (Some(b), _) => Some(b),
            (None, Some(mlp)) => Some(&mut mlp.fc1),
            (None, None) => None,
        }
    }

    /// The same network reading its per-frame condition with `octaves` of sinusoidal features
    /// ([`DitConfig::frame_cond_fourier`]) where it read its values only: the first layer that
    /// reads the condition gets zero weights for the new features, so the function is unchanged
    /// until training gives them weight.
    pub fn with_fourier(mut self, octaves: usize) -> Result<Dit, WmError> {
        if self.config.frame_cond_fourier != 0 || self.config.frame_cond_dim == 0 {
            return Err(WmError::invalid(
                "frame_cond_fourier",
                format!(
                    "a DiT reading the plain values of a per-frame condition; this one reads {} values with {} octaves",
                    self.config.frame_cond_dim, self.config.frame_cond_fourier
                ),
            ));
        }
        let Some(first) = self.condition_input_layer() else {
            unreachable!("a per-frame condition has an MLP")
        };
        let w = first.weight.val();
        let [rows, out] = w.dims();
        let device = w.device();
        let w = Tensor::<2>::from_data(w.into_data(), &device);
        let zeros = Tensor::<2>::zeros([2 * octaves * rows, out], &device);
        first.weight = Param::from_tensor(Tensor::cat(vec![w, zeros], 0));
        self.config.frame_cond_fourier = octaves;
        Ok(self)
    }

    /// Each frame's condition embedding `MLP(B·c_t)` `[B, T, D]`, added to its time embedding.
    fn frame_condition(&self, cond: &DitCondition) -> Option<Tensor<3>> {
        match (&self.frame_embed, &cond.per_frame) {
            (Some(mlp), Some(f)) => Some(mlp.silu(self.bottlenecked(f))),
            _ => None,
        }
    }

    /// The readout's prediction `[B, T, readout_dim]` from each frame's bottleneck or, without
    /// one, its condition embedding; `None` without a readout or a per-frame condition.
    pub fn readout(&self, cond: &DitCondition) -> Option<Tensor<3>> {
        let head = self.readout.as_ref()?;
        let from = match &self.bottleneck {
            Some(_) => self.bottlenecked(cond.per_frame.as_ref()?),
            None => self.frame_condition(cond)?,
        };
        Some(head.forward(from))
    }

    /// The velocity `v(x, τ)` for latents `x [B, T, C, h, w]` with per-frame times `tau [B, T]`.
    pub fn forward(&self, x: Tensor<5>, tau: Tensor<2>, cond: &DitCondition) -> Tensor<5> {
        let cfg = &self.config;
        let [b, t, c, h, w] = x.dims();
        let p = cfg.patch;
        let d = cfg.hidden;
        let mut tokens = self.patch_in.forward(patchify(x.clone(), p));
        if let Some(ci) = &self.context_in {
            // tokens[b, t, i] += W_c · patch_i(x[b, 0]) for every frame t.
            let hw = (h / p) * (w / p);
            let ctx = ci.forward(patchify(x.narrow(1, 0, 1), p)); // [B, hw, D]
            tokens =
                (tokens.reshape([b, t, hw, d]) + ctx.unsqueeze_dim::<4>(1)).reshape([b, t * hw, d]);
        }
        let grid = [t, h / p, w / p];
        // Read by the position input and the condition map: made once for both.
        let maps = self.cond_map.is_some() && cond.per_frame.is_some();
        let positions =
            (self.position_in.is_some() || maps).then(|| position_features(grid, &tokens.device()));
        if let (Some(pi), Some(pos)) = (&self.position_in, &positions) {
            tokens = tokens + pi.forward(pos.clone()).unsqueeze_dim::<3>(0);
        }

        let mut e = self
            .time_embed
            .silu(time_features(tau.reshape([b * t])).reshape([b, t, TIME_FEATURES]));
        if let Some(c) = self.frame_condition(cond) {
            if let (Some(map), Some(pos)) = (&self.cond_map, positions) {
                tokens = tokens + map.forward(pos, c.clone(), grid);
            }
            e = e + c;
        }
        let e = silu(e);
        let context = match (&self.context_embed, &cond.context) {
            (Some(mlp), Some(c)) => Some(mlp.silu(c.clone())),
            _ => None,
        };
        let rope = Rope::grid(grid, d / cfg.heads, cfg.rope_theta, &tokens.device());
        for block in &self.blocks {
            tokens = block.forward(tokens, e.clone(), context.clone(), &rope);
        }
        let [shift, scale]: [Tensor<3>; 2] = self
            .modulation_out
            .forward(e)
            .chunk(2, 2)
            .try_into()
            .unwrap_or_else(|_| unreachable!("chunk(2) of a 2·d axis"));
        let out = self
            .patch_out
            .forward(modulate(self.norm_out.forward(tokens), shift, scale));
        unpatchify(out, p, t, c, h, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn tiny(context_dim: usize, frame_cond_dim: usize) -> DitConfig {
        DitConfig {
            latent_channels: 4,
            patch: 2,
            hidden: 24,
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
        }
    }

    /// Sinusoidal condition features added to a trained DiT leave its function as it was (the
    /// new weights start at zero) and then reach the output once given weight; a DiT that has
    /// them already, or no per-frame condition, is refused.
    #[test]
    fn fourier_features_start_unread_and_then_count() {
        let device = Device::flex();
        for bottleneck in [0, 3] {
            let cfg = DitConfig {
                cond_bottleneck: bottleneck,
                ..tiny(0, 5)
            };
            let mut dit = cfg.init(&device);
            open_gates(&mut dit, &device);
            let x = Tensor::<5>::random([2, 3, 4, 4, 6], Distribution::Normal(0.0, 1.0), &device);
            let tau = Tensor::<2>::random([2, 3], Distribution::Uniform(0.0, 1.0), &device);
            let cond = DitCondition {
                context: None,
                per_frame: Some(Tensor::random(
                    [2, 3, 5],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                )),
            };
            let before = dit.forward(x.clone(), tau.clone(), &cond);
            let mut wide = dit.with_fourier(3).unwrap();
            assert_eq!(wide.config.frame_cond_input(), 5 * 7);
            let after = wide.forward(x.clone(), tau.clone(), &cond);
            assert_eq!(
                before.clone().into_data(),
                after.into_data(),
                "bottleneck {bottleneck}"
            );
            let first = match (&mut wide.bottleneck, &mut wide.frame_embed) {
                (Some(b), _) => b,
                (_, Some(m)) => &mut m.fc1,
                _ => unreachable!(),
            };
            let [rows, out] = first.weight.val().dims();
            first.weight = Param::from_tensor(Tensor::random(
                [rows, out],
                Distribution::Normal(0.0, 0.5),
                &device,
            ));
            let moved = wide.forward(x.clone(), tau.clone(), &cond);
            assert_ne!(before.into_data(), moved.into_data());
            assert!(wide.with_fourier(2).is_err(), "already has octaves");
        }
        assert!(
            tiny(4, 0).init(&device).with_fourier(2).is_err(),
            "no per-frame condition"
        );
        // The features: the values, then sin and cos − 1 of π·2^k times them; all 0 at 0.
        let v = Tensor::<3>::from_floats([[[0.25f32, 0.0]]], &device);
        let f: Vec<f32> = fourier_features(v, 2).into_data().try_into_vec().unwrap();
        let pi = std::f32::consts::PI;
        let want = [
            0.25,
            0.0,
            (pi / 4.0).sin(),
            0.0,
            (pi / 4.0).cos() - 1.0,
            0.0,
            (pi / 2.0).sin(),
            0.0,
            (pi / 2.0).cos() - 1.0,
            0.0,
        ];
        assert!(
            f.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{f:?}"
        );
    }

    /// Re-draws the zero-started AdaLN-Zero gates and output layer of a `tiny` DiT, so the
    /// residual stream (and with it every input) shows in the output.
    fn open_gates(dit: &mut Dit, device: &Device) {
        dit.patch_out = LinearConfig::new(24, 16).init(device);
        dit.modulation_out = LinearConfig::new(24, 48).init(device);
        for b in &mut dit.blocks {
            b.modulation = LinearConfig::new(24, 144).init(device);
        }
    }

    #[test]
    fn patchify_round_trips() {
        let device = Device::flex();
        let x = Tensor::<5>::random([2, 3, 4, 4, 6], Distribution::Normal(0.0, 1.0), &device);
        let tokens = patchify(x.clone(), 2);
        assert_eq!(tokens.dims(), [2, 18, 16]);
        let back = unpatchify(tokens, 2, 3, 4, 4, 6);
        assert_eq!(back.into_data(), x.into_data());
    }

    #[test]
    fn zero_init_predicts_zero_and_condition_reaches_the_output() {
        let device = Device::flex();
        let x = Tensor::<5>::random([2, 3, 4, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let tau = Tensor::<2>::from_floats([[1.0, 0.3, 0.3], [1.0, 0.8, 0.8]], &device);
        for (cdim, fdim) in [(6, 0), (0, 5)] {
            let mut dit = tiny(cdim, fdim).init(&device);
            let cond = |scale: f32| DitCondition {
                context: (cdim > 0).then(|| Tensor::<3>::ones([2, 3, cdim], &device) * scale),
                per_frame: (fdim > 0).then(|| Tensor::<3>::ones([2, 3, fdim], &device) * scale),
            };
            let v = dit.forward(x.clone(), tau.clone(), &cond(1.0));
            assert_eq!(v.dims(), [2, 3, 4, 4, 4]);
            assert_eq!(v.abs().max().into_scalar::<f32>(), 0.0);
            // With the zero layers re-drawn, the output depends on the condition.
            open_gates(&mut dit, &device);
            let a = dit.forward(x.clone(), tau.clone(), &cond(1.0));
            let z = dit.forward(x.clone(), tau.clone(), &cond(0.0));
            let diff = (a - z).abs().max().into_scalar::<f32>();
            assert!(diff > 1e-4, "context {cdim} frame {fdim}: {diff}");
        }
    }

    /// Widened for more latent channels, the DiT predicts what it did on the old channels,
    /// whatever the new ones hold, and zero velocity on the new ones.
    #[test]
    fn a_widened_dit_starts_as_the_old_one_on_the_old_channels() {
        let device = Device::flex();
        device.seed(3);
        let tau = Tensor::<2>::from_floats([[1.0, 0.3, 0.3], [1.0, 0.8, 0.8]], &device);
        let mut dit = DitConfig {
            context_input: true,
            ..tiny(0, 5)
        }
        .init(&device);
        open_gates(&mut dit, &device);
        let cond = DitCondition {
            context: None,
            per_frame: Some(Tensor::<3>::ones([2, 3, 5], &device)),
        };
        let x = Tensor::<5>::random([2, 3, 4, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let before = dit.forward(x.clone(), tau.clone(), &cond);
        let wide = dit.clone().widen_latent(6).unwrap();
        assert_eq!(wide.config.latent_channels, 6);
        let new = Tensor::<5>::random([2, 3, 2, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let v = wide.forward(Tensor::cat(vec![x, new], 2), tau, &cond);
        assert_eq!(v.dims(), [2, 3, 6, 4, 4]);
        let gap = (v.clone().narrow(2, 0, 4) - before)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(gap < 1e-5, "{gap}");
        assert_eq!(v.narrow(2, 4, 2).abs().max().into_scalar::<f32>(), 0.0);
        assert!(dit.widen_latent(4).is_err());
    }

    /// Deepened, the DiT predicts what it did (the new blocks are the identity, cross-attention
    /// included), and a training step reaches the new blocks' gates.
    #[test]
    fn a_deepened_dit_starts_as_the_old_one_and_trains_its_new_blocks() {
        let device = Device::flex().autodiff();
        device.seed(4);
        let tau = Tensor::<2>::from_floats([[1.0, 0.3, 0.3], [1.0, 0.8, 0.8]], &device);
        let mut dit = tiny(6, 5).init(&device);
        open_gates(&mut dit, &device);
        let cond = DitCondition {
            context: Some(Tensor::<3>::ones([2, 3, 6], &device)),
            per_frame: Some(Tensor::<3>::ones([2, 3, 5], &device)),
        };
        let x = Tensor::<5>::random([2, 3, 4, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let before = dit.forward(x.clone(), tau.clone(), &cond);
        let deep = dit.clone().deepen(5).unwrap();
        assert_eq!((deep.config.depth, deep.blocks.len()), (5, 5));
        let v = deep.forward(x.clone(), tau.clone(), &cond);
        let gap = (v.clone() - before).abs().max().into_scalar::<f32>();
        assert!(gap < 1e-6, "{gap}");
        // New blocks are the old ones' copies, gates closed.
        let w = |b: &DitBlock| b.attn.out.weight.val().into_data();
        assert_eq!(w(&deep.blocks[2]), w(&deep.blocks[0]));
        assert_eq!(w(&deep.blocks[4]), w(&deep.blocks[0]));
        assert_eq!(w(&deep.blocks[3]), w(&deep.blocks[1]));
        let id = |b: &DitBlock| b.attn.out.weight.id;
        assert_ne!(id(&deep.blocks[2]), id(&deep.blocks[0]));
        let grads = (v * x).sum().backward();
        for block in &deep.blocks[2..] {
            let g = block.modulation.weight.grad(&grads).unwrap();
            let g = g.abs().max().into_scalar::<f32>();
            assert!(g > 0.0, "no gradient on a new block's modulation");
        }
        let e = dit.deepen(2).unwrap_err().to_string();
        assert!(e.contains("more than the DiT's 2 blocks"), "{e}");
    }

    /// Zeroed cross-attention outputs make the context irrelevant at the start, while a random
    /// start reads it; a DiT without cross-attention is refused.
    #[test]
    fn a_zero_started_cross_attention_ignores_the_context_until_trained() {
        let device = Device::flex();
        device.seed(2);
        let x = Tensor::<5>::random([2, 3, 4, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let tau = Tensor::<2>::from_floats([[1.0, 0.3, 0.3], [1.0, 0.8, 0.8]], &device);
        let mut dit = tiny(6, 5).init(&device);
        open_gates(&mut dit, &device);
        let with = |dit: &Dit, scale: f32| {
            let cond = DitCondition {
                context: Some(Tensor::<3>::ones([2, 3, 6], &device) * scale),
                per_frame: Some(Tensor::<3>::ones([2, 3, 5], &device)),
            };
            dit.forward(x.clone(), tau.clone(), &cond)
        };
        let gap = |a: Tensor<5>, b: Tensor<5>| (a - b).abs().max().into_scalar::<f32>();
        assert!(
            gap(with(&dit, 1.0), with(&dit, -1.0)) > 1e-4,
            "a random start reads it"
        );
        let zeroed = dit.with_zero_cross_attention().unwrap();
        assert_eq!(gap(with(&zeroed, 1.0), with(&zeroed, -1.0)), 0.0);
        for b in &zeroed.blocks {
            let w = b.cross.as_ref().unwrap().out.weight.val();
            assert_eq!(w.abs().max().into_scalar::<f32>(), 0.0);
        }
        let err = tiny(0, 5)
            .init(&device)
            .with_zero_cross_attention()
            .unwrap_err();
        assert!(err.to_string().contains("cross-attention"), "{err}");
    }

    #[test]
    fn macs_grow_with_tokens() {
        let c = tiny(6, 0);
        assert!(c.forward_macs(1, 17, 8, 8, 8) > 2 * c.forward_macs(1, 8, 8, 8, 8));
        assert_eq!(
            c.forward_macs(2, 3, 4, 4, 8),
            2 * c.forward_macs(1, 3, 4, 4, 8)
        );
    }

    /// Split per-frame weights start as the shared ones: a frame's condition in its own block
    /// gives what the shared network gives it.
    #[test]
    fn split_frame_embed_starts_as_the_shared_network() {
        for bottleneck in [0, 3] {
            split_starts_as_shared(bottleneck);
        }
    }

    fn split_starts_as_shared(bottleneck: usize) {
        let device = Device::flex();
        let mut dit = DitConfig {
            cond_bottleneck: bottleneck,
            ..tiny(0, 5)
        }
        .init(&device);
        open_gates(&mut dit, &device);
        let x = Tensor::<5>::random([1, 3, 4, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let tau = Tensor::<2>::from_floats([[1.0, 0.4, 0.7]], &device);
        let f = Tensor::<3>::random([1, 3, 5], Distribution::Normal(0.0, 1.0), &device);
        let shared = dit.forward(
            x.clone(),
            tau.clone(),
            &DitCondition {
                context: None,
                per_frame: Some(f.clone()),
            },
        );
        let split = dit.split_frame_embed(3);
        assert_eq!(split.config.frame_cond_dim, 15);
        if bottleneck > 0 {
            // The readout reads the bottleneck, which is what split.
            assert_eq!(
                split.bottleneck.as_ref().unwrap().weight.dims(),
                [15, bottleneck]
            );
        }
        // Frame j's condition in block j.
        let zeros = f.clone().narrow(1, 0, 1).zeros_like();
        let rows: Vec<Tensor<3>> = (0..3)
            .map(|j| {
                let row = f.clone().narrow(1, j, 1);
                let blocks = (0..3).map(|k| if k == j { row.clone() } else { zeros.clone() });
                Tensor::cat(blocks.collect(), 2)
            })
            .collect();
        let v = split.forward(
            x,
            tau,
            &DitCondition {
                context: None,
                per_frame: Some(Tensor::cat(rows, 1)),
            },
        );
        let diff = (v - shared).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "bottleneck {bottleneck}: {diff}");
    }

    /// Regrouped from 4 actions per latent frame to 2, `(a, b, s)` drives the network as
    /// `(a, a, b, b, s)` drove the old one, and back from 2 to 4; a condition of another
    /// width is refused.
    #[test]
    fn regrouped_actions_embed_as_the_held_actions_did() {
        let device = Device::flex();
        let slot = 3;
        let run = |dit: &Dit, f: Tensor<3>| {
            let x = Tensor::<5>::from_floats([[[[[0.3; 4]; 4]; 4]; 2]], &device);
            let tau = Tensor::<2>::from_floats([[1.0, 0.4]], &device);
            let per_frame = Some(f);
            dit.forward(
                x,
                tau,
                &DitCondition {
                    context: None,
                    per_frame,
                },
            )
        };
        let part = |f: &Tensor<3>, k: usize| f.clone().narrow(2, k * slot, slot);
        let mut four = tiny(0, 5 * slot).init(&device);
        open_gates(&mut four, &device);
        let f2 = Tensor::<3>::random([1, 2, 3 * slot], Distribution::Normal(0.0, 1.0), &device);
        let (a, b, s) = (part(&f2, 0), part(&f2, 1), part(&f2, 2));
        let held = Tensor::cat(vec![a.clone(), a, b.clone(), b, s], 2);
        let want = run(&four, held.clone());
        let two = four.regroup_frame_actions(4, 2, slot).unwrap();
        assert_eq!(two.config.frame_cond_dim, 3 * slot);
        let diff = (run(&two, f2) - want.clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "4 → 2: {diff}");
        let back = two.regroup_frame_actions(2, 4, slot).unwrap();
        let diff = (run(&back, held) - want).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "2 → 4: {diff}");
        let err = back
            .regroup_frame_actions(2, 1, slot)
            .unwrap_err()
            .to_string();
        assert!(err.contains("2 actions") && err.contains("15"), "{err}");
    }

    /// With a bottleneck the readout reads it (its input is the bottleneck's width), and a
    /// bottleneck without a per-frame condition is refused.
    #[test]
    fn the_readout_reads_the_bottleneck() {
        let device = Device::flex();
        let config = DitConfig {
            cond_bottleneck: 3,
            readout_dim: 4,
            ..tiny(0, 5)
        };
        let dit = config.init(&device);
        assert_eq!(dit.readout.as_ref().unwrap().weight.dims(), [3, 4]);
        assert_eq!(dit.frame_embed.as_ref().unwrap().fc1.weight.dims(), [3, 24]);
        let cond = DitCondition {
            context: None,
            per_frame: Some(Tensor::random(
                [2, 3, 5],
                Distribution::Normal(0.0, 1.0),
                &device,
            )),
        };
        let b = dit.bottleneck.as_ref().unwrap();
        let want = dit
            .readout
            .as_ref()
            .unwrap()
            .forward(b.forward(cond.per_frame.clone().unwrap()));
        assert_eq!(dit.readout(&cond).unwrap().into_data(), want.into_data());
        let err = DitConfig {
            cond_bottleneck: 3,
            ..tiny(6, 0)
        }
        .validate()
        .unwrap_err();
        assert!(err.contains("bottleneck"), "{err}");
    }

    /// The position input starts as a no-op (so `--init` from a checkpoint without it keeps its
    /// function), and once trained it tells identical tokens apart by where they are.
    #[test]
    fn position_input_starts_as_a_no_op_and_then_tells_places_apart() {
        let device = Device::flex();
        let mut dit = tiny(0, 5).init(&device);
        open_gates(&mut dit, &device);
        // A uniform input: every token of a frame is the same.
        let x = Tensor::<5>::ones([1, 2, 4, 4, 4], &device) * 0.5;
        let tau = Tensor::<2>::from_floats([[1.0, 0.4]], &device);
        let cond = DitCondition {
            context: None,
            per_frame: Some(Tensor::<3>::ones([1, 2, 5], &device)),
        };
        let without = dit.forward(x.clone(), tau.clone(), &cond);
        let mut with = dit.clone();
        with.position_in = Some(zero_linear(POSITION_FEATURES, 24, &device));
        let same = with.forward(x.clone(), tau.clone(), &cond);
        assert_eq!(same.into_data(), without.into_data());

        with.position_in = Some(LinearConfig::new(POSITION_FEATURES, 24).init(&device));
        let v = with.forward(x, tau, &cond);
        // Frame 1's two patches (top-left and bottom-right 2×2 corners) now differ.
        let frame = v.narrow(1, 1, 1);
        let a = frame.clone().narrow(3, 0, 2).narrow(4, 0, 2);
        let b = frame.narrow(3, 2, 2).narrow(4, 2, 2);
        let diff = (a - b).abs().max().into_scalar::<f32>();
        assert!(diff > 1e-3, "{diff}");
    }

    /// A condition map starts as a no-op (its output at zero), and once drawn makes the
    /// condition's effect depend on the token's place: on a uniform input, AdaLN alone moves
    /// every token of a frame alike when the condition changes, the map does not.
    #[test]
    fn cond_map_starts_as_a_no_op_and_then_places_the_condition() {
        let device = Device::flex();
        let mut dit = tiny(0, 5).init(&device);
        open_gates(&mut dit, &device);
        let x = Tensor::<5>::ones([1, 2, 4, 4, 4], &device) * 0.5;
        let tau = Tensor::<2>::from_floats([[1.0, 0.4]], &device);
        let cond = |v: f32| DitCondition {
            context: None,
            per_frame: Some(Tensor::<3>::ones([1, 2, 5], &device) * v),
        };
        // Frame 1's change from condition 1 to condition −1, at its top-left and bottom-right patch.
        let change_by_place = |dit: &Dit| {
            let change = (dit.forward(x.clone(), tau.clone(), &cond(1.0))
                - dit.forward(x.clone(), tau.clone(), &cond(-1.0)))
            .narrow(1, 1, 1);
            let a = change.clone().narrow(3, 0, 2).narrow(4, 0, 2);
            let b = change.narrow(3, 2, 2).narrow(4, 2, 2);
            let moved = a.clone().abs().max().into_scalar::<f32>();
            (moved, (a - b).abs().max().into_scalar::<f32>())
        };
        let (moved, apart) = change_by_place(&dit);
        assert!(moved > 1e-3, "AdaLN carries the condition: {moved}");
        assert!(
            apart < 1e-4 * moved.max(1.0),
            "AdaLN moves every place alike: {apart} of {moved}"
        );

        let mut with = DitConfig {
            cond_map: 6,
            ..tiny(0, 5)
        }
        .init(&device);
        let map = with.cond_map.take().expect("a condition map");
        let mut with = dit.clone();
        with.cond_map = Some(map);
        assert_eq!(
            with.forward(x.clone(), tau.clone(), &cond(1.0)).into_data(),
            dit.forward(x.clone(), tau.clone(), &cond(1.0)).into_data(),
            "a fresh map adds nothing"
        );
        if let Some(map) = &mut with.cond_map {
            map.out = LinearConfig::new(6, 24).init(&device);
        }
        let (moved, apart) = change_by_place(&with);
        assert!(
            apart > 1e-2 * moved,
            "the map moves places differently: {apart} of {moved}"
        );
        assert!(
            DitConfig {
                cond_map: 6,
                ..tiny(4, 0)
            }
            .validate()
            .is_err(),
            "a map needs a per-frame condition"
        );
    }
}
