//! The humanoid arm: a torso below the table's near edge, then waist → shoulder → elbow → wrist
//! → two-finger gripper. State and action are joint positions `[waist, shoulder, elbow, wrist,
//! gripper]` (radians; gripper 0 open … 1 closed).

use std::f64::consts::{FRAC_PI_2, PI};

use super::physics::Effector;
use super::raster::{Canvas, sdf};

/// Joint-space vector width.
pub const DIM: usize = 5;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arm {
    /// Torso centre (below the visible table).
    pub base: (f64, f64),
    /// Shoulder offset from the torso centre, in the waist's frame.
    pub shoulder: (f64, f64),
    pub upper: f64,
    pub fore: f64,
    /// Wrist to gripper centre.
    pub hand: f64,
    /// How much of the heading to the target the waist takes.
    pub waist_share: f64,
}

fn wrap(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI
    } else if a <= -PI {
        a += 2.0 * PI
    }
    a
}

/// The five points of the arm in table coordinates.
pub struct Pose {
    pub torso: (f64, f64),
    pub shoulder: (f64, f64),
    pub elbow: (f64, f64),
    pub wrist: (f64, f64),
    pub effector: Effector,
}

impl Arm {
    /// An arm that reaches the whole placement area of a table `width` wide (height 1).
    pub fn for_table(width: f64) -> Arm {
        let base = (width / 2.0, 1.12);
        // Farthest point the scripts ever target, from the torso.
        let far = (width / 2.0 - 0.05).hypot(base.1 - 0.05);
        let s = (far / 1.02).max(1.0);
        Arm {
            base,
            shoulder: (0.13, -0.03),
            upper: 0.58 * s,
            fore: 0.52 * s,
            hand: 0.07,
            waist_share: 0.35,
        }
    }

    fn shoulder_at(&self, waist: f64) -> (f64, f64) {
        let (c, s) = (waist.cos(), waist.sin());
        let (ox, oy) = self.shoulder;
        (self.base.0 + c * ox - s * oy, self.base.1 + s * ox + c * oy)
    }

    /// Forward kinematics.
    pub fn pose(&self, q: &[f32]) -> Pose {
        let q: Vec<f64> = q.iter().map(|&v| f64::from(v)).collect();
        let shoulder = self.shoulder_at(q[0]);
        let a1 = -FRAC_PI_2 + q[0] + q[1];
        let a2 = a1 + q[2];
        let yaw = a2 + q[3];
        let elbow = (
            shoulder.0 + self.upper * a1.cos(),
            shoulder.1 + self.upper * a1.sin(),
        );
        let wrist = (
            elbow.0 + self.fore * a2.cos(),
            elbow.1 + self.fore * a2.sin(),
        );
        Pose {
            torso: self.base,
            shoulder,
            elbow,
            wrist,
            effector: Effector {
                x: wrist.0 + self.hand * yaw.cos(),
                y: wrist.1 + self.hand * yaw.sin(),
                yaw: wrap(yaw),
                grip: q[4],
            },
        }
    }

    /// Inverse kinematics (elbow to the outside). Unreachable targets are clamped to the
    /// workspace boundary; the scripts keep targets inside it.
    pub fn joints(&self, e: &Effector) -> [f32; DIM] {
        let wrist = (e.x - self.hand * e.yaw.cos(), e.y - self.hand * e.yaw.sin());
        let heading = (wrist.0 - self.base.0).atan2(self.base.1 - wrist.1);
        let waist = self.waist_share * heading;
        let s = self.shoulder_at(waist);
        let (dx, dy) = (wrist.0 - s.0, wrist.1 - s.1);
        let (l1, l2) = (self.upper, self.fore);
        let d = dx.hypot(dy).clamp((l1 - l2).abs() + 1e-6, l1 + l2 - 1e-6);
        let cos_e = ((d * d - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
        let elbow = cos_e.acos(); // positive: the elbow bends outwards for a right arm
        let a1 = dy.atan2(dx) - (l2 * elbow.sin()).atan2(l1 + l2 * elbow.cos());
        let shoulder = wrap(a1 - (-FRAC_PI_2 + waist));
        let wrist_q = wrap(e.yaw - (a1 + elbow));
        [
            waist as f32,
            shoulder as f32,
            elbow as f32,
            wrist_q as f32,
            e.grip as f32,
        ]
    }

    pub fn render(&self, canvas: &mut Canvas, q: &[f32], px: f32) {
        let p = self.pose(q);
        let pt = |a: (f64, f64)| (a.0 as f32 * px, a.1 as f32 * px);
        const SHELL: [f32; 3] = [215.0, 218.0, 225.0];
        const DARK: [f32; 3] = [60.0, 64.0, 72.0];
        const JOINT: [f32; 3] = [95.0, 100.0, 112.0];
        let torso = pt(p.torso);
        let r = 0.2 * px;
        canvas.fill(
            [torso.0 - r, torso.1 - r, torso.0 + r, torso.1 + r],
            DARK,
            1.0,
            |x, y| sdf::circle(x - torso.0, y - torso.1, r),
        );
        canvas.fill(
            [torso.0 - r, torso.1 - r, torso.0 + r, torso.1 + r],
            SHELL,
            1.0,
            |x, y| sdf::circle(x - torso.0, y - torso.1, r - 0.012 * px),
        );
        let link = |canvas: &mut Canvas, a: (f32, f32), b: (f32, f32), w: f32| {
            let bbox = [
                a.0.min(b.0) - w,
                a.1.min(b.1) - w,
                a.0.max(b.0) + w,
                a.1.max(b.1) + w,
            ];
            let (bx, by) = (b.0 - a.0, b.1 - a.1);
            canvas.fill(bbox, DARK, 1.0, |x, y| {
                sdf::capsule(x - a.0, y - a.1, bx, by, w)
            });
            canvas.fill(bbox, SHELL, 1.0, |x, y| {
                sdf::capsule(x - a.0, y - a.1, bx, by, w - 0.012 * px)
            });
        };
        let (s, el, w) = (pt(p.shoulder), pt(p.elbow), pt(p.wrist));
        link(canvas, s, el, 0.05 * px);
        link(canvas, el, w, 0.042 * px);
        for (c, rad) in [(s, 0.04), (el, 0.032)] {
            let r = rad * px;
            canvas.fill([c.0 - r, c.1 - r, c.0 + r, c.1 + r], JOINT, 1.0, |x, y| {
                sdf::circle(x - c.0, y - c.1, r)
            });
        }
        // Gripper: a palm bar across the wrist and two fingers whose gap closes with the grip.
        let e = p.effector;
        let (ux, uy) = (e.yaw.cos() as f32, e.yaw.sin() as f32);
        let (nx, ny) = (-uy, ux);
        let gap = (0.045 - 0.03 * e.grip.clamp(0.0, 1.0)) as f32 * px;
        let half = 0.05 * px;
        let bar_a = (w.0 - nx * half, w.1 - ny * half);
        link(
            canvas,
            bar_a,
            (w.0 + nx * half, w.1 + ny * half),
            0.018 * px,
        );
        for side in [-1.0f32, 1.0] {
            let a = (w.0 + nx * gap * side, w.1 + ny * gap * side);
            let b = (a.0 + ux * 0.1 * px, a.1 + uy * 0.1 * px);
            let fw = 0.014 * px;
            let bbox = [
                a.0.min(b.0) - fw,
                a.1.min(b.1) - fw,
                a.0.max(b.0) + fw,
                a.1.max(b.1) + fw,
            ];
            canvas.fill(bbox, DARK, 1.0, |x, y| {
                sdf::capsule(x - a.0, y - a.1, b.0 - a.0, b.1 - a.1, fw)
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_inverts_fk_over_the_workspace() {
        for width in [1.0, 320.0 / 192.0] {
            let arm = Arm::for_table(width);
            let [x0, y0, x1, y1] = [0.05, 0.05, width - 0.05, 0.85];
            for i in 0..=10 {
                for j in 0..=10 {
                    let e = Effector {
                        x: x0 + (x1 - x0) * f64::from(i) / 10.0,
                        y: y0 + (y1 - y0) * f64::from(j) / 10.0,
                        yaw: -1.2 + 0.1 * f64::from(i),
                        grip: 0.3,
                    };
                    let back = arm.pose(&arm.joints(&e)).effector;
                    let err = (back.x - e.x).hypot(back.y - e.y);
                    assert!(
                        err < 1e-5,
                        "width {width}: ({}, {}) came back {err} off",
                        e.x,
                        e.y
                    );
                    assert!((wrap(back.yaw - e.yaw)).abs() < 1e-5);
                }
            }
        }
    }
}
