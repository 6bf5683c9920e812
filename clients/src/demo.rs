//! `wmunit demo`: the shipped tabletop world model in-process, on held-out episodes made by the
//! benchmark's generator (no dataset needed). The default demo rolls the humanoid out from its
//! first frame with its own actions and, next to it, with the *human* performing the same motion
//! (conditioning through UniT); both are scored against the humanoid's ground-truth video, which is
//! the exact counterfactual of the human episode. A third rollout with an unrelated episode's
//! actions is the control (a model that ignores its actions scores the same with them).
//! `demo cross-embodiment` compares UniT with raw actions in both directions, in-process or
//! against running servers (`--server`, `--raw-server`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use burn::tensor::Device;
use clap::{Args, Subcommand};
use serde::Serialize;
use wmunit_data::tabletop::{Config, Kind, Split, generate};
use wmunit_metrics::epe::epe_video;
use wmunit_metrics::psnr::psnr_frame;
use wmunit_metrics::ssim::{SsimVariant, ssim_frame};
use wmunit_metrics::weights::shipped;
use wmunit_model::wm::{RolloutSpec, SceneState, WorldModel};
use wmunit_video::{Frame, Video, write_video};

use crate::connect::Connect;
use crate::generator::Generator;
use crate::object_position::{position_error, task_colour};

#[derive(Args)]
pub struct DemoArgs {
    #[command(subcommand)]
    command: Option<DemoCommand>,
    #[command(flatten)]
    common: Common,
}

#[derive(Subcommand)]
enum DemoCommand {
    /// Source-embodiment actions drive the target embodiment's video, through UniT and through raw
    /// actions, side by side with the ground-truth counterfactual.
    CrossEmbodiment(CrossArgs),
}

#[derive(Args, Clone)]
struct Common {
    /// World-model checkpoint (default: the shipped `weights/wm-unit-tabletop`).
    #[arg(long, global = true)]
    checkpoint: Option<PathBuf>,
    /// Where the videos and `metrics.json` go.
    #[arg(long, global = true, default_value = "demo_out")]
    out: PathBuf,
    /// Held-out (test split) episode of the benchmark generator.
    #[arg(long, global = true, default_value_t = 0)]
    episode: usize,
    #[arg(long, global = true, default_value_t = 10)]
    chunks: usize,
    /// Sampler steps (default: the checkpoint's).
    #[arg(long, global = true)]
    steps: Option<usize>,
    #[arg(long, global = true, default_value_t = 0)]
    seed: u64,
}

#[derive(Args, Clone)]
struct CrossArgs {
    /// Raw-action baseline checkpoint (default: the shipped `weights/wm-raw-tabletop`).
    #[arg(long)]
    raw_checkpoint: Option<PathBuf>,
    /// Source embodiment: `human` or `humanoid`; the target is the other one. Both directions
    /// run when omitted.
    #[arg(long)]
    from: Option<String>,
    /// Held-out episodes scored (from `--episode` on); the video shows the first.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Roll the UniT-conditioned model out on this server (`http://host:port`, as `wmunit
    /// serve` prints) instead of loading `--checkpoint`.
    #[arg(long, conflicts_with = "checkpoint")]
    server: Option<String>,
    /// Roll the raw-action model out on this server instead of loading `--raw-checkpoint`.
    #[arg(long, conflicts_with = "raw_checkpoint")]
    raw_server: Option<String>,
    /// TLS and token for secured servers (the same for both).
    #[command(flatten)]
    connect: crate::connect::ConnectArgs,
    /// Both models in-process (the default without `--server`/`--raw-server`).
    #[arg(long, conflicts_with_all = ["server", "raw_server"])]
    local: bool,
    /// The state the DiT reads in the rollouts driven by the source's actions (the source and
    /// control rows): `source`, the actions' own embodiment's, as a Rollout call sends it;
    /// `target`, the scene's body's recorded state at each chunk's start, the tokenizer still
    /// reading the source's (the features' own transfer, every row given the same poses).
    #[arg(long, value_enum, default_value_t = SceneStateArg::Source)]
    scene_state: SceneStateArg,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SceneStateArg {
    Source,
    Target,
}

#[derive(Debug, Serialize)]
struct Score {
    panel: String,
    psnr_db: f64,
    ssim: f64,
    flow_epe_px: f64,
    /// Task-object centroid distance to the ground truth's (px; `null` if never found).
    object_error_px: Option<f64>,
    /// Fraction of frames showing the object in the ground truth where it is found.
    object_found: f64,
}

fn load(dir: Option<&Path>, default: &str) -> anyhow::Result<WorldModel> {
    let dir = match dir {
        Some(d) => d.to_path_buf(),
        None => shipped(default).map_err(anyhow::Error::msg)?,
    };
    WorldModel::load(&dir, &Device::flex())
        .with_context(|| format!("cannot load the world model at {}", dir.display()))
}

/// Control episodes are taken this far past the scored ones, so they never overlap.
const CONTROL_OFFSET: usize = 100_000;

/// The pair of held-out episodes (same scene, same motion) for both embodiments.
fn episode_pair(index: usize, size: (usize, usize)) -> [wmunit_data::tabletop::Episode; 2] {
    let config = Config {
        height: size.0 as u32,
        width: size.1 as u32,
        ..Config::default()
    };
    [Kind::Human, Kind::Humanoid].map(|k| generate(0, Split::Test, index, k, &config))
}

/// A rollout with chunks of `hz` frames from `observation`, driven by `actor`'s states and
/// actions.
fn spec(
    hz: usize,
    observation: &Frame,
    actor: &wmunit_data::tabletop::Episode,
    chunks: usize,
    common: &Common,
) -> anyhow::Result<RolloutSpec> {
    let dim = actor.kind.dim();
    let frames = actor.states.len() / dim;
    let chunks = chunks.min((frames - 1) / hz);
    if chunks == 0 {
        bail!(
            "episode {} is too short for one chunk of {hz}",
            common.episode
        );
    }
    let state = chunk_states(actor, hz, chunks);
    Ok(RolloutSpec {
        observation: observation.clone(),
        embodiment: actor.kind.embodiment().into(),
        state,
        actions: actor.actions[..chunks * hz * dim].to_vec(),
        chunks,
        steps: common.steps,
        guidance: None,
        seed: common.seed,
        scene: None,
    })
}

/// `actor`'s recorded state at the start of each of `chunks` chunks of `hz`.
fn chunk_states(actor: &wmunit_data::tabletop::Episode, hz: usize, chunks: usize) -> Vec<f32> {
    let dim = actor.kind.dim();
    (0..chunks)
        .flat_map(|c| actor.states[c * hz * dim..(c * hz + 1) * dim].to_vec())
        .collect()
}

/// `spec` with the scene's body (`target`) given its own recorded states.
fn with_scene(
    mut spec: RolloutSpec,
    target: &wmunit_data::tabletop::Episode,
    hz: usize,
) -> RolloutSpec {
    spec.scene = Some(SceneState {
        embodiment: target.kind.embodiment().into(),
        state: chunk_states(target, hz, spec.chunks),
    });
    spec
}

fn score(
    panel: &str,
    frames: &[Frame],
    truth: &[Frame],
    colour: [f32; 3],
    fps: f64,
) -> anyhow::Result<Score> {
    let n = frames.len().min(truth.len());
    let (mut p, mut s) = (0.0, 0.0);
    for (a, b) in frames.iter().zip(truth).take(n) {
        p += psnr_frame(a, b).min(100.0);
        s += ssim_frame(a, b, SsimVariant::Gaussian)?;
    }
    let video = |f: &[Frame]| Video::new(f[..n].to_vec(), fps).map_err(anyhow::Error::msg);
    let object = position_error(&frames[..n], &truth[..n], colour);
    Ok(Score {
        panel: panel.into(),
        psnr_db: p / n as f64,
        ssim: s / n as f64,
        flow_epe_px: epe_video(&video(frames)?, &video(truth)?)?,
        object_error_px: object.map(|o| o.mean_px).filter(|e| e.is_finite()),
        object_found: object.map_or(0.0, |o| o.found),
    })
}

/// Panels side by side, one video.
fn side_by_side(panels: &[&[Frame]]) -> Vec<Frame> {
    let n = panels.iter().map(|p| p.len()).min().unwrap_or(0);
    let (w, h) = panels[0][0].dimensions();
    (0..n)
        .map(|i| {
            let mut f = Frame::new(w * panels.len() as u32 + 2 * (panels.len() as u32 - 1), h);
            for (k, p) in panels.iter().enumerate() {
                image::imageops::replace(&mut f, &p[i], i64::from(k as u32 * (w + 2)), 0);
            }
            f
        })
        .collect()
}

fn write(out: &Path, name: &str, frames: Vec<Frame>, fps: f64) -> anyhow::Result<()> {
    let video = Video::new(frames, fps).map_err(anyhow::Error::msg)?;
    for ext in ["mp4", "gif"] {
        let path = out.join(format!("{name}.{ext}"));
        write_video(&path, &video).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// The mean of per-episode scores; the object error over the episodes where it was found.
fn mean_score(panel: &str, per: &[Score]) -> Score {
    let mean = |f: &dyn Fn(&Score) -> f64| per.iter().map(f).sum::<f64>() / per.len() as f64;
    let errors: Vec<f64> = per.iter().filter_map(|s| s.object_error_px).collect();
    Score {
        panel: panel.into(),
        psnr_db: mean(&|s| s.psnr_db),
        ssim: mean(&|s| s.ssim),
        flow_epe_px: mean(&|s| s.flow_epe_px),
        object_error_px: (!errors.is_empty())
            .then(|| errors.iter().sum::<f64>() / errors.len() as f64),
        object_found: mean(&|s| s.object_found),
    }
}

fn print_table(title: &str, scores: &[Score]) {
    println!("{title}");
    println!(
        "  {:<38} {:>9} {:>7} {:>9} {:>10} {:>7}",
        "panel", "PSNR dB", "SSIM", "EPE px", "object px", "found"
    );
    for s in scores {
        let object = s.object_error_px.map_or("-".into(), |e| format!("{e:.2}"));
        println!(
            "  {:<38} {:>9.2} {:>7.4} {:>9.3} {:>10} {:>7.2}",
            s.panel, s.psnr_db, s.ssim, s.flow_epe_px, object, s.object_found
        );
    }
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.common.out)
        .with_context(|| format!("cannot create {}", args.common.out.display()))?;
    match &args.command {
        None => default_demo(&args.common),
        Some(DemoCommand::CrossEmbodiment(cross)) => cross_embodiment(&args.common, cross),
    }
}

fn default_demo(common: &Common) -> anyhow::Result<()> {
    let started = Instant::now();
    let wm = load(common.checkpoint.as_deref(), "wm-unit-tabletop")?;
    let info = wm.info().clone();
    let [human, humanoid] = episode_pair(common.episode, (info.height, info.width));
    let obs = &humanoid.frames[0];
    let own = spec(info.horizon, obs, &humanoid, common.chunks, common)?;
    let cross = spec(info.horizon, obs, &human, own.chunks, common)?;
    let chunks = own.chunks;
    println!(
        "WM-UniT ({} conditioning, {}x{}, {} chunks of {} frames, {} sampler steps): held-out episode {}",
        info.cond_mode,
        info.width,
        info.height,
        chunks,
        info.horizon,
        common.steps.unwrap_or(info.default_steps),
        common.episode
    );
    // The control: an unrelated held-out episode's humanoid actions from the same first frame.
    let [_, unrelated] = episode_pair(common.episode + CONTROL_OFFSET, (info.height, info.width));
    let control = spec(info.horizon, obs, &unrelated, chunks, common)?;
    let t0 = Instant::now();
    let videos = wm.rollout(vec![own, cross, control], |r, c, _| {
        if r == 0 {
            eprintln!(
                "  chunk {}/{chunks} at {:.1} s",
                c + 1,
                t0.elapsed().as_secs_f64()
            );
        }
    })?;
    let gen_seconds = t0.elapsed().as_secs_f64();
    let truth = &humanoid.frames[1..=chunks * info.horizon];
    let colour = task_colour(&humanoid.trajectory.scene);
    let panels = [
        "humanoid actions (own)",
        "human actions via UniT (cross)",
        "unrelated humanoid actions (control)",
    ];
    let scores = panels
        .iter()
        .zip(&videos)
        .map(|(panel, v)| score(panel, v, truth, colour, info.fps))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let frames: usize = videos.iter().map(Vec::len).sum();
    print_table("scores against the humanoid's ground-truth video:", &scores);
    write(
        &common.out,
        "demo",
        side_by_side(&[truth, &videos[0], &videos[1]]),
        info.fps,
    )?;
    std::fs::write(
        common.out.join("metrics.json"),
        serde_json::to_string_pretty(&scores)? + "\n",
    )?;
    println!(
        "wrote {}/demo.mp4 and demo.gif (ground truth | own actions | human actions), metrics.json; \
         {frames} frames generated in {gen_seconds:.1} s ({:.1} frames/s), {:.1} s in all",
        common.out.display(),
        frames as f64 / gen_seconds,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// A model given by URL (`server`) or checkpoint directory (default: the shipped `default`).
fn generator(
    server: Option<&str>,
    connect: &Connect,
    dir: Option<&Path>,
    default: &str,
) -> anyhow::Result<Generator> {
    match server {
        Some(url) => Generator::remote(url, connect),
        None => Ok(Generator::Local(Box::new(load(dir, default)?))),
    }
}

fn cross_embodiment(common: &Common, cross: &CrossArgs) -> anyhow::Result<()> {
    // `--local` only spells out the default; clap keeps it apart from the server flags.
    let (server, raw_server) = if cross.local {
        (None, None)
    } else {
        (cross.server.as_deref(), cross.raw_server.as_deref())
    };
    let connect = cross.connect.resolve()?;
    let mut unit = generator(
        server,
        &connect,
        common.checkpoint.as_deref(),
        "wm-unit-tabletop",
    )?;
    let mut raw = generator(
        raw_server,
        &connect,
        cross.raw_checkpoint.as_deref(),
        "wm-raw-tabletop",
    )?;
    let (info, raw_info) = (unit.info()?, raw.info()?);
    if info.cond_mode == "raw" || raw_info.cond_mode != "raw" {
        bail!(
            "the first model (--checkpoint/--server) must be UniT-conditioned and the second \
             (--raw-checkpoint/--raw-server) a raw-action one; got `{}` and `{}`",
            info.cond_mode,
            raw_info.cond_mode
        );
    }
    if (raw_info.height, raw_info.width, raw_info.horizon)
        != (info.height, info.width, info.horizon)
    {
        bail!("the UniT and raw models differ in frame size or chunk length");
    }
    let directions: Vec<(usize, usize)> = match cross.from.as_deref() {
        None => vec![(0, 1), (1, 0)],
        Some("human") => vec![(0, 1)],
        Some("humanoid") => vec![(1, 0)],
        Some(other) => bail!("--from: expected human or humanoid, got `{other}`"),
    };
    let pairs: Vec<_> = (common.episode..common.episode + cross.episodes.max(1))
        .map(|i| episode_pair(i, (info.height, info.width)))
        .filter(|p| p[0].frames.len() > info.horizon)
        .collect();
    if pairs.is_empty() {
        bail!("no episode is long enough for one chunk");
    }
    // The control: another held-out episode's source actions (a different scene and motion)
    // drive the same first frame. A model that ignores its actions scores the same with them.
    let controls: Vec<_> = (0..pairs.len())
        .map(|k| {
            episode_pair(
                common.episode + CONTROL_OFFSET + k,
                (info.height, info.width),
            )
        })
        .collect();
    // The tokenized model's name in the tables: UniT, or the action-only tokenizer baseline.
    let tokenized = match info.cond_mode.as_str() {
        "unit" => "UniT".to_string(),
        other => other.to_string(),
    };
    let mut all = Vec::new();
    for (src, dst) in directions {
        let mut cross_specs = Vec::new();
        let mut own_specs = Vec::new();
        let mut control_specs = Vec::new();
        for (pair, control) in pairs.iter().zip(&controls) {
            let (source, target) = (&pair[src], &pair[dst]);
            let s = spec(
                info.horizon,
                &target.frames[0],
                source,
                common.chunks,
                common,
            )?;
            own_specs.push(spec(
                info.horizon,
                &target.frames[0],
                target,
                s.chunks,
                common,
            )?);
            let c = spec(
                info.horizon,
                &target.frames[0],
                &control[src],
                s.chunks,
                common,
            )?;
            let scene = cross.scene_state == SceneStateArg::Target;
            control_specs.push(if scene {
                with_scene(c, target, info.horizon)
            } else {
                c
            });
            cross_specs.push(if scene {
                with_scene(s, target, info.horizon)
            } else {
                s
            });
        }
        let runs = [
            ("source actions", false, &cross_specs),
            ("source actions", true, &cross_specs),
            ("target's own actions", false, &own_specs),
            ("target's own actions", true, &own_specs),
            ("unrelated actions (control)", false, &control_specs),
            ("unrelated actions (control)", true, &control_specs),
        ];
        let mut videos = Vec::new();
        let mut scores = Vec::new();
        for (actions, is_raw, specs) in runs {
            let panel = &format!("{}, {actions}", if is_raw { "raw" } else { &tokenized });
            let model = if is_raw { &mut raw } else { &mut unit };
            let out = model.rollout(specs.to_vec())?;
            let mut per = Vec::new();
            for (v, pair) in out.iter().zip(&pairs) {
                let truth = &pair[dst];
                let colour = task_colour(&truth.trajectory.scene);
                per.push(score(
                    panel,
                    v,
                    &truth.frames[1..=v.len()],
                    colour,
                    info.fps,
                )?);
            }
            scores.push(mean_score(panel, &per));
            videos.push(out.into_iter().next().unwrap_or_default());
        }
        let (source, target) = (&pairs[0][src], &pairs[0][dst]);
        let n = videos[0].len();
        let name = format!("{}_to_{}", source.kind.name(), target.kind.name());
        print_table(
            &format!(
                "{} actions → {} video, {} held-out episodes, scored against the ground-truth counterfactual:",
                source.kind.name(),
                target.kind.name(),
                pairs.len()
            ),
            &scores,
        );
        write(
            &common.out,
            &name,
            side_by_side(&[
                &source.frames[1..=n],
                &videos[0],
                &videos[1],
                &target.frames[1..=n],
            ]),
            info.fps,
        )?;
        println!(
            "wrote {}/{name}.mp4 (source reference | {tokenized} | raw | ground-truth counterfactual)",
            common.out.display()
        );
        all.push(
            serde_json::json!({ "direction": name, "episodes": pairs.len(), "scores": scores }),
        );
    }
    std::fs::write(
        common.out.join("cross_embodiment.json"),
        serde_json::to_string_pretty(&all)? + "\n",
    )?;
    Ok(())
}
