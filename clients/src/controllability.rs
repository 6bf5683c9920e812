//! `wmunit eval controllability`: does the world model follow its actions? On held-out episodes
//! of each dataset (one embodiment each), per chunk:
//!
//! - ΔPSNR (Genie's ΔtPSNR): PSNR(truth, rollout with the episode's own actions) − PSNR(truth,
//!   rollout with the next episode's motion re-based on this episode's start pose,
//!   `a′_t = s₀ + a_j,t − s_j,0`, and its states re-based alike);
//! - swap distance against seed distance: PSNR between the own- and swapped-action videos, and
//!   between two seeds with the own actions (actions should move the video more than noise);
//! - effector tracking (tabletop benchmark datasets): the effector located in generated frames
//!   against the path the recorded states give through the kinematics, for own and swapped
//!   actions, with the locator's own score on the dataset's frames;
//! - the task object found in generated frames, and where, per chunk;
//! - with a local checkpoint, the action loss gap: the held-out flow-matching loss with swapped
//!   actions minus the loss with the own ones, at fixed τ values and fixed noise;
//! - with a local checkpoint and `--from-truth τ₀,…`, each chunk regenerated from its own truth
//!   noised to τ₀ (SDEdit) with its own actions: PSNR, effector and objects found, beside the
//!   autoencoder's reconstruction (τ₀ = 1). Where the effector survives a late start and not an
//!   early one, the model loses it deciding where things go; where it is lost even from a late
//!   start, finishing the sample is what erases it.
//!
//! Every statistic is a mean over (episode, chunk) pairs with its 95% confidence interval; the
//! paired ones (ΔPSNR, the gap, seed − swap distance) are means of per-pair differences.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use burn::tensor::{Device, Tensor, TensorData};
use clap::Args;
use serde::{Deserialize, Serialize};
use wmunit_data::rng::Rng;
use wmunit_data::{LeRobotDataset, LoadedEpisode, Registry};
use wmunit_metrics::psnr::psnr_frame;
use wmunit_metrics::summary::{Aggregate, Summary};
use wmunit_model::wm::controllability::rebase;
use wmunit_model::wm::frames::{frames_to_tensor, tensor_to_frames};
use wmunit_model::wm::{ChunkBatch, RolloutSpec, WorldModel};
use wmunit_video::Frame;

use crate::effector_position::{SEARCH, locate};
use crate::generator::Generator;
use crate::object_position::{VisibleFound, VisibleTally, centroid, describe_visible, sighting};
use crate::tabletop_truth::{EpisodeTruth, Tabletop};

/// τ values of the action loss gap (τ = 1 is data): the buckets below 0.5 are where the
/// future is mostly noise and the actions must say where things go.
pub const GAP_TAUS: [f64; 5] = [0.1, 0.3, 0.5, 0.7, 0.9];
/// PSNR of identical frames is infinite; frame PSNRs are capped here so means stay finite.
pub const PSNR_CAP: f64 = 100.0;
/// Effector error counted for a frame where the effector is not found near its true path: one
/// pixel beyond the locator's search window.
pub const MISSED_PX: f64 = SEARCH as f64 + 1.0;

#[derive(Args)]
pub struct ControllabilityArgs {
    /// World-model checkpoint, run in-process (also gives the action loss gap).
    #[arg(long, conflicts_with = "server", required_unless_present = "server")]
    checkpoint: Option<PathBuf>,
    /// A running `wmunit serve` (e.g. http://127.0.0.1:50051).
    #[arg(long)]
    server: Option<String>,
    /// TLS and token for secured servers.
    #[command(flatten)]
    pub connect: crate::connect::ConnectArgs,
    /// Held-out LeRobot datasets, one embodiment each (repeat).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Episodes per dataset (the first N; at least 2, each swapped with the next).
    #[arg(long, default_value_t = 8)]
    episodes: usize,
    /// Chunks per rollout.
    #[arg(long, default_value_t = 3)]
    chunks: usize,
    /// Start every rollout at this frame of its episode instead of the first: with `--chunks 1`,
    /// `--start 16` scores a later chunk given a true frame as context (teacher forcing), to
    /// tell apart a later chunk's own difficulty from the drift of generated context.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Sampler steps (default: the checkpoint's).
    #[arg(long)]
    steps: Option<usize>,
    /// Guidance weight (default: the checkpoint's).
    #[arg(long)]
    guidance: Option<f32>,
    /// With `--checkpoint`: guidance only while τ is below this, the conditional field alone
    /// after (default: the checkpoint's `guidance_until`, 1 = every step).
    #[arg(long)]
    guidance_until: Option<f64>,
    /// Noise seed of the rollouts (the seed-distance rollouts use seed + 1).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Report file (JSON); printed to stdout when absent.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Compute device for `--checkpoint`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// With `--checkpoint`: also regenerate each chunk from its truth noised to each of these
    /// times (comma-separated, in 0..1; 1 is data), scored like the rollouts.
    #[arg(long, value_delimiter = ',')]
    from_truth: Vec<f64>,
}

/// Chunks regenerated from their truth noised to `tau0` (`tau0 = 1`: the autoencoder's
/// reconstruction of the chunk, no DiT).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FromTruth {
    pub tau0: f64,
    /// Against the dataset's frames, per (episode, chunk).
    pub psnr_db: Aggregate,
    pub effector: Option<Tracking>,
    /// Share of the frames showing the task object where it is found.
    pub object_found: Option<f64>,
    /// The same per chunk.
    pub object_found_per_chunk: Vec<Option<f64>>,
    /// Both chunks' frames split by how much of the object the dataset frame shows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub object_by_visible_area: Vec<VisibleFound>,
}

/// A paired difference and the two sides it comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossGap {
    pub tau: f64,
    /// Swapped − own, per chunk.
    pub gap: Aggregate,
    pub own: Aggregate,
    pub swapped: Aggregate,
}

/// Effector tracking in one set of frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tracking {
    /// Share of frames where the locator finds the effector near the true path.
    pub found: f64,
    /// Per frame: the distance from the true path where found, [`MISSED_PX`] where not.
    pub error_px: Aggregate,
    /// Mean distance (px) from the true path over the frames where found only: how exactly the
    /// effector is drawn where it is drawn at all (`error_px` mostly counts the misses).
    #[serde(default)]
    pub found_error_px: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EffectorReport {
    /// The locator on the dataset's own frames (its error floor).
    pub on_truth: Tracking,
    pub own: Tracking,
    pub swapped: Tracking,
    /// own / swapped mean error (the target is at most 1/3).
    pub own_over_swapped: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectChunk {
    /// Frames of this chunk whose dataset frame shows the task object.
    pub frames: usize,
    /// Share of those where it is found in the own-action rollout.
    pub found: Option<f64>,
    /// Mean distance (px) from where the detector finds it in the dataset frame.
    pub error_px: Option<f64>,
    /// The share found, the frames split by how much of the object the dataset frame shows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub by_visible_area: Vec<VisibleFound>,
}

/// The share of the task object's frames where it is found, over all `chunks` together: each
/// chunk weighs by its frames, not equally.
pub fn pooled_found(chunks: &[ObjectChunk]) -> Option<f64> {
    let frames: usize = chunks.iter().map(|c| c.frames).sum();
    let found: f64 = chunks
        .iter()
        .filter_map(|c| c.found.map(|f| f * c.frames as f64))
        .sum();
    (frames > 0).then(|| found / frames as f64)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmbodimentReport {
    pub dataset: String,
    pub embodiment: String,
    pub episodes: usize,
    /// Empty against a server (the loss needs the network itself).
    pub loss_gap: Vec<LossGap>,
    /// Own − swapped PSNR against the truth, over (episode, chunk) pairs.
    pub delta_psnr_db: Aggregate,
    pub delta_psnr_per_chunk_db: Vec<Aggregate>,
    pub psnr_own_db: Aggregate,
    pub psnr_swapped_db: Aggregate,
    /// PSNR between the own- and the swapped-action video.
    pub swap_distance_db: Aggregate,
    /// PSNR between two seeds with the own actions.
    pub seed_distance_db: Aggregate,
    /// Seed distance − swap distance (positive: the actions move the video more than noise).
    pub seed_minus_swap_db: Aggregate,
    pub effector: Option<EffectorReport>,
    pub object_per_chunk: Vec<ObjectChunk>,
    /// The share found over every chunk's object frames together (with `--chunks 2`, the
    /// first-two-chunks row of docs/RESULTS.md); `None` without the benchmark's truth or object
    /// frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_found_pooled: Option<f64>,
    /// `--from-truth`: the autoencoder's reconstruction first, then each τ₀ asked for.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub from_truth: Vec<FromTruth>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllabilityReport {
    pub model: String,
    pub chunks: usize,
    /// The episode frame the rollouts start from (`--start`).
    #[serde(default)]
    pub start: usize,
    pub frames_per_chunk: usize,
    pub seed: u64,
    pub steps: Option<usize>,
    pub guidance: Option<f32>,
    pub embodiments: Vec<EmbodimentReport>,
}

/// One held-out episode as the evaluation needs it.
pub struct Episode {
    pub frames: Vec<Frame>,
    /// `[frames, state_dim]` and `[frames, action_dim]`, the dataset's units.
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    pub truth: Option<EpisodeTruth>,
}

impl Episode {
    /// The episode from frame `start` on, as if it began there.
    pub fn starting_at(self, start: usize) -> Episode {
        let per = |v: &[f32]| v.len() / self.frames.len().max(1);
        let (s, a) = (per(&self.states), per(&self.actions));
        let start = start.min(self.frames.len());
        Episode {
            states: self.states[start * s..].to_vec(),
            actions: self.actions[start * a..].to_vec(),
            frames: self.frames[start..].to_vec(),
            truth: self.truth.map(|t| t.starting_at(start)),
        }
    }
}

/// What the evaluation of one embodiment is given.
pub struct Setup<'a> {
    pub embodiment: &'a str,
    pub state_dim: usize,
    pub action_dim: usize,
    pub horizon: usize,
    pub chunks: usize,
    pub seed: u64,
    pub steps: Option<usize>,
    pub guidance: Option<f32>,
}

impl Setup<'_> {
    /// Per-chunk states `[chunks, S]` and actions `[chunks·horizon, A]` of episode `own` driven
    /// by the motion of episode `by` (re-based on `own`'s start where actions are next states).
    fn drive(&self, own: &Episode, by: &Episode) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
        let (s, a, h) = (self.state_dim, self.action_dim, self.horizon);
        let n = self.chunks * h;
        let states: Vec<f32> = (0..self.chunks)
            .flat_map(|c| by.states[c * h * s..(c * h + 1) * s].to_vec())
            .collect();
        let actions = by.actions[..n * a].to_vec();
        if std::ptr::eq(own, by) || s != a {
            return Ok((states, actions));
        }
        let (start, other) = (&own.states[..s], &by.states[..s]);
        Ok((
            rebase(&states, other, start)?,
            rebase(&actions, other, start)?,
        ))
    }

    fn spec(&self, ep: &Episode, state: Vec<f32>, actions: Vec<f32>, seed: u64) -> RolloutSpec {
        RolloutSpec {
            observation: ep.frames[0].clone(),
            embodiment: self.embodiment.to_string(),
            state,
            actions,
            chunks: self.chunks,
            steps: self.steps,
            guidance: self.guidance,
            seed,
            scene: None,
        }
    }
}

/// Mean capped frame PSNR between two equally long runs of frames.
fn mean_psnr(a: &[Frame], b: &[Frame]) -> f64 {
    let n = a.len().min(b.len()).max(1);
    a.iter()
        .zip(b)
        .map(|(x, y)| psnr_frame(x, y).min(PSNR_CAP))
        .sum::<f64>()
        / n as f64
}

#[derive(Default)]
struct TrackingSum {
    frames: usize,
    found: usize,
    error: Summary,
    found_error: f64,
}

impl TrackingSum {
    fn add(&mut self, frame: &Frame, truth: &EpisodeTruth, t: usize) {
        let template = &truth.templates[t];
        if template.is_empty() {
            return;
        }
        self.frames += 1;
        match locate(frame, template).filter(|l| l.found) {
            Some(l) => {
                self.found += 1;
                let e = l.error(truth.effector[t]).min(MISSED_PX);
                self.error.add(e);
                self.found_error += e;
            }
            None => self.error.add(MISSED_PX),
        }
    }

    fn finish(&self) -> Tracking {
        Tracking {
            found: self.found as f64 / self.frames.max(1) as f64,
            error_px: self.error.aggregate(),
            found_error_px: (self.found > 0).then(|| self.found_error / self.found as f64),
        }
    }
}

#[derive(Default, Clone)]
struct ObjectSum {
    frames: usize,
    found: usize,
    error: f64,
    by_area: VisibleTally,
}

/// Scores generated videos of one embodiment; `generate` runs rollouts (a model in-process, a
/// server, or in tests a constructed "model").
pub fn score_videos(
    setup: &Setup,
    episodes: &[Episode],
    mut generate: impl FnMut(Vec<RolloutSpec>) -> anyhow::Result<Vec<Vec<Frame>>>,
) -> anyhow::Result<EmbodimentReport> {
    let n = episodes.len();
    if n < 2 {
        bail!(
            "{}: at least 2 episodes are needed (each is swapped with the next), got {n}",
            setup.embodiment
        );
    }
    let (h, k) = (setup.horizon, setup.chunks);
    let mut specs = Vec::with_capacity(3 * n);
    for (e, ep) in episodes.iter().enumerate() {
        let partner = &episodes[(e + 1) % n];
        let (s, a) = setup.drive(ep, ep)?;
        specs.push(setup.spec(ep, s.clone(), a.clone(), setup.seed));
        specs.push(setup.spec(ep, s, a, setup.seed + 1));
        let (s, a) = setup.drive(ep, partner)?;
        specs.push(setup.spec(ep, s, a, setup.seed));
    }
    let videos = generate(specs)?;
    if videos.len() != 3 * n || videos.iter().any(|v| v.len() != k * h) {
        bail!(
            "the model returned {} videos of {:?} frames, expected {} of {}",
            videos.len(),
            videos.iter().map(Vec::len).collect::<Vec<_>>(),
            3 * n,
            k * h
        );
    }
    let mut delta = Summary::default();
    let mut per_chunk = vec![Summary::default(); k];
    let (mut own_psnr, mut swap_psnr) = (Summary::default(), Summary::default());
    let (mut swap_dist, mut seed_dist, mut seed_minus_swap) =
        (Summary::default(), Summary::default(), Summary::default());
    let (mut on_truth, mut own_track, mut swap_track) = (
        TrackingSum::default(),
        TrackingSum::default(),
        TrackingSum::default(),
    );
    let mut objects = vec![ObjectSum::default(); k];
    for (e, ep) in episodes.iter().enumerate() {
        let (own, reseeded, swapped) = (&videos[3 * e], &videos[3 * e + 1], &videos[3 * e + 2]);
        for c in 0..k {
            let range = c * h..(c + 1) * h;
            let truth = &ep.frames[1 + c * h..1 + (c + 1) * h];
            let (o, r, s) = (
                &own[range.clone()],
                &reseeded[range.clone()],
                &swapped[range],
            );
            let (po, ps) = (mean_psnr(truth, o), mean_psnr(truth, s));
            own_psnr.add(po);
            swap_psnr.add(ps);
            delta.add(po - ps);
            per_chunk[c].add(po - ps);
            let (ds, dr) = (mean_psnr(o, s), mean_psnr(o, r));
            swap_dist.add(ds);
            seed_dist.add(dr);
            seed_minus_swap.add(dr - ds);
            let Some(t) = &ep.truth else { continue };
            for i in 0..h {
                let f = 1 + c * h + i;
                on_truth.add(&ep.frames[f], t, f);
                own_track.add(&o[i], t, f);
                swap_track.add(&s[i], t, f);
                let (reference, visible) = sighting(&ep.frames[f], t.colour);
                if let Some((rx, ry)) = reference {
                    objects[c].frames += 1;
                    let found = centroid(&o[i], t.colour);
                    if let Some((x, y)) = found {
                        objects[c].found += 1;
                        objects[c].error += (x - rx).hypot(y - ry);
                    }
                    objects[c].by_area.add(visible, found.is_some());
                }
            }
        }
    }
    let with_truth = episodes.iter().any(|e| e.truth.is_some());
    let effector = with_truth.then(|| {
        let (own, swapped) = (own_track.finish(), swap_track.finish());
        EffectorReport {
            on_truth: on_truth.finish(),
            own_over_swapped: own.error_px.mean / swapped.error_px.mean,
            own,
            swapped,
        }
    });
    let object_per_chunk: Vec<ObjectChunk> = if with_truth {
        objects
            .iter()
            .map(|o| ObjectChunk {
                frames: o.frames,
                found: (o.frames > 0).then(|| o.found as f64 / o.frames as f64),
                error_px: (o.found > 0).then(|| o.error / o.found as f64),
                by_visible_area: o.by_area.finish(),
            })
            .collect()
    } else {
        Vec::new()
    };
    Ok(EmbodimentReport {
        dataset: String::new(),
        embodiment: setup.embodiment.to_string(),
        episodes: n,
        loss_gap: Vec::new(),
        delta_psnr_db: delta.aggregate(),
        delta_psnr_per_chunk_db: per_chunk.iter().map(Summary::aggregate).collect(),
        psnr_own_db: own_psnr.aggregate(),
        psnr_swapped_db: swap_psnr.aggregate(),
        swap_distance_db: swap_dist.aggregate(),
        seed_distance_db: seed_dist.aggregate(),
        seed_minus_swap_db: seed_minus_swap.aggregate(),
        effector,
        from_truth: Vec::new(),
        object_found_pooled: pooled_found(&object_per_chunk),
        object_per_chunk,
    })
}

/// The action loss gap of `wm` on every (episode, chunk): the chunk's frames encoded as training
/// sees them, fixed noise per chunk, own against swapped actions at each of [`GAP_TAUS`].
pub fn loss_gaps(
    wm: &WorldModel,
    setup: &Setup,
    episodes: &[Episode],
) -> anyhow::Result<Vec<LossGap>> {
    let (latents, own_chunks, swap_chunks) = chunk_inputs(wm, setup, episodes)?;
    let device = wm.device().clone();
    let noise = future_noise(&latents, setup.seed, "controllability-gap-noise", &device);
    GAP_TAUS
        .iter()
        .map(|&tau| {
            let own = wm.chunk_losses(latents.clone(), &own_chunks, tau, noise.clone())?;
            let swapped = wm.chunk_losses(latents.clone(), &swap_chunks, tau, noise.clone())?;
            let (mut go, mut gs, mut gap) =
                (Summary::default(), Summary::default(), Summary::default());
            for (o, s) in own.iter().zip(&swapped) {
                go.add(*o);
                gs.add(*s);
                gap.add(s - o);
            }
            Ok(LossGap {
                tau,
                gap: gap.aggregate(),
                own: go.aggregate(),
                swapped: gs.aggregate(),
            })
        })
        .collect()
}

/// Fixed standard-normal draws (`seed`, `label`) shaped like the future of `latents
/// [B, 1 + L, C, h, w]`: `[B, L, C, h, w]`.
fn future_noise(latents: &Tensor<5>, seed: u64, label: &str, device: &Device) -> Tensor<5> {
    let [b, t, ch, lh, lw] = latents.dims();
    let mut rng = Rng::derive(seed, label, 0);
    let noise: Vec<f32> = (0..b * (t - 1) * ch * lh * lw)
        .map(|_| rng.normal() as f32)
        .collect();
    Tensor::<5>::from_data(TensorData::new(noise, [b, t - 1, ch, lh, lw]), device)
}

/// Every (episode, chunk)'s latents `[n·k, 1 + L, C, h, w]` (episode-major, its frames encoded
/// as training sees them) and its conditions with the own and with the swapped actions.
fn chunk_inputs(
    wm: &WorldModel,
    setup: &Setup,
    episodes: &[Episode],
) -> anyhow::Result<(Tensor<5>, ChunkBatch, ChunkBatch)> {
    let n = episodes.len();
    let (h, k) = (setup.horizon, setup.chunks);
    let norm = wm.normalizer(setup.embodiment)?;
    let g = wm.autoencoder.temporal_factor();
    let device = wm.device().clone();
    let mut own_chunks = ChunkBatch::new(h, g);
    let mut swap_chunks = ChunkBatch::new(h, g);
    let mut latents: Vec<Tensor<5>> = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        let (so, ao) = setup.drive(ep, ep)?;
        let (ss, asw) = setup.drive(ep, &episodes[(e + 1) % n])?;
        let (a, s) = (setup.action_dim, setup.state_dim);
        for c in 0..k {
            let clip: Vec<&Frame> = ep.frames[c * h..=(c + 1) * h].iter().collect();
            latents.push(
                wm.autoencoder
                    .encode(frames_to_tensor(&clip, &device).unsqueeze_dim(0)),
            );
            for (batch, states, actions) in
                [(&mut own_chunks, &so, &ao), (&mut swap_chunks, &ss, &asw)]
            {
                let (state, acts) = wm.unify(
                    norm,
                    &states[c * s..(c + 1) * s],
                    &actions[c * h * a..(c + 1) * h * a],
                )?;
                batch.push(&acts, &state, norm.embodiment_id);
            }
        }
    }
    Ok((Tensor::cat(latents, 0), own_chunks, swap_chunks))
}

/// `--from-truth`: every (episode, chunk) regenerated from its truth noised to each `tau0` (and
/// decoded as it is, τ₀ = 1, first), scored against the dataset's frames.
pub fn from_truth(
    wm: &WorldModel,
    setup: &Setup,
    episodes: &[Episode],
    taus: &[f64],
) -> anyhow::Result<Vec<FromTruth>> {
    if let Some(t) = taus.iter().find(|t| !(0.0..1.0).contains(*t)) {
        bail!("--from-truth: expected times in 0..1 (1 is the data itself), got {t}");
    }
    let (h, k) = (setup.horizon, setup.chunks);
    let (latents, own_chunks, _) = chunk_inputs(wm, setup, episodes)?;
    let device = wm.device().clone();
    let [_, t, ch, lh, lw] = latents.dims();
    let noise = future_noise(
        &latents,
        setup.seed,
        "controllability-from-truth-noise",
        &device,
    );
    std::iter::once(1.0)
        .chain(taus.iter().copied())
        .map(|tau0| {
            let regenerated =
                wm.regenerate_chunks(latents.clone(), &own_chunks, tau0, noise.clone())?;
            let (mut psnr, mut track) = (Summary::default(), TrackingSum::default());
            let mut objects = vec![ObjectSum::default(); k];
            for (e, ep) in episodes.iter().enumerate() {
                for (c, chunk_objects) in objects.iter_mut().enumerate() {
                    let z =
                        regenerated
                            .clone()
                            .narrow(0, e * k + c, 1)
                            .reshape([t - 1, ch, lh, lw]);
                    let frames = tensor_to_frames(wm.autoencoder.decode_frames(z))?;
                    let truth = &ep.frames[1 + c * h..1 + (c + 1) * h];
                    psnr.add(mean_psnr(truth, &frames));
                    let Some(tt) = &ep.truth else { continue };
                    for (i, frame) in frames.iter().enumerate() {
                        let f = 1 + c * h + i;
                        track.add(frame, tt, f);
                        let (reference, visible) = sighting(&ep.frames[f], tt.colour);
                        if reference.is_some() {
                            chunk_objects.frames += 1;
                            let found = centroid(frame, tt.colour).is_some();
                            chunk_objects.found += usize::from(found);
                            chunk_objects.by_area.add(visible, found);
                        }
                    }
                }
            }
            let with_truth = episodes.iter().any(|e| e.truth.is_some());
            let share =
                |found: usize, frames: usize| (frames > 0).then(|| found as f64 / frames as f64);
            Ok(FromTruth {
                tau0,
                psnr_db: psnr.aggregate(),
                effector: with_truth.then(|| track.finish()),
                object_found: share(
                    objects.iter().map(|o| o.found).sum(),
                    objects.iter().map(|o| o.frames).sum(),
                ),
                object_found_per_chunk: objects.iter().map(|o| share(o.found, o.frames)).collect(),
                object_by_visible_area: if with_truth {
                    let mut all = VisibleTally::default();
                    objects.iter().for_each(|o| all.merge(&o.by_area));
                    all.finish()
                } else {
                    Vec::new()
                },
            })
        })
        .collect()
}

/// The first `n` episodes of a dataset, each checked to be long enough for the rollouts.
fn load_episodes(
    path: &Path,
    n: usize,
    start: usize,
    need_frames: usize,
) -> anyhow::Result<(String, Vec<Episode>)> {
    let ds = LeRobotDataset::open(path)?;
    let robot = ds.info.robot_type.clone().unwrap_or_default();
    let embodiment = Registry::builtin()
        .resolve(&robot)
        .with_context(|| format!("{}: robot_type `{robot}`", path.display()))?
        .name
        .clone();
    let tabletop = Tabletop::open(path)?;
    let key = ds.first_video_key()?;
    let count = ds.episodes.len().min(n);
    let mut out = Vec::with_capacity(count);
    for meta in ds.episodes.iter().take(count) {
        let ep = LoadedEpisode::load(&ds, meta.episode_index, &key)?;
        if ep.frames.len() < start + need_frames {
            bail!(
                "{}: episode {} has {} frames; --start {start} --chunks needs {} (the start, the \
                 first frame and the chunks' frames)",
                path.display(),
                ep.episode.index,
                ep.frames.len(),
                start + need_frames
            );
        }
        let truth = match &tabletop {
            Some(t) => Some(t.truth(ep.episode.index, &ep.episode.state)?),
            None => None,
        };
        out.push(
            Episode {
                states: ep.episode.state.clone(),
                actions: ep.episode.action.clone(),
                frames: ep.frames,
                truth,
            }
            .starting_at(start),
        );
    }
    Ok((embodiment, out))
}

pub fn run(args: ControllabilityArgs) -> anyhow::Result<()> {
    if args.episodes < 2 || args.chunks == 0 {
        bail!("--episodes must be at least 2 and --chunks positive");
    }
    let (mut generator, model) = match (&args.checkpoint, &args.server) {
        (Some(dir), _) => {
            let device = crate::device::device(&args.device)?;
            let mut wm = WorldModel::load(dir, &device)
                .with_context(|| format!("--checkpoint {}", dir.display()))?;
            if let Some(until) = args.guidance_until {
                if !(until > 0.0 && until <= 1.0) {
                    bail!("--guidance-until: expected a time in (0, 1], got {until}");
                }
                wm.config.guidance_until = until;
            }
            (Generator::Local(Box::new(wm)), dir.display().to_string())
        }
        (None, Some(url)) => (
            Generator::remote(url, &args.connect.resolve()?)?,
            url.clone(),
        ),
        (None, None) => bail!("give --checkpoint or --server"),
    };
    if args.guidance_until.is_some() && !matches!(generator, Generator::Local(_)) {
        bail!("--guidance-until needs --checkpoint: a server samples with its checkpoint's");
    }
    if !args.from_truth.is_empty() && !matches!(generator, Generator::Local(_)) {
        bail!("--from-truth needs --checkpoint: it runs the network on noised true latents");
    }
    let info = generator.info()?;
    let horizon = info.horizon;
    let mut report = ControllabilityReport {
        model,
        chunks: args.chunks,
        start: args.start,
        frames_per_chunk: horizon,
        seed: args.seed,
        steps: args.steps,
        guidance: args.guidance,
        embodiments: Vec::new(),
    };
    for path in &args.data {
        let (embodiment, episodes) =
            load_episodes(path, args.episodes, args.start, 1 + args.chunks * horizon)?;
        let e = generator.embodiment(&embodiment).with_context(|| {
            format!(
                "{}: the model does not serve its embodiment",
                path.display()
            )
        })?;
        if let Some(f) = episodes.first().and_then(|e| e.frames.first()) {
            let (w, h) = f.dimensions();
            if (w as usize, h as usize) != (info.width, info.height) {
                bail!(
                    "{}: frames are {w}x{h}, the model generates {}x{}",
                    path.display(),
                    info.width,
                    info.height
                );
            }
        }
        let setup = Setup {
            embodiment: &embodiment,
            state_dim: e.0,
            action_dim: e.1,
            horizon,
            chunks: args.chunks,
            seed: args.seed,
            steps: args.steps,
            guidance: args.guidance,
        };
        eprintln!(
            "{}: {} episodes × {} chunks of {embodiment}",
            path.display(),
            episodes.len(),
            args.chunks
        );
        let mut r = score_videos(&setup, &episodes, |specs| generator.rollout(specs))?;
        if let Generator::Local(wm) = &generator {
            r.loss_gap = loss_gaps(wm, &setup, &episodes)?;
            if !args.from_truth.is_empty() {
                r.from_truth = from_truth(wm, &setup, &episodes, &args.from_truth)?;
            }
        }
        r.dataset = path.display().to_string();
        print_summary(&r);
        report.embodiments.push(r);
    }
    let json = serde_json::to_string_pretty(&report)? + "\n";
    match &args.out {
        Some(p) => crate::write_atomic(p, json.as_bytes())?,
        None => print!("{json}"),
    }
    Ok(())
}

fn print_summary(r: &EmbodimentReport) {
    let s = |a: &Aggregate| format!("{:.2} ± {:.2}", a.mean, a.ci95);
    eprintln!("  {}", r.embodiment);
    for g in &r.loss_gap {
        eprintln!(
            "    loss gap at τ {:.1}: {:.5} ± {:.5} (own {:.4}, swapped {:.4})",
            g.tau, g.gap.mean, g.gap.ci95, g.own.mean, g.swapped.mean
        );
    }
    eprintln!(
        "    ΔPSNR own − swapped {} dB (own {} dB, swapped {} dB)",
        s(&r.delta_psnr_db),
        s(&r.psnr_own_db),
        s(&r.psnr_swapped_db)
    );
    eprintln!(
        "    swap distance {} dB, seed distance {} dB, seed − swap {} dB",
        s(&r.swap_distance_db),
        s(&r.seed_distance_db),
        s(&r.seed_minus_swap_db)
    );
    let px = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2} px"));
    if let Some(e) = &r.effector {
        eprintln!(
            "    effector error: own {} px (found {:.1}%, {} where found), swapped {} px (found {:.1}%, {} where found), ratio {:.2}; locator on the dataset's frames {} px (found {:.1}%)",
            s(&e.own.error_px),
            100.0 * e.own.found,
            px(e.own.found_error_px),
            s(&e.swapped.error_px),
            100.0 * e.swapped.found,
            px(e.swapped.found_error_px),
            e.own_over_swapped,
            s(&e.on_truth.error_px),
            100.0 * e.on_truth.found
        );
    }
    for (c, o) in r.object_per_chunk.iter().enumerate() {
        eprintln!(
            "    chunk {c}: object found {} of {} frames, {}; by its pixels in the dataset frame: {}",
            o.found.map_or("-".into(), |f| format!("{:.1}%", 100.0 * f)),
            o.frames,
            o.error_px.map_or("-".into(), |e| format!("{e:.2} px")),
            describe_visible(&o.by_visible_area)
        );
    }
    if let Some(p) = r.object_found_pooled {
        let frames: usize = r.object_per_chunk.iter().map(|o| o.frames).sum();
        eprintln!(
            "    chunks 0-{} together: object found {:.1}% of {frames} frames",
            r.object_per_chunk.len() - 1,
            100.0 * p
        );
    }
    for f in &r.from_truth {
        let what = if f.tau0 >= 1.0 {
            "the autoencoder alone (τ₀ 1)".to_string()
        } else {
            format!("regenerated from the truth at τ₀ {}", f.tau0)
        };
        let pct = |o: Option<f64>| o.map_or("-".into(), |o| format!("{:.1}%", 100.0 * o));
        let chunks: Vec<String> = f.object_found_per_chunk.iter().map(|o| pct(*o)).collect();
        eprintln!(
            "    {what}: PSNR {:.2} ± {:.2} dB, effector found {}, object found {} (per chunk {}; by its pixels in the dataset frame: {})",
            f.psnr_db.mean,
            f.psnr_db.ci95,
            pct(f.effector.as_ref().map(|e| e.found)),
            pct(f.object_found),
            chunks.join(" / "),
            describe_visible(&f.object_by_visible_area)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-dimensional world: the state is a dot's column, each action the next column.
    fn dot_frame(x: f32) -> Frame {
        Frame::from_fn(16, 16, |px, _| {
            let d = (px as f32 - x).abs();
            let v = (255.0 * (1.0 - d / 2.0).max(0.0)) as u8;
            image::Rgb([v, v / 2, 255 - v])
        })
    }

    fn episode(start: f32, speed: f32, len: usize) -> Episode {
        let pos: Vec<f32> = (0..len).map(|t| start + speed * t as f32).collect();
        Episode {
            frames: pos.iter().map(|&p| dot_frame(p)).collect(),
            states: pos.clone(),
            actions: (0..len).map(|t| start + speed * (t + 1) as f32).collect(),
            truth: None,
        }
    }

    /// The true simulator: renders the dot where the actions put it.
    fn simulate(specs: Vec<RolloutSpec>) -> anyhow::Result<Vec<Vec<Frame>>> {
        Ok(specs
            .iter()
            .map(|s| s.actions.iter().map(|&a| dot_frame(a)).collect())
            .collect())
    }

    fn setup() -> Setup<'static> {
        Setup {
            embodiment: "dot",
            state_dim: 1,
            action_dim: 1,
            horizon: 4,
            chunks: 2,
            seed: 0,
            steps: None,
            guidance: None,
        }
    }

    fn episodes() -> Vec<Episode> {
        vec![
            episode(3.0, 0.8, 9),
            episode(12.0, -0.9, 9),
            episode(6.0, 0.3, 9),
        ]
    }

    #[test]
    fn the_true_simulator_scores_the_maximum_and_a_copying_model_zero() {
        let eps = episodes();
        let oracle = score_videos(&setup(), &eps, simulate).unwrap();
        assert_eq!(oracle.psnr_own_db.mean, PSNR_CAP);
        assert!(
            oracle.delta_psnr_db.mean > 50.0,
            "{:?}",
            oracle.delta_psnr_db
        );
        assert!(oracle.delta_psnr_db.mean - oracle.delta_psnr_db.ci95 > 0.0);
        // Deterministic: the seeds agree, the swap moves the video.
        assert_eq!(oracle.seed_distance_db.mean, PSNR_CAP);
        assert!(oracle.seed_minus_swap_db.mean > 50.0);

        // A model that ignores its actions and repeats the observation.
        let copy = score_videos(&setup(), &eps, |specs| {
            Ok(specs
                .iter()
                .map(|s| vec![s.observation.clone(); 8])
                .collect())
        })
        .unwrap();
        assert_eq!(copy.delta_psnr_db.mean, 0.0);
        assert_eq!(copy.seed_minus_swap_db.mean, 0.0);
        assert!(copy.effector.is_none() && copy.object_per_chunk.is_empty());
        assert_eq!(copy.object_found_pooled, None);
    }

    #[test]
    fn the_pooled_object_share_weighs_each_chunk_by_its_frames() {
        let chunk = |frames, found| ObjectChunk {
            frames,
            found,
            error_px: None,
            by_visible_area: Vec::new(),
        };
        // 9 of 10 frames found in the first chunk, 1 of 30 in the second: 10 of 40, not the
        // mean of 90% and 3.3%.
        let pooled = pooled_found(&[chunk(10, Some(0.9)), chunk(30, Some(1.0 / 30.0))]).unwrap();
        assert!((pooled - 0.25).abs() < 1e-12, "{pooled}");
        // A chunk without object frames adds nothing; none at all gives no share.
        assert_eq!(
            pooled_found(&[chunk(4, Some(0.5)), chunk(0, None)]),
            Some(0.5)
        );
        assert_eq!(pooled_found(&[chunk(0, None)]), None);
        assert_eq!(pooled_found(&[]), None);
    }

    #[test]
    fn swapped_motion_keeps_the_start_and_takes_the_others_steps() {
        let eps = episodes();
        let (states, actions) = setup().drive(&eps[0], &eps[1]).unwrap();
        // Episode 1 moves by −0.9 per step from 12; re-based on episode 0's start 3.
        assert!((actions[0] - (3.0 - 0.9)).abs() < 1e-5, "{actions:?}");
        assert!((states[1] - (3.0 - 0.9 * 4.0)).abs() < 1e-5, "{states:?}");
        let (s, a) = setup().drive(&eps[0], &eps[0]).unwrap();
        assert_eq!(
            (s, a),
            (vec![3.0, 3.0 + 0.8 * 4.0], eps[0].actions[..8].to_vec())
        );
    }

    #[test]
    fn an_episode_from_a_later_frame_starts_there() {
        let ep = episode(3.0, 0.8, 9).starting_at(4);
        assert_eq!(ep.frames.len(), 5);
        assert_eq!(ep.frames[0], dot_frame(3.0 + 0.8 * 4.0));
        assert_eq!(ep.states, episode(3.0, 0.8, 9).states[4..].to_vec());
        assert_eq!(ep.actions[0], 3.0 + 0.8 * 5.0);
        // The later start is an episode like any other: the simulator still scores the maximum.
        let eps: Vec<Episode> = episodes()
            .into_iter()
            .map(|e| Episode {
                frames: (0..13).map(|t| dot_frame(e.states[0] + t as f32)).collect(),
                states: (0..13).map(|t| e.states[0] + t as f32).collect(),
                actions: (0..13).map(|t| e.states[0] + (t + 1) as f32).collect(),
                truth: None,
            })
            .map(|e| e.starting_at(4))
            .collect();
        let oracle = score_videos(&setup(), &eps, simulate).unwrap();
        assert_eq!(oracle.psnr_own_db.mean, PSNR_CAP);
    }

    #[test]
    fn too_few_episodes_or_wrong_lengths_are_refused() {
        let eps = episodes();
        let e = score_videos(&setup(), &eps[..1], |_| Ok(Vec::new())).unwrap_err();
        assert!(e.to_string().contains("at least 2 episodes"), "{e}");
        let e = score_videos(&setup(), &eps, |specs| {
            Ok(specs
                .iter()
                .map(|s| vec![s.observation.clone(); 3])
                .collect())
        })
        .unwrap_err();
        assert!(e.to_string().contains("expected 9 of 8"), "{e}");
    }

    /// `--from-truth` on a tiny model: the autoencoder's own reconstruction comes first and
    /// scores what decoding the chunk's true latents scores, then each τ₀ asked for; times
    /// outside 0..1 are refused.
    #[test]
    fn regenerating_from_the_truth_starts_with_the_autoencoder() {
        use burn::tensor::Device;
        use wmunit_model::wm::CondMode;
        use wmunit_model::wm::tiny::tiny_model;
        let wm = tiny_model(CondMode::Raw, &Device::flex()).unwrap();
        let info = wm.info().clone();
        let e = info
            .embodiments
            .iter()
            .find(|e| e.name == "tabletop_human")
            .unwrap();
        let h = info.horizon;
        let frame = |t: usize| {
            Frame::from_fn(32, 32, |x, y| {
                image::Rgb([(x * 8) as u8, (y * 8 + t as u32 * 5) as u8, 90])
            })
        };
        let len = h + 1;
        let eps: Vec<Episode> = (0..2)
            .map(|k| Episode {
                frames: (0..len).map(|t| frame(t + k)).collect(),
                states: vec![0.1 * k as f32; len * e.state_dim],
                actions: vec![0.2; len * e.action_dim],
                truth: None,
            })
            .collect();
        let setup = Setup {
            embodiment: "tabletop_human",
            state_dim: e.state_dim,
            action_dim: e.action_dim,
            horizon: h,
            chunks: 1,
            seed: 0,
            steps: None,
            guidance: None,
        };
        let rows = from_truth(&wm, &setup, &eps, &[0.5]).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.tau0).collect::<Vec<_>>(),
            vec![1.0, 0.5]
        );
        let device = wm.device().clone();
        let mut direct = Summary::default();
        for ep in &eps {
            let clip: Vec<&Frame> = ep.frames.iter().collect();
            let z = wm
                .autoencoder
                .encode(frames_to_tensor(&clip, &device).unsqueeze_dim(0));
            let [_, t, c, lh, lw] = z.dims();
            let future = z.narrow(1, 1, t - 1).reshape([t - 1, c, lh, lw]);
            let frames = tensor_to_frames(wm.autoencoder.decode_frames(future)).unwrap();
            direct.add(mean_psnr(&ep.frames[1..], &frames));
        }
        assert!((rows[0].psnr_db.mean - direct.aggregate().mean).abs() < 1e-9);
        assert_ne!(rows[1].psnr_db.mean, rows[0].psnr_db.mean);
        for bad in [1.0, -0.1, f64::NAN] {
            let err = from_truth(&wm, &setup, &eps, &[bad]).unwrap_err();
            assert!(err.to_string().contains("--from-truth"), "{err}");
        }
    }
}
