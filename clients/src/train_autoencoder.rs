//! `wmunit train autoencoder`: the world model's video autoencoder on the frames of LeRobot
//! datasets, with held-out reconstruction PSNR/SSIM (the metrics crate) at every checkpoint.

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
    /// Compute device: `cpu` (burn Flex) or `wgpu` (needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct AutoencoderReport {
    pub step: usize,
    pub heldout_frames: usize,
    pub psnr_db: f64,
    pub ssim: f64,
    pub latent_std: f64,
}

/// `[N, 3, H, W]` in [-1, 1] from RGB8 frames.
fn evaluate(
    model: &Autoencoder,
    frames: &[&Frame],
    device: &Device,
    step: usize,
) -> anyhow::Result<AutoencoderReport> {
    let mut psnr = 0.0;
    let mut ssim = 0.0;
    let mut sq = 0.0;
    let mut count = 0.0;
    for chunk in frames.chunks(16) {
        let x = frames_to_tensor(chunk, device);
        let z = model.encode_frames(x);
        let zs = z.clone().square().mean().into_scalar::<f32>();
        sq += f64::from(zs) * chunk.len() as f64;
        count += chunk.len() as f64;
        let r = tensor_to_frames(model.decode_frames(z))?;
        for (a, b) in chunk.iter().zip(&r) {
            psnr += wmunit_metrics::psnr::psnr_frame(a, b).min(100.0);
            ssim += wmunit_metrics::ssim::ssim_frame(a, b, SsimVariant::Gaussian)?;
        }
    }
    let n = frames.len() as f64;
    Ok(AutoencoderReport {
        step,
        heldout_frames: frames.len(),
        psnr_db: psnr / n,
        ssim: ssim / n,
        latent_std: (sq / count).sqrt(),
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
    let config = AutoencoderConfig {
        latent_channels: args.latent_channels,
        ..AutoencoderConfig::default()
    };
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
    let mut model = config.init(&device).train();
    let mut optim = AdamWConfig::new()
        .with_weight_decay(1e-5)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    let eval_frames: Vec<&Frame> = heldout
        .iter()
        .flat_map(|e| e.frames.iter().step_by(4))
        .take(256)
        .collect();
    let started = Instant::now();
    for step in 1..=args.steps {
        let mut rng = Rng::derive(args.seed, "autoencoder-batch", step as u64);
        let frames: Vec<&Frame> = (0..args.batch)
            .map(|_| {
                let ep = &train[rng.below(train.len())];
                &ep.frames[rng.below(ep.len())]
            })
            .collect();
        let loss = model.reconstruction_loss(frames_to_tensor(&frames, &device));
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
                "  held-out reconstruction: PSNR {:.2} dB, SSIM {:.4} over {} frames",
                report.psnr_db, report.ssim, report.heldout_frames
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
