//! `wmunit train tokenizer`: UniT cross-reconstruction training on LeRobot datasets (e.g. the
//! tabletop benchmark's human and humanoid datasets), with the official multi-scenario rows,
//! AdamW, gradient clipping, a warm-up + cosine schedule, checkpoints and resume. Windows are
//! streamed (`wmunit_data::Stream`, one per dataset), so memory does not grow with the data.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use burn::module::Module;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use clap::{Args, Subcommand};
use wmunit_data::rng::Rng;
use wmunit_data::{
    LeRobotDataset, Normalizer, Registry, Stream, StreamConfig, Window, WindowConfig,
    window_counts, window_maker,
};
use wmunit_model::distributed::{Collective, all_reduce_mean};
use wmunit_model::unit::alexnet::AlexNet;
use wmunit_model::unit::backbone::VisualBackbone;
use wmunit_model::unit::code_restart::CodeRestart;
use wmunit_model::unit::codebook_usage::CodebookUsage;
use wmunit_model::unit::train::{ScenarioLosses, multi_scenario_losses};
use wmunit_model::unit::{Presence, TokenizerInput, UnitConfig, UnitTokenizer};
use wmunit_train::{
    Gradients, Progress, RunState, Schedule, Settings, Task, TrainLoop, resume_files,
};
use wmunit_video::Frame;

// Parsed once per process: the size of the largest variant's arguments does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
pub enum TrainCommand {
    /// Train the UniT tokenizer (cross-reconstruction over vision and action).
    Tokenizer(TokenizerArgs),
    /// Train the world model's video autoencoder.
    Autoencoder(crate::train_autoencoder::AutoencoderArgs),
    /// Train the world model (flow matching over autoencoder latents).
    Wm(crate::train_wm::WmArgs),
}

#[derive(Args)]
pub struct TokenizerArgs {
    /// LeRobot datasets (repeat); each one's `robot_type` names its embodiment.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Output checkpoint directory (config.json, model.safetensors, normalizers.json, train_state.json).
    #[arg(long)]
    out: PathBuf,
    /// Official-format config.json; default: the tabletop config shipped with the model crate.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Length of the run: the learning-rate schedule (warm-up, cosine decay) spans this many steps.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Stop with a checkpoint at this step, keeping the schedule of `--steps`; `--resume` goes on.
    #[arg(long)]
    stop_at: Option<usize>,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 200)]
    save_every: usize,
    #[arg(long, default_value_t = 20)]
    log_every: usize,
    /// Continue from the checkpoint in --out: weights, step and AdamW's moments.
    #[arg(long)]
    resume: bool,
    /// Train an action-only tokenizer (the paper's WM-Action baseline): only the action-only
    /// route, vision reconstruction weight 0, so nothing anchors its codes to vision.
    #[arg(long)]
    action_only: bool,
    /// Compute device: `cpu` (burn Flex) or `wgpu` (needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Data-parallel training over several processes or machines.
    #[command(flatten)]
    pub ranks: crate::ranks::RankArgs,
    #[command(flatten)]
    pub loader: LoaderArgs,
}

/// How training samples are streamed from the datasets (`train tokenizer`: windows, one stream
/// per dataset; `train autoencoder`: clips, one stream over all).
#[derive(Args, Debug, Clone)]
pub struct LoaderArgs {
    /// Samples held for shuffling (per stream); part of the sample order.
    #[arg(long, default_value_t = 1024)]
    pub shuffle_buffer: usize,
    /// Threads decoding episodes, per stream.
    #[arg(long, default_value_t = 2)]
    pub loader_workers: usize,
    /// Episodes decoded ahead of need, per stream.
    #[arg(long, default_value_t = 4)]
    pub prefetch: usize,
}

pub const NORMALIZERS_FILE: &str = "normalizers.json";
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

pub fn run(cmd: TrainCommand) -> anyhow::Result<()> {
    match cmd {
        TrainCommand::Tokenizer(args) => train_tokenizer(&args),
        TrainCommand::Autoencoder(args) => crate::train_autoencoder::run(args),
        TrainCommand::Wm(args) => crate::train_wm::run(args),
    }
}

struct Source {
    path: PathBuf,
    norm: Normalizer,
    windows: Stream<Window>,
}

/// ImageNet-normalised `[B, 3, S, S]` from RGB8 frames (bilinear resize to `size`).
pub fn images_to_tensor(frames: &[&Frame], size: u32, device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(frames.len() * 3 * (size * size) as usize);
    for f in frames {
        let r = if f.dimensions() == (size, size) {
            (*f).clone()
        } else {
            image::imageops::resize(*f, size, size, image::imageops::FilterType::Triangle)
        };
        for c in 0..3 {
            v.extend(
                r.pixels()
                    .map(|p| (f32::from(p.0[c]) / 255.0 - MEAN[c]) / STD[c]),
            );
        }
    }
    let s = size as usize;
    Tensor::from_data(TensorData::new(v, [frames.len(), 3, s, s]), device)
}

/// Opens each dataset and its window stream, each stream resumed after `draws[i]` windows.
fn load_sources(
    paths: &[PathBuf],
    registry: &Registry,
    window: WindowConfig,
    seed: u64,
    loader: &LoaderArgs,
    draws: &[u64],
) -> anyhow::Result<Vec<Source>> {
    let mut sources = Vec::new();
    for (i, path) in paths.iter().enumerate() {
        let ds = LeRobotDataset::open(path)?;
        let robot = ds.info.robot_type.clone().unwrap_or_default();
        let e = registry
            .resolve(&robot)
            .with_context(|| format!("{}: robot_type `{robot}`", path.display()))?;
        let norm = Normalizer::from_stats(
            e,
            ds.stats.get("observation.state"),
            ds.stats.get("action"),
            ds.modality.as_ref(),
        )?;
        let counts = window_counts(&ds, window)?;
        eprintln!(
            "{}: {} ({}), {} episodes, {} windows (streamed)",
            path.display(),
            e.name,
            e.id,
            counts.len(),
            counts.iter().sum::<usize>()
        );
        let config = StreamConfig {
            seed: Rng::derive(seed, "tokenizer-stream", i as u64).next_u64(),
            shuffle_buffer: loader.shuffle_buffer,
            workers: loader.loader_workers,
            prefetch: loader.prefetch,
        };
        let make = window_maker(Arc::new(ds), norm.clone(), window)?;
        let windows = Stream::new(counts, config, draws[i], make)
            .with_context(|| format!("{}: window stream", path.display()))?;
        sources.push(Source {
            path: path.clone(),
            norm,
            windows,
        });
    }
    Ok(sources)
}

/// Which dataset each window of step `step`'s batch comes from (uniform over datasets, as the
/// official mixture weights them equally), from the step's seeded generator.
fn batch_sources(seed: u64, step: usize, batch: usize, n: usize) -> Vec<usize> {
    let mut rng = Rng::derive(seed, "tokenizer-batch", step as u64);
    (0..batch).map(|_| rng.below(n)).collect()
}

/// Windows drawn from each dataset before step `step`: where a resumed run's streams start.
fn draws_before(seed: u64, step: usize, batch: usize, n: usize) -> Vec<u64> {
    let mut draws = vec![0; n];
    for s in 0..step {
        for i in batch_sources(seed, s, batch, n) {
            draws[i] += 1;
        }
    }
    draws
}

/// Warm-up over 5% of the run, then a cosine decay to zero.
fn schedule(args: &TokenizerArgs) -> Schedule {
    Schedule {
        peak: args.lr,
        steps: args.steps,
        warmup: (args.steps / 20).max(1),
        floor: 0.0,
    }
}

fn train_tokenizer(args: &TokenizerArgs) -> anyhow::Result<()> {
    if args.batch == 0 || args.steps == 0 {
        bail!("--batch and --steps must be positive");
    }
    let config = match &args.config {
        Some(p) => UnitConfig::from_json(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a UniT config", p.display()))?,
        None => UnitConfig::tabletop(),
    };
    let mut config = config;
    if args.action_only {
        config.reconstruction_loss_weights.vision = 0.0;
    }
    let image_size = config.backbone_cfg.image_size.unwrap_or(128) as u32;
    let registry = Registry::builtin();
    let window = WindowConfig::default();
    // What the window sequence depends on: a resume with others would not continue it.
    let settings = Settings::new()
        .with("seed", args.seed)?
        .with("data", &args.data)?
        .with("batch", args.batch)?
        .with("shuffle_buffer", args.loader.shuffle_buffer)?
        .with("action_only", args.action_only)?;
    let resume_at = RunState::resume_point(&args.out, args.resume, &settings, args.steps)?;
    let first_step = resume_at.as_ref().map_or(0, |r| r.step);
    let draws = draws_before(args.seed, first_step, args.batch, args.data.len());
    let sources = load_sources(
        &args.data,
        &registry,
        window,
        args.seed,
        &args.loader,
        &draws,
    )?;
    for s in &sources {
        if s.norm.embodiment_id as usize >= config.num_embodiments() {
            bail!(
                "embodiment {} (id {}) needs max_num_embodiments > {}",
                s.norm.embodiment,
                s.norm.embodiment_id,
                s.norm.embodiment_id
            );
        }
    }
    let plain = crate::device::device(&args.device)?;
    let device = plain.clone().autodiff();
    let backbone = AlexNet::shipped(&plain)?;
    // Any picture gives the patch count: frames are resized to the backbone's size.
    let blank = Frame::new(image_size, image_size);
    let probe = backbone.features(images_to_tensor(&[&blank], image_size, &plain));
    let num_patches = probe.dims()[1];
    let mut optim = AdamWConfig::new()
        .with_beta_1(0.95)
        .with_beta_2(0.999)
        .with_epsilon(1e-8)
        .with_weight_decay(1e-5)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    let mut model = match resume_at {
        Some(_) => UnitTokenizer::load(&args.out, &device)?.0,
        None => {
            // Seeded, so every rank of a data-parallel run (and every rerun) starts the same.
            device.seed(args.seed);
            UnitTokenizer::init(&config, backbone.feature_dim(), num_patches, &device)?
        }
    }
    .train();
    let mut restart = CodeRestart::new(&model.config.vq_stages());
    if resume_at.is_some() {
        // The same weights again, now with the parameter ids the optimizer state is keyed by.
        let restored;
        (optim, restored) = resume_files::restore(&args.out, &mut model, optim)?;
        restored.announce(&args.out, first_step);
        // The codes counted since the last restart (absent in checkpoints that predate it).
        let path = args.out.join(CODE_USAGE_FILE);
        if path.is_file() {
            let counts: Vec<Vec<u64>> = serde_json::from_str(&std::fs::read_to_string(&path)?)
                .with_context(|| format!("{}: not codebook usage counts", path.display()))?;
            restart
                .restore_counts(counts)
                .with_context(|| path.display().to_string())?;
        }
    }
    // The logged losses are reduced at log steps, so those must agree too.
    let agreed = format!(
        "{}|{}|{}|{}|{}|{:?}|{}|{}|{:?}|{}|{}",
        serde_json::to_string(&config)?,
        args.loader.shuffle_buffer,
        args.batch,
        args.seed,
        args.steps,
        args.stop_at,
        args.log_every,
        args.lr,
        args.data,
        args.resume,
        args.action_only
    );
    let collective = args.ranks.join_replicas(args.batch, &agreed, &model)?;
    let mut task = TokenizerTask {
        args,
        sources,
        backbone,
        image_size,
        window,
        plain: plain.clone(),
        device,
        // Codes chosen since the last progress line, per residual-VQ stage.
        usage: CodebookUsage::new(&model.vq.codebook_sizes()),
        restart,
        stage_inputs: Vec::new(),
        restarted: 0,
        collective: &*collective,
        logged: Logged::default(),
    };
    let train_loop = TrainLoop {
        out: &args.out,
        schedule: schedule(args),
        stop_at: args.stop_at,
        log_every: args.log_every,
        eval_every: 0,
        save_every: args.save_every,
        settings,
        collective: &*collective,
        device: &plain,
    };
    train_loop.run(resume_at.as_ref(), model, optim, &mut task)?;
    Ok(())
}

/// The last step's losses on this rank, for the progress line.
#[derive(Default)]
struct Logged {
    windows: usize,
    /// Total, vision, action and VQ losses of the multi-scenario batch.
    all: [f32; 4],
    /// The action-only rows' vision and action losses.
    action_only: (f32, f32),
}

/// `train tokenizer`'s part of the shared loop: the official multi-scenario losses on windows
/// drawn from each dataset in turn.
struct TokenizerTask<'a> {
    args: &'a TokenizerArgs,
    sources: Vec<Source>,
    backbone: AlexNet,
    image_size: u32,
    window: WindowConfig,
    plain: Device,
    /// The training device (autodiff).
    device: Device,
    usage: CodebookUsage,
    /// The residual VQ's dead-code restart, and the last step's stage inputs it samples.
    restart: CodeRestart,
    stage_inputs: Vec<Tensor<2>>,
    /// Codes restarted since the last progress line.
    restarted: usize,
    collective: &'a dyn Collective,
    logged: Logged,
}

/// The codes each VQ stage chose since the last dead-code restart, saved with each checkpoint
/// so a resumed run restarts the same codes as an uninterrupted one.
const CODE_USAGE_FILE: &str = "code_usage.json";

impl Task<UnitTokenizer> for TokenizerTask<'_> {
    fn gradients(&mut self, model: &UnitTokenizer, step: usize) -> anyhow::Result<Gradients> {
        let args = self.args;
        let mut windows = Vec::with_capacity(args.batch);
        for i in batch_sources(args.seed, step, args.batch, self.sources.len()) {
            let s = &mut self.sources[i];
            let w = s.windows.next_sample();
            windows.push(w.with_context(|| format!("{}", s.path.display()))?);
        }
        // Data-parallel: this rank's share of the batch drawn whole above (the same everywhere).
        let (world, rank) = (self.collective.world_size(), self.collective.rank());
        let windows: Vec<_> = windows
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % world == rank)
            .map(|(_, w)| w)
            .collect();
        let b = windows.len();
        let (image_size, device) = (self.image_size, &self.device);
        let feats = |pick: &dyn Fn(&Window) -> &Frame| -> Tensor<3> {
            let frames: Vec<&Frame> = windows.iter().map(pick).collect();
            let f = self
                .backbone
                .features(images_to_tensor(&frames, image_size, &self.plain));
            Tensor::from_data(f.into_data(), device)
        };
        let (t, a) = (self.window.horizon, wmunit_data::UNIFIED_DIM);
        let flat =
            |f: &dyn Fn(&Window) -> Vec<f32>| windows.iter().flat_map(f).collect::<Vec<f32>>();
        let input = TokenizerInput {
            actions: Tensor::from_data(
                TensorData::new(flat(&|w| w.actions.clone()), [b, t, a]),
                device,
            ),
            state: Tensor::from_data(
                TensorData::new(flat(&|w| w.state.clone()), [b, 1, a]),
                device,
            ),
            embodiment_id: Tensor::<1, Int>::from_ints(
                windows
                    .iter()
                    .map(|w| i64::from(w.embodiment_id))
                    .collect::<Vec<_>>()
                    .as_slice(),
                device,
            ),
            presence: Presence::action_only(b),
            obs_features: Some(feats(&|w| &w.obs)),
            goal_features: Some(feats(&|w| &w.goal)),
        };
        let mask = Tensor::from_data(
            TensorData::new(
                flat(&|w| {
                    w.action_mask
                        .iter()
                        .map(|&m| f32::from(u8::from(m)))
                        .collect()
                }),
                [b, t, a],
            ),
            device,
        );
        let losses = if args.action_only {
            // WM-Action's tokenizer: the action-only route alone, no visual anchoring.
            let l = model.losses(&input, mask)?;
            let pair = (
                l.vision.clone().into_scalar::<f32>(),
                l.action.clone().into_scalar::<f32>(),
            );
            ScenarioLosses {
                all: l,
                both: pair,
                vision_only: pair,
                action_only: pair,
            }
        } else {
            multi_scenario_losses(model, &input, mask)?
        };
        self.usage.add(losses.all.indices.clone())?;
        self.restart.observe(losses.all.indices.clone())?;
        self.stage_inputs = losses.all.stage_inputs.clone();
        let scalar = |t: &Tensor<1>| t.clone().into_scalar::<f32>();
        self.logged = Logged {
            windows: b,
            all: [
                scalar(&losses.all.total),
                scalar(&losses.all.vision),
                scalar(&losses.all.action),
                scalar(&losses.all.vq),
            ],
            action_only: losses.action_only,
        };
        let total = losses.all.total;
        Ok(Gradients {
            grads: GradientsParams::from_grads(total.backward(), model),
            samples: b,
            loss: f64::from(self.logged.all[0]),
        })
    }

    fn updated(&mut self, model: UnitTokenizer, step: usize) -> anyhow::Result<UnitTokenizer> {
        // One forward call per update: `step + 1` calls are done.
        let calls = step + 1;
        if !self.restart.any_due(calls) {
            return Ok(model);
        }
        let mut model = model;
        let mut rng = Rng::derive(self.args.seed, "code-restart", calls as u64);
        let (vq, restarted) = self.restart.restart(
            model.vq,
            &self.stage_inputs,
            calls,
            &mut rng,
            self.collective,
        )?;
        model.vq = vq;
        self.restarted += restarted.iter().sum::<usize>();
        Ok(model)
    }

    fn progress(&mut self, p: &Progress) -> anyhow::Result<String> {
        // The logged losses are the global batch's (every rank takes part in the reduce).
        let b = self.logged.windows;
        let mut global = [0.0; 4];
        for (g, &v) in global.iter_mut().zip(&self.logged.all) {
            *g = all_reduce_mean(f64::from(v), b, p.collective)?;
        }
        let [loss, vision, action, vq] = global;
        let line = format!(
            "loss {loss:.4}  vision {vision:.4}  action {action:.4}  vq {vq:.4}  action-only rows: vision {:.4} action {:.4}  codes used (perplexity) {}  restarted {}  {:.2} steps/s{}",
            self.logged.action_only.0,
            self.logged.action_only.1,
            self.usage.summary(),
            self.restarted,
            p.rate,
            if p.collective.world_size() > 1 {
                "  (action-only rows and codes: rank 0's share)"
            } else {
                ""
            }
        );
        self.usage.reset();
        self.restarted = 0;
        Ok(line)
    }

    fn save(&mut self, model: &UnitTokenizer, out: &Path, _done: usize) -> anyhow::Result<()> {
        model.valid().save(out)?;
        crate::write_atomic(
            &out.join(CODE_USAGE_FILE),
            serde_json::to_string(self.restart.usage().counts())?.as_bytes(),
        )?;
        let norms: Vec<&Normalizer> = self.sources.iter().map(|s| &s.norm).collect();
        crate::write_atomic(
            &out.join(NORMALIZERS_FILE),
            serde_json::to_string_pretty(&norms)?.as_bytes(),
        )
    }
}
