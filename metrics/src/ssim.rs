//! Structural similarity (Wang et al. 2004), in the two variants the literature reports.
//!
//! - [`SsimVariant::Gaussian`]: `skimage.metrics.structural_similarity(a, b, gaussian_weights=True,
//!   sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1)`: 11×11 Gaussian
//!   window (radius `int(3.5·1.5 + 0.5) = 5`), population covariances, per-channel maps averaged
//!   without the 5-pixel border, then the mean over channels.
//! - [`SsimVariant::GrayUniform`]: skimage's defaults on grayscale (`rgb2gray` weights 0.2125,
//!   0.7154, 0.0721): 7×7 uniform window, sample covariances (×49/48), border of 3 excluded. This is
//!   what IRASim reports.
//!
//! Because the border that skimage crops equals the window radius, every retained output pixel
//! has its whole window inside the image: padding never matters, so only the interior is computed.
//! Everything runs in f64, like skimage.

use crate::error::{Result, invalid};
use crate::pair::{channel_f64, check_pair};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use wmunit_video::{Frame, Video};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SsimVariant {
    /// 11×11 Gaussian (σ = 1.5) window on RGB, population covariance.
    #[default]
    Gaussian,
    /// 7×7 uniform window on luminance, sample covariance.
    GrayUniform,
}

impl SsimVariant {
    /// The name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            SsimVariant::Gaussian => "ssim_gaussian",
            SsimVariant::GrayUniform => "ssim_gray_uniform",
        }
    }

    fn window(self) -> Vec<f64> {
        match self {
            SsimVariant::Gaussian => {
                let sigma = 1.5f64;
                let radius = (3.5 * sigma + 0.5) as i32;
                let w: Vec<f64> = (-radius..=radius)
                    .map(|x| (-0.5 * f64::from(x * x) / (sigma * sigma)).exp())
                    .collect();
                let s: f64 = w.iter().sum();
                w.into_iter().map(|v| v / s).collect()
            }
            SsimVariant::GrayUniform => vec![1.0 / 7.0; 7],
        }
    }

    /// Factor turning the windowed second moments into covariances.
    fn cov_norm(self, taps: usize) -> f64 {
        match self {
            SsimVariant::Gaussian => 1.0,
            SsimVariant::GrayUniform => {
                let np = (taps * taps) as f64;
                np / (np - 1.0)
            }
        }
    }
}

const K1: f64 = 0.01;
const K2: f64 = 0.03;

/// Mean SSIM of one plane pair (values in [0, 1], row-major `h × w`).
pub fn ssim_plane(x: &[f64], y: &[f64], w: usize, h: usize, variant: SsimVariant) -> Result<f64> {
    let taps = variant.window().len();
    if w < taps || h < taps {
        return Err(invalid(format!(
            "frame {w}x{h} is smaller than the {taps}x{taps} SSIM window"
        )));
    }
    let oh = h - (taps - 1);
    let ow = w - (taps - 1);
    // Two bands of output rows per plane keep both cores busy (the bands overlap by the window).
    let bands = if oh >= 32 { 2 } else { 1 };
    let per = oh.div_ceil(bands);
    // Collected, then summed in order: results are bit-identical from run to run.
    let sums: Vec<f64> = (0..bands)
        .into_par_iter()
        .map(|b| ssim_rows(x, y, w, variant, b * per, ((b + 1) * per).min(oh)))
        .collect();
    Ok(sums.iter().sum::<f64>() / (ow * oh) as f64)
}

/// Sum of the SSIM map over output rows `[start, end)` (output row `r` is centred on image row
/// `r + radius`).
fn ssim_rows(
    x: &[f64],
    y: &[f64],
    w: usize,
    variant: SsimVariant,
    start: usize,
    end: usize,
) -> f64 {
    let g = variant.window();
    let cov_norm = variant.cov_norm(g.len());
    // The window length as a constant lets the compiler unroll the taps and vectorise across
    // pixels, with every partial sum in a register.
    match g.len() {
        11 => ssim_rows_n::<11>(x, y, w, &g, cov_norm, start, end),
        7 => ssim_rows_n::<7>(x, y, w, &g, cov_norm, start, end),
        n => unreachable!("no SSIM window has {n} taps"),
    }
}

/// `dst[i] = Σ_k g[k]·taps[k][i]` for a symmetric window `g`, folded as
/// `g[R]·taps[R][i] + Σ_{k<R} g[k]·(taps[k][i] + taps[T−1−k][i])`: half the multiplications.
/// The horizontal pass passes shifted views of one row, the vertical pass `T` rows.
#[inline(always)]
fn filter_symmetric<const T: usize>(g: &[f64; T], taps: [&[f64]; T], dst: &mut [f64]) {
    let n = dst.len();
    let taps = taps.map(|t| &t[..n]);
    let r = T / 2;
    for (i, d) in dst.iter_mut().enumerate() {
        let mut acc = g[r] * taps[r][i];
        for k in 0..r {
            acc += g[k] * (taps[k][i] + taps[T - 1 - k][i]);
        }
        *d = acc;
    }
}

fn ssim_rows_n<const T: usize>(
    x: &[f64],
    y: &[f64],
    w: usize,
    window: &[f64],
    cov_norm: f64,
    start: usize,
    end: usize,
) -> f64 {
    let g: [f64; T] = window.try_into().expect("window length equals T");
    let (c1, c2) = (K1 * K1, K2 * K2);
    let ow = w - (T - 1);

    // Horizontal pass of the five moments (x, y, x², y², xy), interior columns only, into a ring
    // of the last `T` rows: the working set stays in cache, and each image row is filtered once.
    let mut ring = vec![0.0f64; 5 * T * ow];
    let mut prod = vec![0.0f64; 3 * w];
    let mut filter_row = |row: usize, out: &mut [f64]| {
        let xr = &x[row * w..(row + 1) * w];
        let yr = &y[row * w..(row + 1) * w];
        let (xx, rest) = prod.split_at_mut(w);
        let (yy, xy) = rest.split_at_mut(w);
        for i in 0..w {
            xx[i] = xr[i] * xr[i];
            yy[i] = yr[i] * yr[i];
            xy[i] = xr[i] * yr[i];
        }
        for (src, dst) in [xr, yr, &*xx, &*yy, &*xy]
            .into_iter()
            .zip(out.chunks_exact_mut(ow))
        {
            filter_symmetric(&g, std::array::from_fn(|k| &src[k..]), dst);
        }
    };
    for k in 0..T - 1 {
        filter_row(start + k, &mut ring[k * 5 * ow..(k + 1) * 5 * ow]);
    }
    // Vertical pass and the SSIM map, summed row by row.
    let mut total = 0.0f64;
    let mut v = vec![0.0f64; 5 * ow];
    let mut map = vec![0.0f64; ow];
    for orow in 0..end - start {
        let newest = (orow + T - 1) % T;
        filter_row(
            start + orow + T - 1,
            &mut ring[newest * 5 * ow..(newest + 1) * 5 * ow],
        );
        for (m, dst) in v.chunks_exact_mut(ow).enumerate() {
            // The window's rows of moment `m`, oldest first.
            let rows: [&[f64]; T] =
                std::array::from_fn(|k| &ring[(((orow + k) % T) * 5 + m) * ow..][..ow]);
            filter_symmetric(&g, rows, dst);
        }
        let (ux, rest) = v.split_at(ow);
        let (uy, rest) = rest.split_at(ow);
        let (uxx, rest) = rest.split_at(ow);
        let (uyy, uxy) = rest.split_at(ow);
        for i in 0..ow {
            let vx = cov_norm * (uxx[i] - ux[i] * ux[i]);
            let vy = cov_norm * (uyy[i] - uy[i] * uy[i]);
            let vxy = cov_norm * (uxy[i] - ux[i] * uy[i]);
            let a1 = 2.0 * ux[i] * uy[i] + c1;
            let a2 = 2.0 * vxy + c2;
            let b1 = ux[i] * ux[i] + uy[i] * uy[i] + c1;
            let b2 = vx + vy + c2;
            map[i] = (a1 * a2) / (b1 * b2);
        }
        total += lane_sum(&map);
    }
    total
}

/// Sum in eight interleaved partial sums (vectorisable, and still a fixed order).
fn lane_sum(values: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let chunks = values.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().sum();
    for c in chunks {
        for (l, &x) in lanes.iter_mut().zip(c) {
            *l += x;
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// skimage's `rgb2gray` luminance.
pub fn rgb_to_gray(frame: &Frame) -> Vec<f64> {
    frame
        .as_raw()
        .chunks_exact(3)
        .map(|p| {
            (0.2125 * f64::from(p[0]) + 0.7154 * f64::from(p[1]) + 0.0721 * f64::from(p[2])) / 255.0
        })
        .collect()
}

/// Mean SSIM of one RGB8 frame pair.
pub fn ssim_frame(a: &Frame, b: &Frame, variant: SsimVariant) -> Result<f64> {
    let (w, h) = a.dimensions();
    let (w, h) = (w as usize, h as usize);
    match variant {
        SsimVariant::Gaussian => {
            let per_channel = (0..3)
                .into_par_iter()
                .map(|c| ssim_plane(&channel_f64(a, c), &channel_f64(b, c), w, h, variant))
                .collect::<Result<Vec<f64>>>()?;
            Ok(per_channel.iter().sum::<f64>() / 3.0)
        }
        SsimVariant::GrayUniform => ssim_plane(&rgb_to_gray(a), &rgb_to_gray(b), w, h, variant),
    }
}

/// Mean SSIM over the frames of a video pair.
pub fn ssim_video(pred: &Video, reference: &Video, variant: SsimVariant) -> Result<f64> {
    check_pair(pred, reference)?;
    let per_frame = pred
        .frames()
        .par_iter()
        .zip(reference.frames())
        .map(|(a, b)| ssim_frame(a, b, variant))
        .collect::<Result<Vec<f64>>>()?;
    Ok(per_frame.iter().sum::<f64>() / per_frame.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_planes_score_one_and_small_planes_fail() {
        let x: Vec<f64> = (0..400).map(|i| ((i * 37) % 101) as f64 / 100.0).collect();
        for v in [SsimVariant::Gaussian, SsimVariant::GrayUniform] {
            assert!((ssim_plane(&x, &x, 20, 20, v).unwrap() - 1.0).abs() < 1e-12);
        }
        assert!(ssim_plane(&x[..100], &x[..100], 10, 10, SsimVariant::Gaussian).is_err());
    }

    #[test]
    fn gaussian_window_matches_scipy() {
        // exp(-x²/(2σ²)) normalised, at x = 0 and x = -5 (as scipy.ndimage builds it)
        let g = SsimVariant::Gaussian.window();
        assert_eq!(g.len(), 11);
        assert!((g[5] - 0.266_011_724_861_794_4).abs() < 1e-15);
        assert!((g[0] - 0.001_028_380_084_479_11).abs() < 1e-15);
    }
}
