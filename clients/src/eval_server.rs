//! `wmunit eval --server URL --data DIR`: rolls out a dataset's episodes through a world-model
//! server and scores the generated videos against the recorded ones with the batch evaluation
//! job.
//!
//! For each episode: the first frame is the observation, the recorded states at each chunk's
//! first row and the actions of rows `0..chunks*horizon` condition the rollout, and the reference is the recorded
//! frames `0..=chunks*horizon` (the action at row t leads to frame t+1). Both videos start with
//! the observation frame; `--skip-first 1` leaves it out of the scores.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use wmunit_data::LeRobotDataset;
use wmunit_metrics::eval::{self, EvalConfig, EvalReport};
use wmunit_video::{Frame, Video};

use crate::remote::{Observation, Remote, RolloutInput};

#[derive(Args, Default)]
pub struct ServerEvalArgs {
    /// World-model server whose rollouts are scored (with --data) instead of --pred videos.
    #[arg(long, requires = "data", conflicts_with = "pred")]
    pub server: Option<String>,
    /// TLS and token for secured servers.
    #[command(flatten)]
    pub connect: crate::connect::ConnectArgs,
    /// LeRobot dataset (one split) whose episodes are rolled out and scored.
    #[arg(long, requires = "server")]
    pub data: Option<PathBuf>,
    /// Episodes to roll out (the first N; default all).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Chunks per rollout (default: the server's default chunk count, at most what each episode
    /// holds).
    #[arg(long)]
    pub chunks: Option<usize>,
    /// Sampler steps per chunk (default: the checkpoint's).
    #[arg(long)]
    pub steps: Option<u32>,
    /// Seed of episode i's rollout is seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Embodiment (default: the dataset's robot_type).
    #[arg(long)]
    pub embodiment: Option<String>,
    /// Camera to condition on and score (default: the dataset's first video feature).
    #[arg(long)]
    pub video_key: Option<String>,
    /// Keep the generated and reference videos under DIR/pred and DIR/ref (default: a
    /// temporary folder, removed afterwards).
    #[arg(long)]
    pub keep: Option<PathBuf>,
}

impl ServerEvalArgs {
    pub fn is_set(&self) -> bool {
        self.server.is_some() || self.data.is_some()
    }
}

/// Rolls out every chosen episode and runs the evaluation job on the results.
pub fn run(args: &ServerEvalArgs, config: &EvalConfig) -> anyhow::Result<EvalReport> {
    let (Some(server), Some(data)) = (&args.server, &args.data) else {
        bail!("wmunit eval --server URL needs --data DIR (a LeRobot dataset)");
    };
    let connect = args.connect.resolve()?;
    let dataset = LeRobotDataset::open(data)?;
    let video_key = match &args.video_key {
        Some(k) => k.clone(),
        None => dataset.first_video_key()?,
    };
    let embodiment = match (&args.embodiment, &dataset.info.robot_type) {
        (Some(e), _) | (None, Some(e)) => e.clone(),
        (None, None) => bail!(
            "{}: meta/info.json names no robot_type; pass --embodiment",
            data.display()
        ),
    };
    let tmp = tempfile::tempdir()?;
    let root = args
        .keep
        .clone()
        .unwrap_or_else(|| tmp.path().to_path_buf());
    let (pred, reference) = (root.join("pred"), root.join("ref"));
    for d in [&pred, &reference] {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let n = args.episodes.unwrap_or(dataset.len()).min(dataset.len());
    if n == 0 {
        bail!("{}: no episodes to roll out", data.display());
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut remote = Remote::connect(server, &connect).await?;
        let info = remote.info.clone();
        let e = remote.embodiment(&embodiment)?.clone();
        let horizon = info.horizon as usize;
        for i in 0..n {
            let episode_index = dataset.episodes[i].episode_index;
            let episode = dataset.episode(episode_index)?;
            let frames = dataset.frames(&episode, &video_key)?;
            if episode.action_dim != e.action_dim as usize
                || episode.state_dim != e.state_dim as usize
            {
                bail!(
                    "episode {episode_index}: {} state and {} action values per row, but `{}` has {} and {}",
                    episode.state_dim,
                    episode.action_dim,
                    e.name,
                    e.state_dim,
                    e.action_dim
                );
            }
            let fit = (frames.len().saturating_sub(1)).min(episode.len()) / horizon.max(1);
            let chunks = args
                .chunks
                .unwrap_or(info.default_chunks as usize)
                .min(info.max_chunks as usize)
                .min(fit);
            if chunks == 0 {
                bail!(
                    "episode {episode_index}: {} frames, too short for one chunk of {horizon}",
                    frames.len()
                );
            }
            let rows = chunks * horizon;
            let input = RolloutInput {
                observation: Observation::Frame(frames[0].clone()),
                embodiment: e.name.clone(),
                // The recorded state at each chunk's first row, as the data knows it.
                state: (0..chunks)
                    .flat_map(|c| episode.state_at(c * horizon).to_vec())
                    .collect(),
                actions: episode.action[..rows * episode.action_dim].to_vec(),
                chunks,
                steps: args.steps,
                guidance: None,
                seed: args.seed.wrapping_add(i as u64),
                raw_frames: true,
                scene: None,
            };
            let request = remote.request(&input)?;
            let generated = remote
                .rollout(request, |_| {})
                .await
                .with_context(|| format!("episode {episode_index}"))?;
            // Folders of PNG frames: lossless, so the scores see exactly what the server sent.
            let name = format!("episode_{episode_index:06}");
            let mut out: Vec<Frame> = vec![frames[0].clone()];
            out.extend(generated);
            write(&pred.join(&name), out, info.fps)?;
            write(&reference.join(&name), frames[..=rows].to_vec(), info.fps)?;
            eprintln!("episode {episode_index}: {chunks} chunk(s) rolled out ({}/{n})", i + 1);
        }
        anyhow::Ok(())
    })?;
    let report = eval::run(&pred, &reference, config, &|_, _| {})?;
    Ok(report)
}

fn write(path: &Path, frames: Vec<Frame>, fps: f64) -> anyhow::Result<()> {
    let video = Video::new(frames, fps).map_err(anyhow::Error::msg)?;
    wmunit_video::write_video(path, &video)?;
    Ok(())
}
