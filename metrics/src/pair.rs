//! Checks shared by every paired metric: same frame count and size, something to compare.

use crate::error::{Result, invalid};
use wmunit_video::Video;

/// Rejects pairs of videos that cannot be compared frame by frame.
pub fn check_pair(pred: &Video, reference: &Video) -> Result<()> {
    if pred.is_empty() || reference.is_empty() {
        return Err(invalid("empty video: expected at least one frame"));
    }
    if pred.len() != reference.len() {
        return Err(invalid(format!(
            "frame counts differ: prediction has {}, reference has {}",
            pred.len(),
            reference.len()
        )));
    }
    if pred.dimensions() != reference.dimensions() {
        let (pw, ph) = pred.dimensions();
        let (rw, rh) = reference.dimensions();
        return Err(invalid(format!(
            "resolutions differ: prediction is {pw}x{ph}, reference is {rw}x{rh}"
        )));
    }
    Ok(())
}

/// One channel of a frame as f64 in [0, 1], row-major.
pub(crate) fn channel_f64(frame: &wmunit_video::Frame, c: usize) -> Vec<f64> {
    frame
        .as_raw()
        .chunks_exact(3)
        .map(|p| f64::from(p[c]) / 255.0)
        .collect()
}
