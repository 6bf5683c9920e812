//! Animated GIF. Colours are quantised to a 256-colour palette per frame, so GIF is lossy.

use crate::{Video, VideoError};
use image::AnimationDecoder;
use image::codecs::gif::{GifDecoder, GifEncoder, Repeat};
use std::path::Path;

pub(crate) fn read(path: &Path) -> Result<Video, VideoError> {
    let file = std::fs::File::open(path).map_err(|e| VideoError::io(path, e))?;
    let decoder = GifDecoder::new(std::io::BufReader::new(file))
        .map_err(|e| VideoError::invalid(path, format!("cannot decode GIF: {e}")))?;
    let mut frames = Vec::new();
    let mut delay_ms = 0.0;
    for frame in decoder.into_frames() {
        let frame = frame
            .map_err(|e| VideoError::invalid(path, format!("GIF frame {}: {e}", frames.len())))?;
        let (num, den) = frame.delay().numer_denom_ms();
        if frames.is_empty() && den > 0 {
            delay_ms = f64::from(num) / f64::from(den);
        }
        frames.push(image::DynamicImage::ImageRgba8(frame.into_buffer()).into_rgb8());
    }
    let fps = if delay_ms > 0.0 {
        1000.0 / delay_ms
    } else {
        Video::DEFAULT_FPS
    };
    Video::new(frames, fps).map_err(|e| VideoError::invalid(path, e))
}

pub(crate) fn write(path: &Path, video: &Video) -> Result<(), VideoError> {
    let file = std::fs::File::create(path).map_err(|e| VideoError::io(path, e))?;
    let mut encoder = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    encoder
        .set_repeat(Repeat::Infinite)
        .map_err(|e| VideoError::invalid(path, e))?;
    let delay = image::Delay::from_numer_denom_ms((1000.0 / video.fps).round() as u32, 1);
    for frame in video.frames() {
        let rgba = image::DynamicImage::ImageRgb8(frame.clone()).into_rgba8();
        encoder
            .encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))
            .map_err(|e| VideoError::invalid(path, format!("cannot write GIF: {e}")))?;
    }
    Ok(())
}
