//! Writing benchmark episodes as a LeRobot dataset, with the scenes recorded alongside so
//! counterfactuals can be rendered from the dataset alone.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use wmunit_video::Video;

use super::agent::Kind;
use super::generate::{Config, Episode, generate};
use super::scene::Scene;
use super::split::Split;
use crate::DataError;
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
    mut progress: impl FnMut(usize),
) -> Result<GenReport, DataError> {
    if request.episodes == 0 {
        return Err(DataError::invalid("--episodes must be at least 1"));
    }
    let started = Instant::now();
    let mut writer = DatasetWriter::create(&request.out, spec(request)?)?;
    let mut records = Vec::with_capacity(request.episodes);
    let mut frames = 0;
    let batch = 4 * rayon::current_num_threads().max(1);
    for start in (0..request.episodes).step_by(batch) {
        let end = (start + batch).min(request.episodes);
        let episodes: Vec<Episode> = (start..end)
            .into_par_iter()
            .map(|i| {
                generate(
                    request.seed,
                    request.split,
                    i,
                    request.kind,
                    &request.config,
                )
            })
            .collect();
        for (i, ep) in (start..end).zip(episodes) {
            records.push(EpisodeRecord {
                episode_index: i,
                seed: request.seed,
                split: request.split,
                embodiment: request.kind,
                config: request.config,
                success: ep.trajectory.success,
                scene: ep.trajectory.scene.clone(),
            });
            frames += ep.frames.len();
            writer.add_episode(&episode_data(ep, request.config.fps)?)?;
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
