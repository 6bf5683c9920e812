//! `wmunit bench rollout`: speed of the world model on the CPU backend — time to the first chunk,
//! generated frames per second over a K-chunk rollout, peak memory, and the DiT forward's
//! achieved GFLOP/s (from its counted multiply-accumulates) against this machine's peak (an FMA
//! loop measured in the same run, or `--peak-gflops`), on the CPU kernel and on burn's forward.
//! `--sweep` also scores rollouts of held-out episodes at several sampler step counts (PSNR, flow
//! EPE and FVD against the recorded videos).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use serde::Serialize;
use wmunit_data::tabletop::{Config, Kind, Split, generate};
use wmunit_metrics::epe::epe_video;
use wmunit_metrics::frechet::Covariance;
use wmunit_metrics::fvd::{FvdAccumulator, video_features};
use wmunit_metrics::i3d::{FEATURE_DIM, I3d};
use wmunit_metrics::psnr::psnr_frame;
use wmunit_metrics::weights::shipped;
use wmunit_model::wm::rollout::frame_times;
use wmunit_model::wm::{DitCondition, RolloutSpec, WorldModel};
use wmunit_video::Video;

#[derive(Args)]
pub struct RolloutBenchArgs {
    /// World-model checkpoint (default: the shipped `weights/wm-unit-tabletop`).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value_t = 10)]
    chunks: usize,
    /// Timed repeats of the whole rollout (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// The machine's peak GFLOP/s the DiT's rate is compared with (default: measured in this run
    /// with an FMA loop on every core).
    #[arg(long)]
    peak_gflops: Option<f64>,
    /// Also score held-out rollouts at these sampler step counts (comma-separated).
    #[arg(long, value_delimiter = ',')]
    sweep: Vec<usize>,
    /// Held-out episodes per sweep point.
    #[arg(long, default_value_t = 8)]
    sweep_episodes: usize,
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct SweepRow {
    steps: usize,
    rollouts: usize,
    psnr_db: f64,
    flow_epe_px: f64,
    /// Biased-covariance FVD of the rollouts' first 16 frames against the recorded videos'. From
    /// a handful of videos it is dominated by the sample size: compare rows, not other tables.
    fvd_biased: Option<f64>,
    seconds: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    checkpoint: String,
    steps: usize,
    chunks: usize,
    frames_per_chunk: usize,
    first_chunk_s: f64,
    rollout_s: f64,
    frames_per_s: f64,
    realtime_factor: f64,
    /// The peak the rates are compared with, and whether it was measured here.
    peak_gflops: f64,
    peak_measured: bool,
    dit_forward_ms: f64,
    dit_gflops: f64,
    dit_fraction_of_peak: f64,
    /// The same forward at the server's default batch (8 rollouts).
    dit_batch_rows: usize,
    dit_batch_forward_ms: f64,
    dit_batch_gflops: f64,
    dit_batch_fraction_of_peak: f64,
    /// Whether the forwards above ran on the fused CPU kernel (what rollouts use on this device).
    dit_cpu_kernel: bool,
    /// burn's own forward of the same network, same inputs (the kernel's reference), batch 1 and
    /// the server's batch.
    dit_burn_forward_ms: f64,
    dit_burn_batch_forward_ms: f64,
    /// The autoencoder's part of one chunk: decoding its latent frames to `frames_per_chunk`
    /// frames, and encoding the last one as the next chunk's conditioning frame.
    decode_chunk_ms: f64,
    encode_frame_ms: f64,
    peak_rss_mib: f64,
    sweep: Vec<SweepRow>,
}

/// Median seconds of `repeats` calls of `f`, after one warm-up call.
fn median_of(repeats: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut times: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64()
        })
        .collect();
    median(&mut times)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn held_out_spec(
    wm: &WorldModel,
    index: usize,
    kind: Kind,
    chunks: usize,
    steps: Option<usize>,
) -> Option<(RolloutSpec, Vec<wmunit_video::Frame>)> {
    let info = wm.info();
    let config = Config {
        height: info.height as u32,
        width: info.width as u32,
        ..Config::default()
    };
    let ep = generate(0, Split::Test, index, kind, &config);
    let (hz, dim) = (info.horizon, kind.dim());
    let chunks = chunks.min((ep.frames.len() - 1) / hz);
    if chunks == 0 {
        return None;
    }
    let state = (0..chunks)
        .flat_map(|c| ep.states[c * hz * dim..(c * hz + 1) * dim].to_vec())
        .collect();
    let truth = ep.frames[1..=chunks * hz].to_vec();
    Some((
        RolloutSpec {
            observation: ep.frames[0].clone(),
            embodiment: kind.embodiment().into(),
            state,
            actions: ep.actions[..chunks * hz * dim].to_vec(),
            chunks,
            steps,
            guidance: None,
            seed: index as u64,
            scene: None,
        },
        truth,
    ))
}

pub fn run(args: RolloutBenchArgs) -> anyhow::Result<()> {
    let dir = match args.checkpoint.clone() {
        Some(d) => d,
        None => shipped("wm-unit-tabletop").map_err(anyhow::Error::msg)?,
    };
    let device = Device::flex();
    let wm = WorldModel::load(&dir, &device)
        .with_context(|| format!("cannot load {}", dir.display()))?;
    let info = wm.info().clone();
    // Episode 0 may be shorter than K chunks: use the first one that is long enough.
    let (spec, _) = (0..200)
        .find_map(|i| {
            held_out_spec(&wm, i, Kind::Humanoid, args.chunks, None)
                .filter(|(s, _)| s.chunks == args.chunks)
        })
        .context("no held-out episode is long enough")?;

    let _ = wm.rollout(vec![spec.clone()], |_, _, _| {})?; // warm-up
    let mut first = Vec::new();
    let mut total = Vec::new();
    for _ in 0..args.repeats.max(1) {
        let t0 = Instant::now();
        let mut t_first = None;
        wm.rollout(vec![spec.clone()], |_, c, _| {
            if c == 0 {
                t_first = Some(t0.elapsed().as_secs_f64());
            }
        })?;
        total.push(t0.elapsed().as_secs_f64());
        first.push(t_first.unwrap_or(f64::NAN));
    }
    let (first_chunk_s, rollout_s) = (median(&mut first), median(&mut total));
    let frames = (args.chunks * info.horizon) as f64;

    // The DiT alone: one forward at the batch a guided or unguided sampler step uses, and at
    // the server's default batch of 8 rollouts.
    let cfg = &wm.config.dit;
    let (c, h, w) = wm.latent_shape();
    let t = wm.latent_frames() + 1;
    let guided_rows = if info.default_guidance != 1.0 { 2 } else { 1 };
    // `kernel`: the forward rollouts use (the CPU kernel on this device); else burn's own.
    let time_dit = |rows: usize, kernel: bool| {
        let x = Tensor::<5>::random([rows, t, c, h, w], Distribution::Normal(0.0, 1.0), &device);
        let tau = frame_times(&vec![0.5; rows], wm.latent_frames(), &device);
        let cond = DitCondition {
            context: (cfg.context_dim > 0)
                .then(|| Tensor::zeros([rows, info.unit_queries, cfg.context_dim], &device)),
            per_frame: (cfg.frame_cond_dim > 0)
                .then(|| Tensor::zeros([rows, t, cfg.frame_cond_dim], &device)),
        };
        let seconds = median_of(20, || {
            let v = match kernel {
                true => wm.dit_forward(x.clone(), tau.clone(), &cond),
                false => wm.dit().forward(x.clone(), tau.clone(), &cond),
            };
            let _ = v.into_data();
        });
        let macs = cfg.forward_macs(rows, t, h, w, info.unit_queries);
        (seconds, 2.0 * macs as f64 / seconds / 1e9)
    };
    let (dit_s, gflops) = time_dit(guided_rows, true);
    let batch_rows = 8 * guided_rows;
    let (dit_batch_s, batch_gflops) = time_dit(batch_rows, true);
    let (burn_s, _) = time_dit(guided_rows, false);
    let (burn_batch_s, _) = time_dit(batch_rows, false);
    let peak = args
        .peak_gflops
        .unwrap_or_else(|| wmunit_kernels::peak::fma_peak_gflops(300, 5));

    // The autoencoder's share of a chunk: decoding its latent frames, re-encoding its last frame.
    let latents = Tensor::<4>::random(
        [wm.latent_frames(), c, h, w],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let decode_s = median_of(10, || {
        let _ = wm.autoencoder.decode_frames(latents.clone()).into_data();
    });
    let [fh, fw] = [info.height, info.width];
    let frame = Tensor::<4>::random([1, 3, fh, fw], Distribution::Uniform(-1.0, 1.0), &device);
    let encode_s = median_of(10, || {
        let _ = wm.autoencoder.encode_frames(frame.clone()).into_data();
    });

    let mut sweep = Vec::new();
    let i3d = match args.sweep.is_empty() {
        true => None,
        false => Some(I3d::new(&wmunit_metrics::default_device())?),
    };
    // The recorded videos are the same at every sweep point: their I3D features are computed once.
    let mut truth_features: Option<Vec<[f32; FEATURE_DIM]>> = None;
    for &steps in &args.sweep {
        let t0 = Instant::now();
        let pairs: Vec<_> = (0..args.sweep_episodes)
            .filter_map(|i| held_out_spec(&wm, i, Kind::Humanoid, args.chunks, Some(steps)))
            .collect();
        let (specs, truths): (Vec<_>, Vec<_>) = pairs.into_iter().unzip();
        let videos = wm.rollout(specs, |_, _, _| {})?;
        let video = |f: &[wmunit_video::Frame]| {
            Video::new(f.to_vec(), info.fps).map_err(anyhow::Error::msg)
        };
        let i3d = i3d.as_ref().context("I3D is loaded for a sweep")?;
        let truth_features = match &mut truth_features {
            Some(f) => f,
            none => none.insert(
                truths
                    .iter()
                    .map(|gt| Ok(video_features(i3d, &video(gt)?)?))
                    .collect::<anyhow::Result<Vec<_>>>()?,
            ),
        };
        let (mut psnr, mut epe, mut n) = (0.0, 0.0, 0usize);
        let mut fvd = FvdAccumulator::default();
        for ((v, gt), gt_features) in videos.iter().zip(&truths).zip(truth_features.iter()) {
            for (a, b) in v.iter().zip(gt) {
                psnr += psnr_frame(a, b).min(100.0) / v.len() as f64;
            }
            epe += epe_video(&video(v)?, &video(gt)?)?;
            fvd.add_pred(&video_features(i3d, &video(v)?)?)?;
            fvd.add_reference(gt_features)?;
            n += 1;
        }
        sweep.push(SweepRow {
            steps,
            rollouts: n,
            psnr_db: psnr / n.max(1) as f64,
            flow_epe_px: epe / n.max(1) as f64,
            fvd_biased: fvd.distance(Covariance::Biased).ok(),
            seconds: t0.elapsed().as_secs_f64(),
        });
    }

    let report = Report {
        checkpoint: dir.display().to_string(),
        steps: info.default_steps,
        chunks: args.chunks,
        frames_per_chunk: info.horizon,
        first_chunk_s,
        rollout_s,
        frames_per_s: frames / rollout_s,
        realtime_factor: frames / rollout_s / info.fps,
        peak_gflops: peak,
        peak_measured: args.peak_gflops.is_none(),
        dit_forward_ms: dit_s * 1e3,
        dit_gflops: gflops,
        dit_fraction_of_peak: gflops / peak,
        dit_batch_rows: batch_rows,
        dit_batch_forward_ms: dit_batch_s * 1e3,
        dit_batch_gflops: batch_gflops,
        dit_batch_fraction_of_peak: batch_gflops / peak,
        dit_cpu_kernel: wm.dit_on_cpu_kernel(),
        dit_burn_forward_ms: burn_s * 1e3,
        dit_burn_batch_forward_ms: burn_batch_s * 1e3,
        decode_chunk_ms: decode_s * 1e3,
        encode_frame_ms: encode_s * 1e3,
        peak_rss_mib: peak_rss_mib(),
        sweep,
    };
    println!(
        "{} ({} steps, batch 1): first chunk {:.3} s; {} chunks = {} frames in {:.2} s = {:.1} frames/s ({:.1}x real time at {} fps)",
        report.checkpoint,
        report.steps,
        report.first_chunk_s,
        report.chunks,
        frames,
        report.rollout_s,
        report.frames_per_s,
        report.realtime_factor,
        info.fps
    );
    println!(
        "DiT forward ({guided_rows} rows x {t} frames): {:.2} ms, {:.1} GFLOP/s = {:.0}% of {:.0} GFLOP/s ({}); at {batch_rows} rows: {:.2} ms, {:.1} GFLOP/s = {:.0}%",
        report.dit_forward_ms,
        report.dit_gflops,
        100.0 * report.dit_fraction_of_peak,
        peak,
        match (
            report.peak_measured,
            wmunit_kernels::peak::wider_vectors_than_measured()
        ) {
            (false, _) => "given",
            (true, false) => "FMA loop, this run",
            (true, true) =>
                "FMA loop on 256-bit vectors, this run; this CPU has AVX-512, so up to 2x more",
        },
        report.dit_batch_forward_ms,
        report.dit_batch_gflops,
        100.0 * report.dit_batch_fraction_of_peak,
    );
    println!(
        "  {}; burn's forward of the same network: {:.2} ms ({:.1}x), at {batch_rows} rows {:.2} ms ({:.1}x)",
        match report.dit_cpu_kernel {
            true => "on the fused CPU kernel",
            false => "on burn's operations (no CPU kernel on this device)",
        },
        report.dit_burn_forward_ms,
        report.dit_burn_forward_ms / report.dit_forward_ms,
        report.dit_burn_batch_forward_ms,
        report.dit_burn_batch_forward_ms / report.dit_batch_forward_ms,
    );
    println!(
        "autoencoder per chunk: decode {} frames {:.2} ms, encode the next conditioning frame {:.2} ms; peak RSS {:.0} MiB",
        info.horizon, report.decode_chunk_ms, report.encode_frame_ms, report.peak_rss_mib
    );
    for r in &report.sweep {
        println!(
            "  {:>3} steps: PSNR {:.2} dB, flow EPE {:.3} px, FVD {} over {} rollouts ({:.1} s)",
            r.steps,
            r.psnr_db,
            r.flow_epe_px,
            r.fvd_biased.map_or_else(
                || "n/a (fewer than 2 videos of 16 frames)".into(),
                |d| format!("{d:.0}")
            ),
            r.rollouts,
            r.seconds
        );
    }
    if let Some(p) = &args.json {
        crate::write_atomic(
            p,
            (serde_json::to_string_pretty(&report)? + "\n").as_bytes(),
        )?;
    }
    Ok(())
}
