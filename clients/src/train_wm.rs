//! `wmunit train wm`: flow-matching training of the world model's DiT on LeRobot datasets, over a
//! trained video autoencoder and (modes `unit`, `action-tokenizer`) a frozen UniT tokenizer.
//! AdamW with warm-up and cosine decay, gradient clipping, EMA weights (what the checkpoint
//! holds), checkpoints + resume, and periodic evaluation rollouts scored with PSNR and SSIM.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use burn::module::Module;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use clap::Args;
use serde::Serialize;
use wmunit_data::rng::Rng;
use wmunit_data::{LeRobotDataset, LoadedEpisode, Normalizer, Registry, UNIFIED_DIM};
use wmunit_metrics::psnr::psnr_frame;
use wmunit_metrics::ssim::{SsimVariant, ssim_frame};
use wmunit_model::unit::UnitTokenizer;
use wmunit_model::wm::autoencoder::AutoencoderConfig;
use wmunit_model::wm::condition::raw_features;
use wmunit_model::wm::dit::Dit;
use wmunit_model::wm::flow::TimeSampling;
use wmunit_model::wm::frames::frames_to_tensor;
use wmunit_model::wm::pipeline::{AUTOENCODER_DIR, TOKENIZER_DIR};
use wmunit_model::wm::readout::{ReadoutTarget, readout_loss};
use wmunit_model::wm::ridge::{ReducedRank, Ridge, r_squared};
use wmunit_model::wm::train::{
    ContextNoise, PositionWeights, ema_update, flow_matching_losses_with,
};
use wmunit_model::wm::{
    Autoencoder, ChunkBatch, CondMode, ContextSource, DitConfig, Method, RolloutSpec,
    SamplerConfig, UnitFeatures, WmConfig, WorldModel,
};
use wmunit_video::Frame;

use crate::latent_store::{EpisodeLatents, LatentStore};
use init_plan::InitPlan;
use object_cells::ObjectCells;
use wmunit_model::distributed::{Collective, all_reduce_mean, rows_of, select};
use wmunit_train::{
    Evaluation, Gradients, Progress, RunState, Schedule, Settings, Task, TrainLoop, resume_files,
    write_atomic,
};

mod init_plan;
mod object_cells;

#[derive(Args)]
pub struct WmArgs {
    /// LeRobot training datasets (repeat); batches draw from each in turn.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Trained video autoencoder (`wmunit train autoencoder`).
    #[arg(long)]
    autoencoder: PathBuf,
    /// UniT tokenizer checkpoint (modes `unit` and `action-tokenizer`). With `--init`, the
    /// checkpoint's own by default; another one has its feature statistics measured anew.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// `unit` (UniT features, cross-attention), `raw` (raw actions, AdaLN) or `action-tokenizer`.
    #[arg(long, default_value = "unit")]
    cond: String,
    #[arg(long)]
    out: PathBuf,
    /// Start from this world-model checkpoint's weights (fine-tuning; same architecture). A
    /// `raw` checkpoint may come from an autoencoder of another temporal factor: its action
    /// condition is regrouped to `--autoencoder`'s frames per latent frame.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Length of the run: the learning-rate schedule (warm-up, cosine decay) spans this many steps.
    #[arg(long, default_value_t = 6000)]
    steps: usize,
    /// Stop with a checkpoint at this step, keeping the schedule of `--steps`; `--resume` goes on.
    #[arg(long)]
    stop_at: Option<usize>,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0.999)]
    ema: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Actions (and generated frames) per chunk.
    #[arg(long, default_value_t = 4)]
    horizon: usize,
    /// DiT width (a new model's; default 192).
    #[arg(long)]
    hidden: Option<usize>,
    /// DiT blocks (default 6). With `--init`, more than the checkpoint's deepens it: the new
    /// blocks are appended as the identity (gates at zero) and trained from there.
    #[arg(long)]
    depth: Option<usize>,
    /// Attention heads (a new model's; default 6).
    #[arg(long)]
    heads: Option<usize>,
    /// Spatial patch size (a new model's; default 2).
    #[arg(long)]
    patch: Option<usize>,
    /// Default sampler steps stored in the checkpoint.
    #[arg(long, default_value_t = 8)]
    sampler_steps: usize,
    /// Shift `s` of the training times towards noise (σ' = sσ / (1 + (s − 1)σ), SD3 / Cosmos;
    /// 1 = the plain logit-normal). A new model's default is 3; with `--init`, left out, the
    /// checkpoint's is kept.
    #[arg(long)]
    time_shift: Option<f64>,
    /// Shift of the sampler's time grid stored in the checkpoint (as `--time-shift`: a new
    /// model's default 3, `--init` keeps the checkpoint's when left out).
    #[arg(long)]
    sampler_shift: Option<f64>,
    #[arg(long, default_value_t = 250)]
    save_every: usize,
    #[arg(long, default_value_t = 25)]
    log_every: usize,
    /// Held-out datasets scored by evaluation rollouts (repeat).
    #[arg(long)]
    eval_data: Vec<PathBuf>,
    #[arg(long, default_value_t = 1000)]
    eval_every: usize,
    #[arg(long, default_value_t = 4)]
    eval_episodes: usize,
    #[arg(long, default_value_t = 3)]
    eval_chunks: usize,
    /// Directory caching each dataset's latents (keyed by the dataset's path and the autoencoder's
    /// encoder and config: a decoder fine-tuned alone keeps them).
    #[arg(long)]
    latent_cache: Option<PathBuf>,
    /// Continue from `--out`'s last checkpoint: weights, EMA, step and AdamW's moments.
    #[arg(long)]
    resume: bool,
    /// Context noise augmentation: noise the conditioning latent to a level σ ~ U(0, MAX) per
    /// sample, given to the DiT as its frame time (GameNGen); 0 keeps it clean. This and the
    /// other recipe flags below default to 0 for a new model; with `--init`, left out, they keep
    /// the checkpoint's value.
    #[arg(long)]
    context_noise: Option<f64>,
    /// The context noise level rollouts of the checkpoint use (0 = clean).
    #[arg(long)]
    sample_context_noise: Option<f64>,
    /// Share of samples whose context is the latent of the group of frames ending at the context
    /// frame instead of that frame's lone latent. Above 0, the checkpoint's rollouts take their
    /// later chunks' context from the last generated latent (no decode and re-encode), which is
    /// what such a context looks like.
    #[arg(long)]
    group_context: Option<f64>,
    /// Gaussian noise of this standard deviation (normalised units) on each action value the
    /// embodiment has, in the training condition only (readout targets stay exact): how
    /// exactly must the condition give the actions? 0 = exact.
    #[arg(long)]
    action_noise: Option<f64>,
    /// With `--action-noise`: one draw per chunk and action dimension, the same for every
    /// action of the window (an error smooth in time), instead of one per action value.
    #[arg(long, action = clap::ArgAction::Set)]
    action_noise_per_window: Option<bool>,
    /// Give every frame's tokens the context frame's patch at the same place (channel
    /// concatenation of the context, as DIAMOND does), so the unchanged scene is a local copy.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    context_input: bool,
    /// Give every token its absolute (frame, row, column) position beside RoPE's relative one
    /// (default off for new models: no effect measured at 2500 steps, docs/RESULTS.md). With
    /// `--init`, `true` adds it to a checkpoint made without it (starting as a no-op); left out,
    /// `--init` keeps the checkpoint's choice.
    #[arg(long, action = clap::ArgAction::Set)]
    position_input: Option<bool>,
    /// Octaves of sinusoidal features of the per-frame condition (`sin` and `cos − 1` of `2^k·π·c`,
    /// k < K, beside each value `c`), so the condition MLP resolves small differences of pose.
    /// A new model's choice (default 0); with `--init`, added to a checkpoint without them
    /// (the new features start unread, so it starts as the checkpoint).
    #[arg(long)]
    frame_cond_fourier: Option<usize>,
    /// Width of the condition map (0 = none): every token also gets a product of its absolute
    /// position's features and its frame's condition embedding, so a token can read where the
    /// actions put the effector (`DitConfig::cond_map`). A new model's choice (default 0); with
    /// `--init`, added to a checkpoint without one (its output starts at zero, so it starts as
    /// the checkpoint).
    #[arg(long)]
    cond_map: Option<usize>,
    /// Weight of the moving latent positions in the loss: each position counts `1 + λ·m`, `m`
    /// its change from the context relative to the sample's mean change (0 = plain loss).
    #[arg(long)]
    moving_weight: Option<f64>,
    /// Weight added in the loss on the latent positions the benchmark's objects cover (each
    /// counts `1 + λ·m + W`; exact masks from the datasets' scene records, so benchmark
    /// datasets only; 0 = none). Recorded in the checkpoint's config.
    #[arg(long)]
    object_weight: Option<f64>,
    /// Condition readout: a linear head on each generated frame's condition embedding learns
    /// to predict `--readout-target` for that frame, with weight λ in the loss (0 = none). A new
    /// model with λ > 0 gets the head (training only; rollouts never read it); with `--init`,
    /// λ may change only on a checkpoint that has one.
    #[arg(long)]
    readout_weight: Option<f64>,
    /// What the readout predicts: `actions` (the frame's own normalised actions) or
    /// `latent-change` (its latent's change from the context). A new model's choice.
    #[arg(long, default_value = "actions")]
    readout_target: String,
    /// Condition bottleneck: each generated frame's condition passes through a linear map to
    /// this many values before the condition MLP, and the readout reads them (0 = none). A new
    /// model's choice; with the readout it makes the DiT see the condition only through the
    /// directions that predict the frame's actions. With `--init`, left out or equal to the
    /// checkpoint's.
    #[arg(long)]
    cond_bottleneck: Option<usize>,
    /// With `--cond-bottleneck K` and an actions readout: a new model's bottleneck and readout
    /// start as the rank-K ridge fit of each generated frame's actions from its condition on the
    /// training chunks the feature statistics are measured on, instead of random weights, so
    /// the DiT reads the actions through the bottleneck from its first step.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    bottleneck_fit: bool,
    /// Modes with a tokenizer: also add the standardised UniT features to every generated
    /// frame's AdaLN embedding, beside cross-attention (`false`: cross-attention only).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    unit_adaln: bool,
    /// Modes with a tokenizer, with `--unit-adaln`: each generated latent frame reads the
    /// features through its own weights instead of weights shared by the frames. With `--init`,
    /// `true` splits a checkpoint's shared weights into per-frame copies (the same function at
    /// the start); left out, `--init` keeps the checkpoint's choice.
    #[arg(long, action = clap::ArgAction::Set)]
    unit_per_frame: Option<bool>,
    /// Modes with a tokenizer, with `--unit-adaln`: the chunk's state beside the features in
    /// every frame's AdaLN input (UniT's decoder reads the state beside its tokens). A new
    /// model's choice; `--init` keeps the checkpoint's.
    #[arg(long, action = clap::ArgAction::Set)]
    unit_state: Option<bool>,
    /// Modes with a tokenizer: whiten the standardised UniT features (ZCA on the training
    /// set's correlation), so the DiT reads decorrelated inputs. A new model's choice; `--init`
    /// keeps the checkpoint's, measured anew for another tokenizer.
    #[arg(long, action = clap::ArgAction::Set)]
    unit_whiten: Option<bool>,
    /// Modes with a tokenizer, with `--unit-adaln`: `false` drops the cross-attention to the
    /// features, so they enter only through each frame's AdaLN embedding, as `raw`'s actions
    /// do. A new model's choice; `--init` keeps the checkpoint's.
    #[arg(long, action = clap::ArgAction::Set)]
    unit_cross_attention: Option<bool>,
    /// A new model's cross-attention starts with its output projections at zero (the blocks
    /// start as without it, as AdaLN-Zero starts the gated branches), instead of random.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    cross_attention_zero_init: bool,
    /// Compute device: `cpu` (burn Flex) or `wgpu` (needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Data-parallel training over several processes or machines.
    #[command(flatten)]
    pub ranks: crate::ranks::RankArgs,
}

/// Raw weights as checkpoints before [`resume_files`] wrote them (no parameter ids, no optimizer).
const LEGACY_RAW_FILE: &str = "train_raw.safetensors";

/// One dataset: its episodes' tables and, for training, their frames in latent space (on disk,
/// read a chunk at a time) or, for evaluation, the frames of the episodes evaluated.
pub struct Source {
    path: PathBuf,
    norm: Normalizer,
    /// Training sources keep no frames (`frames` empty): the latents stand for them.
    episodes: Vec<LoadedEpisode>,
    latents: Option<LatentStore>,
    /// With `--object-weight`: the latent cells the objects cover.
    objects: Option<ObjectCells>,
}

impl Source {
    /// The context latent at frame `t` (that frame alone, or with `group_context` the group of
    /// `g` frames ending at it), then the chunk's `horizon / g` latent frames.
    fn chunk_latents(
        &self,
        e: usize,
        t: usize,
        horizon: usize,
        g: usize,
        group_context: bool,
        out: &mut Vec<f32>,
    ) -> anyhow::Result<()> {
        let store = self
            .latents
            .as_ref()
            .context("an evaluation source has no latents")?;
        let mut read = || -> anyhow::Result<()> {
            if group_context && g > 1 && t + 1 >= g {
                store.group(e, t + 1 - g, out)?;
            } else {
                store.single(e, t, out)?;
            }
            for j in 0..horizon / g {
                let f = t + 1 + j * g;
                if g == 1 {
                    store.single(e, f, out)?;
                } else {
                    store.group(e, f, out)?;
                }
            }
            Ok(())
        };
        read().with_context(|| {
            format!(
                "{}: episode {}, chunk at frame {t}",
                self.path.display(),
                self.episodes[e].episode.index
            )
        })
    }
}

fn normalizer_for(
    path: &Path,
    ds: &LeRobotDataset,
    registry: &Registry,
    tokenizer_norms: &[Normalizer],
) -> anyhow::Result<Normalizer> {
    let robot = ds.info.robot_type.clone().unwrap_or_default();
    let e = registry
        .resolve(&robot)
        .with_context(|| format!("{}: robot_type `{robot}`", path.display()))?;
    // The tokenizer was trained with its own normalisers: unit features need exactly those.
    if let Some(n) = tokenizer_norms.iter().find(|n| n.embodiment == e.name) {
        return Ok(n.clone());
    }
    Ok(Normalizer::from_stats(
        e,
        ds.stats.get("observation.state"),
        ds.stats.get("action"),
        ds.modality.as_ref(),
    )?)
}

/// The temporal factor of the autoencoder an `--init` checkpoint was trained on: its own
/// autoencoder's, which every saved world model carries.
fn init_temporal_factor(dir: &Path) -> anyhow::Result<usize> {
    let ae = AutoencoderConfig::read(&dir.join(AUTOENCODER_DIR))
        .map_err(|e| anyhow::anyhow!("--init {}: {e}", dir.display()))?;
    Ok(ae.temporal_factor)
}

/// The tokenizer a tokenizer mode conditions on: `--tokenizer`, else `--init`'s own.
fn tokenizer_dir(args: &WmArgs, cond: CondMode) -> anyhow::Result<Option<PathBuf>> {
    if !cond.uses_tokenizer() {
        return Ok(None);
    }
    match (&args.tokenizer, &args.init) {
        (Some(dir), _) => Ok(Some(dir.clone())),
        (None, Some(init)) if init.join(TOKENIZER_DIR).is_dir() => {
            Ok(Some(init.join(TOKENIZER_DIR)))
        }
        (None, Some(init)) => bail!(
            "--cond {cond} needs --tokenizer: --init {} has no {TOKENIZER_DIR}/",
            init.display()
        ),
        (None, None) => bail!("--cond {cond} needs --tokenizer"),
    }
}

/// Whether two tokenizer checkpoints hold the same weights and configuration.
fn same_tokenizer(a: &Path, b: &Path) -> anyhow::Result<bool> {
    if !b.is_dir() {
        return Ok(false);
    }
    let read = |dir: &Path, file: &str| {
        let path = dir.join(file);
        std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))
    };
    let config = |dir: &Path| -> anyhow::Result<serde_json::Value> {
        let path = dir.join("config.json");
        serde_json::from_slice(&read(dir, "config.json")?)
            .with_context(|| format!("{} is not JSON", path.display()))
    };
    if config(a)? != config(b)? {
        return Ok(false);
    }
    // The tensors, not the files: the same weights saved twice may order their header apart.
    let (wa, wb) = (read(a, "model.safetensors")?, read(b, "model.safetensors")?);
    let parse = |bytes: &[u8], dir: &Path| -> anyhow::Result<Vec<(String, Vec<u8>)>> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow::anyhow!("{}/model.safetensors: {e}", dir.display()))?;
        let mut tensors: Vec<(String, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(name, t)| {
                (
                    format!("{name} {:?} {:?}", t.dtype(), t.shape()),
                    t.data().to_vec(),
                )
            })
            .collect();
        tensors.sort();
        Ok(tensors)
    };
    Ok(parse(&wa, a)? == parse(&wb, b)?)
}

/// FNV-1a, continued from `h`.
fn fnv(h: u64, bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(h, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// Names latent caches after what made the latents: the autoencoder's config (its latent scale
/// included) and its encoder's tensors, by name, type, shape and bytes in name order. Not the
/// decoder's, so a decoder fine-tuned alone (`train autoencoder --decoder-only`) keeps the cache.
fn encoder_hash(dir: &Path) -> anyhow::Result<u64> {
    let read = |file: &str| {
        let path = dir.join(file);
        std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))
    };
    let weights = read("model.safetensors")?;
    let st = safetensors::SafeTensors::deserialize(&weights)
        .map_err(|e| anyhow::anyhow!("{}/model.safetensors: {e}", dir.display()))?;
    let mut tensors = st.tensors();
    tensors.retain(|(name, _)| name.starts_with("encoder."));
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let h = fnv(0xcbf2_9ce4_8422_2325, &read("config.json")?);
    Ok(tensors.iter().fold(h, |h, (name, t)| {
        let h = fnv(
            h,
            format!("{name} {:?} {:?}", t.dtype(), t.shape()).as_bytes(),
        );
        fnv(h, t.data())
    }))
}

/// Opens each training dataset with its latents: from `--latent-cache` when it holds them for
/// this autoencoder, else encoded now, one episode at a time, into the cache (or, without one, a
/// temporary file removed at exit). Memory holds the tables and one episode's frames.
fn load_sources(
    paths: &[PathBuf],
    autoencoder: &Autoencoder,
    tokenizer_norms: &[Normalizer],
    cache: Option<(&Path, u64)>,
    device: &Device,
) -> anyhow::Result<(Vec<Source>, (u32, u32))> {
    let registry = Registry::builtin();
    let mut out = Vec::new();
    let g = autoencoder.temporal_factor();
    let mut size = None;
    for (d, path) in paths.iter().enumerate() {
        let ds = LeRobotDataset::open(path)?;
        let norm = normalizer_for(path, &ds, &registry, tokenizer_norms)?;
        let key = ds.first_video_key()?;
        let mut episodes: Vec<LoadedEpisode> = ds
            .episodes
            .iter()
            .map(|m| {
                Ok(LoadedEpisode {
                    episode: ds.episode(m.episode_index)?,
                    frames: Vec::new(),
                })
            })
            .collect::<Result<_, wmunit_data::DataError>>()?;
        let lengths: Vec<usize> = episodes.iter().map(LoadedEpisode::len).collect();
        // The frame size, from the first episode (the latent row size follows from it).
        let (w, h) = match size {
            Some(s) => s,
            None => {
                let first = episodes
                    .iter()
                    .find(|e| !e.is_empty())
                    .with_context(|| format!("{}: no episode has frames", path.display()))?;
                let first = ds
                    .frames(&first.episode, &key)?
                    .first()
                    .map(Frame::dimensions)
                    .with_context(|| format!("{}: an episode without frames", path.display()))?;
                size = Some(first);
                first
            }
        };
        let (c, lh, lw) = autoencoder.config.latent_shape(h as usize, w as usize);
        let row = c * lh * lw;
        let started = Instant::now();
        let cache_file = match cache {
            Some((dir, ae)) => {
                let name = std::fs::canonicalize(path).unwrap_or_else(|_| path.clone());
                let tag = fnv(ae, name.display().to_string().as_bytes());
                dir.join(format!("latents-{tag:016x}.safetensors"))
            }
            None => std::env::temp_dir().join(format!(
                "wmunit-latents-{}-{d}.safetensors",
                std::process::id()
            )),
        };
        if cache.is_some()
            && let Some(store) = LatentStore::open(&cache_file, &lengths, g, row)
        {
            eprintln!(
                "{}: {} episodes, latents from the cache",
                path.display(),
                episodes.len()
            );
            out.push(Source {
                path: path.clone(),
                norm,
                episodes,
                latents: Some(store),
                objects: None,
            });
            continue;
        }
        let to_rows = |z: Tensor<4>, n: usize| -> anyhow::Result<Vec<Vec<f32>>> {
            let v = z
                .into_data()
                .try_into_vec_as::<f32>()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let per = v.len() / n.max(1);
            Ok(v.chunks_exact(per).map(<[f32]>::to_vec).collect())
        };
        let store = LatentStore::create(&cache_file, &lengths, g, row, cache.is_none(), |i| {
            let frames = ds.frames(&episodes[i].episode, &key)?;
            if let Some(f) = frames.first()
                && f.dimensions() != (w, h)
            {
                bail!(
                    "{}: episode {i}'s frames are {:?}, the model uses {:?}",
                    path.display(),
                    f.dimensions(),
                    (w, h)
                );
            }
            let mut singles = Vec::with_capacity(frames.len());
            for chunk in frames.chunks(32) {
                let refs: Vec<_> = chunk.iter().collect();
                let z = autoencoder.encode_frames(frames_to_tensor(&refs, device));
                singles.extend(to_rows(z, chunk.len())?);
            }
            let mut groups = Vec::new();
            if g > 1 {
                // Every window of `g` frames, 32 windows per forward pass.
                let windows = (frames.len() + 1).saturating_sub(g);
                for start in (0..windows).step_by(32) {
                    let n = 32.min(windows - start);
                    let refs: Vec<_> = frames[start..start + n + g - 1].iter().collect();
                    let z = autoencoder.encode_windows(frames_to_tensor(&refs, device));
                    groups.extend(to_rows(z, n)?);
                }
            }
            Ok(EpisodeLatents { singles, groups })
        })?;
        // Tables only from here: the frames are in the store.
        for e in &mut episodes {
            e.frames = Vec::new();
        }
        eprintln!(
            "{}: {} ({}), {} episodes encoded in {:.0} s",
            path.display(),
            norm.embodiment,
            norm.embodiment_id,
            episodes.len(),
            started.elapsed().as_secs_f64()
        );
        out.push(Source {
            path: path.clone(),
            norm,
            episodes,
            latents: Some(store),
            objects: None,
        });
    }
    let size = size.context("no training data")?;
    Ok((out, size))
}

/// Opens each evaluation dataset with the frames of the episodes the periodic evaluation uses:
/// the first `episodes`, and the first `episodes` longer than `min_len` frames (the
/// controllability check's).
fn load_eval_sources(
    paths: &[PathBuf],
    tokenizer_norms: &[Normalizer],
    size: (u32, u32),
    episodes: usize,
    min_len: usize,
) -> anyhow::Result<Vec<Source>> {
    let registry = Registry::builtin();
    let mut out = Vec::new();
    for path in paths {
        let ds = LeRobotDataset::open(path)?;
        let norm = normalizer_for(path, &ds, &registry, tokenizer_norms)?;
        let key = ds.first_video_key()?;
        let (mut first, mut long) = (0, 0);
        let mut loaded = Vec::new();
        for m in &ds.episodes {
            if first >= episodes && long >= episodes {
                break;
            }
            let ep = LoadedEpisode::load(&ds, m.episode_index, &key)?;
            if let Some(f) = ep.frames.first()
                && f.dimensions() != size
            {
                bail!(
                    "{}: frames are {:?}, the model uses {size:?}",
                    path.display(),
                    f.dimensions()
                );
            }
            // Kept only if one of the two evaluations uses it.
            let is_long = ep.frames.len() > min_len;
            if first < episodes || (is_long && long < episodes) {
                loaded.push(ep);
            }
            first += 1;
            long += usize::from(is_long);
        }
        out.push(Source {
            path: path.clone(),
            norm,
            episodes: loaded,
            latents: None,
            objects: None,
        });
    }
    Ok(out)
}

/// Chunks drawn for the UniT feature statistics.
const FEATURE_STAT_CHUNKS: usize = 1024;

/// Up to [`FEATURE_STAT_CHUNKS`] training chunks drawn like the batches (seeded), in batches of
/// at most 64, with their action masks: what the feature statistics and the bottleneck fit
/// are measured on.
fn stat_chunks(
    sources: &[Source],
    horizon: usize,
    frames_per_latent: usize,
    seed: u64,
) -> anyhow::Result<Vec<ChunkBatch>> {
    let mut rng = Rng::derive(seed, "unit-feature-stats", 0);
    let mut out: Vec<ChunkBatch> = Vec::new();
    let (mut drawn, mut tries) = (0, 0);
    while drawn < FEATURE_STAT_CHUNKS && tries < 4 * FEATURE_STAT_CHUNKS {
        let mut chunks = ChunkBatch::new(horizon, frames_per_latent);
        for i in 0..64 {
            tries += 1;
            let s = &sources[(drawn + i) % sources.len()];
            let ep = &s.episodes[rng.below(s.episodes.len())];
            if ep.len() <= horizon {
                continue;
            }
            let t = rng.below(ep.len() - horizon);
            let (actions, mask) = ep.actions(&s.norm, t, horizon)?;
            chunks.push_masked(
                &actions,
                &mask,
                &ep.state(&s.norm, t)?,
                s.norm.embodiment_id,
            );
        }
        if chunks.is_empty() {
            continue;
        }
        drawn += chunks.len();
        out.push(chunks);
    }
    Ok(out)
}

/// Mean and deviation of UniT's features over the statistic chunks ([`stat_chunks`]).
fn feature_statistics(
    tok: &UnitTokenizer,
    chunks: &[ChunkBatch],
    adaln: bool,
    whiten: bool,
) -> anyhow::Result<UnitFeatures> {
    let mut rows: Vec<Vec<f32>> = Vec::with_capacity(FEATURE_STAT_CHUNKS);
    for batch in chunks {
        let f = raw_features(tok, batch)?;
        let [_, q, d] = f.dims();
        let v = f
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        rows.extend(v.chunks_exact(q * d).map(<[f32]>::to_vec));
    }
    let features = UnitFeatures::measure(&rows, adaln)?;
    Ok(if whiten {
        features.whitened(&rows)?
    } else {
        features
    })
}

/// Ridge weight of the bottleneck fit, relative to the mean diagonal of `XᵀX`: the fit has
/// ~4000 rows for ~1200 inputs, so a little more shrinkage than a probe's.
const BOTTLENECK_RIDGE: f64 = 1e-2;

/// The reduced-rank ridge fit of each generated frame's actions (its embodiment's own
/// dimensions) from that frame's condition, as the DiT receives it, on the statistic chunks.
fn bottleneck_fit(
    cond: CondMode,
    tokenizer: Option<&UnitTokenizer>,
    features: &UnitFeatures,
    chunks: &[ChunkBatch],
    rank: usize,
    device: &Device,
) -> anyhow::Result<(ReducedRank, f64)> {
    let (mut rows, mut targets, mut weights) = (Vec::new(), Vec::new(), Vec::new());
    for batch in chunks {
        let keep = vec![true; batch.len()];
        let condition = cond.condition(tokenizer, features, batch, &keep, device)?;
        let per_frame = condition
            .per_frame
            .context("the bottleneck fit needs a per-frame condition")?;
        let [b, frames, width] = per_frame.dims();
        let x = per_frame
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mask = batch
            .action_mask()
            .context("statistic chunks carry their action masks")?;
        let (h, g) = (batch.horizon, batch.frames_per_latent);
        let per = g * UNIFIED_DIM;
        for row in 0..b {
            // Frame j ≥ 1 codes actions (j − 1)g … jg − 1; frame 0, the context, has none.
            for j in 1..frames {
                rows.push(x[(row * frames + j) * width..][..width].to_vec());
                let from = row * h * UNIFIED_DIM + (j - 1) * per;
                targets.push(batch.actions[from..from + per].to_vec());
                weights.push(
                    mask[from..from + per]
                        .iter()
                        .map(|&m| f32::from(u8::from(m)))
                        .collect(),
                );
            }
        }
    }
    let fit = Ridge::fit(&rows, &targets, Some(&weights), BOTTLENECK_RIDGE)?;
    let reduced = fit.reduced(&rows, Some(&weights), rank)?;
    // R² of the rank-K map on the rows it was fitted on, over the weighted elements.
    let predictions: Vec<Vec<f64>> = rows.iter().map(|x| reduced.predict(x)).collect();
    let r2 = r_squared(&predictions, &targets, Some(&weights)).unwrap_or(0.0);
    Ok((reduced, r2))
}

/// Warm-up over 2% of the run (at most 500 steps), then a cosine decay to a tenth of the peak.
fn schedule(args: &WmArgs) -> Schedule {
    Schedule {
        peak: args.lr,
        steps: args.steps,
        warmup: (args.steps / 50).clamp(1, 500),
        floor: 0.1,
    }
}

pub fn run(args: WmArgs) -> anyhow::Result<()> {
    if args.batch == 0 || args.steps == 0 || args.horizon == 0 {
        bail!("--batch, --steps and --horizon must be positive");
    }
    let cond = CondMode::parse(&args.cond).context("--cond")?;
    let readout_target = ReadoutTarget::parse(&args.readout_target).context("--readout-target")?;
    // What the batch sequence depends on: a resume with others is refused before anything loads.
    let settings = Settings::new()
        .with("seed", args.seed)?
        .with("cond", cond)?
        .with("data", &args.data)?
        .with("batch", args.batch)?;
    let resume_at = RunState::resume_point(&args.out, args.resume, &settings, args.steps)?;
    let plain = crate::device::device(&args.device)?;
    let device = plain.clone().autodiff();
    let autoencoder = Autoencoder::load(&args.autoencoder, &plain)?;
    let g = autoencoder.temporal_factor();
    if !args.horizon.is_multiple_of(g) {
        bail!(
            "--horizon {} must be a multiple of the autoencoder's {g} frames per latent frame ({})",
            args.horizon,
            args.autoencoder.display()
        );
    }
    let tokenizer_dir = tokenizer_dir(&args, cond)?;
    let tokenizer = match &tokenizer_dir {
        Some(dir) => Some(UnitTokenizer::load(dir, &plain)?.0),
        None => None,
    };
    let tokenizer_norms: Vec<Normalizer> = match &tokenizer_dir {
        Some(dir) => {
            // Checkpoints saved before `train wm` wrote tokenizer/normalizers.json keep only the
            // world model's own beside it.
            let own = dir.join(crate::train::NORMALIZERS_FILE);
            let p = match &args.init {
                Some(init) if !own.is_file() && *dir == init.join(TOKENIZER_DIR) => {
                    init.join(crate::train::NORMALIZERS_FILE)
                }
                _ => own,
            };
            serde_json::from_str(
                &std::fs::read_to_string(&p)
                    .with_context(|| format!("cannot read {}", p.display()))?,
            )
            .with_context(|| format!("{}", p.display()))?
        }
        _ => Vec::new(),
    };

    let cache = match &args.latent_cache {
        Some(d) => Some((d.as_path(), encoder_hash(&args.autoencoder)?)),
        None => None,
    };
    let (sources, (w, h)) =
        load_sources(&args.data, &autoencoder, &tokenizer_norms, cache, &plain)?;
    // Drawn on first use, for the feature statistics or the bottleneck fit: `raw` without a
    // fit and an `--init` that keeps its tokenizer need none.
    let stat_cell = std::cell::OnceCell::new();
    let stat = || -> anyhow::Result<&Vec<ChunkBatch>> {
        stat_cell
            .get_or_init(|| stat_chunks(&sources, args.horizon, g, args.seed))
            .as_ref()
            .map_err(|e| anyhow::anyhow!("{e:#}"))
    };
    let measure_features = |adaln: bool, whiten: bool| match &tokenizer {
        Some(tok) => feature_statistics(tok, stat()?, adaln, whiten),
        None => Ok(UnitFeatures::default()),
    };
    let mut config = match &args.init {
        Some(dir) => {
            let mut config = WorldModel::load(dir, &plain)?.config;
            if let Some(tok_dir) = &tokenizer_dir
                && !same_tokenizer(tok_dir, &dir.join(TOKENIZER_DIR))?
            {
                // The DiT reads standardised features: a new tokenizer needs its own statistics.
                config.unit_features = UnitFeatures {
                    per_frame: config.unit_features.per_frame,
                    state: config.unit_features.state,
                    adaln_only: config.unit_features.adaln_only,
                    ..measure_features(
                        config.unit_features.adaln,
                        !config.unit_features.whiten.is_empty(),
                    )?
                };
                eprintln!(
                    "{} is not the tokenizer of --init {}: its feature statistics measured anew",
                    tok_dir.display(),
                    dir.display()
                );
            }
            config
        }
        None => {
            let unit_features = UnitFeatures {
                per_frame: args.unit_per_frame.unwrap_or(false),
                state: args.unit_state.unwrap_or(false),
                adaln_only: args.unit_cross_attention == Some(false),
                ..measure_features(args.unit_adaln, args.unit_whiten.unwrap_or(false))?
            };
            let (context_dim, frame_cond_dim) = cond.dit_widths(
                tokenizer.as_ref().map(UnitTokenizer::feature_shape),
                &unit_features,
                autoencoder.temporal_factor(),
                args.horizon,
            );
            WmConfig {
                cond,
                dit: DitConfig {
                    latent_channels: autoencoder.config.latent_channels,
                    patch: args.patch.unwrap_or(2),
                    hidden: args.hidden.unwrap_or(192),
                    depth: args.depth.unwrap_or(6),
                    heads: args.heads.unwrap_or(6),
                    mlp_ratio: 4,
                    context_dim,
                    frame_cond_dim,
                    rope_theta: 10_000.0,
                    context_input: args.context_input,
                    position_input: args.position_input.unwrap_or(false),
                    readout_dim: if args.readout_weight.unwrap_or(0.0) > 0.0 {
                        let latent = autoencoder.config.latent_shape(h as usize, w as usize);
                        readout_target.width(latent, autoencoder.temporal_factor())
                    } else {
                        0
                    },
                    cond_bottleneck: args.cond_bottleneck.unwrap_or(0),
                    frame_cond_fourier: args.frame_cond_fourier.unwrap_or(0),
                    cond_map: args.cond_map.unwrap_or(0),
                },
                height: h as usize,
                width: w as usize,
                fps: 10.0,
                horizon: args.horizon,
                sampler: SamplerConfig {
                    method: Method::Euler,
                    steps: args.sampler_steps,
                    shift: 3.0,
                },
                guidance: 1.0,
                guidance_until: 1.0,
                train_times: TimeSampling::LogitNormal {
                    mean: 0.0,
                    std: 1.0,
                    shift: 3.0,
                },
                cond_dropout: 0.1,
                default_chunks: 10,
                max_chunks: 64,
                unit_features,
                train_context_noise: 0.0,
                context_noise: 0.0,
                context: ContextSource::Frame,
                train_group_context: 0.0,
                train_moving_weight: 0.0,
                train_object_weight: 0.0,
                train_readout_weight: 0.0,
                train_readout_target: readout_target,
                train_action_noise: 0.0,
                train_action_noise_per_window: false,
            }
        }
    };
    // The recipe flags given; `--init` keeps the checkpoint's others.
    for (value, field) in [
        (args.context_noise, &mut config.train_context_noise),
        (args.sample_context_noise, &mut config.context_noise),
        (args.group_context, &mut config.train_group_context),
        (args.moving_weight, &mut config.train_moving_weight),
        (args.object_weight, &mut config.train_object_weight),
        (args.readout_weight, &mut config.train_readout_weight),
        (args.action_noise, &mut config.train_action_noise),
    ] {
        // Ranges are checked with the whole config when the model is assembled.
        if let Some(v) = value {
            *field = v;
        }
    }
    if let Some(shift) = args.time_shift {
        config.train_times = config.train_times.with_shift(shift);
    }
    if let Some(shift) = args.sampler_shift {
        config.sampler.shift = shift;
    }
    if let Some(per_window) = args.action_noise_per_window {
        config.train_action_noise_per_window = per_window;
    }
    if config.train_action_noise_per_window && config.train_action_noise == 0.0 {
        bail!("--action-noise-per-window true needs --action-noise σ > 0");
    }
    if args.group_context.is_some() {
        config.context = if config.train_group_context > 0.0 {
            ContextSource::Latent
        } else {
            ContextSource::Frame
        };
    }
    if args.cross_attention_zero_init && (args.init.is_some() || config.dit.context_dim == 0) {
        bail!(
            "--cross-attention-zero-init is a new model's choice and needs cross-attention (a mode with a tokenizer, not --unit-cross-attention false)"
        );
    }
    if args.bottleneck_fit {
        if args.init.is_some() {
            bail!("--bottleneck-fit is a new model's choice, and --init starts from a checkpoint");
        }
        if config.dit.cond_bottleneck == 0
            || config.dit.readout_dim == 0
            || config.train_readout_target != ReadoutTarget::Actions
        {
            bail!(
                "--bottleneck-fit needs --cond-bottleneck K, --readout-weight > 0 and --readout-target actions"
            );
        }
    }
    // Only `--init` can disagree with the model flags: a new model took them above.
    let init_plan = match &args.init {
        Some(dir) => Some(InitPlan::new(
            dir,
            &args,
            &mut config,
            cond,
            g,
            autoencoder.config.latent_channels,
            (w, h),
        )?),
        None => None,
    };
    if args.unit_whiten == Some(true) && !cond.uses_tokenizer() {
        bail!("--unit-whiten needs a mode with a tokenizer, --cond is `{cond}`");
    }
    let u = &config.unit_features;
    if (u.per_frame || u.state || u.adaln_only) && !(cond.uses_tokenizer() && u.adaln) {
        bail!(
            "--unit-per-frame, --unit-state and --unit-cross-attention false need a mode with a tokenizer and --unit-adaln true"
        );
    }
    let mut norms: Vec<Normalizer> = Vec::new();
    for s in &sources {
        if !norms.iter().any(|n| n.embodiment == s.norm.embodiment) {
            norms.push(s.norm.clone());
        }
    }
    // Seeded, so every rank of a data-parallel run (and every rerun) starts from the same weights.
    device.seed(args.seed);
    let mut model: Dit = config.dit.init(&device);
    let mut ema: Dit = config.dit.init(&plain);
    let mut optim = AdamWConfig::new()
        .with_beta_1(0.9)
        .with_beta_2(0.99)
        .with_weight_decay(1e-4)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    if let Some(step) = resume_at.as_ref().map(|r| r.step) {
        let restored;
        (optim, restored) = resume_files::restore(&args.out, &mut model, optim)?;
        if restored == resume_files::Restored::Nothing {
            let legacy = args.out.join(LEGACY_RAW_FILE);
            model
                .load_from(&mut SafetensorsStore::from_file(&legacy))
                .map_err(|e| anyhow::anyhow!("{}: {e}", legacy.display()))?;
        }
        ema = WorldModel::load(&args.out, &plain)?.into_dit();
        restored.announce(&args.out, step);
    } else if let Some(plan) = &init_plan {
        model = plan.load(&config.dit, model, &device)?;
        // The checkpoint's weights are its EMA weights, so both start from them.
        ema = ema_update(ema, &model.valid(), 0.0);
        eprintln!("fine-tuning from {}", plan.dir().display());
    } else {
        if args.cross_attention_zero_init {
            model = model.with_zero_cross_attention()?;
        }
        if args.bottleneck_fit {
            let stat = stat()?;
            let (fit, r2) = bottleneck_fit(
                cond,
                tokenizer.as_ref(),
                &config.unit_features,
                stat,
                config.dit.cond_bottleneck,
                &plain,
            )?;
            eprintln!(
                "condition bottleneck fitted to the actions: {} inputs → rank {} keeping {:.4} of the fitted variance, R² {r2:.3} on the {} statistic chunks",
                fit.inputs,
                fit.rank,
                fit.explained,
                stat.iter().map(ChunkBatch::len).sum::<usize>()
            );
            model = model.with_bottleneck_fit(&fit)?;
        }
        ema = ema_update(ema, &model.valid(), 0.0);
    }
    // What every rank must agree on.
    let agreed = format!(
        "{}|{}|{}|{}|{:?}|{}|{:?}|{:?}|{}",
        serde_json::to_string(&config)?,
        args.batch,
        args.seed,
        args.steps,
        args.stop_at,
        args.lr,
        args.data,
        args.init,
        args.resume
    );
    let collective = args.ranks.join_replicas(args.batch, &agreed, &model)?;
    let params = model.num_params();
    eprintln!(
        "world model: mode {cond}, {params} DiT parameters, {}x{} frames, chunks of {}",
        config.width, config.height, config.horizon
    );
    let eval_sources = load_eval_sources(
        &args.eval_data,
        &tokenizer_norms,
        (w, h),
        args.eval_episodes,
        args.eval_chunks * config.horizon,
    )?;
    let latent_shape = autoencoder.config.latent_shape(config.height, config.width);
    let mut sources = sources;
    if config.train_object_weight > 0.0 {
        let started = Instant::now();
        let grid = (latent_shape.1, latent_shape.2);
        for s in &mut sources {
            s.objects = Some(ObjectCells::load(&s.path, &s.episodes, (w, h), grid)?);
        }
        eprintln!(
            "object masks of {} datasets on the latent grid in {:.0} s",
            sources.len(),
            started.elapsed().as_secs_f64()
        );
    }
    let mut task = WmTask {
        args: &args,
        config,
        sources,
        eval_sources,
        autoencoder,
        tokenizer,
        norms,
        tokenizer_norms: tokenizer_norms.clone(),
        ema,
        latent_shape,
        logged_readout: (0.0, 0),
        plain: plain.clone(),
        device,
        collective: &*collective,
    };
    // The model that saving and evaluation assemble; validated once up front.
    task.assemble()?;
    let train_loop = TrainLoop {
        out: &args.out,
        schedule: schedule(&args),
        stop_at: args.stop_at,
        log_every: args.log_every,
        eval_every: args.eval_every,
        save_every: args.save_every,
        settings,
        collective: &*collective,
        device: &plain,
    };
    train_loop.run(resume_at.as_ref(), model, optim, &mut task)?;
    Ok(())
}

/// `train wm`'s part of the shared loop: flow matching on chunks drawn from the latents.
struct WmTask<'a> {
    args: &'a WmArgs,
    config: WmConfig,
    sources: Vec<Source>,
    eval_sources: Vec<Source>,
    autoencoder: Autoencoder,
    tokenizer: Option<UnitTokenizer>,
    norms: Vec<Normalizer>,
    /// The tokenizer's own normalisers, saved in the checkpoint's `tokenizer/` so that it is a
    /// whole tokenizer checkpoint (every embodiment it knows, not only this run's data).
    tokenizer_norms: Vec<Normalizer>,
    /// The weights checkpoints hold and evaluation rolls out.
    ema: Dit,
    /// `(C, h, w)` of one latent frame.
    latent_shape: (usize, usize, usize),
    /// The readout's unweighted loss summed over this rank's samples since the last progress
    /// line, and their count.
    logged_readout: (f64, usize),
    plain: Device,
    /// The training device (autodiff).
    device: Device,
    collective: &'a dyn Collective,
}

impl WmTask<'_> {
    /// The world model of the EMA weights.
    fn assemble(&self) -> anyhow::Result<WorldModel> {
        Ok(WorldModel::new(
            self.config.clone(),
            self.ema.clone(),
            self.autoencoder.clone(),
            self.tokenizer.clone(),
            self.norms.clone(),
            &self.plain,
        )?)
    }
}

impl Task<Dit> for WmTask<'_> {
    fn gradients(&mut self, model: &Dit, step: usize) -> anyhow::Result<Gradients> {
        let config = &self.config;
        let device = &self.device;
        let (c, lh, lw) = self.latent_shape;
        let per = c * lh * lw;
        let hz = config.horizon;
        let g = self.autoencoder.temporal_factor();
        let lat = hz / g;
        let mut rng = Rng::derive(self.args.seed, "wm-batch", step as u64);
        let b = self.args.batch;
        let mut latents = Vec::with_capacity(b * (lat + 1) * per);
        let mut objects = Vec::new();
        let mut chunks = ChunkBatch::new(hz, g);
        for i in 0..b {
            let s = &self.sources[(step * b + i) % self.sources.len()];
            let e = rng.below(s.episodes.len());
            let ep = &s.episodes[e];
            if ep.len() <= hz {
                continue;
            }
            let t = rng.below(ep.len() - hz);
            // Drawn only for models trained with group contexts, so others keep their batches.
            let grouped =
                config.train_group_context > 0.0 && rng.chance(config.train_group_context);
            s.chunk_latents(e, t, hz, g, grouped, &mut latents)?;
            if config.train_object_weight > 0.0 {
                s.objects
                    .as_ref()
                    .context("--object-weight: a training source without its object masks")?
                    .chunk(e, t, hz, g, &mut objects);
            }
            let (actions, mask) = ep.actions(&s.norm, t, hz)?;
            chunks.push_masked(
                &actions,
                &mask,
                &ep.state(&s.norm, t)?,
                s.norm.embodiment_id,
            );
        }
        let n = chunks.len();
        if n == 0 {
            bail!("no episode is longer than the horizon {hz}");
        }
        let keep: Vec<bool> = (0..n).map(|_| !rng.chance(config.cond_dropout)).collect();
        let tau = config.train_times.sample_batch(&mut rng, n);
        let noise: Vec<f32> = (0..n * lat * per).map(|_| rng.normal() as f32).collect();
        let latents =
            Tensor::<5>::from_data(TensorData::new(latents, [n, lat + 1, c, lh, lw]), device);
        let noise = Tensor::<5>::from_data(TensorData::new(noise, [n, lat, c, lh, lw]), device);
        let objects = (config.train_object_weight > 0.0).then(|| {
            Tensor::<5>::from_data(TensorData::new(objects, [n, lat, 1, lh, lw]), device)
                * config.train_object_weight
        });
        let context = (config.train_context_noise > 0.0).then(|| {
            let sigma = config.train_context_noise;
            let eps: Vec<f32> = (0..n * per).map(|_| rng.normal() as f32).collect();
            ContextNoise {
                tau: (0..n).map(|_| 1.0 - sigma * rng.uniform()).collect(),
                noise: Tensor::<5>::from_data(TensorData::new(eps, [n, 1, c, lh, lw]), device),
            }
        });
        // The condition's actions, noised where the recipe asks (drawn only then, so other
        // runs keep their batches; `None`: the exact ones); the readout targets come from the
        // exact ones.
        let mut cond_chunks = None;
        if config.train_action_noise > 0.0 {
            let cond_chunks = cond_chunks.insert(chunks.clone());
            let mask = cond_chunks
                .action_mask()
                .context("training chunks carry their action masks")?
                .to_vec();
            let sigma = config.train_action_noise;
            // One draw per value, or per dimension for the whole window.
            let window = cond_chunks.horizon * UNIFIED_DIM;
            let draws = if config.train_action_noise_per_window {
                UNIFIED_DIM
            } else {
                window
            };
            for (a, m) in cond_chunks
                .actions
                .chunks_exact_mut(window)
                .zip(mask.chunks_exact(window))
            {
                let e: Vec<f32> = (0..draws).map(|_| (sigma * rng.normal()) as f32).collect();
                for (i, (a, &m)) in a.iter_mut().zip(m).enumerate() {
                    if m {
                        *a += e[i % draws];
                    }
                }
            }
        }
        // Data-parallel: this rank's share of the batch, which was drawn whole above, the same
        // on every rank.
        let collective = self.collective;
        let rows = rows_of(n, collective.world_size(), collective.rank());
        let (chunks, cond_chunks, keep, tau, latents, noise, context, objects) =
            if collective.world_size() == 1 || rows.is_empty() {
                (
                    chunks,
                    cond_chunks,
                    keep,
                    tau,
                    latents,
                    noise,
                    context,
                    objects,
                )
            } else {
                (
                    chunks.select(&rows),
                    cond_chunks.map(|c| c.select(&rows)),
                    select(&keep, 1, &rows),
                    select(&tau, 1, &rows),
                    shard5(latents, &rows),
                    shard5(noise, &rows),
                    context.map(|c| ContextNoise {
                        tau: select(&c.tau, 1, &rows),
                        noise: shard5(c.noise, &rows),
                    }),
                    objects.map(|o| shard5(o, &rows)),
                )
            };
        if rows.is_empty() {
            return Ok(Gradients {
                grads: GradientsParams::new(),
                samples: 0,
                loss: 0.0,
            });
        }
        let cond_in = config.cond.condition(
            self.tokenizer.as_ref(),
            &config.unit_features,
            cond_chunks.as_ref().unwrap_or(&chunks),
            &keep,
            device,
        )?;
        let readout = if config.train_readout_weight > 0.0 {
            let (targets, weights) = config
                .train_readout_target
                .targets(&latents, &chunks, device);
            readout_loss(model, &cond_in, targets, weights, &keep)?
        } else {
            None
        };
        if let Some(r) = &readout {
            self.logged_readout.0 += f64::from(r.clone().into_scalar::<f32>()) * rows.len() as f64;
            self.logged_readout.1 += rows.len();
        }
        let readout = readout.map(|r| r * config.train_readout_weight);
        let flow = flow_matching_losses_with(
            model,
            latents,
            &cond_in,
            &tau,
            noise,
            context.as_ref(),
            &PositionWeights {
                moving: config.train_moving_weight,
                objects,
            },
        )
        .mean();
        let loss = match readout {
            Some(r) => flow + r,
            None => flow,
        };
        let value = f64::from(loss.clone().into_scalar::<f32>());
        Ok(Gradients {
            grads: GradientsParams::from_grads(loss.backward(), model),
            samples: rows.len(),
            loss: value,
        })
    }

    fn updated(&mut self, model: Dit, step: usize) -> anyhow::Result<Dit> {
        let decay = self.args.ema.min(1.0 - 1.0 / (step + 2) as f64);
        self.ema = ema_update(self.ema.clone(), &model.valid(), decay);
        Ok(model)
    }

    fn progress(&mut self, p: &Progress) -> anyhow::Result<String> {
        // The readout's own mean squared error (before its weight), over the global batch.
        let readout = if self.config.train_readout_weight > 0.0 {
            let (sum, n) = std::mem::take(&mut self.logged_readout);
            let mean = all_reduce_mean(sum / n.max(1) as f64, n, p.collective)?;
            format!("  (readout {mean:.4})")
        } else {
            String::new()
        };
        Ok(format!(
            "loss {:.4}{readout}  lr {:.2e}  {:.2} steps/s ({:.1} samples/s)",
            p.loss,
            p.lr,
            p.rate,
            p.rate * self.args.batch as f64
        ))
    }

    fn evaluate(&mut self, _model: &Dit, done: usize) -> anyhow::Result<Option<Evaluation>> {
        if self.eval_sources.is_empty() {
            return Ok(None);
        }
        let wm = self.assemble()?;
        let report = evaluate(
            &wm,
            &self.eval_sources,
            self.args.eval_episodes,
            self.args.eval_chunks,
            done,
        )?;
        let control: Vec<String> = report
            .controllability
            .iter()
            .map(|c| {
                let gap = c.loss_gap.iter().find(|g| g.0 == 0.3).copied();
                format!(
                    "{}: ΔPSNR {:.2} ± {:.2} dB, seed − swap {:.2} dB, loss gap at τ 0.3 {}",
                    c.embodiment,
                    c.delta_psnr_db.0,
                    c.delta_psnr_db.1,
                    c.seed_minus_swap_db.0,
                    gap.map_or("-".into(), |g| format!("{:.5} ± {:.5}", g.1, g.2))
                )
            })
            .collect();
        Ok(Some(Evaluation {
            line: format!(
                "eval: PSNR {:.2} dB, SSIM {:.4} over {} frames; {}",
                report.psnr_db,
                report.ssim,
                report.frames,
                control.join("; ")
            ),
            record: serde_json::to_value(&report)?,
        }))
    }

    fn save(&mut self, _model: &Dit, out: &Path, _done: usize) -> anyhow::Result<()> {
        self.assemble()?.save(out)?;
        if self.tokenizer.is_some() {
            write_atomic(
                &out.join(TOKENIZER_DIR).join(crate::train::NORMALIZERS_FILE),
                serde_json::to_string_pretty(&self.tokenizer_norms)?.as_bytes(),
            )?;
        }
        // The older weights-only file is stale once resume files exist (a resume reads those
        // first); until the loop has written them it is what a resume needs.
        if out.join(resume_files::RAW_FILE).is_file() {
            let _ = std::fs::remove_file(out.join(LEGACY_RAW_FILE));
        }
        Ok(())
    }
}

/// The rows `rows` of a `[B, ...]` tensor.
fn shard5(t: Tensor<5>, rows: &[usize]) -> Tensor<5> {
    let device = t.device();
    let idx: Vec<i64> = rows.iter().map(|&r| r as i64).collect();
    let n = idx.len();
    t.select(
        0,
        Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(idx, [n]), &device),
    )
}

#[derive(Debug, Serialize)]
pub struct EvalReport {
    pub step: usize,
    pub rollouts: usize,
    pub frames: usize,
    pub psnr_db: f64,
    pub ssim: f64,
    /// Per held-out dataset with at least 2 long enough episodes: does the model follow its
    /// actions (`wmunit eval controllability`'s measures, without the locators).
    pub controllability: Vec<ControlSummary>,
    pub seconds: f64,
}

#[derive(Debug, Serialize)]
pub struct ControlSummary {
    pub embodiment: String,
    /// ΔPSNR own − swapped actions against the truth (mean, 95% CI half-width), dB.
    pub delta_psnr_db: (f64, f64),
    /// Seed distance − swap distance, dB (positive: actions move the video more than noise).
    pub seed_minus_swap_db: (f64, f64),
    /// `(τ, swapped − own loss, CI)` at each of the gap's τ values.
    pub loss_gap: Vec<(f64, f64, f64)>,
}

/// The periodic controllability check of one held-out source.
fn control_summary(
    wm: &WorldModel,
    s: &Source,
    episodes: usize,
    chunks: usize,
) -> anyhow::Result<Option<ControlSummary>> {
    use crate::controllability::{Episode, Setup, loss_gaps, score_videos};
    let hz = wm.config.horizon;
    let eps: Vec<Episode> = s
        .episodes
        .iter()
        .filter(|e| e.frames.len() > chunks * hz)
        .take(episodes)
        .map(|e| Episode {
            frames: e.frames[..=chunks * hz].to_vec(),
            states: e.episode.state.clone(),
            actions: e.episode.action.clone(),
            truth: None,
        })
        .collect();
    if eps.len() < 2 {
        return Ok(None);
    }
    let Some(info) = wm
        .info()
        .embodiments
        .iter()
        .find(|e| e.id == s.norm.embodiment_id)
    else {
        return Ok(None);
    };
    let setup = Setup {
        embodiment: &info.name,
        state_dim: info.state_dim,
        action_dim: info.action_dim,
        horizon: hz,
        chunks,
        seed: 0,
        steps: None,
        guidance: None,
    };
    let r = score_videos(&setup, &eps, |specs| Ok(wm.rollout(specs, |_, _, _| {})?))?;
    let gaps = loss_gaps(wm, &setup, &eps)?;
    Ok(Some(ControlSummary {
        embodiment: info.name.clone(),
        delta_psnr_db: (r.delta_psnr_db.mean, r.delta_psnr_db.ci95),
        seed_minus_swap_db: (r.seed_minus_swap_db.mean, r.seed_minus_swap_db.ci95),
        loss_gap: gaps
            .iter()
            .map(|g| (g.tau, g.gap.mean, g.gap.ci95))
            .collect(),
    }))
}

/// Rollouts of the first `episodes` episodes of each held-out source (up to `chunks` chunks,
/// ground-truth state at each chunk), scored against the recorded frames.
pub fn evaluate(
    wm: &WorldModel,
    sources: &[Source],
    episodes: usize,
    chunks: usize,
    step: usize,
) -> anyhow::Result<EvalReport> {
    let started = Instant::now();
    let hz = wm.config.horizon;
    let mut specs = Vec::new();
    let mut truth = Vec::new();
    for s in sources {
        for ep in s.episodes.iter().take(episodes) {
            let rc = ep.rollout_chunks(&s.norm, hz, chunks)?;
            if rc.is_empty() {
                continue;
            }
            specs.push(RolloutSpec {
                observation: rc[0].frames[0].clone(),
                embodiment: s.norm.embodiment.clone(),
                state: rc.iter().flat_map(|c| c.raw_state.clone()).collect(),
                actions: rc.iter().flat_map(|c| c.raw_actions.clone()).collect(),
                chunks: rc.len(),
                steps: None,
                guidance: None,
                seed: 0,
                scene: None,
            });
            truth.push(
                rc.iter()
                    .flat_map(|c| c.frames[1..].to_vec())
                    .collect::<Vec<_>>(),
            );
        }
    }
    let videos = wm.rollout(specs, |_, _, _| {})?;
    let (mut psnr, mut ssim, mut n) = (0.0, 0.0, 0usize);
    for (gen_frames, gt) in videos.iter().zip(&truth) {
        for (a, b) in gen_frames.iter().zip(gt) {
            psnr += psnr_frame(a, b).min(100.0);
            ssim += ssim_frame(a, b, SsimVariant::Gaussian)?;
            n += 1;
        }
    }
    let mut controllability = Vec::new();
    for s in sources {
        controllability.extend(control_summary(wm, s, episodes, chunks)?);
    }
    Ok(EvalReport {
        step,
        rollouts: videos.len(),
        frames: n,
        psnr_db: psnr / n.max(1) as f64,
        ssim: ssim / n.max(1) as f64,
        controllability,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmunit_model::wm::autoencoder::{Autoencoder, AutoencoderConfig};

    #[test]
    fn the_latent_cache_key_follows_the_encoder_and_the_config_not_the_decoder() {
        let device = Device::flex();
        let config = AutoencoderConfig {
            channels: vec![8, 8],
            latent_channels: 4,
            ..AutoencoderConfig::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let key = |name: &str, ae: &Autoencoder| {
            let d = dir.path().join(name);
            ae.save(&d).unwrap();
            encoder_hash(&d).unwrap()
        };
        let (a, b) = (config.init(&device), config.init(&device));
        let base = key("a", &a);
        let new_decoder = Autoencoder {
            encoder: a.encoder.clone(),
            decoder: b.decoder.clone(),
            config: a.config.clone(),
        };
        assert_eq!(key("decoder", &new_decoder), base);
        let new_encoder = Autoencoder {
            encoder: b.encoder.clone(),
            ..new_decoder.clone()
        };
        assert_ne!(key("encoder", &new_encoder), base);
        let mut rescaled = a.clone();
        rescaled.config.latent_scale = 0.5;
        assert_ne!(key("scale", &rescaled), base);
        assert!(encoder_hash(&dir.path().join("missing")).is_err());
    }
}
