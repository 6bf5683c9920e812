//! Object-position error of a generated tabletop video: where the task's object is in each
//! generated frame against where it is in the ground-truth frame. The object is found the same
//! way in both (the centroid of the pixels whose colour is the known paint at some shade), so
//! the detector's own bias cancels; a frame where the object is not found in the generated
//! video (it faded or was never drawn) counts as a miss, reported apart from the error.

use serde::{Deserialize, Serialize};
use wmunit_data::tabletop::{COLOURS, Scene, Task};
use wmunit_video::Frame;

/// A pixel is the object's when its colour points the paint's way in RGB (cosine at least this:
/// anti-aliasing against the 0.55× darker outline and blur scale the paint, they hardly turn it;
/// the table woods and skin tones are at most 0.98 from any paint; the human's red and navy
/// sleeves are not, so in human videos they count towards red and blue objects) ...
const MIN_COSINE: f32 = 0.985;
/// ... at a shade between these fractions of the paint's brightness ...
const SHADE: (f32, f32) = (0.45, 1.15);
/// ... and is saturated ((max − min) / max; greys and woods are below).
const MIN_SATURATION: f32 = 0.45;
/// Fewer pixels than this are noise, not an object.
const MIN_PIXELS: usize = 3;

fn is_paint(p: [u8; 3], paint: [f32; 3]) -> bool {
    let p = p.map(f32::from);
    let norm = |v: [f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let (np, nc) = (norm(p), norm(paint));
    if np == 0.0 {
        return false;
    }
    let cos = (p[0] * paint[0] + p[1] * paint[1] + p[2] * paint[2]) / (np * nc);
    let max = p[0].max(p[1]).max(p[2]);
    let min = p[0].min(p[1]).min(p[2]);
    cos >= MIN_COSINE
        && (SHADE.0..=SHADE.1).contains(&(np / nc))
        && (max - min) / max >= MIN_SATURATION
}

/// Lower bounds (px) of the buckets that split the task object's frames by how much of it the
/// detector sees in the reference frame: a block the agent mostly covers leaves a sliver whose
/// few pixels blur below the detector's count, a whole block does not.
pub const VISIBLE_BUCKETS: [usize; 4] = [MIN_PIXELS, 8, 16, 32];

/// The object found, per bucket of [`VISIBLE_BUCKETS`]: frames whose reference shows
/// `min_px..=max_px` paint pixels (`max_px` none: no bound) and the share found in them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisibleFound {
    pub min_px: usize,
    pub max_px: Option<usize>,
    pub frames: usize,
    pub found: Option<f64>,
}

/// Counts behind [`VisibleFound`].
#[derive(Debug, Clone, Default)]
pub struct VisibleTally {
    frames: [usize; VISIBLE_BUCKETS.len()],
    found: [usize; VISIBLE_BUCKETS.len()],
}

impl VisibleTally {
    /// A frame whose reference shows `reference_px` paint pixels; `found`: the detector finds
    /// the object in the frame scored. Frames below the detector's count are not counted.
    pub fn add(&mut self, reference_px: usize, found: bool) {
        if let Some(b) = VISIBLE_BUCKETS.iter().rposition(|&lo| reference_px >= lo) {
            self.frames[b] += 1;
            self.found[b] += usize::from(found);
        }
    }

    pub fn merge(&mut self, other: &VisibleTally) {
        for b in 0..VISIBLE_BUCKETS.len() {
            self.frames[b] += other.frames[b];
            self.found[b] += other.found[b];
        }
    }

    pub fn finish(&self) -> Vec<VisibleFound> {
        (0..VISIBLE_BUCKETS.len())
            .map(|b| VisibleFound {
                min_px: VISIBLE_BUCKETS[b],
                max_px: VISIBLE_BUCKETS.get(b + 1).map(|next| next - 1),
                frames: self.frames[b],
                found: (self.frames[b] > 0).then(|| self.found[b] as f64 / self.frames[b] as f64),
            })
            .collect()
    }
}

/// One line of [`VisibleFound`]s: "3-7 px 20.5% of 44, …".
pub fn describe_visible(by: &[VisibleFound]) -> String {
    let each: Vec<String> = by
        .iter()
        .map(|v| {
            let range = match v.max_px {
                Some(hi) => format!("{}-{hi}", v.min_px),
                None => format!("{}+", v.min_px),
            };
            let pct = v.found.map_or("-".into(), |f| format!("{:.1}%", 100.0 * f));
            format!("{range} px {pct} of {}", v.frames)
        })
        .collect();
    each.join(", ")
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionError {
    /// Mean centroid distance in pixels over the frames where both videos show the object.
    pub mean_px: f64,
    /// Fraction of the ground-truth frames showing the object whose generated frame shows it too.
    pub found: f64,
}

/// The task's object colour (RGB) of a scene.
pub fn task_colour(scene: &Scene) -> [f32; 3] {
    let object = match scene.task {
        Task::PickPlace { object, .. } | Task::Push { object, .. } => object,
    };
    COLOURS[scene.objects[object].colour].1
}

/// Centroid `(x, y)` of the pixels of paint `colour`, if there are enough of them.
pub fn centroid(frame: &Frame, colour: [f32; 3]) -> Option<(f64, f64)> {
    sighting(frame, colour).0
}

/// How many pixels of `frame` have paint `colour` (what the detector sees of the object).
pub fn paint_pixels(frame: &Frame, colour: [f32; 3]) -> usize {
    sighting(frame, colour).1
}

/// [`centroid`] and [`paint_pixels`] from one pass over the frame.
pub fn sighting(frame: &Frame, colour: [f32; 3]) -> (Option<(f64, f64)>, usize) {
    let (sx, sy, n) = paint_sums(frame, colour);
    let centre = (n >= MIN_PIXELS).then(|| (sx / n as f64, sy / n as f64));
    (centre, n)
}

fn paint_sums(frame: &Frame, colour: [f32; 3]) -> (f64, f64, usize) {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for (x, y, p) in frame.enumerate_pixels() {
        if is_paint(p.0, colour) {
            sx += f64::from(x);
            sy += f64::from(y);
            n += 1;
        }
    }
    (sx, sy, n)
}

/// The error of `generated` against `truth` (frame i against frame i); `None` when the object
/// is never visible in the ground truth.
pub fn position_error(
    generated: &[Frame],
    truth: &[Frame],
    colour: [f32; 3],
) -> Option<PositionError> {
    let (mut sum, mut both, mut visible) = (0.0, 0usize, 0usize);
    for (g, t) in generated.iter().zip(truth) {
        let Some((tx, ty)) = centroid(t, colour) else {
            continue;
        };
        visible += 1;
        if let Some((gx, gy)) = centroid(g, colour) {
            sum += ((gx - tx).powi(2) + (gy - ty).powi(2)).sqrt();
            both += 1;
        }
    }
    (visible > 0).then(|| PositionError {
        mean_px: if both > 0 {
            sum / both as f64
        } else {
            f64::NAN
        },
        found: both as f64 / visible as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_with_square(x0: u32, y0: u32, colour: [u8; 3]) -> Frame {
        let mut f = Frame::from_pixel(32, 32, image::Rgb([120, 100, 80]));
        for y in y0..y0 + 4 {
            for x in x0..x0 + 4 {
                f.put_pixel(x, y, image::Rgb(colour));
            }
        }
        f
    }

    #[test]
    fn finds_the_task_object_in_rendered_benchmark_frames() {
        use wmunit_data::tabletop::{Config, Kind, Split, generate};
        let config = Config {
            height: 64,
            width: 64,
            ..Config::default()
        };
        for index in 0..4 {
            for kind in [Kind::Human, Kind::Humanoid] {
                let ep = generate(0, Split::Test, index, kind, &config);
                let colour = task_colour(&ep.trajectory.scene);
                let e = position_error(&ep.frames, &ep.frames, colour).unwrap();
                // Against itself: seen wherever visible, at zero distance.
                assert_eq!((e.found, e.mean_px), (1.0, 0.0), "episode {index} {kind:?}");
                assert!(
                    centroid(&ep.frames[0], colour).is_some(),
                    "episode {index} {kind:?}"
                );
            }
        }
    }

    #[test]
    fn visible_areas_fall_in_their_buckets() {
        let mut t = VisibleTally::default();
        for (px, found) in [
            (0, true),
            (2, false),
            (3, false),
            (7, true),
            (8, true),
            (15, true),
        ] {
            t.add(px, found);
        }
        for (px, found) in [(16, true), (31, false), (32, true), (400, true)] {
            t.add(px, found);
        }
        let got: Vec<(usize, Option<usize>, usize, Option<f64>)> = t
            .finish()
            .into_iter()
            .map(|v| (v.min_px, v.max_px, v.frames, v.found))
            .collect();
        let want = vec![
            (3, Some(7), 2, Some(0.5)),
            (8, Some(15), 2, Some(1.0)),
            (16, Some(31), 2, Some(0.5)),
            (32, None, 2, Some(1.0)),
        ];
        assert_eq!(got, want);
        let mut merged = VisibleTally::default();
        merged.merge(&t);
        merged.merge(&VisibleTally::default());
        assert_eq!(merged.finish(), t.finish());
        assert!(describe_visible(&t.finish()).starts_with("3-7 px 50.0% of 2, 8-15 px"));
    }

    #[test]
    fn finds_the_object_and_measures_its_displacement() {
        let red = COLOURS[0].1;
        let paint = [150, 35, 30]; // red at three quarters of its brightness
        let truth = vec![
            frame_with_square(4, 4, paint),
            frame_with_square(10, 4, paint),
        ];
        let generated = vec![
            frame_with_square(4, 4, paint),
            frame_with_square(10, 8, paint),
        ];
        assert_eq!(centroid(&truth[0], red), Some((5.5, 5.5)));
        assert_eq!(paint_pixels(&truth[0], red), 16);
        let e = position_error(&generated, &truth, red).unwrap();
        assert!((e.mean_px - 2.0).abs() < 1e-12, "{e:?}"); // (0 + 4) / 2
        assert_eq!(e.found, 1.0);
        // A generated video without the object: every visible frame is a miss.
        let empty = vec![Frame::from_pixel(32, 32, image::Rgb([120, 100, 80])); 2];
        let e = position_error(&empty, &truth, red).unwrap();
        assert_eq!(e.found, 0.0);
        assert!(e.mean_px.is_nan());
        // Another paint, and the table's brown, are not the object.
        assert_eq!(centroid(&truth[0], COLOURS[2].1), None);
        assert!(!is_paint([120, 100, 80], red) && !is_paint([178, 134, 86], COLOURS[5].1));
    }
}
