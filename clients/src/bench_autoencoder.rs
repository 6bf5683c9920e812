//! `wmunit bench autoencoder`: the autoencoder's costs, for several checkpoints in one run (by
//! default the shipped tabletop autoencoder next to the one inside the shipped world model):
//! decoding one rollout chunk's latents and encoding its conditioning frame (inference, the
//! CPU kernels), and training throughput — frames per second through a full step (the loss of
//! `batch` groups plus a quarter as many lone frames, backward, AdamW), as `train autoencoder`
//! runs it.

use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Distribution, Tensor};
use clap::Args;
use serde::Serialize;
use wmunit_model::wm::Autoencoder;

use wmunit_metrics::weights::shipped;

use crate::bench::median_ms;

#[derive(Args)]
pub struct AutoencoderBenchArgs {
    /// Autoencoder checkpoints (repeat); default: weights/autoencoder-tabletop and
    /// weights/wm-unit-tabletop/autoencoder.
    #[arg(long)]
    checkpoint: Vec<PathBuf>,
    /// Frame size `HxW` (default 64x64).
    #[arg(long, default_value = "64x64")]
    size: String,
    /// Frames per rollout chunk.
    #[arg(long, default_value_t = 4)]
    horizon: usize,
    /// Groups per training step.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Timed training steps (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    train_steps: usize,
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct Row {
    checkpoint: String,
    parameters: usize,
    spatial_factor: usize,
    temporal_factor: usize,
    latent_channels: usize,
    decode_chunk_ms: f64,
    encode_frame_ms: f64,
    train_frames_per_s: f64,
}

pub fn run(args: AutoencoderBenchArgs) -> anyhow::Result<()> {
    let (h, w) = args
        .size
        .split_once('x')
        .and_then(|(h, w)| Some((h.parse::<usize>().ok()?, w.parse::<usize>().ok()?)))
        .ok_or_else(|| anyhow::anyhow!("--size `{}`: expected HxW, e.g. 64x64", args.size))?;
    let checkpoints = if args.checkpoint.is_empty() {
        vec![
            shipped("autoencoder-tabletop").map_err(anyhow::Error::msg)?,
            shipped("wm-unit-tabletop")
                .map_err(anyhow::Error::msg)?
                .join("autoencoder"),
        ]
    } else {
        args.checkpoint.clone()
    };
    let device = crate::device::device("cpu")?;
    let mut rows = Vec::new();
    for dir in &checkpoints {
        let ae = Autoencoder::load(dir, &device)?;
        ae.check_frame_size(w, h, 3)
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let c = &ae.config;
        let (t, f) = (c.temporal_factor, c.spatial_factor());
        if !args.horizon.is_multiple_of(t) {
            anyhow::bail!(
                "--horizon {} is not a multiple of {}'s temporal factor {t}",
                args.horizon,
                dir.display()
            );
        }
        let latents = Tensor::<4>::random(
            [args.horizon / t, c.latent_channels, h / f, w / f],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let decode = median_ms(args.repeats, || {
            let _ = ae.decode_frames(latents.clone()).into_data();
        });
        let frame = Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(-1.0, 1.0), &device);
        let encode = median_ms(args.repeats, || {
            let _ = ae.encode_frames(frame.clone()).into_data();
        });
        // Training: the trainer's step on random frames.
        let ad = device.clone().autodiff();
        let mut model = Autoencoder::load(dir, &ad)?.train();
        let mut optim = AdamWConfig::new().init();
        let lone = if t > 1 { args.batch.div_ceil(4) } else { 0 };
        let mut step = |model: Autoencoder| {
            let x = Tensor::<4>::random(
                [args.batch * t, 3, h, w],
                Distribution::Uniform(-1.0, 1.0),
                &ad,
            );
            let mut loss = model.reconstruction_loss(x.clone(), None);
            if lone > 0 {
                loss = loss + model.single_frame_loss(x.narrow(0, 0, lone), None);
            }
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            optim.step(1e-4, model, grads)
        };
        model = step(model);
        let started = Instant::now();
        for _ in 0..args.train_steps.max(1) {
            model = step(model);
        }
        let seconds = started.elapsed().as_secs_f64();
        let frames = (args.train_steps.max(1) * (args.batch * t + lone)) as f64;
        let row = Row {
            checkpoint: dir.display().to_string(),
            parameters: ae.num_params(),
            spatial_factor: f,
            temporal_factor: t,
            latent_channels: c.latent_channels,
            decode_chunk_ms: decode,
            encode_frame_ms: encode,
            train_frames_per_s: frames / seconds,
        };
        println!(
            "{}: {} parameters, {f}x spatial, {t}x temporal, {} latent channels: decode a {}-frame chunk {:.1} ms, encode a frame {:.1} ms, training {:.1} frames/s",
            row.checkpoint,
            row.parameters,
            row.latent_channels,
            args.horizon,
            decode,
            encode,
            row.train_frames_per_s
        );
        rows.push(row);
    }
    if let (Some(first), true) = (rows.first(), rows.len() > 1) {
        for r in &rows[1..] {
            println!(
                "{} against {}: decode {:.2}x, training {:.2}x",
                first.checkpoint,
                r.checkpoint,
                r.decode_chunk_ms / first.decode_chunk_ms,
                first.train_frames_per_s / r.train_frames_per_s
            );
        }
    }
    if let Some(out) = &args.out {
        crate::write_atomic(out, serde_json::to_string_pretty(&rows)?.as_bytes())?;
    }
    Ok(())
}
