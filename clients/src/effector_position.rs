//! Where the effector is in a frame. The benchmark knows the agent's appearance at every state,
//! so the locator is template matching: the agent's pixels within [`RADIUS`] of the effector in
//! a clean render at the recorded state, slid over the frame around the recorded position; the
//! best shift (refined to sub-pixel by a parabola through its neighbours) is the effector's
//! offset. It counts as found only when the template matches there clearly better than it
//! matches the same scene without the agent (at most [`ABSENT_SHARE`] of that error, and within
//! [`FOUND_RMS`] levels): an arm that faded or was never drawn does not match anywhere, and a
//! hand whose skin is close to the table's wood must be drawn accurately to count.

use wmunit_video::Frame;

/// Template radius in table heights (the gripper and the end of the forearm; palm and fingers).
pub const RADIUS: f64 = 0.1;
/// Search window: shifts up to this many pixels each way.
pub const SEARCH: i32 = 6;
/// Largest root-mean-square colour error (8-bit levels) at the best shift for a match:
/// ground-truth video frames match within a few levels, the thin gripper within ~20 after video
/// coding; an empty table differs from the arm's shell by tens of levels.
pub const FOUND_RMS: f64 = 30.0;
/// A match must also be within this share of the error of the template's best match in the
/// scene without the agent.
pub const ABSENT_SHARE: f64 = 0.75;

/// The appearance of the effector in one frame: its pixels (x, y, RGB) and where it is.
#[derive(Debug, Clone)]
pub struct Template {
    pixels: Vec<(i32, i32, [u8; 3])>,
    /// The recorded effector position, pixel-centre coordinates (pixel `x` spans `[x, x+1)`
    /// with its centre at `x`).
    pub at: (f64, f64),
    /// RMS error of the best match in the scene without the agent (`calibrate`).
    absent_rms: f64,
}

impl Template {
    /// The pixels of `agent_mask` within `RADIUS` of `at` in the clean render `frame`.
    pub fn new(frame: &Frame, agent_mask: &[bool], at: (f64, f64), px_per_unit: f64) -> Template {
        let r = RADIUS * px_per_unit;
        let (w, h) = frame.dimensions();
        let mut pixels = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                let (dx, dy) = (f64::from(x) - at.0, f64::from(y) - at.1);
                if agent_mask[i] && dx * dx + dy * dy <= r * r {
                    pixels.push((x as i32, y as i32, frame.get_pixel(x, y).0));
                }
            }
        }
        Template {
            pixels,
            at,
            absent_rms: f64::INFINITY,
        }
    }

    /// Sets how well the template matches `without_agent`, the same frame rendered without the
    /// agent: a match must beat that clearly.
    pub fn calibrate(&mut self, without_agent: &Frame) {
        if let Some(best) = search(without_agent, self) {
            self.absent_rms = best.1;
        }
    }

    /// The largest RMS error a match may have.
    pub fn threshold(&self) -> f64 {
        FOUND_RMS.min(ABSENT_SHARE * self.absent_rms)
    }

    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Mean squared colour error of the template shifted by `(dx, dy)` over `frame` (pixels
    /// shifted off the frame count as a full-scale error).
    fn cost(&self, frame: &Frame, dx: i32, dy: i32) -> f64 {
        let (w, h) = frame.dimensions();
        let mut sum = 0.0;
        for &(x, y, c) in &self.pixels {
            let (sx, sy) = (x + dx, y + dy);
            if sx < 0 || sy < 0 || sx >= w as i32 || sy >= h as i32 {
                sum += 3.0 * 255.0 * 255.0;
                continue;
            }
            let p = frame.get_pixel(sx as u32, sy as u32).0;
            for k in 0..3 {
                let d = f64::from(p[k]) - f64::from(c[k]);
                sum += d * d;
            }
        }
        sum / (3 * self.pixels.len().max(1)) as f64
    }
}

/// What the locator found in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Located {
    /// The effector's position in the frame (pixel-centre coordinates).
    pub at: (f64, f64),
    /// RMS colour error of the template at the best shift, in levels.
    pub rms: f64,
    /// Whether that is a match (see the module's comment).
    pub found: bool,
}

impl Located {
    /// Distance from the template's recorded position, in pixels.
    pub fn error(&self, truth: (f64, f64)) -> f64 {
        ((self.at.0 - truth.0).powi(2) + (self.at.1 - truth.1).powi(2)).sqrt()
    }
}

/// The best match of `template` in `frame` within `SEARCH` pixels; `None` for an empty template
/// (an effector entirely off the frame).
pub fn locate(frame: &Frame, template: &Template) -> Option<Located> {
    let (at, rms) = search(frame, template)?;
    Some(Located {
        at,
        rms,
        found: rms <= template.threshold(),
    })
}

/// The best shifted position of `template` over `frame` and its RMS error.
fn search(frame: &Frame, template: &Template) -> Option<((f64, f64), f64)> {
    if template.is_empty() {
        return None;
    }
    let n = (2 * SEARCH + 1) as usize;
    let costs: Vec<f64> = (-SEARCH..=SEARCH)
        .flat_map(|dy| (-SEARCH..=SEARCH).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| template.cost(frame, dx, dy))
        .collect();
    let (best, &c0) = costs.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let (bx, by) = (best % n, best / n);
    // Sub-pixel: the vertex of the parabola through the minimum and its two neighbours.
    let refine = |lo: Option<f64>, hi: Option<f64>| match (lo, hi) {
        (Some(l), Some(h)) => {
            let curvature = l + h - 2.0 * c0;
            if curvature > 0.0 {
                (0.5 * (l - h) / curvature).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        }
        _ => 0.0,
    };
    let at = |x: usize, y: usize| costs[y * n + x];
    let ox = refine(
        (bx > 0).then(|| at(bx - 1, by)),
        (bx + 1 < n).then(|| at(bx + 1, by)),
    );
    let oy = refine(
        (by > 0).then(|| at(bx, by - 1)),
        (by + 1 < n).then(|| at(bx, by + 1)),
    );
    let shift = (
        bx as f64 - f64::from(SEARCH) + ox,
        by as f64 - f64::from(SEARCH) + oy,
    );
    Some((
        (template.at.0 + shift.0, template.at.1 + shift.1),
        c0.sqrt(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmunit_data::tabletop::{Config, Kind, Split, agent_for, generate, render_masks, scale};

    /// `frame` moved by `(dx, dy)` whole pixels (edges repeated).
    fn shifted(frame: &Frame, dx: i32, dy: i32) -> Frame {
        let (w, h) = frame.dimensions();
        Frame::from_fn(w, h, |x, y| {
            let sx = (x as i32 - dx).clamp(0, w as i32 - 1) as u32;
            let sy = (y as i32 - dy).clamp(0, h as i32 - 1) as u32;
            *frame.get_pixel(sx, sy)
        })
    }

    #[test]
    fn finds_the_effector_where_it_is_and_not_where_it_is_not() {
        let config = Config::default();
        let px = f64::from(scale(config.height));
        for kind in [Kind::Humanoid, Kind::Human] {
            let ep = generate(0, Split::Test, 2, kind, &config);
            let agent = agent_for(kind, 0, Split::Test, 2, &config);
            let vectors: Vec<Vec<f32>> = ep
                .states
                .chunks_exact(kind.dim())
                .map(<[f32]>::to_vec)
                .collect();
            let masks = render_masks(&ep.trajectory, &agent, &vectors, &config);
            let t = 12;
            let e = agent.effector(&vectors[t]);
            let truth = (e.x * px - 0.5, e.y * px - 0.5);
            let mut template = Template::new(&ep.frames[t], &masks[t].effector, truth, px);
            assert!(
                template.pixels.len() > 20,
                "{kind:?}: {}",
                template.pixels.len()
            );
            let without = Frame::from_raw(64, 64, masks[t].without_agent.clone()).unwrap();
            template.calibrate(&without);
            // In its own frame: found, at the recorded position (the best whole-pixel shift is
            // zero; the sub-pixel refinement moves it by at most half a pixel each way).
            let near = |l: &Located, at: (f64, f64)| {
                (l.at.0 - at.0).abs() <= 0.5 && (l.at.1 - at.1).abs() <= 0.5
            };
            let l = locate(&ep.frames[t], &template).unwrap();
            assert!(
                l.found && l.rms < 1e-9 && near(&l, truth),
                "{kind:?}: {l:?}"
            );
            // The frame moved by (2, -1): found, moved by as much.
            let l = locate(&shifted(&ep.frames[t], 2, -1), &template).unwrap();
            let moved = (truth.0 + 2.0, truth.1 - 1.0);
            assert!(
                l.found && near(&l, moved),
                "{kind:?}: {l:?} against {moved:?}"
            );
            // The scene without the agent: nothing matches.
            assert!(!locate(&without, &template).unwrap().found, "{kind:?}");
        }
    }
}
