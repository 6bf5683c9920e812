//! Trees of predicted and reference videos for the evaluation job's tests, in every supported
//! format.

use std::path::Path;
use wmunit_video::{Frame, Video, write_video};

/// A moving pattern; `offset` shifts it so predictions differ from references.
pub fn video(frames: usize, size: u32, offset: f32) -> Video {
    let frames = (0..frames)
        .map(|t| {
            Frame::from_fn(size, size, |x, y| {
                let fx = x as f32 + t as f32 * 0.7 + offset;
                let fy = y as f32 + t as f32 * 0.3;
                let v =
                    |k: f32| (128.0 + 90.0 * ((fx * 0.35 + k).sin() * (fy * 0.27 - k).cos())) as u8;
                image::Rgb([v(0.0), v(1.0), v(2.0)])
            })
        })
        .collect();
    Video::new(frames, 10.0).unwrap()
}

pub fn make_trees(
    root: &Path,
    n: usize,
    frames: usize,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let pred = root.join("pred");
    let reference = root.join("ref");
    for i in 0..n {
        // Mix formats: predictions as MP4 or frame folders, references as frame folders.
        let sub = if i % 2 == 0 { "a" } else { "b/c" };
        std::fs::create_dir_all(pred.join(sub)).unwrap();
        std::fs::create_dir_all(reference.join(sub)).unwrap();
        let p = video(frames, 32, 0.4 * i as f32 + 0.5);
        let r = video(frames, 32, 0.4 * i as f32);
        let pred_path = if i % 3 == 0 {
            pred.join(format!("{sub}/ep{i}.mp4"))
        } else {
            pred.join(format!("{sub}/ep{i}"))
        };
        write_video(&pred_path, &p).unwrap();
        write_video(&reference.join(format!("{sub}/ep{i}")), &r).unwrap();
    }
    (pred, reference)
}
