//! Folders of PNG/JPEG frames, ordered by the numbers in their names (`frame_2.png` before
//! `frame_10.png`).

use crate::{Frame, Video, VideoError};
use std::path::{Path, PathBuf};

pub(crate) fn frame_files(dir: &Path) -> Result<Vec<PathBuf>, VideoError> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| VideoError::io(dir, e))? {
        let path = entry.map_err(|e| VideoError::io(dir, e))?.path();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        if path.is_file() && matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
            files.push(path);
        }
    }
    files.sort_by_key(|a| natural_key(a));
    Ok(files)
}

/// Sort key that compares runs of digits by value.
fn natural_key(path: &Path) -> Vec<(u8, u128, String)> {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    let mut key = Vec::new();
    let mut chars = name.chars().peekable();
    while let Some(&c) = chars.peek() {
        let mut run = String::new();
        let digit = c.is_ascii_digit();
        while let Some(&c) = chars.peek() {
            if c.is_ascii_digit() != digit {
                break;
            }
            run.push(c);
            chars.next();
        }
        if digit {
            key.push((0, run.parse().unwrap_or(u128::MAX), run));
        } else {
            key.push((1, 0, run));
        }
    }
    key
}

pub(crate) fn read_frame(path: &Path) -> Result<Frame, VideoError> {
    let img = image::open(path)
        .map_err(|e| VideoError::invalid(path, format!("cannot decode image: {e}")))?;
    // Colour videos only: a grayscale frame would silently become R = G = B and skew every metric.
    let channels = img.color().channel_count();
    if channels < 3 {
        return Err(VideoError::invalid(
            path,
            format!(
                "frame has {channels} channel(s) ({:?}); expected RGB (3 channels, or RGBA)",
                img.color()
            ),
        ));
    }
    Ok(img.into_rgb8())
}

pub(crate) fn read(dir: &Path) -> Result<Video, VideoError> {
    let files = frame_files(dir)?;
    if files.is_empty() {
        return Err(VideoError::invalid(dir, "folder holds no .png/.jpg frames"));
    }
    let frames = files
        .iter()
        .map(|f| read_frame(f))
        .collect::<Result<Vec<_>, _>>()?;
    Video::new(frames, Video::DEFAULT_FPS).map_err(|e| VideoError::invalid(dir, e))
}

/// Writes `frame_000000.png`, ... into `dir`, first into a sibling temporary folder which is then
/// renamed, so readers never see a partial folder. An existing folder of the same name is replaced
/// only when it holds nothing but frames.
pub(crate) fn write(dir: &Path, video: &Video) -> Result<(), VideoError> {
    let mut tmp_name = dir.as_os_str().to_owned();
    tmp_name.push(".partial");
    let tmp = PathBuf::from(tmp_name);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| VideoError::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| VideoError::io(&tmp, e))?;
    let result = (|| {
        for (i, frame) in video.frames().iter().enumerate() {
            let path = tmp.join(format!("frame_{i:06}.png"));
            frame
                .save_with_format(&path, image::ImageFormat::Png)
                .map_err(|e| VideoError::invalid(&path, format!("cannot write PNG: {e}")))?;
        }
        if dir.exists() {
            let others = std::fs::read_dir(dir)
                .map_err(|e| VideoError::io(dir, e))?
                .filter_map(|e| e.ok())
                .any(|e| e.path().extension().and_then(|x| x.to_str()) != Some("png"));
            if others {
                return Err(VideoError::invalid(
                    dir,
                    "exists and holds files other than PNG frames; not replacing it",
                ));
            }
            std::fs::remove_dir_all(dir).map_err(|e| VideoError::io(dir, e))?;
        }
        std::fs::rename(&tmp, dir).map_err(|e| VideoError::io(dir, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}
