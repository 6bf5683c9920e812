//! Peak signal-to-noise ratio on [0, 1] frames (data range 1.0), as
//! `skimage.metrics.peak_signal_noise_ratio(a / 255, b / 255, data_range=1)`.
//!
//! Identical frames have zero error and a PSNR of `+inf`. That value is kept (never replaced by a
//! cap): a video's PSNR is the mean over its frames and is `+inf` only if every frame is identical
//! to its reference, otherwise identical frames are left out of the mean and counted in
//! [`VideoPsnr::identical_frames`]. Reports print `inf`.

use crate::error::Result;
use crate::pair::check_pair;
use rayon::prelude::*;
use wmunit_video::{Frame, Video};

/// PSNR of one frame pair in dB.
pub fn psnr_frame(a: &Frame, b: &Frame) -> f64 {
    // Blocks of 8192 bytes keep the squared differences in u32 (8192·255² < 2³²), which the
    // compiler vectorises; the block sums are exact in u64.
    let sse: u64 = a
        .as_raw()
        .chunks(8192)
        .zip(b.as_raw().chunks(8192))
        .map(|(ca, cb)| {
            let block: u32 = ca
                .iter()
                .zip(cb)
                .map(|(&x, &y)| {
                    let d = u32::from(x.abs_diff(y));
                    d * d
                })
                .sum();
            u64::from(block)
        })
        .sum();
    // Exact integer sum, then one division: mse = sse / (n * 255^2) on [0, 1] data.
    let mse = sse as f64 / (a.as_raw().len() as f64 * 255.0 * 255.0);
    -10.0 * mse.log10()
}

/// PSNR of a video pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VideoPsnr {
    /// Mean over the frames with a finite PSNR; `+inf` when every frame is identical.
    pub db: f64,
    /// Frames identical to their reference (PSNR `+inf`), left out of the mean.
    pub identical_frames: usize,
}

pub fn psnr_video(pred: &Video, reference: &Video) -> Result<VideoPsnr> {
    check_pair(pred, reference)?;
    let per_frame: Vec<f64> = pred
        .frames()
        .par_iter()
        .zip(reference.frames())
        .map(|(a, b)| psnr_frame(a, b))
        .collect();
    let finite: Vec<f64> = per_frame
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let identical_frames = per_frame.len() - finite.len();
    let db = if finite.is_empty() {
        f64::INFINITY
    } else {
        finite.iter().sum::<f64>() / finite.len() as f64
    };
    Ok(VideoPsnr {
        db,
        identical_frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_value_and_identical_frames() {
        let a = Frame::from_pixel(4, 4, image::Rgb([100, 100, 100]));
        let mut b = a.clone();
        b.put_pixel(0, 0, image::Rgb([110, 100, 100]));
        // one channel of 48 values off by 10/255
        let mse = (10.0f64 / 255.0).powi(2) / 48.0;
        assert!((psnr_frame(&a, &b) - (-10.0 * mse.log10())).abs() < 1e-12);
        assert_eq!(psnr_frame(&a, &a), f64::INFINITY);
        let va = Video::new(vec![a.clone(), a.clone()], 10.0).unwrap();
        let vb = Video::new(vec![a.clone(), b], 10.0).unwrap();
        let r = psnr_video(&vb, &va).unwrap();
        assert_eq!(r.identical_frames, 1);
        assert!(r.db.is_finite());
        assert_eq!(psnr_video(&va, &va).unwrap().db, f64::INFINITY);
    }
}
