//! `wmunit train autoencoder`: the world model's video autoencoder on the frames of LeRobot
//! datasets, with held-out reconstruction PSNR/SSIM (the metrics crate) at every checkpoint.
//! With `--temporal-factor T > 1` a batch is groups of `T` consecutive frames, plus a quarter as
//! many lone frames (how a conditioning frame is coded); `--init` starts from another
//! autoencoder's layers, e.g. a trained per-frame one.

use std::path::PathBuf;
use std::time::Instant;
pub use wmunit_model::wm::frames::{frames_to_tensor, tensor_to_frames};

use anyhow::bail;
use burn::module::Module;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use clap::Args;
use serde::{Deserialize, Serialize};
use wmunit_data::rng::Rng;
use wmunit_data::{LeRobotDataset, LoadedEpisode};
use wmunit_metrics::ssim::SsimVariant;
use wmunit_model::wm::{Autoencoder, AutoencoderConfig};
use wmunit_video::Frame;

#[derive(Args)]
pub struct AutoencoderArgs {
    /// LeRobot datasets (repeat); the last 5% of each one's episodes are held out for evaluation.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 3000)]
    steps: usize,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 500)]
    save_every: usize,
    #[arg(long, default_value_t = 50)]
    log_every: usize,
    /// Latent channels (spatial factor 8 with the default three levels).
    #[arg(long, default_value_t = 8)]
    latent_channels: usize,
    /// Frames per latent frame after the first (1: every frame coded alone; 4: Cosmos-like).
    #[arg(long, default_value_t = 1)]
    temporal_factor: usize,
    /// Start from this autoencoder's weights (its channels; new temporal layers start as a mean
    /// over the group and a copy to each frame).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Compute device: `cpu` (burn Flex) or `wgpu` (needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct AutoencoderReport {
    pub step: usize,
    /// Frames per latent frame after the first.
    #[serde(default = "one")]
    pub temporal_factor: usize,
    pub heldout_frames: usize,
    /// Held-out frames coded in groups of `temporal_factor` (PSNR capped at 100 dB per frame).
    pub psnr_db: f64,
    pub ssim: f64,
    /// With `temporal_factor > 1`: the groups' first frames coded alone (conditioning frames),
    /// scored against each of their decoded copies.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub single_frame_psnr_db: Option<f64>,
    pub latent_std: f64,
}

fn one() -> usize {
    1
}

/// Held-out reconstruction of `frames`, consecutive groups of the model's temporal factor.
fn evaluate(
    model: &Autoencoder,
    frames: &[&Frame],
    device: &Device,
    step: usize,
) -> anyhow::Result<AutoencoderReport> {
    let g = model.temporal_factor();
    let score = |a: &Frame, b: &Frame| -> anyhow::Result<(f64, f64)> {
        Ok((
            wmunit_metrics::psnr::psnr_frame(a, b).min(100.0),
            wmunit_metrics::ssim::ssim_frame(a, b, SsimVariant::Gaussian)?,
        ))
    };
    let (mut psnr, mut ssim, mut single) = (0.0, 0.0, 0.0);
    let mut sq = 0.0;
    let mut latents = 0.0;
    for chunk in frames.chunks(16 * g) {
        let z = model.encode_groups(frames_to_tensor(chunk, device));
        let [n, ..] = z.dims();
        sq += f64::from(z.clone().square().mean().into_scalar::<f32>()) * n as f64;
        latents += n as f64;
        let r = tensor_to_frames(model.decode_frames(z))?;
        for (a, b) in chunk.iter().zip(&r) {
            let (p, s) = score(a, b)?;
            psnr += p;
            ssim += s;
        }
        if g > 1 {
            let firsts: Vec<&Frame> = chunk.iter().step_by(g).copied().collect();
            let r = tensor_to_frames(
                model.decode_frames(model.encode_frames(frames_to_tensor(&firsts, device))),
            )?;
            for (i, b) in r.iter().enumerate() {
                single += score(firsts[i / g], b)?.0;
            }
        }
    }
    let n = frames.len() as f64;
    Ok(AutoencoderReport {
        step,
        temporal_factor: g,
        heldout_frames: frames.len(),
        psnr_db: psnr / n,
        ssim: ssim / n,
        single_frame_psnr_db: (g > 1).then(|| single / n),
        latent_std: (sq / latents).sqrt(),
    })
}

pub fn run(args: AutoencoderArgs) -> anyhow::Result<()> {
    if args.batch == 0 || args.steps == 0 {
        bail!("--batch and --steps must be positive");
    }
    let mut train: Vec<LoadedEpisode> = Vec::new();
    let mut heldout: Vec<LoadedEpisode> = Vec::new();
    for path in &args.data {
        let ds = LeRobotDataset::open(path)?;
        let n = ds.len();
        let hold = (n / 20).max(1).min(n.saturating_sub(1));
        for (i, ep) in LoadedEpisode::load_all(&ds)?.into_iter().enumerate() {
            if i >= n - hold {
                heldout.push(ep)
            } else {
                train.push(ep)
            }
        }
    }
    if train.is_empty() {
        bail!("no training episodes (each dataset needs at least 2 episodes: one is held out)");
    }
    let size = train[0].frames[0].dimensions();
    let plain = crate::device::device(&args.device)?;
    let device = plain.clone().autodiff();
    let g = args.temporal_factor;
    let mut config = AutoencoderConfig {
        latent_channels: args.latent_channels,
        temporal_factor: g,
        ..AutoencoderConfig::default()
    };
    if let Some(dir) = &args.init {
        let source = Autoencoder::load(dir, &plain)?;
        config.channels = source.config.channels;
        config.latent_channels = source.config.latent_channels;
    }
    config
        .validate()
        .map_err(|e| anyhow::anyhow!("--temporal-factor/--latent-channels: {e}"))?;
    if train.iter().all(|e| e.len() < g) {
        bail!("no training episode has {g} frames (--temporal-factor)");
    }
    if !(size.0 as usize).is_multiple_of(config.spatial_factor())
        || !(size.1 as usize).is_multiple_of(config.spatial_factor())
    {
        bail!(
            "frames of {}x{} are not divisible by the autoencoder's factor {}",
            size.0,
            size.1,
            config.spatial_factor()
        );
    }
    let mut model = match &args.init {
        Some(dir) => {
            eprintln!("starting from {}", dir.display());
            Autoencoder::load_trunk(dir, &config, &device)?
        }
        None => config.init(&device),
    }
    .train();
    let mut optim = AdamWConfig::new()
        .with_weight_decay(1e-5)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    // 256 held-out frames: every 4th frame, or for `T > 1` every other group of `T`.
    let eval_frames: Vec<&Frame> = if g == 1 {
        heldout
            .iter()
            .flat_map(|e| e.frames.iter().step_by(4))
            .take(256)
            .collect()
    } else {
        heldout
            .iter()
            .flat_map(|e| e.frames.chunks_exact(g).step_by(2).flatten())
            .take(256 / g * g)
            .collect()
    };
    if eval_frames.is_empty() {
        bail!("the held-out episodes have no group of {g} frames");
    }
    let started = Instant::now();
    for step in 1..=args.steps {
        let mut rng = Rng::derive(args.seed, "autoencoder-batch", step as u64);
        // `batch` groups of `g` consecutive frames (for g = 1, `batch` random frames).
        let mut frames: Vec<&Frame> = Vec::with_capacity(args.batch * g);
        while frames.len() < args.batch * g {
            let ep = &train[rng.below(train.len())];
            if ep.len() >= g {
                let start = rng.below(ep.len() + 1 - g);
                frames.extend(&ep.frames[start..start + g]);
            }
        }
        let mut loss = model.reconstruction_loss(frames_to_tensor(&frames, &device));
        if g > 1 {
            let lone: Vec<&Frame> = frames
                .iter()
                .step_by(g)
                .take(args.batch.div_ceil(4))
                .copied()
                .collect();
            loss = loss + model.single_frame_loss(frames_to_tensor(&lone, &device));
        }
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let lr =
            args.lr * 0.5 * (1.0 + (std::f64::consts::PI * step as f64 / args.steps as f64).cos());
        model = optim.step(lr, model, grads);
        if step % args.log_every == 0 || step == args.steps {
            eprintln!(
                "step {step}/{}  loss {value:.5}  {:.2} steps/s",
                args.steps,
                step as f64 / started.elapsed().as_secs_f64()
            );
        }
        if step % args.save_every == 0 || step == args.steps {
            let mut valid = model.valid();
            let report = evaluate(&valid, &eval_frames, &plain, step)?;
            if step == args.steps {
                // Unit-variance latents for the diffusion model.
                valid.config.latent_scale = 1.0 / report.latent_std.max(1e-6);
            }
            eprintln!(
                "  held-out reconstruction: PSNR {:.2} dB, SSIM {:.4} over {} frames{}",
                report.psnr_db,
                report.ssim,
                report.heldout_frames,
                report
                    .single_frame_psnr_db
                    .map(|p| format!(" (groups of {g}; a lone frame: PSNR {p:.2} dB)"))
                    .unwrap_or_default()
            );
            valid.save(&args.out)?;
            crate::write_atomic(
                &args.out.join("report.json"),
                serde_json::to_string_pretty(&report)?.as_bytes(),
            )?;
        }
    }
    println!("trained {}", args.out.display());
    Ok(())
}
