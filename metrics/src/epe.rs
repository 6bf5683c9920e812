//! Optical-flow endpoint error between a generated and a reference video:
//! `EPE = mean over consecutive frame pairs t and pixels p of ‖flow_gen,t(p) − flow_ref,t(p)‖₂`,
//! with TV-L1 flow ([`crate::tvl1`]) on skimage-`rgb2gray` luminance.

use crate::error::{Result, invalid};
use crate::pair::check_pair;
use crate::ssim::rgb_to_gray;
use crate::tvl1::{Flow, Gray, Tvl1Params, optical_flow_tvl1};
use rayon::prelude::*;
use wmunit_video::{Frame, Video};

/// Luminance of an RGB8 frame as the flow solver's input.
pub fn gray_frame(frame: &Frame) -> Gray {
    let (w, h) = frame.dimensions();
    Gray {
        width: w as usize,
        height: h as usize,
        data: rgb_to_gray(frame).into_iter().map(|v| v as f32).collect(),
    }
}

/// TV-L1 flows between consecutive frames of a video (`len − 1` fields).
pub fn video_flows(video: &Video, params: &Tvl1Params) -> Result<Vec<Flow>> {
    let gray: Vec<Gray> = video.frames().par_iter().map(gray_frame).collect();
    gray.par_windows(2)
        .map(|p| optical_flow_tvl1(&p[0], &p[1], params))
        .collect()
}

/// Flow EPE of a video pair. Needs at least two frames.
pub fn epe_video(pred: &Video, reference: &Video) -> Result<f64> {
    check_pair(pred, reference)?;
    if pred.len() < 2 {
        return Err(invalid("flow EPE needs videos of at least 2 frames"));
    }
    let params = Tvl1Params::default();
    let (fp, fr) = rayon::join(
        || video_flows(pred, &params),
        || video_flows(reference, &params),
    );
    let (fp, fr) = (fp?, fr?);
    let total: f64 = fp
        .iter()
        .zip(&fr)
        .map(|(a, b)| a.mean_endpoint_error(b))
        .sum();
    Ok(total / fp.len() as f64)
}
