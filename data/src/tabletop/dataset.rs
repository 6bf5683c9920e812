//! Writing benchmark episodes as a LeRobot dataset, with the scenes recorded alongside so
//! counterfactuals can be rendered from the dataset alone.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use wmunit_video::Video;

use super::agent::Kind;
use super::generate::{Config, Episode, agent_for, counterfactual, generate};
use super::scene::Scene;
use super::split::Split;
use crate::DataError;
use crate::LeRobotDataset;
use crate::embodiment::Registry;
use crate::lerobot::{DatasetSpec, DatasetWriter, EpisodeData, Version};

/// The benchmark's one camera: top-down over the table.
pub const VIDEO_KEY: &str = "observation.images.top";
/// Per-episode scene records, one JSON object per line, next to LeRobot's metadata.
pub const SCENES_FILE: &str = "tabletop_episodes.jsonl";

#[derive(Debug, Clone)]
pub struct GenRequest {
    pub out: PathBuf,
    pub kind: Kind,
    pub split: Split,
    pub episodes: usize,
    pub seed: u64,
    pub config: Config,
    pub version: Version,
}

/// What `meta/tabletop_episodes.jsonl` holds for each episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode_index: usize,
    pub seed: u64,
    pub split: Split,
    pub embodiment: Kind,
    pub config: Config,
    pub success: bool,
    pub scene: Scene,
}

#[derive(Debug, Clone, Serialize)]
pub struct GenReport {
    pub episodes: usize,
    pub frames: usize,
    pub success_rate: f64,
    pub seconds: f64,
}

fn spec(request: &GenRequest) -> Result<DatasetSpec, DataError> {
    let registry = Registry::builtin();
    let e = registry.get(request.kind.embodiment())?;
    Ok(DatasetSpec {
        version: request.version,
        robot_type: e.name.clone(),
        fps: request.config.fps,
        state_names: e.state_names(),
        action_names: e.action_names(),
        videos: vec![(
            VIDEO_KEY.into(),
            request.config.height,
            request.config.width,
        )],
        chunks_size: 1000,
        split: request.split.name().into(),
    })
}

fn episode_data(ep: Episode, fps: f64) -> Result<EpisodeData, DataError> {
    let task = ep.trajectory.scene.describe();
    let video = Video::new(ep.frames, fps).map_err(DataError::invalid)?;
    Ok(EpisodeData {
        task,
        state: ep.states,
        action: ep.actions,
        videos: vec![video],
    })
}

/// Generates `request.episodes` episodes (in parallel, written in order) into a new dataset.
/// `progress` is called with the number of episodes written so far.
pub fn write_dataset(
    request: &GenRequest,
    progress: impl FnMut(usize),
) -> Result<GenReport, DataError> {
    if request.episodes == 0 {
        return Err(DataError::invalid("--episodes must be at least 1"));
    }
    let make = |i: usize| {
        let ep = generate(
            request.seed,
            request.split,
            i,
            request.kind,
            &request.config,
        );
        let record = EpisodeRecord {
            episode_index: i,
            seed: request.seed,
            split: request.split,
            embodiment: request.kind,
            config: request.config,
            success: ep.trajectory.success,
            scene: ep.trajectory.scene.clone(),
        };
        Ok((ep, record))
    };
    write_episodes(
        &request.out,
        spec(request)?,
        request.episodes,
        make,
        progress,
    )
}

/// What `wmunit data counterfactual` asks for: the episodes of the benchmark dataset `from`,
/// performed again by the other embodiment.
#[derive(Debug, Clone)]
pub struct CounterfactualRequest {
    pub from: PathBuf,
    pub to: Kind,
    pub out: PathBuf,
    pub version: Version,
}

/// Renders `request.to` performing each episode of the benchmark dataset `request.from`: the
/// effector path comes from the episode's recorded states (through the recorded embodiment's
/// kinematics), the scene from its record in `meta/tabletop_episodes.jsonl`; the world is
/// simulated again along that path and recorded with the other body. The result is the dataset
/// `wmunit data gen` writes for `request.to` with the same seed and split (up to the states'
/// float32 rounding), with the same scene records.
pub fn write_counterfactual(
    request: &CounterfactualRequest,
    progress: impl FnMut(usize),
) -> Result<GenReport, DataError> {
    let source = LeRobotDataset::open(&request.from)?;
    let records = read_records(&request.from)?;
    let records_path = request.from.join("meta").join(SCENES_FILE);
    if records.len() != source.len() {
        return Err(DataError::malformed(
            &records_path,
            "episode_index",
            format!(
                "{} records for a dataset of {} episodes",
                records.len(),
                source.len()
            ),
        ));
    }
    let first = records.first().ok_or_else(|| {
        DataError::invalid(format!(
            "{}: the dataset has no episodes",
            request.from.display()
        ))
    })?;
    if let Some((line, r)) = records.iter().enumerate().find(|(i, r)| {
        r.episode_index != *i || r.embodiment != first.embodiment || r.config != first.config
    }) {
        return Err(DataError::malformed(
            &records_path,
            "episode_index",
            format!(
                "line {}: records must list episodes 0, 1, … of one embodiment and frame \
                 configuration (episode {}, {})",
                line + 1,
                r.episode_index,
                r.embodiment.name()
            ),
        ));
    }
    if first.embodiment == request.to {
        return Err(DataError::invalid(format!(
            "--to {}: {} is already that embodiment",
            request.to.name(),
            request.from.display()
        )));
    }
    let config = first.config;
    let target = GenRequest {
        out: request.out.clone(),
        kind: request.to,
        split: first.split,
        episodes: records.len(),
        seed: first.seed,
        config,
        version: request.version,
    };
    let make = |i: usize| {
        let r = &records[i];
        let episode = source.episode(i)?;
        let from = agent_for(r.embodiment, r.seed, r.split, i, &config);
        let to = agent_for(request.to, r.seed, r.split, i, &config);
        if episode.state_dim != from.kind().dim() {
            return Err(DataError::invalid(format!(
                "{} episode {i}: {} state values per row, the {} embodiment has {}",
                request.from.display(),
                episode.state_dim,
                r.embodiment.name(),
                from.kind().dim()
            )));
        }
        let ep = counterfactual(&r.scene, &episode.state, &from, &to, &config);
        let record = EpisodeRecord {
            embodiment: request.to,
            success: ep.trajectory.success,
            ..r.clone()
        };
        Ok((ep, record))
    };
    write_episodes(&request.out, spec(&target)?, records.len(), make, progress)
}

/// Writes `count` episodes made by `make` (in parallel, written in order) into the new dataset
/// `out`, with their scene records.
fn write_episodes(
    out: &Path,
    spec: DatasetSpec,
    count: usize,
    make: impl Fn(usize) -> Result<(Episode, EpisodeRecord), DataError> + Sync,
    mut progress: impl FnMut(usize),
) -> Result<GenReport, DataError> {
    let started = Instant::now();
    let fps = spec.fps;
    let mut writer = DatasetWriter::create(out, spec)?;
    let mut records = Vec::with_capacity(count);
    let mut frames = 0;
    let batch = 4 * rayon::current_num_threads().max(1);
    for start in (0..count).step_by(batch) {
        let end = (start + batch).min(count);
        let episodes: Vec<(Episode, EpisodeRecord)> = (start..end)
            .into_par_iter()
            .map(&make)
            .collect::<Result<_, _>>()?;
        for (i, (ep, record)) in (start..end).zip(episodes) {
            records.push(record);
            frames += ep.frames.len();
            writer.add_episode(&episode_data(ep, fps)?)?;
            progress(i + 1);
        }
    }
    let lines: String = records
        .iter()
        .map(|r| serde_json::to_string(r).unwrap_or_default() + "\n")
        .collect();
    writer.write_meta(SCENES_FILE, &lines)?;
    writer.finish()?;
    let successes = records.iter().filter(|r| r.success).count();
    Ok(GenReport {
        episodes: records.len(),
        frames,
        success_rate: successes as f64 / records.len() as f64,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Reads the scene records of a benchmark dataset.
pub fn read_records(root: &Path) -> Result<Vec<EpisodeRecord>, DataError> {
    let path = root.join("meta").join(SCENES_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| DataError::json(&path, Some(i + 1), e)))
        .collect()
}
