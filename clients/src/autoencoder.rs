//! `wmunit autoencoder`: the world model's video autoencoder on its own — `reconstruct` codes a
//! video and writes what comes back, `eval` scores reconstructions of held-out episodes
//! (`autoencoder_eval`).

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use wmunit_model::wm::{Autoencoder, codec};
use wmunit_video::{Video, read_video, write_video};

#[derive(Subcommand)]
pub enum AutoencoderCommand {
    /// Encode a video and decode it back (frame 0 alone, then groups of the temporal factor).
    Reconstruct(ReconstructArgs),
    /// Reconstruction quality on held-out episodes, per dataset (embodiment).
    Eval(crate::autoencoder_eval::AutoencoderEvalArgs),
}

#[derive(Args)]
pub struct ReconstructArgs {
    /// Autoencoder checkpoint (`config.json` + `model.safetensors`), e.g. a world model's
    /// `autoencoder/` folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// A video (.mp4, .gif, a folder of frames, ...) whose size fits the checkpoint.
    #[arg(long)]
    input: PathBuf,
    /// Where to write the reconstruction: .mp4, .gif, or a folder of PNG frames.
    #[arg(long)]
    out: PathBuf,
    /// Drop trailing frames that do not fill a group instead of refusing the video.
    #[arg(long)]
    trim: bool,
}

pub fn run(cmd: AutoencoderCommand) -> anyhow::Result<()> {
    match cmd {
        AutoencoderCommand::Reconstruct(args) => reconstruct(args),
        AutoencoderCommand::Eval(args) => crate::autoencoder_eval::run(args),
    }
}

fn reconstruct(args: ReconstructArgs) -> anyhow::Result<()> {
    let device = crate::device::device("cpu")?;
    let ae = Autoencoder::load(&args.checkpoint, &device)?;
    let video = read_video(&args.input)?;
    let fps = video.fps;
    let mut frames = video.into_frames();
    if args.trim {
        frames.truncate(codec::codable_len(&ae, frames.len()));
    }
    let out = codec::reconstruct(&ae, &frames, &device)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.input.display()))?;
    let psnr: f64 = frames
        .iter()
        .zip(&out)
        .map(|(a, b)| wmunit_metrics::psnr::psnr_frame(a, b).min(100.0))
        .sum::<f64>()
        / out.len() as f64;
    let n = out.len();
    write_video(
        &args.out,
        &Video::new(out, fps).map_err(|e| anyhow::anyhow!("{e}"))?,
    )
    .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!(
        "{} frames -> {} (PSNR {psnr:.2} dB against the input)",
        n,
        args.out.display()
    );
    Ok(())
}
