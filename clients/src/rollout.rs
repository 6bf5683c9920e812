//! `wmunit rollout`: one rollout through a running server, written as a video.
//!
//! ```sh
//! wmunit rollout --server http://127.0.0.1:50051 --obs frame.png --actions episode.parquet \
//!     --embodiment humanoid --out out.mp4
//! ```

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use wmunit_data::LeRobotDataset;
use wmunit_data::lerobot::{ACTION, Column, EPISODE_INDEX, Episode, STATE, Table};
use wmunit_video::{Frame, Video, VideoFormat};

use crate::remote::{Observation, Remote, RolloutInput};

#[derive(Args)]
pub struct RolloutArgs {
    /// Server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// TLS and token for secured servers.
    #[command(flatten)]
    pub connect: crate::connect::ConnectArgs,
    /// The first frame: a PNG/JPEG (sent as it is), a video whose first frame is used, or a
    /// LeRobot dataset directory (any version): the first frame of episode `--obs-episode`
    /// (else `--episode`, else 0), first camera.
    #[arg(long)]
    obs: PathBuf,
    /// Actions: a LeRobot dataset directory (any version; episode `--episode`, else 0), a LeRobot
    /// data table (v2.x `episode_000000.parquet`, or a v3.0 `file-000.parquet` shared by several
    /// episodes: pick one with `--episode`; columns `observation.state` and `action`) or a JSON
    /// file `{"state": [...], "actions": [[...], ...]}`.
    #[arg(long)]
    actions: PathBuf,
    /// The episode to take from a dataset or a data table that holds several (its
    /// `episode_index`).
    #[arg(long)]
    episode: Option<i64>,
    /// The episode whose first frame `--obs DATASET` sends, when not `--episode`'s.
    #[arg(long)]
    obs_episode: Option<i64>,
    /// Embodiment: name, id, or unique suffix (`humanoid` for `tabletop_humanoid`).
    #[arg(long)]
    embodiment: String,
    /// Output: `.mp4`, `.gif`, `.png` (frames side by side in one strip) or a folder (PNG frames).
    /// The observation is frame 0.
    #[arg(long)]
    out: PathBuf,
    /// Chunks to generate (default: as many whole chunks as the actions hold, at most the
    /// server's limit).
    #[arg(long)]
    chunks: Option<usize>,
    /// First row of the episode table to take the state and actions from.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Sampler steps per chunk (default: the checkpoint's).
    #[arg(long)]
    steps: Option<u32>,
    /// Classifier-free guidance (default: the checkpoint's).
    #[arg(long)]
    guidance: Option<f32>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Ask for raw RGB8 frames instead of PNG (bigger messages, no encoding work).
    #[arg(long)]
    raw_frames: bool,
}

/// State `[state_dim]` and action rows `[rows, action_dim]` read from a file.
pub struct ActionFile {
    pub state_dim: usize,
    /// Every row's state.
    pub states: Vec<f32>,
    pub action_dim: usize,
    pub actions: Vec<f32>,
}

impl ActionFile {
    pub fn rows(&self) -> usize {
        self.actions.len() / self.action_dim.max(1)
    }

    pub fn read(path: &Path, episode: Option<i64>) -> anyhow::Result<ActionFile> {
        if path.is_dir() {
            let (_, e) = dataset_episode(path, episode)?;
            return Ok(ActionFile {
                state_dim: e.state_dim,
                states: e.state,
                action_dim: e.action_dim,
                actions: e.action,
            });
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("parquet") => {
                let mut table = Table::read(path)?;
                if let Some(Column::Int(index)) = table.get(EPISODE_INDEX) {
                    let mut held: Vec<i64> = index.clone();
                    held.dedup();
                    let rows: Vec<usize> = match episode {
                        Some(e) => (0..index.len()).filter(|&r| index[r] == e).collect(),
                        None if held.len() > 1 => bail!(
                            "{}: holds episodes {held:?} (a shared LeRobot v3.0 file); pick one with --episode",
                            path.display()
                        ),
                        None => (0..index.len()).collect(),
                    };
                    if rows.is_empty() {
                        bail!(
                            "{}: no rows of episode {} (it holds {held:?})",
                            path.display(),
                            episode.unwrap_or_default()
                        );
                    }
                    table = table.select(&rows);
                } else if let Some(e) = episode {
                    bail!(
                        "{}: --episode {e} given, but the table has no `{EPISODE_INDEX}` column",
                        path.display()
                    );
                }
                let (state_dim, states) = table.floats(path, STATE)?;
                let (action_dim, actions) = table.floats(path, ACTION)?;
                Ok(ActionFile {
                    state_dim,
                    states: states.to_vec(),
                    action_dim,
                    actions: actions.to_vec(),
                })
            }
            Some("json") => {
                #[derive(serde::Deserialize)]
                struct Json {
                    state: Vec<f32>,
                    actions: Vec<Vec<f32>>,
                }
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("cannot read {}", path.display()))?;
                let j: Json = serde_json::from_str(&text).with_context(|| {
                    format!(
                        "{}: expected {{\"state\": [numbers], \"actions\": [[numbers], ...]}}",
                        path.display()
                    )
                })?;
                let action_dim = j.actions.first().map_or(0, Vec::len);
                if action_dim == 0 {
                    bail!("{}: `actions` holds no rows", path.display());
                }
                if let Some(i) = j.actions.iter().position(|r| r.len() != action_dim) {
                    bail!(
                        "{}: actions row {i} has {} values, row 0 has {action_dim}",
                        path.display(),
                        j.actions[i].len()
                    );
                }
                Ok(ActionFile {
                    state_dim: j.state.len(),
                    states: j.state,
                    action_dim,
                    actions: j.actions.concat(),
                })
            }
            _ => bail!(
                "{}: expected a LeRobot dataset directory, episode table (.parquet) or a JSON file (.json)",
                path.display()
            ),
        }
    }
}

/// Episode `episode` (0 when `None`) of the LeRobot dataset at `root`, checked as the trainer
/// reads it.
fn dataset_episode(root: &Path, episode: Option<i64>) -> anyhow::Result<(LeRobotDataset, Episode)> {
    let ds = LeRobotDataset::open(root)?;
    let index = usize::try_from(episode.unwrap_or(0))
        .map_err(|_| anyhow::anyhow!("{}: episode {episode:?} is negative", root.display()))?;
    let e = ds.episode(index)?;
    Ok((ds, e))
}

/// The observation file as the server should receive it; a LeRobot dataset directory gives
/// episode `episode`'s (0 when `None`) first frame of its first camera.
pub fn read_observation(path: &Path, episode: Option<i64>) -> anyhow::Result<Observation> {
    if path.is_dir() {
        let (ds, e) = dataset_episode(path, episode)?;
        let key = ds.first_video_key()?;
        let first =
            ds.frames(&e, &key)?.into_iter().next().with_context(|| {
                format!("{}: episode {} has no frames", path.display(), e.index)
            })?;
        return Ok(Observation::Frame(first));
    }
    match VideoFormat::of(path) {
        Some(VideoFormat::Image) => Ok(Observation::Encoded(
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?,
        )),
        _ => {
            let video = wmunit_video::read_video(path)?;
            let first = video
                .frames()
                .first()
                .cloned()
                .with_context(|| format!("{}: no frames", path.display()))?;
            Ok(Observation::Frame(first))
        }
    }
}

/// Writes `frames` to `out` by its extension (`.png`: one horizontal strip).
pub fn write_frames(out: &Path, frames: Vec<Frame>, fps: f64) -> anyhow::Result<()> {
    let is_png = out
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if is_png {
        let (w, h) = frames.first().map_or((0, 0), |f| f.dimensions());
        let mut strip = Frame::new(w * frames.len() as u32, h);
        for (i, f) in frames.iter().enumerate() {
            image::imageops::replace(&mut strip, f, i64::from(w) * i as i64, 0);
        }
        let mut bytes = Vec::new();
        strip
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .context("cannot encode the PNG strip")?;
        return crate::write_atomic(out, &bytes);
    }
    let video = Video::new(frames, fps).map_err(anyhow::Error::msg)?;
    wmunit_video::write_video(out, &video)?;
    Ok(())
}

pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(run_async(args))
}

async fn run_async(args: RolloutArgs) -> anyhow::Result<()> {
    let observation = read_observation(&args.obs, args.obs_episode.or(args.episode))?;
    let file = ActionFile::read(&args.actions, args.episode)?;
    let mut remote = Remote::connect(&args.server, &args.connect.resolve()?).await?;
    let info = remote.info.clone();
    let e = remote.embodiment(&args.embodiment)?.clone();
    if file.action_dim != e.action_dim as usize || file.state_dim != e.state_dim as usize {
        bail!(
            "{}: {} state and {} action values per row, but `{}` has {} and {}",
            args.actions.display(),
            file.state_dim,
            file.action_dim,
            e.name,
            e.state_dim,
            e.action_dim
        );
    }
    let horizon = info.horizon as usize;
    let rows = file.rows().saturating_sub(args.start);
    let chunks = match args.chunks {
        Some(c) => c,
        None => (rows / horizon.max(1)).min(info.max_chunks as usize),
    };
    if chunks == 0 || chunks * horizon > rows {
        bail!(
            "{}: {rows} action rows from row {}, need {} for {} chunk(s) of {horizon}",
            args.actions.display(),
            args.start,
            chunks.max(1) * horizon,
            chunks.max(1)
        );
    }
    let a0 = args.start * file.action_dim;
    let s0 = args
        .start
        .min(file.states.len() / file.state_dim.max(1) - 1)
        * file.state_dim;
    let input = RolloutInput {
        observation: observation.clone(),
        embodiment: e.name.clone(),
        state: file.states[s0..s0 + file.state_dim].to_vec(),
        actions: file.actions[a0..a0 + chunks * horizon * file.action_dim].to_vec(),
        chunks,
        steps: args.steps,
        guidance: args.guidance,
        seed: args.seed,
        raw_frames: args.raw_frames,
        scene: None,
    };
    let request = remote.request(&input)?;
    let bar = ProgressBar::with_draw_target(Some(chunks as u64), ProgressDrawTarget::stderr());
    let tty = std::io::stderr().is_terminal();
    if !tty {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} chunk {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let generated = remote
        .rollout(request, |c| {
            let msg = format!(
                "({:.0} ms since request, batch of {})",
                c.timing.since_request_ms, c.timing.batch_size
            );
            if tty {
                bar.set_position(c.index as u64 + 1);
                bar.set_message(msg);
            } else {
                eprintln!("chunk {}/{} {msg}", c.index + 1, c.total);
            }
        })
        .await?;
    bar.finish_and_clear();
    let mut frames = vec![observation.frame()?];
    frames.extend(generated);
    let n = frames.len();
    write_frames(&args.out, frames, info.fps)?;
    eprintln!(
        "wrote {} ({n} frames: the observation and {chunks} chunk(s) of {})",
        args.out.display(),
        info.frames_per_chunk
    );
    Ok(())
}
