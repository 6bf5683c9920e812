//! Ground truth of a tabletop-benchmark dataset, rebuilt from its scene records
//! (`meta/tabletop_episodes.jsonl`): each episode is regenerated from its seed, so its clean
//! frames, exact masks, effector path and task-object path are known. Used to score what an
//! autoencoder (or a world model) keeps of the agent and the objects.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::bail;
use serde::{Deserialize, Serialize};
use wmunit_data::tabletop::{
    self, EpisodeRecord, FrameMasks, Kind, SCENES_FILE, Task, agent_for, generate, render_masks,
};
use wmunit_metrics::region::Mask;
use wmunit_video::Frame;

use crate::effector_position::{Template, locate};
use crate::object_position::{centroid, task_colour};

/// The scene records of one benchmark dataset.
pub struct Tabletop {
    root: PathBuf,
    records: HashMap<usize, EpisodeRecord>,
}

/// One episode's ground truth.
pub struct EpisodeTruth {
    pub kind: Kind,
    /// The frames as rendered, before any video coding.
    pub clean: Vec<Frame>,
    pub masks: Vec<FrameMasks>,
    /// The effector's pixel position per frame, from the recorded state through the
    /// embodiment's kinematics (pixel-centre coordinates).
    pub effector: Vec<(f64, f64)>,
    pub templates: Vec<Template>,
    /// The task object's true pixel position per frame.
    pub object: Vec<(f64, f64)>,
    pub colour: [f32; 3],
}

impl EpisodeTruth {
    /// The truth of the episode's frames from `start` on, frame `start` becoming frame 0.
    pub fn starting_at(mut self, start: usize) -> EpisodeTruth {
        let start_at = |n: usize| start.min(n);
        self.clean.drain(..start_at(self.clean.len()));
        self.masks.drain(..start_at(self.masks.len()));
        self.effector.drain(..start_at(self.effector.len()));
        self.templates.drain(..start_at(self.templates.len()));
        self.object.drain(..start_at(self.object.len()));
        self
    }

    /// The effector and object pixels of frame `t` as one mask.
    pub fn moving_mask(&self, t: usize) -> Mask {
        let side = self.clean[t].dimensions();
        let m = &self.masks[t];
        Mask {
            width: side.0,
            height: side.1,
            bits: m
                .effector
                .iter()
                .zip(&m.objects)
                .map(|(a, b)| *a || *b)
                .collect(),
        }
    }
}

impl Tabletop {
    /// The dataset's scene records, or `None` when it is not a benchmark dataset.
    pub fn open(root: &Path) -> anyhow::Result<Option<Tabletop>> {
        if !root.join("meta").join(SCENES_FILE).is_file() {
            return Ok(None);
        }
        let records = tabletop::read_records(root)?
            .into_iter()
            .map(|r| (r.episode_index, r))
            .collect();
        Ok(Some(Tabletop {
            root: root.to_path_buf(),
            records,
        }))
    }

    /// Episode `index` regenerated with its agent and per-frame state vectors; `states` (the
    /// dataset's, `[frames, dim]`) must equal the regenerated ones, so a dataset edited after
    /// generation is refused rather than misjudged.
    fn regenerate(&self, index: usize, states: &[f32]) -> anyhow::Result<Regenerated<'_>> {
        let Some(r) = self.records.get(&index) else {
            bail!(
                "{}: episode {index} has no record in meta/{SCENES_FILE}",
                self.root.display()
            );
        };
        let ep = generate(r.seed, r.split, index, r.embodiment, &r.config);
        let same = ep.states.len() == states.len()
            && ep
                .states
                .iter()
                .zip(states)
                .all(|(a, b)| (a - b).abs() <= 1e-5);
        if !same {
            bail!(
                "{}: episode {index} does not match its scene record (regenerated {} state \
                 values, the dataset has {})",
                self.root.display(),
                ep.states.len(),
                states.len()
            );
        }
        let agent = agent_for(r.embodiment, r.seed, r.split, index, &r.config);
        let dim = r.embodiment.dim();
        let vectors: Vec<Vec<f32>> = ep.states.chunks_exact(dim).map(<[f32]>::to_vec).collect();
        let masks = render_masks(&ep.trajectory, &agent, &vectors, &r.config);
        Ok(Regenerated {
            record: r,
            ep,
            agent,
            vectors,
            masks,
        })
    }

    /// Episode `index`'s exact masks per frame (see [`Tabletop::truth`] for `states`).
    pub fn masks(&self, index: usize, states: &[f32]) -> anyhow::Result<Vec<FrameMasks>> {
        Ok(self.regenerate(index, states)?.masks)
    }

    /// Episode `index` regenerated: its frames, masks, effector and object paths (`states` as
    /// in [`Tabletop::masks`]).
    pub fn truth(&self, index: usize, states: &[f32]) -> anyhow::Result<EpisodeTruth> {
        let Regenerated {
            record: r,
            ep,
            agent,
            vectors,
            masks,
        } = self.regenerate(index, states)?;
        let px = f64::from(tabletop::scale(r.config.height));
        // Pixel `x` covers [x, x + 1) in the renderer's units: its centre is at x + 0.5.
        let to_px = |x: f64, y: f64| (x * px - 0.5, y * px - 0.5);
        let effector: Vec<(f64, f64)> = vectors
            .iter()
            .map(|v| {
                let e = agent.effector(v);
                to_px(e.x, e.y)
            })
            .collect();
        let templates = ep
            .frames
            .iter()
            .zip(&masks)
            .zip(&effector)
            .map(|((f, m), &at)| {
                let mut t = Template::new(f, &m.effector, at, px);
                let (w, h) = f.dimensions();
                if let Some(without) = Frame::from_raw(w, h, m.without_agent.clone()) {
                    t.calibrate(&without);
                }
                t
            })
            .collect();
        let task = match ep.trajectory.scene.task {
            Task::PickPlace { object, .. } | Task::Push { object, .. } => object,
        };
        let object = ep
            .trajectory
            .worlds
            .iter()
            .map(|w| to_px(w.objects[task].x, w.objects[task].y))
            .collect();
        Ok(EpisodeTruth {
            kind: r.embodiment,
            colour: task_colour(&ep.trajectory.scene),
            clean: ep.frames,
            masks,
            effector,
            templates,
            object,
        })
    }
}

/// An episode as [`Tabletop::regenerate`] rebuilds it.
struct Regenerated<'a> {
    record: &'a EpisodeRecord,
    ep: tabletop::Episode,
    agent: tabletop::Agent,
    vectors: Vec<Vec<f32>>,
    masks: Vec<FrameMasks>,
}

/// Sums behind a [`Localisation`].
#[derive(Debug, Clone, Default)]
pub struct LocalisationSum {
    frames: usize,
    effector_found: usize,
    effector_error: f64,
    object_visible: usize,
    object_found: usize,
    object_error: f64,
    object_true_error: f64,
}

/// How well the effector and the task object can be found in a set of frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localisation {
    pub frames: usize,
    /// Fraction of frames where the effector template matches (see `effector_position`).
    pub effector_found: Option<f64>,
    /// Mean distance (px) of the located effector from its kinematic position, where found.
    pub effector_error_px: Option<f64>,
    /// Frames whose reference shows the task object (the detector finds it there).
    pub object_frames: usize,
    /// Fraction of those where it is found in the frame scored.
    pub object_found: Option<f64>,
    /// Mean distance (px) between the object found here and in the reference frame.
    pub object_error_px: Option<f64>,
    /// Mean distance (px) between the object found here and its true position.
    pub object_true_error_px: Option<f64>,
}

impl Localisation {
    pub fn describe(&self) -> String {
        let pct = |v: Option<f64>| v.map_or("-".into(), |v| format!("{:.1}%", 100.0 * v));
        let px = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2} px"));
        format!(
            "effector found {} at {}, object found {} at {}",
            pct(self.effector_found),
            px(self.effector_error_px),
            pct(self.object_found),
            px(self.object_error_px)
        )
    }
}

impl LocalisationSum {
    /// Scores `frames` (frame `k` is the episode's frame `indices[k]`) against the truth, with
    /// `reference` (the same frames as the dataset stores them) for the object detector.
    pub fn add(
        &mut self,
        truth: &EpisodeTruth,
        indices: &[usize],
        frames: &[Frame],
        reference: &[&Frame],
    ) {
        for ((&t, frame), reference) in indices.iter().zip(frames).zip(reference) {
            self.frames += 1;
            if let Some(found) = locate(frame, &truth.templates[t]).filter(|l| l.found) {
                self.effector_found += 1;
                self.effector_error += found.error(truth.effector[t]);
            }
            let Some((rx, ry)) = centroid(reference, truth.colour) else {
                continue;
            };
            self.object_visible += 1;
            if let Some((x, y)) = centroid(frame, truth.colour) {
                self.object_found += 1;
                self.object_error += (x - rx).hypot(y - ry);
                let (tx, ty) = truth.object[t];
                self.object_true_error += (x - tx).hypot(y - ty);
            }
        }
    }

    /// Adds another sum's frames to this one (e.g. an episode's to a colour's and the whole's).
    pub fn merge(&mut self, other: &LocalisationSum) {
        self.frames += other.frames;
        self.effector_found += other.effector_found;
        self.effector_error += other.effector_error;
        self.object_visible += other.object_visible;
        self.object_found += other.object_found;
        self.object_error += other.object_error;
        self.object_true_error += other.object_true_error;
    }

    pub fn finish(&self) -> Localisation {
        let mean = |sum: f64, n: usize| (n > 0).then(|| sum / n as f64);
        let share = |k: usize, n: usize| (n > 0).then(|| k as f64 / n as f64);
        Localisation {
            frames: self.frames,
            effector_found: share(self.effector_found, self.frames),
            effector_error_px: mean(self.effector_error, self.effector_found),
            object_frames: self.object_visible,
            object_found: share(self.object_found, self.object_visible),
            object_error_px: mean(self.object_error, self.object_found),
            object_true_error_px: mean(self.object_true_error, self.object_found),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sum(
        frames: usize,
        found: usize,
        error: f64,
        visible: usize,
        objects: usize,
    ) -> LocalisationSum {
        LocalisationSum {
            frames,
            effector_found: found,
            effector_error: error,
            object_visible: visible,
            object_found: objects,
            object_error: 0.5 * objects as f64,
            object_true_error: objects as f64,
        }
    }

    #[test]
    fn merged_sums_score_as_their_frames_together() {
        let mut whole = sum(10, 8, 4.0, 6, 3);
        whole.merge(&sum(30, 2, 6.0, 0, 0));
        let l = whole.finish();
        assert_eq!((l.frames, l.object_frames), (40, 6));
        assert_eq!(l.effector_found, Some(10.0 / 40.0));
        // The mean error is over the frames where the effector was found, across both parts.
        assert_eq!(l.effector_error_px, Some(1.0));
        assert_eq!(l.object_found, Some(0.5));
        assert_eq!(l.object_error_px, Some(0.5));
        assert_eq!(l.object_true_error_px, Some(1.0));
        // Nothing found: no error to report, rather than 0 px.
        let empty = sum(5, 0, 0.0, 0, 0).finish();
        assert_eq!((empty.effector_error_px, empty.object_found), (None, None));
    }
}
