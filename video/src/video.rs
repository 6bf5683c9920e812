/// One RGB8 frame, row-major, 3 bytes per pixel.
pub type Frame = image::RgbImage;

/// A sequence of RGB8 frames of one size.
#[derive(Debug, Clone, PartialEq)]
pub struct Video {
    frames: Vec<Frame>,
    /// Frames per second, used when writing and for time stamps.
    pub fps: f64,
}

impl Video {
    /// The frame rate assumed when a format carries none (folders of frames, single images).
    pub const DEFAULT_FPS: f64 = 10.0;

    /// Builds a video, checking that every frame has the size of the first.
    pub fn new(frames: Vec<Frame>, fps: f64) -> Result<Video, String> {
        if let Some(first) = frames.first() {
            let (w, h) = first.dimensions();
            if w == 0 || h == 0 {
                return Err(format!("frame 0 has an empty size {w}x{h}"));
            }
            for (i, f) in frames.iter().enumerate() {
                if f.dimensions() != (w, h) {
                    let (fw, fh) = f.dimensions();
                    return Err(format!("frame {i} is {fw}x{fh}, frame 0 is {w}x{h}"));
                }
            }
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(format!("frame rate must be a positive number, got {fps}"));
        }
        Ok(Video { frames, fps })
    }

    /// Builds a video from packed RGB8 bytes `[T, H, W, 3]`.
    pub fn from_rgb8(
        data: &[u8],
        frames: usize,
        height: u32,
        width: u32,
        fps: f64,
    ) -> Result<Video, String> {
        let per = height as usize * width as usize * 3;
        if data.len() != per * frames {
            return Err(format!(
                "expected {frames}x{height}x{width}x3 = {} bytes, got {}",
                per * frames,
                data.len()
            ));
        }
        let frames = data
            .chunks_exact(per.max(1))
            .take(frames)
            .map(|c| Frame::from_raw(width, height, c.to_vec()).ok_or("frame buffer size"))
            .collect::<Result<Vec<_>, _>>()?;
        Video::new(frames, fps)
    }

    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }

    pub fn into_frames(self) -> Vec<Frame> {
        self.frames
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// `(width, height)`, or `(0, 0)` for an empty video.
    pub fn dimensions(&self) -> (u32, u32) {
        self.frames.first().map_or((0, 0), |f| f.dimensions())
    }

    /// Up to `count` frames from `start` on.
    pub fn range(self, start: usize, count: usize) -> Video {
        Video {
            frames: self.frames.into_iter().skip(start).take(count).collect(),
            fps: self.fps,
        }
    }

    /// The frames from `start` on (used to skip conditioning frames before scoring).
    pub fn skip(&self, start: usize) -> Video {
        Video {
            frames: self.frames.iter().skip(start).cloned().collect(),
            fps: self.fps,
        }
    }
}
