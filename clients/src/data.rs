//! `wmunit data`: generate tabletop benchmark datasets, convert EgoDex, inspect LeRobot datasets.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use wmunit_data::LeRobotDataset;
use wmunit_data::egodex;
use wmunit_data::lerobot::Version;
use wmunit_data::tabletop::{
    Config, CounterfactualRequest, GenRequest, Kind, Split, write_counterfactual, write_dataset,
};

#[derive(Subcommand)]
pub enum DataCommand {
    /// Generate a tabletop benchmark dataset (LeRobot v3.0 by default, or v2.1 / v2.0 with `--version`).
    Gen(GenArgs),
    /// Summarise a LeRobot dataset: features, episodes, tasks, statistics.
    Inspect(InspectArgs),
    /// Render the other embodiment performing every episode of a tabletop benchmark dataset
    /// (same scenes, same effector path), as a new dataset.
    Counterfactual(CounterfactualArgs),
    /// Convert another dataset's native layout to LeRobot.
    #[command(subcommand)]
    Convert(ConvertCommand),
}

#[derive(Subcommand)]
pub enum ConvertCommand {
    /// EgoDex (`<task>/<k>.hdf5` next to `<k>.mp4`) to the `human_egodex` embodiment: UniT's
    /// 57-d vector (camera, right hand, left hand: wrist position and rot6d, five fingertip
    /// positions) in the world frame, action = the next frame's state.
    Egodex(EgodexArgs),
}

#[derive(Args)]
pub struct EgodexArgs {
    /// An EgoDex folder (a part, or one task's folder), searched recursively.
    #[arg(long = "in")]
    input: PathBuf,
    /// New dataset directory (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// Output frame size HEIGHTxWIDTH (EgoDex records 1080x1920; 252x448 keeps 16:9).
    #[arg(long, default_value = "252x448")]
    size: String,
    /// Keep every K-th frame: 1 keeps EgoDex's 30 fps (UniT's recipe), 3 gives 10 fps.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Convert only the first N episodes.
    #[arg(long)]
    episodes: Option<usize>,
    /// LeRobot codebase version to write: v3.0, v2.1 or v2.0.
    #[arg(long, default_value = "v3.0")]
    version: String,
}

#[derive(Args)]
pub struct CounterfactualArgs {
    /// A dataset written by `wmunit data gen` (its `meta/tabletop_episodes.jsonl` holds the scenes).
    #[arg(long)]
    from: PathBuf,
    /// The embodiment to render: `human` or `humanoid` (the other one than `--from`'s).
    #[arg(long)]
    to: String,
    /// New dataset directory (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// LeRobot codebase version to write: v3.0 (what LeRobot 0.4 and later read), v2.1 or v2.0.
    #[arg(long, default_value = "v3.0")]
    version: String,
}

#[derive(Args)]
pub struct GenArgs {
    /// New dataset directory (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// `human` (hand) or `humanoid` (arm).
    #[arg(long)]
    embodiment: String,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Same seed and split give the same scenes and motions for both embodiments.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frame size HEIGHTxWIDTH, up to 320 a side.
    #[arg(long, default_value = "64x64")]
    size: String,
    /// train, test, unseen-colour, unseen-texture, unseen-shape or unseen-combo.
    #[arg(long, default_value = "train")]
    split: String,
    #[arg(long, default_value_t = 10.0)]
    fps: f64,
    /// LeRobot codebase version to write: v3.0 (what LeRobot 0.4 and later read), v2.1 or v2.0.
    #[arg(long, default_value = "v3.0")]
    version: String,
}

#[derive(Args)]
pub struct InspectArgs {
    dataset: PathBuf,
    /// Also write this episode (by index) as the trainer reads it, into --frames.
    #[arg(long, requires = "frames")]
    episode: Option<usize>,
    /// A new folder for --episode: its frames of one camera as `000000.png`, `000001.png`, …
    /// and its rows as `rows.json` (one object per row with every non-video column).
    #[arg(long, requires = "episode")]
    frames: Option<PathBuf>,
    /// The camera for --frames (default: the dataset's first video feature).
    #[arg(long, requires = "episode")]
    video_key: Option<String>,
}

pub fn run(cmd: DataCommand) -> anyhow::Result<()> {
    match cmd {
        DataCommand::Gen(args) => generate(args),
        DataCommand::Inspect(args) => inspect(args),
        DataCommand::Counterfactual(args) => counterfactual(args),
        DataCommand::Convert(ConvertCommand::Egodex(args)) => convert_egodex(args),
    }
}

fn convert_egodex(args: EgodexArgs) -> anyhow::Result<()> {
    let size = args
        .size
        .split_once('x')
        .and_then(|(h, w)| Some((h.parse::<u32>().ok()?, w.parse::<u32>().ok()?)))
        .filter(|&(h, w)| h >= 2 && w >= 2 && h % 2 == 0 && w % 2 == 0)
        .with_context(|| {
            format!(
                "--size {}: expected HEIGHTxWIDTH, both even and at least 2 (H.264 4:2:0)",
                args.size
            )
        })?;
    if args.stride == 0 {
        anyhow::bail!("--stride 0: expected a positive number of frames");
    }
    let options = egodex::ConvertOptions {
        size,
        stride: args.stride,
        max_episodes: args.episodes,
        version: parse_version(&args.version)?,
    };
    let total = egodex::find_episodes(&args.input)?.len();
    let bar = episodes_bar(
        args.episodes.map_or(total, |n| n.min(total)),
        "egodex".into(),
    );
    let started = std::time::Instant::now();
    let report = egodex::convert(&args.input, &args.out, &options, |n| {
        bar.set_position(n as u64)
    })?;
    bar.finish_and_clear();
    for (file, poses, video) in &report.mismatched {
        println!(
            "note: {}: {poses} pose frames, {video} video frames; used the shorter",
            file.display()
        );
    }
    for (video, fps) in &report.other_fps {
        println!(
            "note: {}: {fps:.2} fps, not EgoDex's 30; rows are timed at 30 / --stride",
            video.display()
        );
    }
    for file in &report.skipped {
        println!("note: {}: too short for one row, skipped", file.display());
    }
    println!(
        "wrote {}: {} episodes, {} frames at {} fps, {:.1} s",
        args.out.display(),
        report.episodes,
        report.frames,
        egodex::FPS / args.stride as f64,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn parse_version(version: &str) -> anyhow::Result<Version> {
    match version {
        "v2.0" | "2.0" => Ok(Version::V2_0),
        "v2.1" | "2.1" => Ok(Version::V2_1),
        "v3.0" | "3.0" | "v3" => Ok(Version::V3_0),
        other => anyhow::bail!("--version {other}: expected v3.0, v2.1 or v2.0"),
    }
}

fn episodes_bar(total: usize, prefix: String) -> ProgressBar {
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} {bar:40} {pos}/{len} episodes ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(prefix);
    bar
}

fn counterfactual(args: CounterfactualArgs) -> anyhow::Result<()> {
    let to = Kind::parse(&args.to)
        .map_err(anyhow::Error::msg)
        .context("--to")?;
    let request = CounterfactualRequest {
        from: args.from.clone(),
        to,
        out: args.out.clone(),
        version: parse_version(&args.version)?,
    };
    let total = LeRobotDataset::open(&args.from)
        .with_context(|| format!("--from {}", args.from.display()))?
        .len();
    let bar = episodes_bar(total, format!("{} counterfactual", to.name()));
    let report = write_counterfactual(&request, |n| bar.set_position(n as u64))
        .with_context(|| format!("--from {}", args.from.display()))?;
    bar.finish_and_clear();
    println!(
        "wrote {}: {} episodes of the {} embodiment replaying {}, {} frames, task done {:.1}%, \
         {:.1} s",
        args.out.display(),
        report.episodes,
        to.name(),
        args.from.display(),
        report.frames,
        100.0 * report.success_rate,
        report.seconds
    );
    Ok(())
}

fn generate(args: GenArgs) -> anyhow::Result<()> {
    let kind = Kind::parse(&args.embodiment)
        .map_err(anyhow::Error::msg)
        .context("--embodiment")?;
    let split = Split::parse(&args.split)
        .map_err(anyhow::Error::msg)
        .context("--split")?;
    let version = parse_version(&args.version)?;
    if !(args.fps.is_finite() && args.fps > 0.0) {
        anyhow::bail!("--fps {}: expected a positive number", args.fps);
    }
    let config = Config {
        fps: args.fps,
        ..Config::default()
    }
    .with_size(&args.size)
    .map_err(anyhow::Error::msg)
    .context("--size")?;
    let request = GenRequest {
        out: args.out.clone(),
        kind,
        split,
        episodes: args.episodes,
        seed: args.seed,
        config,
        version,
    };
    let bar = episodes_bar(args.episodes, format!("{} {}", kind.name(), split.name()));
    let report = write_dataset(&request, |n| bar.set_position(n as u64))?;
    bar.finish_and_clear();
    println!(
        "wrote {}: {} episodes, {} frames, scripted success {:.1}%, {:.1} s ({:.0} frames/s)",
        args.out.display(),
        report.episodes,
        report.frames,
        100.0 * report.success_rate,
        report.seconds,
        report.frames as f64 / report.seconds.max(1e-9)
    );
    Ok(())
}

/// Writes episode `index` of `ds` into the new folder `out`: its frames of `video_key` as PNGs
/// and its rows as `rows.json`; written beside `out` first, then renamed, so `out` is whole or
/// absent.
fn write_episode(
    ds: &LeRobotDataset,
    index: usize,
    video_key: Option<&str>,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    if out.exists() && std::fs::read_dir(out).map_or(true, |mut d| d.next().is_some()) {
        anyhow::bail!(
            "--frames {}: the folder exists and is not empty",
            out.display()
        );
    }
    let key = match video_key {
        Some(k) => k.to_string(),
        None => ds.first_video_key()?,
    };
    let episode = ds
        .episode(index)
        .with_context(|| format!("--episode {index}"))?;
    let frames = ds.frames(&episode, &key)?;
    let table = ds.episode_table(index)?;
    let rows: Vec<serde_json::Value> = (0..table.rows())
        .map(|r| {
            let mut row = serde_json::Map::new();
            for (name, column) in &table.columns {
                let value = match column {
                    wmunit_data::lerobot::Column::Float { width, list, data } => {
                        let v = &data[r * width..(r + 1) * width];
                        if *list {
                            serde_json::json!(v)
                        } else {
                            serde_json::json!(v[0])
                        }
                    }
                    wmunit_data::lerobot::Column::Int(v) => serde_json::json!(v[r]),
                };
                row.insert(name.clone(), value);
            }
            serde_json::Value::Object(row)
        })
        .collect();
    let name = out
        .file_name()
        .with_context(|| format!("--frames {}: not a folder name", out.display()))?
        .to_string_lossy();
    let tmp = out.with_file_name(format!(".{name}.partial"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    for (i, f) in frames.iter().enumerate() {
        f.save(tmp.join(format!("{i:06}.png")))
            .with_context(|| format!("cannot write frame {i}"))?;
    }
    std::fs::write(
        tmp.join("rows.json"),
        serde_json::to_string_pretty(&rows)? + "\n",
    )?;
    if out.exists() {
        std::fs::remove_dir(out)?;
    }
    std::fs::rename(&tmp, out)?;
    println!(
        "wrote episode {index}: {} frames of `{key}` and {} rows to {}",
        frames.len(),
        rows.len(),
        out.display()
    );
    Ok(())
}

fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    let ds = LeRobotDataset::open(&args.dataset)?;
    if let (Some(index), Some(out)) = (args.episode, &args.frames) {
        return write_episode(&ds, index, args.video_key.as_deref(), out);
    }
    let info = &ds.info;
    println!(
        "{} ({}), {} fps",
        args.dataset.display(),
        info.codebase_version,
        info.fps
    );
    println!(
        "{} episodes, {} frames, {} tasks, robot {}",
        info.total_episodes,
        info.total_frames,
        ds.tasks.len(),
        info.robot_type.as_deref().unwrap_or("?")
    );
    for (name, f) in &info.features {
        let stats = ds.stats.get(name).map(|s| {
            let fmt = |v: &[f64]| {
                v.iter()
                    .take(4)
                    .map(|x| format!("{x:.3}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            format!(
                "  mean [{}{}]",
                fmt(&s.mean),
                if s.mean.len() > 4 { ", ..." } else { "" }
            )
        });
        println!(
            "  {name}: {} {:?}{}",
            f.dtype,
            f.shape,
            stats.unwrap_or_default()
        );
    }
    for t in ds.tasks.iter().take(5) {
        println!("  task {}: {}", t.task_index, t.task);
    }
    if ds.tasks.len() > 5 {
        println!("  ... {} more tasks", ds.tasks.len() - 5);
    }
    Ok(())
}
