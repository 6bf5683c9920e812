//! How an `--init` checkpoint becomes the DiT a run trains: the parts the flags may add to it
//! (each starting as a no-op, so the loaded model computes what the checkpoint did), the
//! reshapes applied after loading, and the flags refused because they would change what the
//! checkpoint learned. [`InitPlan::new`] refuses before any model is built, so a refused run
//! writes nothing.

use std::path::{Path, PathBuf};

use anyhow::bail;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use wmunit_data::UNIFIED_DIM;
use wmunit_model::wm::dit::Dit;
use wmunit_model::wm::{CondMode, DitConfig, WmConfig};

use super::{WmArgs, init_temporal_factor};

pub(super) struct InitPlan {
    /// The checkpoint's directory.
    dir: PathBuf,
    /// The checkpoint's DiT as saved, with the added parts: what its file is loaded into.
    source: DitConfig,
    adds_position: bool,
    adds_cond_map: bool,
    /// Latent frames per chunk, where shared UniT weights are split into per-frame ones.
    splits_frame_embed: Option<usize>,
    /// The temporal factors an action condition is regrouped from and to.
    regroups: Option<(usize, usize)>,
    adds_fourier: Option<usize>,
}

/// A part `--init` may add where the checkpoint has none (`has` at its default) and
/// `can_add`, never change once there: `Ok(true)` where `asked` adds it (now in `has`),
/// `Ok(false)` where it agrees or is not asked, `Err(had)` where it would change `had`.
fn adds<T: Copy + PartialEq + Default>(
    asked: Option<T>,
    has: &mut T,
    can_add: bool,
) -> Result<bool, T> {
    match asked.filter(|a| a != has) {
        None => Ok(false),
        Some(a) if *has == T::default() && can_add => {
            *has = a;
            Ok(true)
        }
        Some(_) => Err(*has),
    }
}

/// A new model's on/off choice that `--init` keeps: `--flag asked` must agree with what the
/// checkpoint `has`.
fn kept(dir: &Path, flag: &str, asked: Option<bool>, has: bool, what: &str) -> anyhow::Result<()> {
    match asked {
        Some(asked) if asked != has => bail!(
            "--init {} was trained {} {what}, --{flag} {asked} cannot change that",
            dir.display(),
            if has { "with" } else { "without" }
        ),
        _ => Ok(()),
    }
}

impl InitPlan {
    /// Checks the flags against the checkpoint `dir`'s `config` and turns that config into
    /// the one this run trains: latent frames of `g` frames, latents of `ae_channels`, frames
    /// of `size`.
    pub(super) fn new(
        dir: &Path,
        args: &WmArgs,
        config: &mut WmConfig,
        cond: CondMode,
        g: usize,
        ae_channels: usize,
        size: (u32, u32),
    ) -> anyhow::Result<InitPlan> {
        let name = dir.display();
        if config.cond != cond {
            bail!(
                "--init {name} is a `{}` model, --cond is `{cond}`",
                config.cond
            );
        }
        let (w, h) = size;
        if (config.width, config.height) != (w as usize, h as usize) {
            bail!(
                "--init {name} makes {}x{} frames, the data has {w}x{h}",
                config.width,
                config.height
            );
        }
        if config.horizon != args.horizon {
            bail!(
                "--init {name} has chunks of {}, --horizon is {}",
                config.horizon,
                args.horizon
            );
        }
        if let Some(k) = args
            .cond_bottleneck
            .filter(|&k| k != config.dit.cond_bottleneck)
        {
            bail!(
                "--cond-bottleneck {k} differs from --init {name}'s {}: a bottleneck is a new model's choice",
                config.dit.cond_bottleneck
            );
        }
        if config.train_readout_weight > 0.0 && config.dit.readout_dim == 0 {
            bail!(
                "--readout-weight {} needs a condition readout, and --init {name} was made without one",
                config.train_readout_weight
            );
        }
        let u = &config.unit_features;
        kept(
            dir,
            "unit-state",
            args.unit_state,
            u.state,
            "the state input",
        )?;
        let whitened = !u.whiten.is_empty();
        kept(
            dir,
            "unit-whiten",
            args.unit_whiten,
            whitened,
            "whitened features",
        )?;
        let cross = !u.adaln_only;
        let what = "cross-attention to the features";
        kept(
            dir,
            "unit-cross-attention",
            args.unit_cross_attention,
            cross,
            what,
        )?;
        // The DiT's shape is a new model's choice, except its depth: a checkpoint given a
        // larger `--depth` is deepened after loading.
        for (flag, asked, has) in [
            ("hidden", args.hidden, config.dit.hidden),
            ("heads", args.heads, config.dit.heads),
            ("patch", args.patch, config.dit.patch),
        ] {
            if let Some(asked) = asked.filter(|&a| a != has) {
                bail!(
                    "--init {name} has {flag} {has}, --{flag} {asked} cannot change it (a new model's choice)"
                );
            }
        }
        // What the file holds; the parts added below are loaded as they were initialised.
        let mut source = config.dit.clone();
        let dit = &mut config.dit;
        let can_add = dit.frame_cond_dim > 0;
        let adds_position =
            adds(args.position_input, &mut dit.position_input, true).or_else(|_| {
                bail!("--init {name} has a position input, --position-input false cannot drop it")
            })?;
        let adds_cond_map = adds(args.cond_map, &mut dit.cond_map, can_add).or_else(|had| {
            bail!(
                "--init {name} has a condition map of {had} on a per-frame condition of {} values; --cond-map {} can only add one where there is none and a per-frame condition",
                dit.frame_cond_dim,
                args.cond_map.unwrap_or(0)
            )
        })?;
        // Sinusoidal condition features are added after any reshaping of the condition
        // ([`Dit::with_fourier`]).
        let adds_fourier = adds(args.frame_cond_fourier, &mut dit.frame_cond_fourier, can_add)
            .or_else(|had| {
                bail!(
                    "--init {name} reads its per-frame condition with {had} octaves of {} values; --frame-cond-fourier {} can only add octaves to one read without them",
                    dit.frame_cond_dim,
                    args.frame_cond_fourier.unwrap_or(0)
                )
            })?
            .then_some(dit.frame_cond_fourier);
        source.position_input = dit.position_input;
        source.cond_map = dit.cond_map;
        // A checkpoint on fewer latent channels than the autoencoder's (one widened by `train
        // autoencoder --latent-channels`) is widened to them; the reverse cannot be.
        if dit.latent_channels > ae_channels {
            bail!(
                "--init {name} reads latents of {} channels, --autoencoder {} makes {ae_channels}",
                dit.latent_channels,
                args.autoencoder.display()
            );
        }
        dit.latent_channels = ae_channels;
        if let Some(depth) = args.depth.filter(|&d| d != source.depth) {
            if depth < source.depth {
                bail!(
                    "--init {name} has {} blocks, --depth {depth} cannot drop any (more deepens it)",
                    source.depth
                );
            }
            dit.depth = depth;
        }
        // Shared UniT weights are split per frame after loading.
        let frames = args.horizon / g;
        let u = &mut config.unit_features;
        let splits_frame_embed = match args.unit_per_frame {
            Some(true) if !u.per_frame => {
                if u.state {
                    bail!("--unit-per-frame true cannot split a checkpoint with a state input");
                }
                u.per_frame = true;
                Some(frames)
            }
            Some(false) if u.per_frame => bail!(
                "--init {name} reads UniT features per frame, --unit-per-frame false cannot merge them"
            ),
            _ => None,
        };
        // A `raw` checkpoint made on an autoencoder of another temporal factor reads another
        // number of actions per latent frame: regrouped after loading
        // ([`Dit::regroup_frame_actions`]). The tokenizer modes' conditions cannot move.
        let source_factor = init_temporal_factor(dir)?;
        let regroups = (source_factor != g).then_some((source_factor, g));
        if regroups.is_some() && cond != CondMode::Raw {
            bail!(
                "--init {name} was trained on an autoencoder of temporal factor {source_factor}, --autoencoder {} has {g}; only a `raw` model moves to another factor",
                args.autoencoder.display()
            );
        }
        if source.frame_cond_fourier > 0 && (regroups.is_some() || splits_frame_embed.is_some()) {
            bail!(
                "--init {name} reads its condition with sinusoidal features: its condition cannot be regrouped or split per frame"
            );
        }
        let dit = &mut config.dit;
        if regroups.is_some() {
            dit.frame_cond_dim = (g + 1) * UNIFIED_DIM;
        }
        if let Some(frames) = splits_frame_embed {
            dit.frame_cond_dim *= frames;
        }
        Ok(InitPlan {
            dir: dir.to_path_buf(),
            source,
            adds_position,
            adds_cond_map,
            splits_frame_embed,
            regroups,
            adds_fourier,
        })
    }

    /// The checkpoint's directory.
    pub(super) fn dir(&self) -> &Path {
        &self.dir
    }

    /// Loads the checkpoint and reshapes it into `target` (the config [`InitPlan::new`] made).
    /// `fresh` is this run's seeded initialisation of `target`: the file is loaded into it
    /// where no reshape is needed, so the added parts start from its draws.
    pub(super) fn load(
        &self,
        target: &DitConfig,
        fresh: Dit,
        device: &Device,
    ) -> anyhow::Result<Dit> {
        let path = self.dir.join(wmunit_model::wm::pipeline::MODEL_FILE);
        let s = &self.source;
        let widens = s.latent_channels != target.latent_channels;
        let deepens = s.depth != target.depth;
        let reshapes = widens
            || deepens
            || self.splits_frame_embed.is_some()
            || self.regroups.is_some()
            || self.adds_fourier.is_some();
        let mut model = if reshapes { s.init(device) } else { fresh };
        // The added parts are the ones the file may lack.
        let loaded = model
            .load_from(
                &mut SafetensorsStore::from_file(&path)
                    .allow_partial(self.adds_position || self.adds_cond_map),
            )
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        if let Some((name, _)) = loaded.missing.iter().find(|(name, _)| {
            !(self.adds_position && name.starts_with("position_in")
                || self.adds_cond_map && name.starts_with("cond_map"))
        }) {
            bail!("{}: no tensor `{name}`", path.display());
        }
        if let Some(frames) = self.splits_frame_embed {
            model = model.split_frame_embed(frames);
            eprintln!("its UniT features split per frame, each a copy of the shared weights");
        }
        if let Some((from, g)) = self.regroups {
            model = model.regroup_frame_actions(from, g, UNIFIED_DIM)?;
            eprintln!(
                "its action condition regrouped from {from} to {g} frames per latent frame (each new slot reads the old slots it spans)"
            );
        }
        if widens {
            model = model.widen_latent(target.latent_channels)?;
            eprintln!(
                "its latent input widened from {} to {} channels (the new ones start unread)",
                s.latent_channels, target.latent_channels
            );
        }
        if deepens {
            model = model.deepen(target.depth)?;
            eprintln!(
                "deepened from {} to {} blocks (the new ones start as the identity)",
                s.depth, target.depth
            );
        }
        if let Some(k) = self.adds_fourier {
            model = model.with_fourier(k)?;
            eprintln!(
                "its per-frame condition read with {k} octaves of sinusoidal features (starting unread)"
            );
        }
        if self.adds_position {
            eprintln!("a position input added (starting at zero)");
        }
        if self.adds_cond_map {
            eprintln!(
                "a condition map of width {} added (its output starting at zero)",
                target.cond_map
            );
        }
        Ok(model)
    }
}
