//! The DiT on the CPU kernel (`wmunit_kernels::dit::CpuDit`): its weights read once out of the
//! burn module, and a forward on burn tensors that runs the kernel. Built where the model is
//! loaded for inference on the plain CPU device (`WorldModel`); training and other devices use
//! the burn module's own forward, which stays the definition (the tests hold the two equal).

use burn::module::Param;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::{Tensor, TensorData};
use wmunit_kernels::dit::{Block, CondMap, CpuDit, Cross, Dims, Input, Mlp as CpuMlp};
use wmunit_kernels::layer_norm::LayerNorm as CpuLayerNorm;
use wmunit_kernels::linear::Linear as CpuLinear;

use super::dit::{Dit, DitCondition, Mlp, NORM_EPS};
use crate::nn::cpu::takes_kernels;

fn values<const D: usize>(p: &Param<Tensor<D>>) -> Option<Vec<f32>> {
    p.val().into_data().try_into_vec::<f32>().ok()
}

fn linear(l: &Linear) -> Option<CpuLinear> {
    let [i, o] = l.weight.dims();
    let bias = optional(&l.bias, values)?;
    Some(CpuLinear::new(values(&l.weight)?, bias, i, o))
}

fn norm(n: &LayerNorm) -> Option<CpuLayerNorm> {
    let beta = optional(&n.beta, values)?;
    Some(CpuLayerNorm::new(values(&n.gamma)?, beta, NORM_EPS))
}

fn mlp(m: &Mlp) -> Option<CpuMlp> {
    Some(CpuMlp {
        fc1: linear(&m.fc1)?,
        fc2: linear(&m.fc2)?,
    })
}

/// The condition MLP with the bottleneck `B` folded into its first layer: `W₁(B c + b) + b₁ =
/// (W₁B) c + (W₁b + b₁)`, two linear maps being one (burn stores a weight as `[in, out]`).
fn folded(bottleneck: &Linear, m: &Mlp) -> Option<CpuMlp> {
    let w1 = m.fc1.weight.val();
    let weight = bottleneck.weight.val().matmul(w1.clone());
    let [i, o] = weight.dims();
    let mut bias = match &bottleneck.bias {
        Some(b) => b.val().unsqueeze_dim::<2>(0).matmul(w1).reshape([o]),
        None => Tensor::zeros([o], &weight.device()),
    };
    if let Some(b1) = &m.fc1.bias {
        bias = bias + b1.val();
    }
    let read = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().ok();
    let weight = weight.into_data().try_into_vec::<f32>().ok()?;
    Some(CpuMlp {
        fc1: CpuLinear::new(weight, Some(read(bias)?), i, o),
        fc2: linear(&m.fc2)?,
    })
}

/// `Option<T>` of a part that may be absent, `None` when it is present but unreadable.
fn optional<T, U>(part: &Option<T>, f: impl Fn(&T) -> Option<U>) -> Option<Option<U>> {
    match part {
        Some(p) => f(p).map(Some),
        None => Some(None),
    }
}

impl Dit {
    /// The weights for the CPU kernel: `None` off the plain CPU device (or on an autodiff one),
    /// or when the weights are not f32.
    pub fn cpu_kernel(&self) -> Option<CpuDit> {
        if !takes_kernels(&self.patch_in.weight.device()) {
            return None;
        }
        let cfg = &self.config;
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let cross = match (&b.norm_cross, &b.cross) {
                (Some(n), Some(a)) => Some(Cross {
                    norm: norm(n)?,
                    q: linear(&a.q)?,
                    kv: CpuLinear::concat(&[linear(&a.k)?, linear(&a.v)?]),
                    out: linear(&a.out)?,
                }),
                _ => None,
            };
            blocks.push(Block {
                norm1: norm(&b.norm1)?,
                qkv: CpuLinear::concat(&[
                    linear(&b.attn.q)?,
                    linear(&b.attn.k)?,
                    linear(&b.attn.v)?,
                ]),
                attn_out: linear(&b.attn.out)?,
                cross,
                norm2: norm(&b.norm2)?,
                fc1: linear(&b.mlp.fc1)?,
                fc2: linear(&b.mlp.fc2)?,
                modulation: linear(&b.modulation)?,
            });
        }
        Some(CpuDit {
            dims: Dims {
                latent_channels: cfg.latent_channels,
                patch: cfg.patch,
                heads: cfg.heads,
                rope_theta: cfg.rope_theta,
            },
            patch_in: linear(&self.patch_in)?,
            context_in: optional(&self.context_in, linear)?,
            position_in: optional(&self.position_in, linear)?,
            time_embed: mlp(&self.time_embed)?,
            frame_embed: optional(&self.frame_embed, |m| match &self.bottleneck {
                Some(b) => folded(b, m),
                None => mlp(m),
            })?,
            cond_map: optional(&self.cond_map, |m| {
                Some(CondMap {
                    position: linear(&m.position)?,
                    condition: linear(&m.condition)?,
                    out: linear(&m.out)?,
                })
            })?,
            context_embed: optional(&self.context_embed, mlp)?,
            blocks,
            norm_out: norm(&self.norm_out)?,
            modulation_out: linear(&self.modulation_out)?,
            patch_out: linear(&self.patch_out)?,
        })
    }
}

/// [`Dit::forward`] on the kernel: `x [B, T, C, h, w]`, `tau [B, T]` → the velocity, the
/// per-frame condition read with `fourier` octaves of sinusoidal features (the DiT's
/// [`super::dit::DitConfig::frame_cond_fourier`]). `None` when a tensor cannot be read as f32
/// (the caller then uses the burn forward).
pub fn forward(
    kernel: &CpuDit,
    x: Tensor<5>,
    tau: Tensor<2>,
    cond: &DitCondition,
    fourier: usize,
) -> Option<Tensor<5>> {
    let shape = x.dims();
    let [b, t, _, h, w] = shape;
    let read = |x: &Tensor<3>| x.clone().into_data().try_into_vec::<f32>().ok();
    let context = optional(&cond.context, read)?;
    let per_frame = optional(&cond.per_frame, |f| {
        read(&super::dit::fourier_features(f.clone(), fourier))
    })?;
    let device = x.device();
    let latents = x.into_data().try_into_vec::<f32>().ok()?;
    let times = tau.into_data().try_into_vec::<f32>().ok()?;
    let out = kernel.forward(&Input {
        latents: &latents,
        times: &times,
        context: context.as_deref(),
        per_frame: per_frame.as_deref(),
        shape: [b, t, h, w],
    });
    Some(Tensor::from_data(TensorData::new(out, shape), &device))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wm::DitConfig;
    use crate::wm::dit::POSITION_FEATURES;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    /// A DiT whose zero-initialised layers are re-drawn, so every path reaches the output.
    fn drawn(cfg: &DitConfig, device: &Device) -> Dit {
        let mut dit = cfg.init(device);
        let d = cfg.hidden;
        if cfg.position_input {
            dit.position_in = Some(LinearConfig::new(POSITION_FEATURES, d).init(device));
        }
        if let Some(map) = &mut dit.cond_map {
            map.out = LinearConfig::new(cfg.cond_map, d).init(device);
        }
        dit.patch_out = LinearConfig::new(d, cfg.patch_dim()).init(device);
        dit.modulation_out = LinearConfig::new(d, 2 * d).init(device);
        for b in &mut dit.blocks {
            b.modulation = LinearConfig::new(d, 6 * d).init(device);
        }
        dit
    }

    /// The kernel equals burn's forward for both condition kinds, and gives the same bits on 1, 2
    /// and 3 threads: with 54 token rows of 18 per sample, 2 and 3 threads split samples.
    #[test]
    fn equals_burns_forward() {
        let device = Device::flex();
        for (
            context_dim,
            frame_cond_dim,
            context_input,
            position_input,
            cond_bottleneck,
            fourier,
            cond_map,
            dropped,
        ) in [
            (6, 0, false, false, 0, 0, 0, false),
            (0, 5, false, false, 0, 0, 0, false),
            (6, 5, false, true, 0, 0, 0, false),
            (0, 5, true, true, 0, 0, 0, false),
            (0, 7, false, false, 3, 0, 0, false),
            (0, 5, false, false, 0, 3, 0, false),
            (0, 7, false, false, 3, 2, 0, false),
            (0, 5, true, false, 0, 0, 6, false),
            (0, 7, false, true, 3, 2, 4, false),
            // A map without its per-frame condition (guidance's unconditional pass).
            (0, 5, true, false, 0, 0, 6, true),
            (0, 7, false, true, 3, 2, 4, true),
        ] {
            let cfg = DitConfig {
                latent_channels: 4,
                patch: 2,
                hidden: 48,
                depth: 2,
                heads: 4,
                mlp_ratio: 3,
                context_dim,
                frame_cond_dim,
                rope_theta: 10_000.0,
                context_input,
                position_input,
                readout_dim: 0,
                cond_bottleneck,
                frame_cond_fourier: fourier,
                cond_map,
            };
            let dit = drawn(&cfg, &device);
            let kernel = dit.cpu_kernel().expect("plain CPU device");
            let (b, t) = (3, 3);
            let x = Tensor::<5>::random([b, t, 4, 4, 6], Distribution::Normal(0.0, 1.0), &device);
            let tau = Tensor::<2>::random([b, t], Distribution::Uniform(0.0, 1.0), &device);
            let cond = DitCondition {
                context: (context_dim > 0).then(|| {
                    Tensor::random([b, 5, context_dim], Distribution::Normal(0.0, 1.0), &device)
                }),
                per_frame: (frame_cond_dim > 0 && !dropped).then(|| {
                    Tensor::random(
                        [b, t, frame_cond_dim],
                        Distribution::Normal(0.0, 1.0),
                        &device,
                    )
                }),
            };
            let want = dit.forward(x.clone(), tau.clone(), &cond);
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("a thread pool");
                pool.install(|| forward(&kernel, x.clone(), tau.clone(), &cond, fourier))
                    .expect("f32 tensors")
            };
            let got = on(2);
            for threads in [1, 3] {
                assert_eq!(
                    on(threads).into_data(),
                    got.clone().into_data(),
                    "{threads} threads"
                );
            }
            let scale = want.clone().abs().max().into_scalar::<f32>();
            let diff = (got - want).abs().max().into_scalar::<f32>();
            assert!(scale > 0.1, "the output is not trivially zero: {scale}");
            assert!(
                diff < 1e-4 * scale.max(1.0),
                "context {context_dim}, per-frame {frame_cond_dim}, bottleneck {cond_bottleneck}: max |Δ| {diff} of {scale}"
            );
        }
    }

    #[test]
    fn no_kernel_on_an_autodiff_device() {
        let cfg = DitConfig {
            latent_channels: 4,
            patch: 2,
            hidden: 8,
            depth: 1,
            heads: 2,
            mlp_ratio: 2,
            context_dim: 0,
            frame_cond_dim: 0,
            rope_theta: 10_000.0,
            context_input: false,
            position_input: false,
            readout_dim: 0,
            cond_bottleneck: 0,
            frame_cond_fourier: 0,
            cond_map: 0,
        };
        assert!(cfg.init(&Device::flex().autodiff()).cpu_kernel().is_none());
        assert!(cfg.init(&Device::flex()).cpu_kernel().is_some());
    }
}
