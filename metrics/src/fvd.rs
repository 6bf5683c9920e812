//! Fréchet Video Distance: I3D logits of 16-frame clips ([`crate::i3d`]) summarised per set as
//! sufficient statistics, then the Fréchet distance ([`crate::frechet`]) between the two sets.
//!
//! Each video contributes one clip: its first 16 frames (after any frames the caller skipped).

use crate::error::{Result, invalid};
use crate::frechet::{Covariance, FeatureStats, frechet_distance};
use crate::i3d::{CLIP_LEN, FEATURE_DIM, I3d};
use wmunit_video::Video;

/// Streaming FVD over pairs (or unpaired sets) of videos.
pub struct FvdAccumulator {
    pub pred: FeatureStats,
    pub reference: FeatureStats,
}

impl Default for FvdAccumulator {
    fn default() -> Self {
        FvdAccumulator {
            pred: FeatureStats::new(FEATURE_DIM),
            reference: FeatureStats::new(FEATURE_DIM),
        }
    }
}

/// I3D features of a video's first clip.
pub fn video_features(i3d: &I3d, video: &Video) -> Result<[f32; FEATURE_DIM]> {
    if video.len() < CLIP_LEN {
        return Err(invalid(format!(
            "FVD needs at least {CLIP_LEN} frames per video (one I3D clip), got {}",
            video.len()
        )));
    }
    let clip = &video.frames()[..CLIP_LEN];
    let features = i3d.features(&[clip])?;
    features
        .into_iter()
        .next()
        .ok_or_else(|| invalid("I3D returned no features"))
}

impl FvdAccumulator {
    pub fn add_pred(&mut self, features: &[f32]) -> Result<()> {
        self.pred.add(features)
    }

    pub fn add_reference(&mut self, features: &[f32]) -> Result<()> {
        self.reference.add(features)
    }

    pub fn merge(&mut self, other: &FvdAccumulator) -> Result<()> {
        self.pred.merge(&other.pred)?;
        self.reference.merge(&other.reference)
    }

    /// The FVD under one covariance convention. Needs at least 2 videos per set.
    pub fn distance(&self, convention: Covariance) -> Result<f64> {
        for (name, set) in [("prediction", &self.pred), ("reference", &self.reference)] {
            if set.count < 2 {
                return Err(invalid(format!(
                    "FVD needs at least 2 videos per set; the {name} set has {}",
                    set.count
                )));
            }
        }
        frechet_distance(&self.pred, &self.reference, convention)
    }

    /// A warning when a set is too small for a stable estimate: below the feature dimension the
    /// covariance is rank-deficient and FVD is strongly biased by the sample size.
    pub fn warning(&self) -> Option<String> {
        let n = self.pred.count.min(self.reference.count);
        (n < FEATURE_DIM as u64).then(|| {
            format!(
                "FVD from {n} videos per set (< {FEATURE_DIM}, the I3D feature width): the covariances are \
                 rank-deficient and the value depends strongly on the set size; compare only numbers \
                 computed from equally many videos"
            )
        })
    }
}
