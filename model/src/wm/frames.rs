//! RGB8 frames ↔ the autoencoder's `[N, 3, H, W]` tensors in [-1, 1].

use burn::tensor::{Device, Tensor, TensorData};
use wmunit_video::Frame;

use super::error::WmError;

/// Frames of one size → `[N, 3, H, W]`, `x/127.5 − 1`.
pub fn frames_to_tensor(frames: &[&Frame], device: &Device) -> Tensor<4> {
    let (w, h) = frames.first().map_or((0, 0), |f| f.dimensions());
    let mut v = Vec::with_capacity(frames.len() * 3 * (w * h) as usize);
    for f in frames {
        for c in 0..3 {
            v.extend(f.pixels().map(|p| f32::from(p.0[c]) / 127.5 - 1.0));
        }
    }
    Tensor::from_data(
        TensorData::new(v, [frames.len(), 3, h as usize, w as usize]),
        device,
    )
}

/// `[N, 3, H, W]` in about [-1, 1] → frames, rounded and clamped to 0..=255.
pub fn tensor_to_frames(x: Tensor<4>) -> Result<Vec<Frame>, WmError> {
    let [n, _, h, w] = x.dims();
    let v = x
        .into_data()
        .try_into_vec_as::<f32>()
        .map_err(|e| WmError::Internal(format!("{e:?}")))?;
    let plane = h * w;
    Ok((0..n)
        .map(|i| {
            Frame::from_fn(w as u32, h as u32, |x, y| {
                let at = |c: usize| {
                    let f = v[i * 3 * plane + c * plane + y as usize * w + x as usize];
                    ((f + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8
                };
                image::Rgb([at(0), at(1), at(2)])
            })
        })
        .collect())
}
