//! `wmunit train autoencoder`: the world model's video autoencoder on the frames of LeRobot
//! datasets. With `--temporal-factor T > 1` a batch is groups of `T` consecutive frames, plus a
//! quarter as many lone frames (how a conditioning frame is coded); `--init` starts from another
//! autoencoder's layers, e.g. a trained per-frame one, and with `--decoder-only true` trains
//! only its decoder, the encoder and latent scale kept bit for bit. `--moving-weight` weighs the
//! loss up on the pixels of the effector and the objects (exact masks on benchmark datasets), and
//! `--object-weight` the objects' apart from the effector's. Every
//! checkpoint is evaluated on held-out episodes — PSNR/SSIM, the moving-region PSNR, and on
//! benchmark datasets where the effector and the task object are found in the reconstructions
//! — and the row appended to `training_eval.jsonl`; `--resume` continues exactly (weights,
//! AdamW's moments, step). Training clips are streamed (`wmunit_data::Stream`), so memory does
//! not grow with the data.

use std::path::{Path, PathBuf};
use std::sync::Arc;
pub use wmunit_model::wm::frames::{frames_to_tensor, tensor_to_frames};

use anyhow::bail;
use burn::module::Module;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use clap::Args;

use crate::tabletop_truth::{EpisodeTruth, Localisation, LocalisationSum, Tabletop};
use serde::{Deserialize, Serialize};
use wmunit_data::rng::Rng;
use wmunit_data::stream::MakeSamples;
use wmunit_data::tabletop::FrameMasks;
use wmunit_data::{DataError, LeRobotDataset, LoadedEpisode, Stream, StreamConfig};
use wmunit_metrics::region::{self, Mask};
use wmunit_metrics::ssim::SsimVariant;
use wmunit_model::distributed::Single;
use wmunit_model::wm::{Autoencoder, AutoencoderConfig};
use wmunit_train::{
    Evaluation, Gradients, Progress, RunState, Schedule, Settings, Task, TrainLoop, resume_files,
};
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
    /// Groups of `--temporal-factor` frames per step (frames for a per-frame model).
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
    /// Latent channels. Default 8; with `--init`, the checkpoint's, and more than the
    /// checkpoint's widens its latent (the new channels start unused: the same reconstruction).
    #[arg(long)]
    latent_channels: Option<usize>,
    /// Frames per latent frame after the first (1: every frame coded alone; 4: Cosmos-like).
    /// Default 1; with `--init`, the checkpoint's (another value adds or replaces the temporal
    /// layers, e.g. a 4× model from a per-frame one; refused with `--decoder-only`).
    #[arg(long)]
    temporal_factor: Option<usize>,
    /// Pixel cell moved onto channels before the first convolution (1: none). The spatial
    /// factor is `patch · 2^levels`.
    #[arg(long, default_value_t = 1)]
    patch: usize,
    /// Channels per level, comma-separated, one 2× downsampling each; `none` for no levels
    /// (then `--width` sets the channels).
    #[arg(long, default_value = "32,64,128")]
    channels: String,
    /// Channels at the latent resolution of a model without levels.
    #[arg(long)]
    width: Option<usize>,
    /// Residual blocks at the latent resolution (encoder and decoder each).
    #[arg(long, default_value_t = 1)]
    mid_blocks: usize,
    /// Extra loss weight on the pixels of the effector and the objects: a pixel there weighs
    /// `1 + this` (the objects' see `--object-weight`). Benchmark datasets have exact masks;
    /// elsewhere the pixels differing from their episode's per-pixel temporal median by more
    /// than 24 levels count.
    #[arg(long, default_value_t = 0.0)]
    moving_weight: f64,
    /// Extra loss weight on the objects' pixels, apart from the effector's (which keep
    /// `--moving-weight`; a pixel the agent covers is the agent's). Default: `--moving-weight`.
    /// Only benchmark datasets tell the two apart; elsewhere every moving pixel gets
    /// `--moving-weight`.
    #[arg(long)]
    object_weight: Option<f64>,
    /// Start from this autoencoder's weights (its channels; new temporal layers start as a mean
    /// over the group and a copy to each frame).
    #[arg(long)]
    init: Option<PathBuf>,
    /// With `--init`: train only the decoder, the encoder (and its latent scale) kept exactly as
    /// the checkpoint's, so world models trained on its latents stay valid and get the new
    /// decoder as it is. The architecture is the checkpoint's.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    decoder_only: bool,
    /// Continue the run in `--out` from its last checkpoint (weights, AdamW's moments, step).
    #[arg(long)]
    resume: bool,
    /// Stop with a checkpoint at this step, keeping the schedule of `--steps`; `--resume` goes on
    /// (with another `--steps` if need be: the cosine schedule then continues at that length).
    #[arg(long)]
    stop_at: Option<usize>,
    /// Compute device: `cpu` (burn Flex) or `wgpu` (needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    loader: crate::train::LoaderArgs,
}

/// Held-out episodes evaluated per dataset (all of them on datasets up to 1280 episodes).
const MAX_HELDOUT: usize = 64;

impl AutoencoderArgs {
    fn config(&self) -> anyhow::Result<AutoencoderConfig> {
        let channels = if self.channels.trim() == "none" {
            Vec::new()
        } else {
            self.channels
                .split(',')
                .map(|c| c.trim().parse::<usize>())
                .collect::<Result<Vec<_>, _>>()
                .map_err(|_| {
                    anyhow::anyhow!(
                        "--channels `{}`: expected comma-separated counts, e.g. 32,64,128, or `none`",
                        self.channels
                    )
                })?
        };
        let config = AutoencoderConfig {
            channels,
            latent_channels: self.latent_channels.unwrap_or(8),
            temporal_factor: self.temporal_factor.unwrap_or(1),
            patch: self.patch,
            mid_blocks: self.mid_blocks,
            width: self.width,
            ..AutoencoderConfig::default()
        };
        config.validate().map_err(|e| {
            anyhow::anyhow!(
                "--channels/--width/--patch/--mid-blocks/--temporal-factor/--latent-channels: {e}"
            )
        })?;
        Ok(config)
    }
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
    /// PSNR over the pixels that move (differ from their episode's temporal median by more than
    /// 24 levels), pooled per episode, mean over episodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moving_psnr_db: Option<f64>,
    /// With `temporal_factor > 1`: the groups' first frames coded alone (conditioning frames),
    /// scored against each of their decoded copies.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub single_frame_psnr_db: Option<f64>,
    /// Tabletop datasets: the effector and task-object locators on the reconstructions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tabletop: Option<Localisation>,
    pub latent_std: f64,
}

fn one() -> usize {
    1
}

/// Held-out frames for the periodic evaluation: consecutive groups of the model's temporal
/// factor from one episode, with that episode's moving-pixel masks.
struct EvalEpisode<'a> {
    episode: &'a LoadedEpisode,
    /// Indices of the scored frames, whole groups.
    frames: Vec<usize>,
    /// The scored frames' moving pixels: exact for benchmark datasets, else from the episode's
    /// temporal median.
    masks: Vec<Mask>,
    truth: Option<EpisodeTruth>,
}

/// Held-out reconstruction of the evaluation groups.
fn evaluate(
    model: &Autoencoder,
    episodes: &[EvalEpisode],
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
    let (mut psnr, mut ssim, mut single, mut n) = (0.0, 0.0, 0.0, 0usize);
    let (mut moving, mut moving_episodes) = (0.0, 0usize);
    let mut sq = 0.0;
    let mut latents = 0.0;
    let mut localisation = LocalisationSum::default();
    for ep in episodes {
        let frames: Vec<&Frame> = ep.frames.iter().map(|&i| &ep.episode.frames[i]).collect();
        let mut recon: Vec<Frame> = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(16 * g) {
            let z = model.encode_groups(frames_to_tensor(chunk, device));
            let [zn, ..] = z.dims();
            sq += f64::from(z.clone().square().mean().into_scalar::<f32>()) * zn as f64;
            latents += zn as f64;
            recon.extend(tensor_to_frames(model.decode_frames(z))?);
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
        let (mut sse, mut values) = (0u64, 0u64);
        for ((a, b), mask) in frames.iter().zip(&recon).zip(&ep.masks) {
            let (p, s) = score(a, b)?;
            psnr += p;
            ssim += s;
            n += 1;
            let (e, v) = region::masked_sse(a, b, mask);
            sse += e;
            values += v;
        }
        if values > 0 {
            moving += region::psnr_from_sse(sse, values).min(100.0);
            moving_episodes += 1;
        }
        if let Some(t) = &ep.truth {
            localisation.add(t, &ep.frames, &recon, &frames);
        }
    }
    let nf = n.max(1) as f64;
    Ok(AutoencoderReport {
        step,
        temporal_factor: g,
        heldout_frames: n,
        psnr_db: psnr / nf,
        ssim: ssim / nf,
        moving_psnr_db: (moving_episodes > 0).then(|| moving / moving_episodes as f64),
        single_frame_psnr_db: (g > 1).then(|| single / nf),
        tabletop: episodes
            .iter()
            .any(|e| e.truth.is_some())
            .then(|| localisation.finish()),
        latent_std: (sq / latents.max(1.0)).sqrt(),
    })
}

/// The extra loss weights of the moving pixels: a pixel weighs 1 + `effector` where the agent is,
/// 1 + `objects` on an object the agent does not cover, 1 elsewhere.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ExtraWeights {
    effector: f32,
    objects: f32,
}

impl ExtraWeights {
    fn of(args: &AutoencoderArgs) -> anyhow::Result<ExtraWeights> {
        let objects = args.object_weight.unwrap_or(args.moving_weight);
        for (flag, w) in [
            ("--moving-weight", args.moving_weight),
            ("--object-weight", objects),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                bail!("{flag} must be a finite number ≥ 0, got {w}");
            }
        }
        Ok(ExtraWeights {
            effector: args.moving_weight as f32,
            objects: objects as f32,
        })
    }

    fn any(&self) -> bool {
        self.effector > 0.0 || self.objects > 0.0
    }
}

/// Where an episode's moving pixels are, for the loss weights.
enum MovingPixels {
    /// The benchmark's exact masks (effector and objects apart), one per frame.
    Exact(Vec<FrameMasks>),
    /// The episode's per-pixel temporal median: a pixel moves where it differs by more than
    /// `region::MOVING_THRESHOLD` levels.
    Median(Frame),
}

impl MovingPixels {
    fn of(episode: &LoadedEpisode, tabletop: Option<&Tabletop>) -> anyhow::Result<MovingPixels> {
        Ok(match tabletop {
            Some(t) => MovingPixels::Exact(
                t.truth(episode.episode.index, &episode.episode.state)?
                    .masks,
            ),
            None => MovingPixels::Median(region::temporal_median(&episode.frames)),
        })
    }

    /// Frame `index`'s loss weight per pixel (row-major).
    fn weights(&self, frame: &Frame, index: usize, extra: ExtraWeights) -> Vec<f32> {
        match self {
            MovingPixels::Exact(masks) => {
                let m = &masks[index];
                m.effector
                    .iter()
                    .zip(&m.objects)
                    .map(|(&effector, &object)| match (effector, object) {
                        (true, _) => 1.0 + extra.effector,
                        (false, true) => 1.0 + extra.objects,
                        (false, false) => 1.0,
                    })
                    .collect()
            }
            MovingPixels::Median(median) => region::moving_masks(
                std::slice::from_ref(frame),
                median,
                region::MOVING_THRESHOLD,
            )[0]
            .bits
            .iter()
            .map(|&moving| if moving { 1.0 + extra.effector } else { 1.0 })
            .collect(),
        }
    }
}

/// One training sample: `g` consecutive frames of an episode and, with extra weights on the
/// moving pixels, each frame's per-pixel loss weights.
struct Clip {
    frames: Vec<Frame>,
    weights: Option<Vec<Vec<f32>>>,
}

/// Per-pixel loss weights of frames (one row-major slice each) as `[N, 1, H, W]`.
fn weight_tensor(weights: &[&[f32]], (w, h): (u32, u32), device: &Device) -> Tensor<4> {
    let v: Vec<f32> = weights.iter().flat_map(|m| m.iter().copied()).collect();
    Tensor::from_data(
        TensorData::new(v, [weights.len(), 1, h as usize, w as usize]),
        device,
    )
}

/// Makes the clips starting at the asked frames of training episode `e` (`refs[e]` = dataset,
/// position in its episode list) on a stream worker: the episode is decoded, and its moving
/// pixels found, only while its clips are cut.
fn clip_maker(
    datasets: Vec<Arc<LeRobotDataset>>,
    tabletops: Vec<Option<Arc<Tabletop>>>,
    refs: Vec<(usize, usize)>,
    g: usize,
    size: (u32, u32),
    extra: ExtraWeights,
) -> Result<Arc<MakeSamples<Clip>>, DataError> {
    let keys = datasets
        .iter()
        .map(|ds| ds.first_video_key())
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Arc::new(move |e, starts| {
        let (d, i) = refs[e];
        let ds = &datasets[d];
        let ep = LoadedEpisode::load(ds, ds.episodes[i].episode_index, &keys[d])?;
        if let Some(f) = ep.frames.first()
            && f.dimensions() != size
        {
            return Err(DataError::invalid(format!(
                "{}: episode {}'s frames are {:?}, the held-out ones {size:?}",
                ds.root.display(),
                ep.episode.index,
                f.dimensions()
            )));
        }
        let moving = if extra.any() {
            let m = MovingPixels::of(&ep, tabletops[d].as_deref())
                .map_err(|err| DataError::invalid(format!("{err:#}")))?;
            Some(m)
        } else {
            None
        };
        starts
            .iter()
            .map(|&start| {
                let range = start..start + g;
                if range.end > ep.frames.len() {
                    return Err(DataError::invalid(format!(
                        "{}: episode {} has {} frames, a clip at {start} needs {g}",
                        ds.root.display(),
                        ep.episode.index,
                        ep.frames.len()
                    )));
                }
                Ok(Clip {
                    frames: ep.frames[range.clone()].to_vec(),
                    weights: moving
                        .as_ref()
                        .map(|m| range.map(|t| m.weights(&ep.frames[t], t, extra)).collect()),
                })
            })
            .collect()
    }))
}

pub fn run(args: AutoencoderArgs) -> anyhow::Result<()> {
    if args.batch == 0 || args.steps == 0 {
        bail!("--batch and --steps must be positive");
    }
    let extra = ExtraWeights::of(&args)?;
    // Training episodes are streamed; the held-out ones (the last 5% of each dataset, at most
    // MAX_HELDOUT of them evaluated) are loaded once.
    let mut datasets = Vec::new();
    let mut refs: Vec<(usize, usize)> = Vec::new();
    let mut lengths: Vec<usize> = Vec::new();
    let mut heldout: Vec<(LoadedEpisode, usize)> = Vec::new();
    let mut tabletops = Vec::new();
    for (d, path) in args.data.iter().enumerate() {
        let ds = LeRobotDataset::open(path)?;
        tabletops.push(Tabletop::open(path)?.map(Arc::new));
        let n = ds.len();
        let hold = (n / 20).max(1).min(n.saturating_sub(1));
        let key = ds.first_video_key()?;
        for (i, meta) in ds.episodes.iter().enumerate() {
            if i < n - hold {
                refs.push((d, i));
                lengths.push(meta.length);
            } else if i < n - hold + MAX_HELDOUT {
                heldout.push((LoadedEpisode::load(&ds, meta.episode_index, &key)?, d));
            }
        }
        datasets.push(Arc::new(ds));
    }
    if refs.is_empty() {
        bail!("no training episodes (each dataset needs at least 2 episodes: one is held out)");
    }
    let Some((size, size_from)) = heldout
        .first()
        .and_then(|(e, d)| e.frames.first().map(|f| (f.dimensions(), *d)))
    else {
        bail!("no held-out episode with frames to evaluate on");
    };
    // What the clip sequence depends on: a resume with others would not continue it.
    let settings = Settings::new()
        .with("seed", args.seed)?
        .with("data", &args.data)?
        .with("batch", args.batch)?
        .with("shuffle_buffer", args.loader.shuffle_buffer)?
        .with("decoder_only", args.decoder_only)?;
    if args.decoder_only && args.init.is_none() && !args.resume {
        bail!(
            "--decoder-only true needs --init DIR: the autoencoder whose encoder is kept (or \
             --resume of a decoder-only run)"
        );
    }
    let resume_at = RunState::resume_point(&args.out, args.resume, &settings, args.steps)?;
    let plain = crate::device::device(&args.device)?;
    let device = plain.clone().autodiff();
    let mut config = match &resume_at {
        Some(_) => Autoencoder::load(&args.out, &plain)?.config,
        None => args.config()?,
    };
    if let Some(dir) = args.init.as_ref().filter(|_| resume_at.is_none()) {
        let source = Autoencoder::load(dir, &plain)?;
        let s = source.config.temporal_factor;
        if args.decoder_only {
            // The encoder is the checkpoint's, so its grouping is too.
            if let Some(t) = args.temporal_factor.filter(|&t| t != s) {
                bail!(
                    "--temporal-factor {t}: --decoder-only keeps {}'s encoder, which groups {s} frames",
                    dir.display()
                );
            }
            if let Some(c) = args
                .latent_channels
                .filter(|&c| c != source.config.latent_channels)
            {
                bail!(
                    "--latent-channels {c}: --decoder-only keeps {}'s encoder, which has {}",
                    dir.display(),
                    source.config.latent_channels
                );
            }
            config = source.config;
        } else {
            let t = args.temporal_factor.unwrap_or(s);
            let c = args
                .latent_channels
                .unwrap_or(source.config.latent_channels);
            if c < source.config.latent_channels {
                bail!(
                    "--latent-channels {c}: {} has {}; a latent can be widened from a \
                     checkpoint, not narrowed",
                    dir.display(),
                    source.config.latent_channels
                );
            }
            config = AutoencoderConfig {
                temporal_factor: t,
                latent_channels: c,
                ..source.config
            };
        }
    }
    let g = config.temporal_factor;
    // A clip may start at every frame that leaves `g` frames.
    let counts: Vec<usize> = lengths.iter().map(|&n| (n + 1).saturating_sub(g)).collect();
    if counts.iter().all(|&c| c == 0) {
        bail!("no training episode has {g} frames (--temporal-factor)");
    }
    config
        .init(&plain)
        .check_frame_size(size.0 as usize, size.1 as usize, 3)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.data[size_from].display()))?;
    let mut optim = AdamWConfig::new()
        .with_weight_decay(1e-5)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    let model = match resume_at.as_ref().map(|r| r.step) {
        Some(step) => {
            let mut model = Autoencoder::load(&args.out, &device)?;
            let restored;
            (optim, restored) = resume_files::restore(&args.out, &mut model, optim)?;
            restored.announce(&args.out, step);
            model
        }
        None => match &args.init {
            Some(dir) if args.decoder_only => {
                eprintln!(
                    "training the decoder of {}, its encoder kept",
                    dir.display()
                );
                Autoencoder::load(dir, &device)?
            }
            Some(dir) => {
                eprintln!("starting from {}", dir.display());
                let source = Autoencoder::load(dir, &plain)?.config.latent_channels;
                let trunk = AutoencoderConfig {
                    latent_channels: source,
                    ..config.clone()
                };
                let model = Autoencoder::load_trunk(dir, &trunk, &device)?;
                if config.latent_channels > source {
                    eprintln!(
                        "widening its latent from {source} to {} channels",
                        config.latent_channels
                    );
                    device.seed(args.seed);
                    model
                        .widen_latent(config.latent_channels, &device)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?
                } else {
                    model
                }
            }
            None => {
                // Seeded, so a rerun (or a resumed run) starts from the same weights.
                device.seed(args.seed);
                config.init(&device)
            }
        },
    }
    .train();
    eprintln!(
        "autoencoder: {} parameters, spatial factor {}, temporal factor {g}, {} latent channels",
        model.num_params(),
        config.spatial_factor(),
        config.latent_channels
    );
    // Each step takes `batch` clips, so a resumed run's stream starts after them.
    let stream_config = StreamConfig {
        seed: Rng::derive(args.seed, "autoencoder-stream", 0).next_u64(),
        shuffle_buffer: args.loader.shuffle_buffer,
        workers: args.loader.loader_workers,
        prefetch: args.loader.prefetch,
    };
    let make = clip_maker(datasets, tabletops.clone(), refs, g, size, extra)?;
    let start = resume_at.as_ref().map_or(0, |r| r.step);
    let clips = Stream::new(counts, stream_config, (start * args.batch) as u64, make)?;
    // 256 held-out frames: every other group of `T` (every 4th frame for a per-frame model),
    // spread over the held-out episodes.
    let per_episode = (256 / heldout.len().max(1)).max(g) / g * g;
    let eval_episodes: Vec<EvalEpisode> = heldout
        .iter()
        .map(|(ep, d)| -> anyhow::Result<EvalEpisode> {
            let step = if g == 1 { 4 } else { 2 * g };
            let frames: Vec<usize> = (0..ep.len().saturating_sub(g - 1))
                .step_by(step)
                .flat_map(|s| s..s + g)
                .take(per_episode)
                .collect();
            let truth = match tabletops[*d].as_deref() {
                Some(t) => Some(t.truth(ep.episode.index, &ep.episode.state)?),
                None => None,
            };
            let masks = match &truth {
                Some(t) => frames.iter().map(|&i| t.moving_mask(i)).collect(),
                None => {
                    let median = region::temporal_median(&ep.frames);
                    let all = region::moving_masks(&ep.frames, &median, region::MOVING_THRESHOLD);
                    frames.iter().map(|&i| all[i].clone()).collect()
                }
            };
            Ok(EvalEpisode {
                episode: ep,
                frames,
                masks,
                truth,
            })
        })
        .filter(|e| e.as_ref().map_or(true, |e| !e.frames.is_empty()))
        .collect::<anyhow::Result<_>>()?;
    if eval_episodes.is_empty() {
        bail!("the held-out episodes have no group of {g} frames");
    }
    let mut task = AutoencoderTask {
        args: &args,
        clips,
        eval_episodes,
        size,
        g,
        plain: plain.clone(),
        device,
        report: None,
    };
    let train_loop = TrainLoop {
        out: &args.out,
        // No warm-up; a cosine decay to zero.
        schedule: Schedule {
            peak: args.lr,
            steps: args.steps,
            warmup: 0,
            floor: 0.0,
        },
        stop_at: args.stop_at,
        log_every: args.log_every,
        // Every checkpoint is evaluated (its latent scale comes from the evaluation).
        eval_every: args.save_every,
        save_every: args.save_every,
        settings,
        collective: &Single,
        device: &plain,
    };
    train_loop.run(resume_at.as_ref(), model, optim, &mut task)?;
    Ok(())
}

/// `train autoencoder`'s part of the shared loop: reconstruction of streamed clips.
struct AutoencoderTask<'a> {
    args: &'a AutoencoderArgs,
    clips: Stream<Clip>,
    eval_episodes: Vec<EvalEpisode<'a>>,
    size: (u32, u32),
    /// Frames per latent frame.
    g: usize,
    plain: Device,
    /// The training device (autodiff).
    device: Device,
    /// The last evaluation: the checkpoint saved with it writes it as report.json.
    report: Option<AutoencoderReport>,
}

impl Task<Autoencoder> for AutoencoderTask<'_> {
    fn gradients(&mut self, model: &Autoencoder, _step: usize) -> anyhow::Result<Gradients> {
        let (args, g, device) = (self.args, self.g, &self.device);
        // `batch` clips of `g` consecutive frames (for g = 1, `batch` frames).
        let batch: Vec<Clip> = (0..args.batch)
            .map(|_| self.clips.next_sample())
            .collect::<Result<_, _>>()?;
        let frames: Vec<&Frame> = batch.iter().flat_map(|c| &c.frames).collect();
        let pixel_weights: Vec<&[f32]> = batch
            .iter()
            .filter_map(|c| c.weights.as_ref())
            .flat_map(|m| m.iter().map(Vec::as_slice))
            .collect();
        let weights = |per_frame: &[&[f32]]| {
            (!per_frame.is_empty()).then(|| weight_tensor(per_frame, self.size, device))
        };
        // With `--decoder-only` the encoder's parameters are not tracked, so they get no
        // gradient and AdamW (weight decay included) leaves them as they are.
        let frozen;
        let model = if args.decoder_only {
            frozen = Autoencoder {
                encoder: model.encoder.clone().no_grad(),
                ..model.clone()
            };
            &frozen
        } else {
            model
        };
        let mut loss =
            model.reconstruction_loss(frames_to_tensor(&frames, device), weights(&pixel_weights));
        if g > 1 {
            let count = args.batch.div_ceil(4);
            let lone: Vec<&Frame> = frames.iter().step_by(g).take(count).copied().collect();
            let lone_weights: Vec<&[f32]> = pixel_weights
                .iter()
                .step_by(g)
                .take(count)
                .copied()
                .collect();
            loss = loss
                + model.single_frame_loss(frames_to_tensor(&lone, device), weights(&lone_weights));
        }
        let value = f64::from(loss.clone().into_scalar::<f32>());
        Ok(Gradients {
            grads: GradientsParams::from_grads(loss.backward(), model),
            samples: args.batch,
            loss: value,
        })
    }

    fn progress(&mut self, p: &Progress) -> anyhow::Result<String> {
        let (batch, g) = (self.args.batch, self.g);
        let frames = batch * g + if g > 1 { batch.div_ceil(4) } else { 0 };
        Ok(format!(
            "loss {:.5}  {:.2} steps/s  {:.1} frames/s",
            p.loss,
            p.rate,
            p.rate * frames as f64
        ))
    }

    fn evaluate(&mut self, model: &Autoencoder, done: usize) -> anyhow::Result<Option<Evaluation>> {
        let g = self.g;
        let report = evaluate(&model.valid(), &self.eval_episodes, &self.plain, done)?;
        let line = format!(
            "held-out: PSNR {:.2} dB, SSIM {:.4}, moving pixels {} over {} frames{}{}",
            report.psnr_db,
            report.ssim,
            report
                .moving_psnr_db
                .map_or("-".into(), |p| format!("{p:.2} dB")),
            report.heldout_frames,
            report
                .single_frame_psnr_db
                .map(|p| format!(" (groups of {g}; a lone frame: PSNR {p:.2} dB)"))
                .unwrap_or_default(),
            report
                .tabletop
                .as_ref()
                .map(|t| format!("; {}", t.describe()))
                .unwrap_or_default()
        );
        let record = serde_json::to_value(&report)?;
        self.report = Some(report);
        Ok(Some(Evaluation { record, line }))
    }

    fn save(&mut self, model: &Autoencoder, out: &Path, done: usize) -> anyhow::Result<()> {
        let mut valid = model.valid();
        // The loop evaluates at every save (`eval_every` is `save_every`), just before it.
        let report = self
            .report
            .take()
            .filter(|r| r.step == done)
            .ok_or_else(|| anyhow::anyhow!("no evaluation at step {done} to save beside"))?;
        if done == self.args.steps && !self.args.decoder_only {
            // Unit-variance latents for the diffusion model (the std was measured on latents
            // already multiplied by the current scale, e.g. one inherited through --init). A
            // decoder-only run keeps its encoder's scale: world models read those latents.
            valid.config.latent_scale /= report.latent_std.max(1e-6);
        }
        valid.save(out)?;
        crate::write_atomic(
            &out.join("report.json"),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_effector_and_the_objects_get_their_own_weights() {
        // Four pixels: the agent over an object, the agent alone, an object alone, the table.
        let masks = FrameMasks {
            effector: vec![true, true, false, false],
            objects: vec![true, false, true, false],
            without_agent: vec![0; 12],
        };
        let frame = Frame::from_raw(2, 2, vec![0; 12]).unwrap();
        let extra = ExtraWeights {
            effector: 4.0,
            objects: 9.0,
        };
        let w = MovingPixels::Exact(vec![masks]).weights(&frame, 0, extra);
        assert_eq!(w, vec![5.0, 5.0, 10.0, 1.0]);
        // Without exact masks, a moving pixel is the effector's weight whatever it shows.
        let median = Frame::from_raw(2, 2, vec![100; 12]).unwrap();
        let mut raw = vec![100u8; 12];
        raw[3..6].copy_from_slice(&[200, 100, 100]);
        let frame = Frame::from_raw(2, 2, raw).unwrap();
        let w = MovingPixels::Median(median).weights(&frame, 0, extra);
        assert_eq!(w, vec![1.0, 5.0, 1.0, 1.0]);
    }
}
