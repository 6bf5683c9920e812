//! Optional decoding through an external `ffmpeg` for codecs OpenH264 cannot read.

use crate::{Video, VideoError};
use std::path::Path;
use std::process::Command;

/// Decodes with `ffmpeg` to raw RGB24. `what` names the codec or container in the error shown when
/// no `ffmpeg` is installed.
pub(crate) fn read(path: &Path, what: &str) -> Result<Video, VideoError> {
    let ffmpeg = std::env::var_os("WMUNIT_FFMPEG").unwrap_or_else(|| "ffmpeg".into());
    let probe = Command::new(&ffmpeg).arg("-version").output();
    if !probe.is_ok_and(|o| o.status.success()) {
        return Err(VideoError::invalid(
            path,
            format!(
                "{what} needs an `ffmpeg` executable (not found on PATH; set WMUNIT_FFMPEG to its path). \
                 H.264 and AV1 MP4, GIF and PNG folders need none."
            ),
        ));
    }
    let (width, height, fps) = probe_stream(&ffmpeg, path)?;
    let out = Command::new(&ffmpeg)
        .args(["-v", "error", "-i"])
        .arg(path)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .output()
        .map_err(|e| VideoError::io(path, e))?;
    if !out.status.success() {
        return Err(VideoError::invalid(
            path,
            format!(
                "ffmpeg failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let per = (width * height * 3) as usize;
    let frames = out.stdout.len() / per.max(1);
    Video::from_rgb8(&out.stdout[..frames * per], frames, height, width, fps)
        .map_err(|e| VideoError::invalid(path, e))
}

/// Width, height and frame rate of the first video stream, parsed from `ffmpeg -i`'s banner.
fn probe_stream(ffmpeg: &std::ffi::OsStr, path: &Path) -> Result<(u32, u32, f64), VideoError> {
    let out = Command::new(ffmpeg)
        .arg("-hide_banner")
        .arg("-i")
        .arg(path)
        .output()
        .map_err(|e| VideoError::io(path, e))?;
    let text = String::from_utf8_lossy(&out.stderr);
    let line = text
        .lines()
        .find(|l| l.contains("Video:"))
        .ok_or_else(|| VideoError::invalid(path, "ffmpeg found no video stream"))?;
    let size = line
        .split([' ', ','])
        .find_map(|tok| {
            let (w, h) = tok.split_once('x')?;
            Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?))
        })
        .ok_or_else(|| {
            VideoError::invalid(path, format!("cannot read the frame size from `{line}`"))
        })?;
    let fps = line
        .split(',')
        .find_map(|part| part.trim().strip_suffix(" fps")?.parse::<f64>().ok())
        .unwrap_or(Video::DEFAULT_FPS);
    Ok((size.0, size.1, fps))
}
