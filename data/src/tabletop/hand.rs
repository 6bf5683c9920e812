//! The human hand: a forearm reaching in from the near edge, a palm and five fingers that curl
//! as they close. State and action are `[wrist_x, wrist_y, wrist_yaw, thumb, index, middle,
//! ring, little]` (table units, radians, closures 0 open … 1 closed).

use super::physics::Effector;
use super::raster::{Canvas, sdf};

pub const DIM: usize = 8;

/// Per-finger closure offsets of one person (zero mean, so the grip is the mean closure).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hand {
    pub finger_bias: [f64; 5],
    pub skin: [f32; 3],
    pub sleeve: [f32; 3],
}

impl Hand {
    pub fn vector(&self, e: &Effector) -> [f32; DIM] {
        let mut v = [
            e.x as f32,
            e.y as f32,
            e.yaw as f32,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ];
        for (i, b) in self.finger_bias.iter().enumerate() {
            // Fingers lead or lag the grip a little; fully open and fully closed stay exact.
            let g = e.grip.clamp(0.0, 1.0);
            v[3 + i] = (g + b * g * (1.0 - g) * 4.0) as f32;
        }
        v
    }

    /// The effector a hand vector describes: the palm centre, its yaw and the mean closure.
    pub fn effector(v: &[f32]) -> Effector {
        let grip = v[3..8].iter().map(|&f| f64::from(f)).sum::<f64>() / 5.0;
        Effector {
            x: f64::from(v[0]),
            y: f64::from(v[1]),
            yaw: f64::from(v[2]),
            grip,
        }
    }

    pub fn render(&self, canvas: &mut Canvas, v: &[f32], px: f32) {
        let (x, y, yaw) = (v[0] * px, v[1] * px, v[2]);
        let (ux, uy) = (yaw.cos(), yaw.sin());
        let (nx, ny) = (-uy, ux);
        let skin = self.skin;
        let shade = [skin[0] * 0.8, skin[1] * 0.72, skin[2] * 0.7];
        let capsule =
            |canvas: &mut Canvas, a: (f32, f32), b: (f32, f32), w: f32, colour: [f32; 3]| {
                let bbox = [
                    a.0.min(b.0) - w,
                    a.1.min(b.1) - w,
                    a.0.max(b.0) + w,
                    a.1.max(b.1) + w,
                ];
                canvas.fill(bbox, colour, 1.0, |px_, py_| {
                    sdf::capsule(px_ - a.0, py_ - a.1, b.0 - a.0, b.1 - a.1, w)
                });
            };
        // Forearm in a sleeve, coming from behind the palm.
        let wrist = (x - ux * 0.06 * px, y - uy * 0.06 * px);
        let elbow = (wrist.0 - ux * 0.9 * px, wrist.1 - uy * 0.9 * px);
        capsule(canvas, elbow, wrist, 0.05 * px, self.sleeve);
        capsule(
            canvas,
            (wrist.0 - ux * 0.02 * px, wrist.1 - uy * 0.02 * px),
            (x, y),
            0.04 * px,
            skin,
        );
        // Palm: a rounded rectangle along the yaw.
        let (hw, hh) = (0.045 * px, 0.05 * px);
        let r = hw.max(hh) * 1.5;
        canvas.fill([x - r, y - r, x + r, y + r], shade, 1.0, |qx, qy| {
            let (dx, dy) = (qx - x, qy - y);
            sdf::rect(dx * ux + dy * uy, dx * nx + dy * ny, hw, hh) - 0.012 * px
        });
        canvas.fill([x - r, y - r, x + r, y + r], skin, 1.0, |qx, qy| {
            let (dx, dy) = (qx - x, qy - y);
            sdf::rect(
                dx * ux + dy * uy,
                dx * nx + dy * ny,
                hw - 0.008 * px,
                hh - 0.008 * px,
            ) - 0.01 * px
        });
        // Four fingers from the palm's far edge, shortening as they curl; the thumb from the side.
        for (i, off) in [-0.036f32, -0.012, 0.012, 0.036].iter().enumerate() {
            let closure = v[4 + i].clamp(0.0, 1.0);
            let len = (0.075 - 0.055 * closure) * px;
            let a = (x + ux * hw + nx * off * px, y + uy * hw + ny * off * px);
            let b = (a.0 + ux * len, a.1 + uy * len);
            capsule(canvas, a, b, 0.013 * px, shade);
            capsule(canvas, a, b, 0.009 * px, skin);
        }
        let thumb = v[3].clamp(0.0, 1.0);
        let a = (x + nx * hh * 0.9, y + ny * hh * 0.9);
        let dir = (
            ux * (0.4 + 0.5 * thumb) + nx * (0.9 - 0.8 * thumb),
            uy * (0.4 + 0.5 * thumb) + ny * (0.9 - 0.8 * thumb),
        );
        let b = (a.0 + dir.0 * 0.06 * px, a.1 + dir.1 * 0.06 * px);
        capsule(canvas, a, b, 0.014 * px, shade);
        capsule(canvas, a, b, 0.01 * px, skin);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_and_effector_agree() {
        let hand = Hand {
            finger_bias: [0.1, -0.05, 0.0, 0.02, -0.07],
            skin: [0.0; 3],
            sleeve: [0.0; 3],
        };
        for grip in [0.0, 0.3, 0.5, 1.0] {
            let e = Effector {
                x: 0.4,
                y: 0.6,
                yaw: -1.0,
                grip,
            };
            let back = Hand::effector(&hand.vector(&e));
            assert!((back.x - e.x).abs() < 1e-6 && (back.yaw - e.yaw).abs() < 1e-6);
            assert!(
                (back.grip - grip).abs() < 1e-6,
                "grip {grip} came back {}",
                back.grip
            );
        }
    }
}
