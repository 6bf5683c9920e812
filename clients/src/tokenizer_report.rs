//! `wmunit tokenizer report`: what a trained tokenizer's action features carry, measured on
//! held-out paired episodes of two embodiments (the tabletop test splits, where episode i of each
//! embodiment is the same motion):
//! - action reconstruction MSE per embodiment (action-only route → codes → action decoder), in
//!   normalised units over the real (unpadded) action dimensions;
//! - noise robustness as the paper measures it: the same with Gaussian noise of σ × the global
//!   action std added to the input actions, scored against the clean actions (ratio noisy/clean),
//!   and the relative drift of `before_quant`;
//! - cross-reconstruction from the action-only tokens: how well they predict the goal frame's
//!   visual features (1 − cos), the visual anchoring an action-only tokenizer lacks;
//! - cross-embodiment alignment of paired windows, for raw actions and for each tokenizer's
//!   `before_quant`: k-NN mixing and paired retrieval, with a PCA scatter (`alignment_pca.png`).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use burn::tensor::{Device, Int, Tensor, TensorData};
use clap::Args;
use serde::Serialize;
use wmunit_data::rng::Rng;
use wmunit_data::{LeRobotDataset, LoadedEpisode, Normalizer, Registry, Window, WindowConfig};
use wmunit_model::unit::alexnet::AlexNet;
use wmunit_model::unit::backbone::VisualBackbone;
use wmunit_model::unit::vision_decoder::cosine_loss;
use wmunit_model::unit::{Presence, TokenizerInput, UnitTokenizer};
use wmunit_video::Frame;

use crate::train::images_to_tensor;

use crate::alignment::{Alignment, alignment, pca2, standardise_each};
use crate::linear_probe::held_out_r2;

#[derive(Args)]
pub struct ReportArgs {
    /// Tokenizer checkpoint (with the `normalizers.json` its training wrote).
    #[arg(long)]
    checkpoint: PathBuf,
    /// A second tokenizer reported alongside (e.g. the action-only WM-Action tokenizer).
    #[arg(long)]
    baseline: Option<PathBuf>,
    /// The two LeRobot datasets of paired episodes (same episode index = same motion), e.g. the
    /// human and humanoid test splits.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Where `report.json` and `alignment_pca.png` go.
    #[arg(long, default_value = "tokenizer_report")]
    out: PathBuf,
    /// Episodes per dataset (the first N; default all).
    #[arg(long)]
    episodes: Option<usize>,
    /// Frames between window starts.
    #[arg(long, default_value_t = 8)]
    stride: usize,
    /// Noise level: Gaussian noise of σ × the embodiment's global action std is added.
    #[arg(long, default_value_t = 0.2)]
    noise: f64,
    /// Neighbours of the k-NN mixing score.
    #[arg(long, default_value_t = 10)]
    knn: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// One tokenizer's numbers on one embodiment.
#[derive(Debug, Serialize)]
struct Reconstruction {
    embodiment: String,
    windows: usize,
    /// Global std of the normalised action values; the noise is σ times this.
    action_std: f64,
    action_mse: f64,
    noisy_action_mse: f64,
    /// `noisy_action_mse / action_mse`: 1 = the noise is absorbed entirely.
    noise_ratio: f64,
    /// Mean ‖bq(noisy) − bq(clean)‖ / ‖bq(clean)‖.
    feature_drift: f64,
    /// Cross-reconstruction from the action-only tokens: 1 − cos between the vision decoder's
    /// prediction of the goal frame's features and the real ones (0 = exact, 1 = unrelated).
    /// Only for tokenizers over the shipped AlexNet trunk.
    vision_loss: Option<f64>,
    /// Held-out R² of a linear probe from `before_quant` to the window's state (the absolute
    /// pose at its start), to its last action (the absolute pose at its end) and to their
    /// difference (the motion): which of them a world model conditioned on the features alone
    /// can read ([`crate::linear_probe`]).
    probe_r2: Probe,
}

#[derive(Debug, Serialize)]
struct Probe {
    state: Option<f64>,
    last_action: Option<f64>,
    motion: Option<f64>,
    /// Every action of the window from the features and the state together: what a world
    /// model given both (`--unit-state true`) can read linearly, frame by frame.
    actions_given_state: Option<f64>,
    /// The same actions from the state alone: what the features add is the difference.
    actions_from_state: Option<f64>,
    /// Per real dimension (in the embodiment's order), the window's motion `a_t − s` at every
    /// step from the features and the state: a pooled R² can hide a dimension that moves the
    /// pixels (a wrist's position) behind ones that barely do (fingers).
    motion_by_dimension: Vec<Option<f64>>,
}

impl Probe {
    /// The three probes of `features` on `windows` (the real dimensions only).
    fn of(features: &[Vec<f32>], windows: &[&Window]) -> Probe {
        let a = wmunit_data::UNIFIED_DIM;
        let (mut state, mut last, mut motion) = (Vec::new(), Vec::new(), Vec::new());
        let (mut actions, mut with_state) = (Vec::new(), Vec::new());
        let mut by_dimension: Vec<Vec<Vec<f32>>> = Vec::new();
        for (w, f) in windows.iter().zip(features) {
            let h = w.actions.len() / a;
            let real: Vec<usize> = (0..a).filter(|&i| w.action_mask[i]).collect();
            let end = &w.actions[(h - 1) * a..h * a];
            let s: Vec<f32> = real.iter().map(|&i| w.state[i]).collect();
            with_state.push(f.iter().chain(&s).copied().collect::<Vec<f32>>());
            actions.push(
                (0..h)
                    .flat_map(|t| real.iter().map(move |&i| w.actions[t * a + i]))
                    .collect::<Vec<f32>>(),
            );
            by_dimension.resize(by_dimension.len().max(real.len()), Vec::new());
            for (k, &i) in real.iter().enumerate() {
                by_dimension[k].push((0..h).map(|t| w.actions[t * a + i] - w.state[i]).collect());
            }
            state.push(s);
            last.push(real.iter().map(|&i| end[i]).collect::<Vec<f32>>());
            motion.push(
                real.iter()
                    .map(|&i| end[i] - w.state[i])
                    .collect::<Vec<f32>>(),
            );
        }
        // Fitted on the even episodes, scored on the odd ones.
        let episodes: Vec<usize> = windows.iter().map(|w| w.episode).collect();
        Probe {
            state: held_out_r2(features, &state, &episodes),
            last_action: held_out_r2(features, &last, &episodes),
            motion: held_out_r2(features, &motion, &episodes),
            actions_given_state: held_out_r2(&with_state, &actions, &episodes),
            actions_from_state: held_out_r2(&state, &actions, &episodes),
            motion_by_dimension: by_dimension
                .iter()
                .map(|targets| held_out_r2(&with_state, targets, &episodes))
                .collect(),
        }
    }
}

#[derive(Debug, Serialize)]
struct TokenizerReport {
    checkpoint: String,
    reconstruction: Vec<Reconstruction>,
    alignment: Alignment,
    /// The same with each embodiment's features z-scored on its own statistics.
    alignment_standardised: Alignment,
}

#[derive(Debug, Serialize)]
struct Report {
    noise_sigma: f64,
    knn: usize,
    paired_windows: usize,
    raw_actions: Alignment,
    tokenizers: Vec<TokenizerReport>,
}

/// A dataset's episodes and its embodiment's name.
struct Source {
    embodiment: String,
    episodes: Vec<LoadedEpisode>,
}

fn load_source(path: &Path, registry: &Registry, limit: Option<usize>) -> anyhow::Result<Source> {
    let ds = LeRobotDataset::open(path)?;
    let robot = ds.info.robot_type.clone().unwrap_or_default();
    let e = registry
        .resolve(&robot)
        .with_context(|| format!("{}: robot_type `{robot}`", path.display()))?;
    let mut episodes = LoadedEpisode::load_all(&ds)?;
    episodes.truncate(limit.unwrap_or(usize::MAX));
    if episodes.is_empty() {
        bail!("{}: no episodes", path.display());
    }
    Ok(Source {
        embodiment: e.name.clone(),
        episodes,
    })
}

/// The windows of every episode (every `stride` frames), keyed by (episode index, start).
fn windows(
    source: &Source,
    norm: &Normalizer,
    config: WindowConfig,
) -> anyhow::Result<Vec<((usize, usize), Window)>> {
    let mut out = Vec::new();
    for ep in &source.episodes {
        for t in (0..ep.len()).step_by(config.stride.max(1)) {
            let w = ep.window(norm, t, config)?;
            out.push(((w.episode, t), w));
        }
    }
    Ok(out)
}

/// The windows of `keys`, in that order.
fn pick<'a>(keys: &[(usize, usize)], windows: &'a [((usize, usize), Window)]) -> Vec<&'a Window> {
    keys.iter()
        .filter_map(|k| windows.iter().find(|(k2, _)| k2 == k).map(|(_, w)| w))
        .collect()
}

/// What one tokenizer makes of a set of windows.
struct Encoded {
    /// `before_quant` of each window, flattened `[Q·D]`.
    features: Vec<Vec<f32>>,
    reconstruction: Reconstruction,
}

fn tensor3(values: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn encode(
    model: &UnitTokenizer,
    backbone: Option<&AlexNet>,
    embodiment: &str,
    windows: &[&Window],
    noise: f64,
    rng: &mut Rng,
) -> anyhow::Result<Encoded> {
    let device = Device::flex();
    let a = wmunit_data::UNIFIED_DIM;
    let t = model.config.action_horizon;
    // The paper's noise: σ × the global standard deviation of the (normalised) action values.
    let values: Vec<f64> = windows
        .iter()
        .flat_map(|w| w.actions.iter().zip(&w.action_mask))
        .filter(|(_, m)| **m)
        .map(|(x, _)| f64::from(*x))
        .collect();
    let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
    let action_std = (values.iter().map(|x| (x - mean).powi(2)).sum::<f64>()
        / values.len().max(1) as f64)
        .sqrt();
    let noise = noise * action_std;
    let mut features = Vec::with_capacity(windows.len());
    let (mut se, mut se_noisy, mut n, mut drift) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut vision = 0.0f64;
    let image_size = model.config.backbone_cfg.image_size.unwrap_or(128) as u32;
    for batch in windows.chunks(64) {
        let b = batch.len();
        let clean: Vec<f32> = batch.iter().flat_map(|w| w.actions.clone()).collect();
        let mask: Vec<bool> = batch.iter().flat_map(|w| w.action_mask.clone()).collect();
        // Noise on the real dimensions only: padded ones stay zero, as the data has them.
        let noisy: Vec<f32> = clean
            .iter()
            .zip(&mask)
            .map(|(&x, &m)| {
                if m {
                    x + (noise * rng.normal()) as f32
                } else {
                    x
                }
            })
            .collect();
        let state = tensor3(
            batch.iter().flat_map(|w| w.state.clone()).collect(),
            [b, 1, a],
            &device,
        );
        let ids = Tensor::<1, Int>::from_ints(
            batch
                .iter()
                .map(|w| i64::from(w.embodiment_id))
                .collect::<Vec<_>>()
                .as_slice(),
            &device,
        );
        let run = |actions: &[f32],
                   with_vision: bool|
         -> anyhow::Result<(Vec<f32>, Vec<f32>, f64)> {
            let input = TokenizerInput {
                actions: tensor3(actions.to_vec(), [b, t, a], &device),
                state: state.clone(),
                embodiment_id: ids.clone(),
                presence: Presence::action_only(b),
                obs_features: None,
                goal_features: None,
            };
            let out = model.tokenize(&input)?;
            let vision_rows = match backbone {
                Some(net) if with_vision => {
                    let feats = |pick: &dyn Fn(&Window) -> &Frame| {
                        let frames: Vec<&Frame> = batch.iter().map(|w| pick(w)).collect();
                        net.features(images_to_tensor(&frames, image_size, &device))
                    };
                    let up = model.project(out.quantized.quantized.clone());
                    let pred = model.vision_decoder.forward(feats(&|w| &w.obs), up);
                    let loss = cosine_loss(pred, feats(&|w| &w.goal));
                    f64::from(loss.sum().into_scalar::<f32>())
                }
                _ => 0.0,
            };
            let recon = model.decode_actions(out.quantized.indices, state.clone(), ids.clone())?;
            let v = |x: Tensor<3>| {
                x.into_data()
                    .try_into_vec_as::<f32>()
                    .map_err(|e| anyhow::anyhow!("{e:?}"))
            };
            Ok((v(out.before_quant)?, v(recon)?, vision_rows))
        };
        let (bq, recon, v) = run(&clean, true)?;
        let (bq_noisy, recon_noisy, _) = run(&noisy, false)?;
        vision += v;
        for i in 0..clean.len() {
            if mask[i] {
                se += f64::from(recon[i] - clean[i]).powi(2);
                se_noisy += f64::from(recon_noisy[i] - clean[i]).powi(2);
                n += 1.0;
            }
        }
        let d = bq.len() / b;
        for (f, g) in bq.chunks_exact(d).zip(bq_noisy.chunks_exact(d)) {
            let norm = f.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
            let diff = f
                .iter()
                .zip(g)
                .map(|(x, y)| f64::from(x - y).powi(2))
                .sum::<f64>()
                .sqrt();
            drift += diff / norm.max(1e-12);
            features.push(f.to_vec());
        }
    }
    let (mse, noisy_mse) = (se / n.max(1.0), se_noisy / n.max(1.0));
    Ok(Encoded {
        reconstruction: Reconstruction {
            embodiment: embodiment.into(),
            windows: windows.len(),
            action_std,
            action_mse: mse,
            noisy_action_mse: noisy_mse,
            noise_ratio: noisy_mse / mse.max(1e-12),
            feature_drift: drift / windows.len().max(1) as f64,
            vision_loss: backbone.map(|_| vision / windows.len().max(1) as f64),
            probe_r2: Probe::of(&features, windows),
        },
        features,
    })
}

/// The shipped AlexNet trunk, when the tokenizer's config names it as its visual backbone.
fn backbone_of(model: &UnitTokenizer) -> anyhow::Result<Option<AlexNet>> {
    let kind = model.config.backbone_cfg.vision_model_type.as_deref();
    Ok(match kind {
        Some("alexnet_lpips") => Some(AlexNet::shipped(&Device::flex())?),
        _ => None,
    })
}

fn load_tokenizer(dir: &Path) -> anyhow::Result<(UnitTokenizer, Vec<Normalizer>)> {
    let (model, _) = UnitTokenizer::load(dir, &Device::flex())
        .with_context(|| format!("cannot load the tokenizer at {}", dir.display()))?;
    let path = dir.join(crate::train::NORMALIZERS_FILE);
    let norms: Vec<Normalizer> = serde_json::from_str(
        &std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {} (written by training)", path.display()))?,
    )
    .with_context(|| format!("{}: not a list of normalizers", path.display()))?;
    Ok((model, norms))
}

pub fn run(args: &ReportArgs) -> anyhow::Result<()> {
    let [first, second] = args.data.as_slice() else {
        bail!(
            "--data: expected two datasets of paired episodes, got {}",
            args.data.len()
        );
    };
    if !(args.noise.is_finite() && args.noise >= 0.0) {
        bail!("--noise: expected σ ≥ 0, got {}", args.noise);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let registry = Registry::builtin();
    let sources = [first, second].map(|p| load_source(p, &registry, args.episodes));
    let [a, b] = sources;
    let sources = [a?, b?];
    let mut dirs = vec![args.checkpoint.clone()];
    dirs.extend(args.baseline.clone());
    let mut tokenizers = Vec::new();
    let mut raw: Option<[Vec<Vec<f32>>; 2]> = None;
    let mut pca_sets = Vec::new();
    let mut paired = 0;
    for dir in &dirs {
        let (model, norms) = load_tokenizer(dir)?;
        let config = WindowConfig {
            horizon: model.config.action_horizon,
            goal_offset: model.config.action_horizon,
            stride: args.stride,
        };
        let mut per = Vec::new();
        for s in &sources {
            let norm = norms
                .iter()
                .find(|n| n.embodiment == s.embodiment)
                .with_context(|| {
                    format!(
                        "{}: the tokenizer was not trained on `{}`",
                        dir.display(),
                        s.embodiment
                    )
                })?;
            per.push(windows(s, norm, config)?);
        }
        // Keep the windows both embodiments have, in the same order.
        let keys: Vec<(usize, usize)> = per[0]
            .iter()
            .map(|(k, _)| *k)
            .filter(|k| per[1].iter().any(|(k2, _)| k2 == k))
            .collect();
        if keys.len() < 2 {
            bail!("the datasets share fewer than two (episode, frame) windows: are they paired?");
        }
        paired = keys.len();
        let chosen = [pick(&keys, &per[0]), pick(&keys, &per[1])];
        if raw.is_none() {
            let flat = |ws: &[&Window]| ws.iter().map(|w| w.actions.clone()).collect();
            raw = Some([flat(&chosen[0]), flat(&chosen[1])]);
        }
        let mut rng = Rng::derive(args.seed, "tokenizer-report-noise", 0);
        let backbone = backbone_of(&model)?;
        let mut encoded = Vec::new();
        for (s, ws) in sources.iter().zip(&chosen) {
            encoded.push(encode(
                &model,
                backbone.as_ref(),
                &s.embodiment,
                ws,
                args.noise,
                &mut rng,
            )?);
        }
        let al = alignment(&encoded[0].features, &encoded[1].features, args.knn);
        let al_std = alignment(
            &standardise_each(&encoded[0].features),
            &standardise_each(&encoded[1].features),
            args.knn,
        );
        pca_sets.push([encoded[0].features.clone(), encoded[1].features.clone()]);
        tokenizers.push(TokenizerReport {
            checkpoint: dir.display().to_string(),
            reconstruction: encoded.into_iter().map(|e| e.reconstruction).collect(),
            alignment: al,
            alignment_standardised: al_std,
        });
    }
    let raw = raw.context("no tokenizer")?;
    let report = Report {
        noise_sigma: args.noise,
        knn: args.knn,
        paired_windows: paired,
        raw_actions: alignment(&raw[0], &raw[1], args.knn),
        tokenizers,
    };
    print(&report, &sources);
    let mut panels = vec![raw];
    panels.extend(pca_sets);
    let png = args.out.join("alignment_pca.png");
    scatter(&panels)
        .save(&png)
        .with_context(|| format!("cannot write {}", png.display()))?;
    crate::write_atomic(
        &args.out.join("report.json"),
        (serde_json::to_string_pretty(&report)? + "\n").as_bytes(),
    )?;
    println!(
        "wrote {}/report.json and alignment_pca.png (panels: raw actions, then each tokenizer's \
         before_quant; {} orange, {} blue)",
        args.out.display(),
        sources[0].embodiment,
        sources[1].embodiment
    );
    Ok(())
}

fn print(report: &Report, sources: &[Source; 2]) {
    println!(
        "{} paired windows ({} | {}), noise σ = {}, k = {}",
        report.paired_windows,
        sources[0].embodiment,
        sources[1].embodiment,
        report.noise_sigma,
        report.knn
    );
    println!(
        "  {:<40} {:>8} {:>8} {:>8} {:>8}",
        "alignment", "k-NN mix", "top-1", "top-5", "chance"
    );
    let row = |name: &str, a: &Alignment| {
        println!(
            "  {:<40} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
            name, a.knn_mixing, a.top1, a.top5, a.chance_top1
        );
    };
    row("raw actions", &report.raw_actions);
    for t in &report.tokenizers {
        row(&t.checkpoint, &t.alignment);
        row(
            &format!("{}, each standardised", t.checkpoint),
            &t.alignment_standardised,
        );
    }
    println!(
        "  {:<40} {:>10} {:>10} {:>8} {:>8} {:>8}",
        "reconstruction", "MSE", "noisy MSE", "ratio", "drift", "vision"
    );
    for t in &report.tokenizers {
        for r in &t.reconstruction {
            println!(
                "  {:<40} {:>10.5} {:>10.5} {:>8.3} {:>8.3} {:>8}",
                format!("{} on {}", t.checkpoint, r.embodiment),
                r.action_mse,
                r.noisy_action_mse,
                r.noise_ratio,
                r.feature_drift,
                r.vision_loss.map_or("-".into(), |v| format!("{v:.4}"))
            );
        }
    }
    println!(
        "  {:<40} {:>10} {:>12} {:>10} {:>22} {:>20}",
        "linear probe, held-out R²",
        "state",
        "last action",
        "motion",
        "actions, with state",
        "actions, state only"
    );
    let r2 = |v: Option<f64>| v.map_or("-".into(), |x| format!("{x:.3}"));
    for t in &report.tokenizers {
        for r in &t.reconstruction {
            println!(
                "  {:<40} {:>10} {:>12} {:>10} {:>22} {:>20}",
                format!("{} on {}", t.checkpoint, r.embodiment),
                r2(r.probe_r2.state),
                r2(r.probe_r2.last_action),
                r2(r.probe_r2.motion),
                r2(r.probe_r2.actions_given_state),
                r2(r.probe_r2.actions_from_state)
            );
        }
    }
    println!("  motion a_t − s per dimension (features and state), held-out R²");
    for t in &report.tokenizers {
        for r in &t.reconstruction {
            let dims: Vec<String> = r
                .probe_r2
                .motion_by_dimension
                .iter()
                .map(|v| r2(*v))
                .collect();
            println!(
                "  {:<40} {}",
                format!("{} on {}", t.checkpoint, r.embodiment),
                dims.join(" ")
            );
        }
    }
}

/// One 240×240 PCA panel per feature set, side by side: first set orange, second blue.
fn scatter(panels: &[[Vec<Vec<f32>>; 2]]) -> image::RgbImage {
    const S: u32 = 240;
    let colours = [image::Rgb([230u8, 120, 20]), image::Rgb([30u8, 90, 200])];
    let mut img = image::RgbImage::from_pixel(
        S * panels.len() as u32 + 4 * (panels.len() as u32 - 1),
        S,
        image::Rgb([255, 255, 255]),
    );
    for (p, sets) in panels.iter().enumerate() {
        let all: Vec<Vec<f32>> = sets.iter().flatten().cloned().collect();
        let xy = pca2(&all);
        let (lo, hi) = xy
            .iter()
            .fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), q| {
                (
                    [lo[0].min(q[0]), lo[1].min(q[1])],
                    [hi[0].max(q[0]), hi[1].max(q[1])],
                )
            });
        let x0 = p as u32 * (S + 4);
        for (i, q) in xy.iter().enumerate() {
            let colour = colours[usize::from(i >= sets[0].len())];
            let at = |k: usize| {
                let span = (hi[k] - lo[k]).max(1e-12);
                (10.0 + (q[k] - lo[k]) / span * f64::from(S - 20)) as u32
            };
            let (cx, cy) = (x0 + at(0), S - 1 - at(1));
            for dy in 0..3 {
                for dx in 0..3 {
                    let (x, y) = (cx + dx - 1, cy + dy - 1);
                    if x < img.width() && y < S {
                        img.put_pixel(x, y, colour);
                    }
                }
            }
        }
        if p + 1 < panels.len() {
            for y in 0..S {
                for x in 0..4 {
                    img.put_pixel(x0 + S + x, y, image::Rgb([200, 200, 200]));
                }
            }
        }
    }
    img
}
