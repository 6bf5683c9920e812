//! A tiny anti-aliased rasteriser: shapes are signed distance functions in pixel units, drawn
//! over their bounding box with one-pixel coverage ramps.

/// Signed distances, 2-D, in whatever unit the caller uses (negative inside).
pub mod sdf {
    #[inline]
    pub fn circle(x: f32, y: f32, r: f32) -> f32 {
        (x * x + y * y).sqrt() - r
    }

    #[inline]
    pub fn rect(x: f32, y: f32, hw: f32, hh: f32) -> f32 {
        let qx = x.abs() - hw;
        let qy = y.abs() - hh;
        let ox = qx.max(0.0);
        let oy = qy.max(0.0);
        (ox * ox + oy * oy).sqrt() + qx.max(qy).min(0.0)
    }

    /// Equilateral triangle of circumradius-like size `r`, pointing up (−y).
    #[inline]
    pub fn triangle(x: f32, y: f32, r: f32) -> f32 {
        const K: f32 = 1.732_050_8;
        let (mut px, mut py) = (x.abs() - r, -y + r / K);
        if px + K * py > 0.0 {
            (px, py) = ((px - K * py) / 2.0, (-K * px - py) / 2.0);
        }
        px -= px.clamp(-2.0 * r, 0.0);
        -(px * px + py * py).sqrt() * py.signum()
    }

    #[inline]
    pub fn hexagon(x: f32, y: f32, r: f32) -> f32 {
        const KX: f32 = -0.866_025_4;
        const KY: f32 = 0.5;
        const KZ: f32 = 0.577_350_26;
        let (mut px, mut py) = (x.abs(), y.abs());
        let d = 2.0 * (KX * px + KY * py).min(0.0);
        px -= d * KX;
        py -= d * KY;
        px -= px.clamp(-KZ * r, KZ * r);
        py -= r;
        (px * px + py * py).sqrt() * py.signum()
    }

    #[inline]
    pub fn cross(x: f32, y: f32, r: f32) -> f32 {
        rect(x, y, r, r * 0.36).min(rect(x, y, r * 0.36, r))
    }

    /// Capsule around the segment a→b (coordinates relative to a).
    #[inline]
    pub fn capsule(px: f32, py: f32, bx: f32, by: f32, r: f32) -> f32 {
        let bb = bx * bx + by * by;
        let h = if bb > 0.0 {
            ((px * bx + py * by) / bb).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (dx, dy) = (px - bx * h, py - by * h);
        (dx * dx + dy * dy).sqrt() - r
    }
}

pub type Rgb = [f32; 3];

/// An RGB8 image being drawn on.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize) -> Canvas {
        Canvas {
            width,
            height,
            pixels: vec![0; width * height * 3],
        }
    }

    pub fn copy_from(&mut self, other: &Canvas) {
        self.pixels.copy_from_slice(&other.pixels);
    }

    /// Blends `colour` with coverage from `dist(x, y)` (pixel units, negative inside) over the
    /// pixels whose centres lie within `[x0, x1] × [y0, y1]`. `opacity` scales the coverage.
    #[inline]
    pub fn fill(
        &mut self,
        bbox: [f32; 4],
        colour: Rgb,
        opacity: f32,
        dist: impl Fn(f32, f32) -> f32,
    ) {
        let [x0, y0, x1, y1] = bbox;
        let xs = (x0 - 1.0).floor().max(0.0) as usize;
        let ys = (y0 - 1.0).floor().max(0.0) as usize;
        let xe = ((x1 + 1.0).ceil().max(0.0) as usize).min(self.width);
        let ye = ((y1 + 1.0).ceil().max(0.0) as usize).min(self.height);
        for y in ys..ye {
            let py = y as f32 + 0.5;
            let row = &mut self.pixels[y * self.width * 3..(y + 1) * self.width * 3];
            for x in xs..xe {
                let a = (0.5 - dist(x as f32 + 0.5, py)).clamp(0.0, 1.0) * opacity;
                if a > 0.0 {
                    let p = &mut row[x * 3..x * 3 + 3];
                    for c in 0..3 {
                        let v = f32::from(p[c]);
                        p[c] = (v + (colour[c] - v) * a + 0.5) as u8;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sdf_signs() {
        for f in [sdf::circle, sdf::triangle, sdf::hexagon, sdf::cross] {
            assert!(f(0.0, 0.0, 1.0) < 0.0);
            assert!(f(3.0, 0.5, 1.0) > 0.0);
        }
        assert!((sdf::rect(2.0, 0.0, 1.0, 1.0) - 1.0).abs() < 1e-6);
        assert!((sdf::capsule(1.0, 1.0, 2.0, 0.0, 0.5) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn fill_covers_the_shape_and_only_it() {
        let mut c = Canvas::new(16, 16);
        c.fill([4.0, 4.0, 12.0, 12.0], [255.0, 0.0, 0.0], 1.0, |x, y| {
            sdf::circle(x - 8.0, y - 8.0, 4.0)
        });
        let at = |x: usize, y: usize| c.pixels[(y * 16 + x) * 3];
        assert_eq!(at(8, 8), 255);
        assert_eq!(at(0, 0), 0);
        let edge = at(11, 8); // centre 11.5 is 3.5 from 8: inside by half a pixel
        assert!(edge > 200, "{edge}");
    }
}
