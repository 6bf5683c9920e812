//! `wmunit autoencoder eval`: what an autoencoder keeps of held-out episodes, per dataset
//! (embodiment). Each episode's first `1 + k·T` frames (up to `--frames`) are coded as rollouts
//! code them and scored against the dataset's frames:
//! - full-frame PSNR, SSIM (Gaussian RGB) and LPIPS (AlexNet), per episode;
//! - moving-region PSNR, pooled over an episode's effector and object pixels: exact masks from
//!   the benchmark's renderer, or for other datasets the pixels more than 24 levels from the
//!   episode's per-pixel temporal median;
//! - benchmark datasets: the effector located in each reconstruction against its kinematic
//!   position, and the task object's detector on it against the same detector on the dataset
//!   frame. Both locators are validated first on the dataset's own frames (their own error),
//!   and the effector's also on frames of the same episode where the effector is elsewhere (at
//!   least `SEARCH + 6` px away: how often it finds an effector that is not there). The
//!   reconstruction's locators are also reported per task-object colour, since the detector
//!   reads the paint's hue and a colour the autoencoder shifts is missed in every frame.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::bail;
use clap::Args;
use serde::Serialize;
use wmunit_data::tabletop::COLOURS;
use wmunit_data::{LeRobotDataset, LoadedEpisode};
use wmunit_metrics::lpips::Lpips;
use wmunit_metrics::region::{self, Mask};
use wmunit_metrics::ssim::SsimVariant;
use wmunit_metrics::summary::{Aggregate, Summary};
use wmunit_model::wm::{Autoencoder, codec};
use wmunit_video::Frame;

use crate::effector_position::{SEARCH, locate};
use crate::object_position::{
    VisibleFound, VisibleTally, centroid, describe_visible, paint_pixels,
};
use crate::tabletop_truth::{EpisodeTruth, Localisation, LocalisationSum, Tabletop};

#[derive(Args)]
pub struct AutoencoderEvalArgs {
    /// Autoencoder checkpoint (`config.json` + `model.safetensors`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Held-out LeRobot datasets (repeat: one report section each), e.g. the test splits.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Episodes per dataset (the first ones).
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Frames per episode at most (the longest `1 + k·T` prefix; 41 = the first frame and ten
    /// rollout chunks of 4).
    #[arg(long, default_value_t = 41)]
    frames: usize,
    /// Skip LPIPS (the slowest part).
    #[arg(long)]
    no_lpips: bool,
    #[arg(long)]
    out: Option<PathBuf>,
    /// A PNG of the first episode of each dataset: ground truth above reconstruction.
    #[arg(long)]
    picture: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
pub struct DatasetReport {
    pub data: String,
    pub embodiment: String,
    pub episodes: usize,
    pub frames: usize,
    /// Per-episode means, aggregated over episodes.
    pub psnr_db: Aggregate,
    pub ssim: Aggregate,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lpips: Option<Aggregate>,
    pub moving_psnr_db: Aggregate,
    /// `exact` (the benchmark's renderer) or `temporal-median`.
    pub moving_mask: &'static str,
    /// Share of the pixels in the moving region.
    pub moving_share: f64,
    /// Benchmark datasets: PSNR of the dataset's frames against the renderer's clean frames (what
    /// the dataset's video coding already lost).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dataset_vs_render_psnr_db: Option<Aggregate>,
    /// Benchmark datasets: the locators on the reconstructions.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reconstruction: Option<Localisation>,
    /// Benchmark datasets: the locators on the reconstructions of the episodes whose task
    /// object has each colour (`object_frames` counts that colour's visible frames).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reconstruction_by_colour: Option<BTreeMap<String, Localisation>>,
    /// Benchmark datasets: the locators on the reconstructions of the frames where the task
    /// object moves (`moving`: its true position more than `OBJECT_MOVING_PX` from the previous
    /// or the next frame's) and where it is still, since a group of frames coded together smears
    /// what moves within it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reconstruction_by_motion: Option<BTreeMap<String, Localisation>>,
    /// Benchmark datasets: the task object found in the reconstructions, its frames split by
    /// how many of its pixels the detector sees in the dataset frame (`VISIBLE_BUCKETS`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reconstruction_by_visible_area: Option<Vec<VisibleFound>>,
    /// The same locators on the dataset's own frames (their own error).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub locators_on_truth: Option<Localisation>,
    /// Share of (template, frame) pairs whose effector is elsewhere in which the effector
    /// locator still finds a match (false positives).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub effector_found_elsewhere: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub checkpoint: String,
    pub spatial_factor: usize,
    pub temporal_factor: usize,
    pub latent_channels: usize,
    /// Pixels per latent value (compression ratio of a group).
    pub compression: f64,
    pub datasets: Vec<DatasetReport>,
    pub seconds: f64,
}

struct Scored {
    frames: Vec<Frame>,
    reconstruction: Vec<Frame>,
}

pub fn run(args: AutoencoderEvalArgs) -> anyhow::Result<()> {
    if args.episodes == 0 || args.frames == 0 {
        bail!("--episodes and --frames must be positive");
    }
    let started = Instant::now();
    let device = crate::device::device("cpu")?;
    let ae = Autoencoder::load(&args.checkpoint, &device)?;
    let lpips = if args.no_lpips {
        None
    } else {
        Some(Lpips::new(&wmunit_metrics::default_device())?)
    };
    let mut sections = Vec::new();
    let mut picture_rows: Vec<(Vec<Frame>, Vec<Frame>)> = Vec::new();
    for path in &args.data {
        let (section, first) = evaluate_dataset(&ae, path, &args, lpips.as_ref(), &device)?;
        eprintln!("{}", describe(&section));
        sections.push(section);
        picture_rows.push((first.frames, first.reconstruction));
    }
    let c = &ae.config;
    let f = c.spatial_factor();
    let report = Report {
        checkpoint: args.checkpoint.display().to_string(),
        spatial_factor: f,
        temporal_factor: c.temporal_factor,
        latent_channels: c.latent_channels,
        compression: (3 * f * f * c.temporal_factor) as f64 / c.latent_channels as f64,
        datasets: sections,
        seconds: started.elapsed().as_secs_f64(),
    };
    if let Some(out) = &args.out {
        crate::write_atomic(out, serde_json::to_string_pretty(&report)?.as_bytes())?;
        eprintln!("wrote {}", out.display());
    }
    if let Some(png) = &args.picture {
        write_picture(png, &picture_rows)?;
        eprintln!("wrote {}", png.display());
    }
    Ok(())
}

fn describe(s: &DatasetReport) -> String {
    let mut line = format!(
        "{} ({}, {} episodes, {} frames): PSNR {:.2} ± {:.2} dB, SSIM {:.4}, {}moving-region PSNR {:.2} ± {:.2} dB ({} masks, {:.1}% of pixels)",
        s.data,
        s.embodiment,
        s.episodes,
        s.frames,
        s.psnr_db.mean,
        s.psnr_db.ci95,
        s.ssim.mean,
        s.lpips
            .map(|l| format!("LPIPS {:.4}, ", l.mean))
            .unwrap_or_default(),
        s.moving_psnr_db.mean,
        s.moving_psnr_db.ci95,
        s.moving_mask,
        100.0 * s.moving_share
    );
    if let (Some(r), Some(t)) = (&s.reconstruction, &s.locators_on_truth) {
        if let Some(c) = &s.dataset_vs_render_psnr_db {
            line += &format!("\n  dataset frames vs clean renders: PSNR {:.2} dB", c.mean);
        }
        line += &format!(
            "\n  reconstruction: {}\n  locators on the dataset's frames: {}{}",
            r.describe(),
            t.describe(),
            s.effector_found_elsewhere
                .map(|v| format!("; effector found where it is not in {:.1}%", 100.0 * v))
                .unwrap_or_default()
        );
        if let Some(by) = &s.reconstruction_by_colour {
            line += &objects_found("by colour", by, 0);
        }
        if let Some(by) = &s.reconstruction_by_motion {
            line += &objects_found("moving or still", by, 1);
        }
        if let Some(by) = &s.reconstruction_by_visible_area {
            line += &format!(
                "\n  task object found, by its pixels in the dataset frame: {}",
                describe_visible(by)
            );
        }
    }
    line
}

/// A report line of the task object found in each part of the frames (`decimals` in the
/// percentages).
fn objects_found(parts: &str, by: &BTreeMap<String, Localisation>, decimals: usize) -> String {
    let pct = |v: Option<f64>| v.map_or("-".into(), |v| format!("{:.decimals$}%", 100.0 * v));
    let each: Vec<String> = by
        .iter()
        .map(|(name, l)| format!("{name} {} of {}", pct(l.object_found), l.object_frames))
        .collect();
    format!("\n  task object found, {parts}: {}", each.join(", "))
}

fn evaluate_dataset(
    ae: &Autoencoder,
    path: &Path,
    args: &AutoencoderEvalArgs,
    lpips: Option<&Lpips>,
    device: &burn::tensor::Device,
) -> anyhow::Result<(DatasetReport, Scored)> {
    let ds = LeRobotDataset::open(path)?;
    let tabletop = Tabletop::open(path)?;
    let n = ds.len().min(args.episodes);
    if n == 0 {
        bail!("{}: no episodes", path.display());
    }
    let key = ds.first_video_key()?;
    let (mut psnr, mut ssim, mut lp, mut moving) = (
        Summary::default(),
        Summary::default(),
        Summary::default(),
        Summary::default(),
    );
    let (mut recon_loc, mut truth_loc) = (LocalisationSum::default(), LocalisationSum::default());
    let mut by_colour: BTreeMap<String, LocalisationSum> = BTreeMap::new();
    let (mut moving_loc, mut still_loc) = (LocalisationSum::default(), LocalisationSum::default());
    let mut by_area = VisibleTally::default();
    let (mut elsewhere_found, mut elsewhere_frames) = (0usize, 0usize);
    let mut coding = Summary::default();
    let (mut masked, mut pixels, mut frames_total) = (0usize, 0usize, 0usize);
    let mut first = None;
    let mut embodiment = ds.info.robot_type.clone().unwrap_or_default();
    for i in 0..n {
        let ep = LoadedEpisode::load(&ds, i, &key)?;
        let len = codec::codable_len(ae, ep.frames.len().min(args.frames));
        let frames = ep.frames[..len].to_vec();
        let reconstruction = codec::reconstruct(ae, &frames, device)
            .map_err(|e| anyhow::anyhow!("{} episode {i}: {e}", path.display()))?;
        let truth: Option<EpisodeTruth> = match &tabletop {
            Some(t) => Some(t.truth(ep.episode.index, &ep.episode.state)?),
            None => None,
        };
        let masks: Vec<Mask> = match &truth {
            Some(t) => (0..len).map(|k| t.moving_mask(k)).collect(),
            None => {
                let median = region::temporal_median(&ep.frames);
                region::moving_masks(&frames, &median, region::MOVING_THRESHOLD)
            }
        };
        let (mut p, mut s, mut sse, mut values) = (0.0, 0.0, 0u64, 0u64);
        for ((a, b), m) in frames.iter().zip(&reconstruction).zip(&masks) {
            p += wmunit_metrics::psnr::psnr_frame(a, b).min(100.0);
            s += wmunit_metrics::ssim::ssim_frame(a, b, SsimVariant::Gaussian)?;
            let (e, v) = region::masked_sse(a, b, m);
            sse += e;
            values += v;
            masked += m.count();
            pixels += m.bits.len();
        }
        frames_total += len;
        psnr.add(p / len as f64);
        ssim.add(s / len as f64);
        if values > 0 {
            moving.add(region::psnr_from_sse(sse, values).min(100.0));
        }
        if let Some(l) = lpips {
            let v = l.frames(&frames, &reconstruction)?;
            lp.add(v.iter().sum::<f64>() / v.len() as f64);
        }
        if let Some(t) = &truth {
            embodiment = t.kind.name().to_string();
            let p: f64 = frames
                .iter()
                .zip(&t.clean)
                .map(|(a, b)| wmunit_metrics::psnr::psnr_frame(a, b).min(100.0))
                .sum();
            coding.add(p / len as f64);
            let indices: Vec<usize> = (0..len).collect();
            let refs: Vec<&Frame> = frames.iter().collect();
            // The locators run once per frame, on the moving and the still frames apart; the
            // episode's sums go to the whole, its colour and its motion class.
            let (moving_frames, still_frames): (Vec<usize>, Vec<usize>) =
                indices.iter().partition(|&&k| object_moves(&t.object, k));
            let pick = |ks: &[usize]| -> (Vec<Frame>, Vec<&Frame>) {
                (
                    ks.iter().map(|&k| reconstruction[k].clone()).collect(),
                    ks.iter().map(|&k| &frames[k]).collect(),
                )
            };
            let mut episode_loc = LocalisationSum::default();
            for (ks, sum) in [
                (&moving_frames, &mut moving_loc),
                (&still_frames, &mut still_loc),
            ] {
                let (recon, refs) = pick(ks);
                let mut part = LocalisationSum::default();
                part.add(t, ks, &recon, &refs);
                sum.merge(&part);
                episode_loc.merge(&part);
            }
            for k in 0..len {
                by_area.add(
                    paint_pixels(&frames[k], t.colour),
                    centroid(&reconstruction[k], t.colour).is_some(),
                );
            }
            recon_loc.merge(&episode_loc);
            by_colour
                .entry(colour_name(t.colour))
                .or_default()
                .merge(&episode_loc);
            truth_loc.add(t, &indices, &frames, &refs);
            // Negatives: template k on the frame farthest in time whose effector is out of the
            // search window's reach.
            let far = f64::from(SEARCH) + 6.0;
            for k in 0..len {
                let (x, y) = t.effector[k];
                let other = (0..len)
                    .filter(|&j| {
                        let (u, v) = t.effector[j];
                        (u - x).hypot(v - y) >= far
                    })
                    .max_by_key(|&j| j.abs_diff(k));
                if let Some(j) = other
                    && let Some(l) = locate(&frames[j], &t.templates[k])
                {
                    elsewhere_frames += 1;
                    elsewhere_found += usize::from(l.found);
                }
            }
        }
        if first.is_none() {
            first = Some(Scored {
                frames,
                reconstruction,
            });
        }
    }
    let section = DatasetReport {
        data: path.display().to_string(),
        embodiment,
        episodes: n,
        frames: frames_total,
        psnr_db: psnr.aggregate(),
        ssim: ssim.aggregate(),
        lpips: lpips.map(|_| lp.aggregate()),
        moving_psnr_db: moving.aggregate(),
        moving_mask: if tabletop.is_some() {
            "exact"
        } else {
            "temporal-median"
        },
        moving_share: masked as f64 / pixels.max(1) as f64,
        dataset_vs_render_psnr_db: tabletop.as_ref().map(|_| coding.aggregate()),
        reconstruction: tabletop.as_ref().map(|_| recon_loc.finish()),
        reconstruction_by_colour: tabletop.as_ref().map(|_| {
            by_colour
                .iter()
                .map(|(name, sum)| (name.clone(), sum.finish()))
                .collect()
        }),
        reconstruction_by_motion: tabletop.as_ref().map(|_| {
            BTreeMap::from([
                ("moving".to_string(), moving_loc.finish()),
                ("still".to_string(), still_loc.finish()),
            ])
        }),
        reconstruction_by_visible_area: tabletop.as_ref().map(|_| by_area.finish()),
        locators_on_truth: tabletop.as_ref().map(|_| truth_loc.finish()),
        effector_found_elsewhere: (elsewhere_frames > 0)
            .then(|| elsewhere_found as f64 / elsewhere_frames as f64),
    };
    let first = first.ok_or_else(|| anyhow::anyhow!("{}: no episodes", path.display()))?;
    Ok((section, first))
}

/// How far (px) the task object's true position must move from the previous or the next
/// frame's for frame `k` to count as one where it moves.
pub const OBJECT_MOVING_PX: f64 = 0.1;

/// Whether the task object moves at frame `k` of its true path `path`.
fn object_moves(path: &[(f64, f64)], k: usize) -> bool {
    let step = |a: usize, b: usize| {
        let ((x, y), (u, v)) = (path[a], path[b]);
        (u - x).hypot(v - y)
    };
    (k > 0 && step(k - 1, k) > OBJECT_MOVING_PX)
        || (k + 1 < path.len() && step(k, k + 1) > OBJECT_MOVING_PX)
}

/// The benchmark's name for a paint (`COLOURS`), or its RGB when it is none of them.
fn colour_name(colour: [f32; 3]) -> String {
    COLOURS
        .iter()
        .find(|(_, c)| *c == colour)
        .map_or_else(|| format!("{colour:?}"), |(name, _)| (*name).to_string())
}

/// Frames shown per dataset in the picture.
const PICTURE_FRAMES: [usize; 6] = [0, 4, 8, 16, 24, 40];

/// Ground truth above reconstruction for each dataset, the frames of [`PICTURE_FRAMES`] side by
/// side, scaled 2× (nearest), with a 2-pixel gap between tiles.
fn write_picture(path: &Path, rows: &[(Vec<Frame>, Vec<Frame>)]) -> anyhow::Result<()> {
    let Some((first, _)) = rows.first() else {
        return Ok(());
    };
    let (w, h) = first[0].dimensions();
    let (tw, th) = (2 * w + 2, 2 * h + 2);
    let cols = PICTURE_FRAMES.len() as u32;
    let mut canvas = image::RgbImage::from_pixel(
        cols * tw,
        2 * rows.len() as u32 * th,
        image::Rgb([255, 255, 255]),
    );
    for (r, (truth, recon)) in rows.iter().enumerate() {
        for (line, frames) in [truth, recon].into_iter().enumerate() {
            for (c, &t) in PICTURE_FRAMES.iter().enumerate() {
                let Some(f) = frames.get(t) else { continue };
                let (x0, y0) = (c as u32 * tw, (2 * r as u32 + line as u32) * th);
                for y in 0..2 * h {
                    for x in 0..2 * w {
                        canvas.put_pixel(x0 + x, y0 + y, *f.get_pixel(x / 2, y / 2));
                    }
                }
            }
        }
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    canvas
        .save(path)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_object_moves_at_the_frames_on_either_side_of_a_step() {
        // Still, then one step of 0.5 px between frames 2 and 3, then still.
        let path = [
            (10.0, 10.0),
            (10.0, 10.0),
            (10.0, 10.0),
            (10.5, 10.0),
            (10.5, 10.0),
        ];
        let moves: Vec<bool> = (0..path.len()).map(|k| object_moves(&path, k)).collect();
        assert_eq!(moves, vec![false, false, true, true, false]);
        // A drift below the threshold is still.
        let slow = [(0.0, 0.0), (0.05, 0.0), (0.1, 0.0)];
        assert!((0..3).all(|k| !object_moves(&slow, k)));
    }
}
