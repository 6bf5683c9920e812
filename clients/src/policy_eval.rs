//! `wmunit eval policy`: how good is a policy, judged inside the world model, and does the world
//! model rank policies as the simulator does? Each policy runs closed-loop from the first frames
//! of held-out tabletop episodes twice: in the world model (an Interact session per episode: the
//! policy sees a generated frame, picks its next chunk, the model answers) and in the
//! benchmark's simulator (its physics and renderer), with the same seeds. Success is judged the
//! same way in both, from pixels: the task's rule applied to where the object detector finds the
//! task object in the last frame (and, in the simulator, also to the object's true position,
//! which validates the detector). The report gives each policy's success rates with Wilson 95%
//! intervals, and across policies Spearman's ρ and the mean absolute difference between the
//! world model's and the simulator's rates.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use serde::{Deserialize, Serialize};
use wmunit_data::tabletop::{
    self, Agent, Config, Kind, Scene, Sim, Task, agent_for, read_records, simulate,
};
use wmunit_metrics::agreement::{spearman, wilson};
use wmunit_model::wm::{SessionSpec, WorldModel};
use wmunit_video::Frame;

use crate::generator::Generator;
use crate::object_position::{centroid, task_colour};
use crate::policy::{Policy, TabletopPolicy};

#[derive(Args)]
pub struct PolicyEvalArgs {
    /// World-model checkpoint, run in-process.
    #[arg(long, conflicts_with = "server")]
    checkpoint: Option<PathBuf>,
    /// A running `wmunit serve` (e.g. http://127.0.0.1:50051).
    #[arg(long)]
    server: Option<String>,
    /// TLS and token for secured servers.
    #[command(flatten)]
    pub connect: crate::connect::ConnectArgs,
    /// A tabletop benchmark dataset of held-out episodes (`wmunit data gen --split test`): the
    /// first frames, states and scenes come from its scene records.
    #[arg(long)]
    data: PathBuf,
    /// Policies, comma-separated (scripted, noisy, biased, lazy).
    #[arg(long, default_value = "scripted,noisy,biased,lazy")]
    policy: String,
    /// Episodes per policy (the dataset's first N).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Chunks per episode (each the model's horizon of frames).
    #[arg(long, default_value_t = 4)]
    chunks: usize,
    /// Actions per chunk with --sim-only (otherwise the model's horizon).
    #[arg(long, default_value_t = 16)]
    horizon: usize,
    /// Sampler steps (default: the checkpoint's).
    #[arg(long)]
    steps: Option<usize>,
    /// Guidance weight (default: the checkpoint's).
    #[arg(long)]
    guidance: Option<f32>,
    /// Seed of the policies' randomness and the rollouts' noise (episode i uses seed + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Only the simulator: the policies' true success rates (no world model).
    #[arg(long)]
    sim_only: bool,
    /// Report file (JSON); printed to stdout when absent.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write one PNG per policy here: for each of the first --strip-episodes episodes, the
    /// simulator's frame at the start and at the end of every chunk above the world model's.
    #[arg(long)]
    strips: Option<PathBuf>,
    #[arg(long, default_value_t = 4)]
    strip_episodes: usize,
    /// Compute device for `--checkpoint`.
    #[arg(long, default_value = "cpu")]
    device: String,
}

/// A success rate and its Wilson 95% interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub successes: usize,
    pub episodes: usize,
    pub rate: f64,
    pub ci95: [f64; 2],
}

impl Rate {
    fn of(outcomes: impl Iterator<Item = bool>) -> Rate {
        let (mut k, mut n) = (0, 0);
        for s in outcomes {
            k += usize::from(s);
            n += 1;
        }
        let (lo, hi) = wilson(k, n);
        Rate {
            successes: k,
            episodes: n,
            rate: if n == 0 { 0.0 } else { k as f64 / n as f64 },
            ci95: [lo, hi],
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyRow {
    pub policy: String,
    /// In the simulator, by the object's true final position (the policy's true success rate).
    pub simulator: Rate,
    /// In the simulator, judged from its last frame by the detector.
    pub simulator_detected: Rate,
    /// Episodes where the detector's verdict on the simulator's frame equals the true one.
    pub detector_agreement: f64,
    /// In the world model, judged from its last generated frame by the detector.
    pub world_model: Option<Rate>,
    /// Episodes whose last generated frame shows the task object at all.
    pub world_model_object_found: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyReport {
    /// The checkpoint or server; none with --sim-only.
    pub model: Option<String>,
    pub dataset: String,
    pub embodiment: String,
    pub episodes: usize,
    pub chunks: usize,
    pub frames_per_chunk: usize,
    pub seed: u64,
    pub steps: Option<usize>,
    pub guidance: Option<f32>,
    pub policies: Vec<PolicyRow>,
    /// Spearman's ρ between the world model's and the simulator's success rates across
    /// policies, both judged from pixels the same way (none when either is constant, or with
    /// --sim-only).
    pub spearman: Option<f64>,
    /// Mean over policies of |world-model rate − simulator rate|, both judged the same way.
    pub mean_abs_difference: Option<f64>,
    /// The same against the simulator's true outcomes (the detector's own errors included).
    pub spearman_vs_true: Option<f64>,
    pub mean_abs_difference_vs_true: Option<f64>,
    pub seconds: f64,
}

/// One held-out episode's start: its scene, body and first frame.
pub struct Start {
    pub index: usize,
    pub scene: Scene,
    pub agent: Agent,
    pub config: Config,
    pub kind: Kind,
    pub state: Vec<f32>,
    pub frame: Frame,
}

impl Start {
    /// The simulator at this start.
    pub fn sim(&self) -> Sim {
        Sim::new(
            self.scene.clone(),
            self.agent.clone(),
            self.config,
            &self.state,
        )
    }

    /// The policy `name` for this episode, seeded by `seed` and the episode.
    pub fn policy(&self, name: &str, seed: u64) -> anyhow::Result<TabletopPolicy> {
        TabletopPolicy::new(
            name,
            &self.scene,
            self.agent.clone(),
            self.config.height,
            seed.wrapping_add(self.index as u64),
        )
    }
}

/// The first `n` episodes of a benchmark dataset, rebuilt from its scene records.
pub fn load_starts(data: &Path, n: usize) -> anyhow::Result<Vec<Start>> {
    let mut records = read_records(data).with_context(|| {
        format!(
            "{}: not a tabletop benchmark dataset (no readable meta/{})",
            data.display(),
            tabletop::SCENES_FILE
        )
    })?;
    records.sort_by_key(|r| r.episode_index);
    if records.len() < n {
        bail!(
            "{}: {} episodes, {n} asked for",
            data.display(),
            records.len()
        );
    }
    let kind = records[0].embodiment;
    records
        .into_iter()
        .take(n)
        .map(|r| {
            if r.embodiment != kind {
                bail!(
                    "{}: episode {} is `{}`, episode 0 `{}`: one embodiment per dataset",
                    data.display(),
                    r.episode_index,
                    r.embodiment.name(),
                    kind.name()
                );
            }
            let trajectory = simulate(r.seed, r.split, r.episode_index, &r.config);
            let agent = agent_for(r.embodiment, r.seed, r.split, r.episode_index, &r.config);
            let state = agent.vector(&trajectory.effectors[0]);
            let mut start = Start {
                index: r.episode_index,
                scene: trajectory.scene,
                agent,
                config: r.config,
                kind,
                state,
                frame: Frame::default(),
            };
            start.frame = start.sim().frame().clone();
            Ok(start)
        })
        .collect()
}

/// The task's rule applied to the detected object: `(found in the last frame, success)`.
/// Pick-and-place: the object inside its container and the gripper open. Push: moved at least
/// 0.6 of the distance along the direction from where it was in the first frame.
pub fn judge(start: &Start, first: &Frame, last: &Frame, last_state: &[f32]) -> (bool, bool) {
    let colour = task_colour(&start.scene);
    let px = f64::from(tabletop::scale(start.config.height));
    let to_world = |(x, y): (f64, f64)| ((x + 0.5) / px, (y + 0.5) / px);
    let Some((x, y)) = centroid(last, colour).map(to_world) else {
        return (false, false);
    };
    let success = match start.scene.task {
        Task::PickPlace { container, .. } => {
            start.scene.containers[container].contains(x, y)
                && !start.agent.effector(last_state).closed()
        }
        Task::Push {
            object,
            direction,
            distance,
        } => {
            let o = &start.scene.objects[object];
            let (x0, y0) = centroid(first, colour).map_or((o.x, o.y), to_world);
            let (dx, dy) = direction.vector();
            (x - x0) * dx + (y - y0) * dy >= 0.6 * distance
        }
    };
    (true, success)
}

/// One episode's outcome.
#[derive(Debug, Clone)]
struct Outcome {
    found: bool,
    detected: bool,
    /// The true outcome (simulator only).
    truth: Option<bool>,
    /// The first frame and the last frame of every chunk.
    frames: Vec<Frame>,
}

/// Runs policy `name` in the simulator from every start.
fn in_simulator(
    starts: &[Start],
    name: &str,
    seed: u64,
    chunks: usize,
    horizon: usize,
) -> anyhow::Result<Vec<Outcome>> {
    starts
        .iter()
        .map(|s| {
            let mut policy = s.policy(name, seed)?;
            let mut sim = s.sim();
            let mut frames = vec![s.frame.clone()];
            for _ in 0..chunks {
                let actions = policy.act(sim.frame(), sim.state(), horizon);
                sim.step(&actions);
                frames.push(sim.frame().clone());
            }
            let (found, detected) = judge(s, &s.frame, sim.frame(), sim.state());
            Ok(Outcome {
                found,
                detected,
                truth: Some(sim.success()),
                frames,
            })
        })
        .collect()
}

/// Runs policy `name` in the world model from every start, a group of sessions at a time.
fn in_world_model(
    generator: &mut Generator,
    starts: &[Start],
    name: &str,
    args: &PolicyEvalArgs,
    horizon: usize,
) -> anyhow::Result<Vec<Outcome>> {
    let group = generator.max_sessions().clamp(1, 8);
    let mut out = Vec::with_capacity(starts.len());
    let t = std::time::Instant::now();
    for batch in starts.chunks(group) {
        let mut policies = batch
            .iter()
            .map(|s| s.policy(name, args.seed))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let specs = batch
            .iter()
            .map(|s| SessionSpec {
                observation: s.frame.clone(),
                embodiment: s.kind.embodiment().into(),
                state: s.state.clone(),
                steps: args.steps,
                guidance: args.guidance,
                seed: args.seed.wrapping_add(s.index as u64),
            })
            .collect();
        let mut sessions = generator.sessions(specs)?;
        let mut frames: Vec<Frame> = batch.iter().map(|s| s.frame.clone()).collect();
        let mut states: Vec<Vec<f32>> = batch.iter().map(|s| s.state.clone()).collect();
        let mut kept: Vec<Vec<Frame>> = frames.iter().map(|f| vec![f.clone()]).collect();
        for _ in 0..args.chunks {
            let actions: Vec<Vec<f32>> = policies
                .iter_mut()
                .zip(&frames)
                .zip(&states)
                .map(|((p, f), s)| p.act(f, s, horizon))
                .collect();
            let generated = sessions.step(&actions)?;
            for (i, (g, a)) in generated.into_iter().zip(&actions).enumerate() {
                let dim = batch[i].kind.dim();
                frames[i] = g
                    .last()
                    .cloned()
                    .ok_or_else(|| anyhow::anyhow!("a chunk came back without frames"))?;
                // The body's state after the chunk: its last action (the next state).
                states[i] = a[a.len() - dim..].to_vec();
                kept[i].push(frames[i].clone());
            }
        }
        sessions.close()?;
        for (((s, f), st), kept) in batch.iter().zip(&frames).zip(&states).zip(kept) {
            let (found, detected) = judge(s, &s.frame, f, st);
            out.push(Outcome {
                found,
                detected,
                truth: None,
                frames: kept,
            });
        }
        // A policy's episodes take minutes in the world model: say how far it is.
        eprintln!(
            "{name}: {}/{} episodes rolled out in the world model ({:.0} s)",
            out.len(),
            starts.len(),
            t.elapsed().as_secs_f64()
        );
    }
    Ok(out)
}

pub fn run(args: PolicyEvalArgs) -> anyhow::Result<()> {
    if args.episodes == 0 || args.chunks == 0 {
        bail!("--episodes and --chunks must be positive");
    }
    let names: Vec<String> = args
        .policy
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect();
    if names.is_empty() {
        bail!("--policy: name at least one of the tabletop policies");
    }
    for n in &names {
        crate::policy::variant(n)?;
    }
    let t = Instant::now();
    let starts = load_starts(&args.data, args.episodes)?;
    let kind = starts[0].kind;
    let (mut generator, model) = if args.sim_only {
        (None, None)
    } else {
        match (&args.checkpoint, &args.server) {
            (Some(dir), _) => {
                let device = crate::device::device(&args.device)?;
                let wm = WorldModel::load(dir, &device)
                    .with_context(|| format!("--checkpoint {}", dir.display()))?;
                (
                    Some(Generator::Local(Box::new(wm))),
                    Some(dir.display().to_string()),
                )
            }
            (None, Some(url)) => (
                Some(Generator::remote(url, &args.connect.resolve()?)?),
                Some(url.clone()),
            ),
            (None, None) => bail!("give --checkpoint or --server (or --sim-only)"),
        }
    };
    let horizon = match &generator {
        Some(g) => {
            let info = g.info()?;
            let (w, h) = starts[0].frame.dimensions();
            if (w as usize, h as usize) != (info.width, info.height) {
                bail!(
                    "{}: frames are {w}x{h}, the model generates {}x{}",
                    args.data.display(),
                    info.width,
                    info.height
                );
            }
            g.embodiment(kind.embodiment()).with_context(|| {
                format!(
                    "{}: the model does not serve its embodiment",
                    args.data.display()
                )
            })?;
            info.horizon
        }
        None => args.horizon.max(1),
    };
    let mut rows = Vec::new();
    for name in &names {
        let sim = in_simulator(&starts, name, args.seed, args.chunks, horizon)?;
        let wm = match generator.as_mut() {
            Some(g) => Some(in_world_model(g, &starts, name, &args, horizon)?),
            None => None,
        };
        if let Some(dir) = &args.strips {
            write_strip(
                &dir.join(format!("{name}.png")),
                &sim,
                wm.as_deref(),
                args.strip_episodes,
            )?;
        }
        let agree = sim.iter().filter(|o| Some(o.detected) == o.truth).count();
        let row = PolicyRow {
            policy: name.clone(),
            simulator: Rate::of(sim.iter().map(|o| o.truth == Some(true))),
            simulator_detected: Rate::of(sim.iter().map(|o| o.detected)),
            detector_agreement: agree as f64 / sim.len() as f64,
            world_model: wm.as_ref().map(|w| Rate::of(w.iter().map(|o| o.detected))),
            world_model_object_found: wm
                .as_ref()
                .map(|w| w.iter().filter(|o| o.found).count() as f64 / w.len() as f64),
        };
        print_row(&row);
        rows.push(row);
    }
    let (spearman, mad) = agreement(&rows, |r| r.simulator_detected.rate);
    let (spearman_vs_true, mad_vs_true) = agreement(&rows, |r| r.simulator.rate);
    let report = PolicyReport {
        model,
        dataset: args.data.display().to_string(),
        embodiment: kind.embodiment().into(),
        episodes: starts.len(),
        chunks: args.chunks,
        frames_per_chunk: horizon,
        seed: args.seed,
        steps: args.steps,
        guidance: args.guidance,
        policies: rows,
        spearman,
        mean_abs_difference: mad,
        spearman_vs_true,
        mean_abs_difference_vs_true: mad_vs_true,
        seconds: t.elapsed().as_secs_f64(),
    };
    if let Some(r) = report.spearman {
        eprintln!(
            "world model vs simulator across {} policies, both judged from pixels: Spearman ρ {r:.2}, mean |Δ rate| {:.3} (against the true outcomes: ρ {}, {:.3})",
            report.policies.len(),
            report.mean_abs_difference.unwrap_or(f64::NAN),
            report
                .spearman_vs_true
                .map_or("-".into(), |r| format!("{r:.2}")),
            report.mean_abs_difference_vs_true.unwrap_or(f64::NAN)
        );
    }
    let json = serde_json::to_string_pretty(&report)? + "\n";
    match &args.out {
        Some(p) => crate::write_atomic(p, json.as_bytes())?,
        None => print!("{json}"),
    }
    Ok(())
}

/// One PNG: per episode, the simulator's chunk-end frames above the world model's.
fn write_strip(
    path: &Path,
    sim: &[Outcome],
    wm: Option<&[Outcome]>,
    episodes: usize,
) -> anyhow::Result<()> {
    let Some(first) = sim.first().and_then(|o| o.frames.first()) else {
        return Ok(());
    };
    let (w, h) = first.dimensions();
    let cols = sim[0].frames.len() as u32;
    let per = if wm.is_some() { 2 } else { 1 };
    let n = episodes.min(sim.len()) as u32;
    let gap = 2;
    let mut strip = Frame::from_pixel(
        cols * (w + gap),
        n * per * (h + gap),
        image::Rgb([255, 255, 255]),
    );
    for (e, s) in sim.iter().take(n as usize).enumerate() {
        let rows = std::iter::once(s).chain(wm.and_then(|w| w.get(e)));
        for (r, o) in rows.enumerate() {
            let y = (e as u32 * per + r as u32) * (h + gap);
            for (c, f) in o.frames.iter().enumerate() {
                image::imageops::replace(
                    &mut strip,
                    f,
                    i64::from(c as u32 * (w + gap)),
                    i64::from(y),
                );
            }
        }
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut bytes = Vec::new();
    strip.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )?;
    crate::write_atomic(path, &bytes)
}

/// Spearman's ρ and the mean absolute difference between the world model's and the simulator's
/// rates (`simulator` picks which), when there is a world model.
fn agreement(
    rows: &[PolicyRow],
    simulator: impl Fn(&PolicyRow) -> f64,
) -> (Option<f64>, Option<f64>) {
    let pairs: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| r.world_model.map(|w| (w.rate, simulator(r))))
        .collect();
    if pairs.is_empty() {
        return (None, None);
    }
    let (wm, sim): (Vec<f64>, Vec<f64>) = pairs.iter().copied().unzip();
    let mad = pairs.iter().map(|(a, b)| (a - b).abs()).sum::<f64>() / pairs.len() as f64;
    (spearman(&wm, &sim), Some(mad))
}

fn print_row(r: &PolicyRow) {
    let rate = |x: &Rate| {
        format!(
            "{:5.1}% [{:.0}, {:.0}]",
            100.0 * x.rate,
            100.0 * x.ci95[0],
            100.0 * x.ci95[1]
        )
    };
    let wm = r.world_model.as_ref().map_or("-".to_string(), rate);
    eprintln!(
        "{:<9} simulator {} (detected {}, detector agrees {:.0}%)  world model {wm}{}",
        r.policy,
        rate(&r.simulator),
        rate(&r.simulator_detected),
        100.0 * r.detector_agreement,
        r.world_model_object_found
            .map_or(String::new(), |f| format!(
                " (object found {:.0}%)",
                100.0 * f
            ))
    );
}
