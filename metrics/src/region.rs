//! Scores over a region of the frame: the pixels that move (the effector and the objects it
//! moves are a few percent of a tabletop frame, so a full-frame PSNR hides whether they are
//! there). Where a renderer knows the region exactly it passes its own mask; for any other
//! video, [`moving_masks`] marks the pixels that differ from the video's per-pixel temporal
//! median (its static background) by more than a threshold.

use wmunit_video::Frame;

/// One flag per pixel, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub width: u32,
    pub height: u32,
    pub bits: Vec<bool>,
}

impl Mask {
    pub fn new(width: u32, height: u32) -> Mask {
        Mask {
            width,
            height,
            bits: vec![false; (width * height) as usize],
        }
    }

    pub fn count(&self) -> usize {
        self.bits.iter().filter(|&&b| b).count()
    }
}

/// The per-pixel, per-channel median over `frames` (all of one size; the upper median for an
/// even count).
pub fn temporal_median(frames: &[Frame]) -> Frame {
    let Some(first) = frames.first() else {
        return Frame::new(0, 0);
    };
    let (w, h) = first.dimensions();
    let mut out = Frame::new(w, h);
    let mut values = Vec::with_capacity(frames.len());
    for (i, v) in out.iter_mut().enumerate() {
        values.clear();
        values.extend(frames.iter().map(|f| f.as_raw()[i]));
        let mid = values.len() / 2;
        *v = *values.select_nth_unstable(mid).1;
    }
    out
}

/// Default threshold of [`moving_masks`], in 8-bit levels: above the compression noise of a
/// video file, below the contrast of an arm against a table.
pub const MOVING_THRESHOLD: u8 = 24;

/// For each frame, the pixels whose largest channel difference from `median` exceeds
/// `threshold` levels.
pub fn moving_masks(frames: &[Frame], median: &Frame, threshold: u8) -> Vec<Mask> {
    frames
        .iter()
        .map(|f| {
            let (w, h) = f.dimensions();
            let bits = f
                .as_raw()
                .chunks_exact(3)
                .zip(median.as_raw().chunks_exact(3))
                .map(|(p, m)| (0..3).any(|c| p[c].abs_diff(m[c]) > threshold))
                .collect();
            Mask {
                width: w,
                height: h,
                bits,
            }
        })
        .collect()
}

/// Squared error summed over the masked pixels' channels, and the number of values summed.
pub fn masked_sse(a: &Frame, b: &Frame, mask: &Mask) -> (u64, u64) {
    let (mut sse, mut n) = (0u64, 0u64);
    for ((pa, pb), &m) in a
        .as_raw()
        .chunks_exact(3)
        .zip(b.as_raw().chunks_exact(3))
        .zip(&mask.bits)
    {
        if m {
            for c in 0..3 {
                let d = u64::from(pa[c].abs_diff(pb[c]));
                sse += d * d;
            }
            n += 3;
        }
    }
    (sse, n)
}

/// PSNR (data range 1, as [`crate::psnr`]) over the pixels of `mask`; `None` when the mask is
/// empty, `+inf` when they are identical.
pub fn psnr_masked(a: &Frame, b: &Frame, mask: &Mask) -> Option<f64> {
    let (sse, n) = masked_sse(a, b, mask);
    (n > 0).then(|| psnr_from_sse(sse, n))
}

/// PSNR in dB of a summed squared error over `n` 8-bit values.
pub fn psnr_from_sse(sse: u64, n: u64) -> f64 {
    let mse = sse as f64 / (n as f64 * 255.0 * 255.0);
    -10.0 * mse.log10()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(w: u32, h: u32, v: u8) -> Frame {
        Frame::from_pixel(w, h, image::Rgb([v, v, v]))
    }

    #[test]
    fn median_masks_and_masked_psnr() {
        // A static grey background with one bright pixel moving right, frame by frame.
        let frames: Vec<Frame> = (0..5)
            .map(|t| {
                let mut f = flat(8, 4, 100);
                f.put_pixel(t, 1, image::Rgb([250, 100, 100]));
                f
            })
            .collect();
        let median = temporal_median(&frames);
        assert_eq!(median, flat(8, 4, 100));
        let masks = moving_masks(&frames, &median, MOVING_THRESHOLD);
        for (t, m) in masks.iter().enumerate() {
            assert_eq!(m.count(), 1);
            assert!(m.bits[8 + t]);
        }
        // Only the masked pixel counts: an error of 10 levels there, and a huge one elsewhere.
        let mut b = frames[2].clone();
        b.put_pixel(2, 1, image::Rgb([240, 100, 100]));
        b.put_pixel(7, 3, image::Rgb([0, 0, 0]));
        let p = psnr_masked(&frames[2], &b, &masks[2]).expect("mask not empty");
        let expected = -10.0 * (100.0 / 3.0 / (255.0f64 * 255.0)).log10();
        assert!((p - expected).abs() < 1e-9, "{p} vs {expected}");
        assert!(psnr_masked(&frames[2], &b, &Mask::new(8, 4)).is_none());
        assert_eq!(
            psnr_masked(&frames[2], &frames[2], &masks[2]),
            Some(f64::INFINITY)
        );
    }
}
