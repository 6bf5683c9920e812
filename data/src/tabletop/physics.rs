//! Object physics shared by every embodiment: what happens to objects depends only on the
//! effector's pose and grip, never on the body that carries it. That is what makes the other
//! embodiment's video a ground-truth counterfactual.

use serde::{Deserialize, Serialize};

use super::scene::{Object, Scene};

/// The end effector in table coordinates: the gripper's or the palm's centre, the direction it
/// points, and how closed it is (0 open, 1 closed). A closed effector is on the table (it grasps
/// and pushes); an open one hovers above the objects.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Effector {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub grip: f64,
}

impl Effector {
    pub fn closed(&self) -> bool {
        self.grip >= GRIP_CLOSED
    }
}

pub const GRIP_CLOSED: f64 = 0.5;
/// Radius of the closed effector's contact disc.
pub const CONTACT_RADIUS: f64 = 0.035;
/// How far from an object's centre a closing effector still catches it.
pub const GRASP_MARGIN: f64 = 0.02;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub width: f64,
    pub objects: Vec<Object>,
    /// The held object and its pose in the effector's frame (dx, dy, dyaw).
    pub held: Option<(usize, f64, f64, f64)>,
    was_closed: bool,
}

impl World {
    pub fn new(scene: &Scene) -> World {
        World {
            width: scene.width,
            objects: scene.objects.clone(),
            held: None,
            was_closed: false,
        }
    }

    /// Advances the objects by one frame given the effector's new pose.
    pub fn step(&mut self, e: &Effector) {
        let closed = e.closed();
        let (c, s) = (e.yaw.cos(), e.yaw.sin());
        if closed && !self.was_closed && self.held.is_none() {
            // Grasp the nearest object under the closing effector.
            let best = self
                .objects
                .iter()
                .enumerate()
                .map(|(i, o)| (i, (o.x - e.x).hypot(o.y - e.y), o))
                .filter(|(_, d, o)| *d < o.radius + GRASP_MARGIN)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, _, o)) = best {
                let (dx, dy) = (o.x - e.x, o.y - e.y);
                self.held = Some((i, c * dx + s * dy, -s * dx + c * dy, o.yaw - e.yaw));
            }
        }
        if !closed {
            self.held = None; // release: the object stays where it is
        }
        if let Some((i, lx, ly, lyaw)) = self.held {
            let o = &mut self.objects[i];
            o.x = e.x + c * lx - s * ly;
            o.y = e.y + s * lx + c * ly;
            o.yaw = e.yaw + lyaw;
        } else if closed {
            // A closed effector without an object pushes whatever it touches.
            for o in &mut self.objects {
                let (dx, dy) = (o.x - e.x, o.y - e.y);
                let d = dx.hypot(dy);
                let min = CONTACT_RADIUS + 0.9 * o.radius;
                if d < min {
                    let (ux, uy) = if d > 1e-9 {
                        (dx / d, dy / d)
                    } else {
                        (e.yaw.cos(), e.yaw.sin())
                    };
                    o.x = e.x + ux * min;
                    o.y = e.y + uy * min;
                }
            }
        }
        self.separate();
        self.was_closed = closed;
    }

    /// Pushed objects shove their neighbours (two relaxation passes) and stay on the table.
    fn separate(&mut self) {
        let held = self.held.map(|h| h.0);
        for _ in 0..2 {
            for i in 0..self.objects.len() {
                for j in i + 1..self.objects.len() {
                    let (a, b) = (&self.objects[i], &self.objects[j]);
                    let (dx, dy) = (b.x - a.x, b.y - a.y);
                    let d = dx.hypot(dy);
                    let min = 0.9 * (a.radius + b.radius);
                    if d >= min || d < 1e-9 || held == Some(i) || held == Some(j) {
                        continue;
                    }
                    let push = (min - d) / 2.0;
                    let (ux, uy) = (dx / d, dy / d);
                    self.objects[i].x -= ux * push;
                    self.objects[i].y -= uy * push;
                    self.objects[j].x += ux * push;
                    self.objects[j].y += uy * push;
                }
            }
        }
        for o in &mut self.objects {
            o.x = o.x.clamp(o.radius, self.width - o.radius);
            o.y = o.y.clamp(o.radius, 1.0 - o.radius);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tabletop::scene::{Shape, Task, Texture};

    fn scene() -> Scene {
        let o = |x, y| Object {
            shape: Shape::Block,
            colour: 0,
            x,
            y,
            yaw: 0.0,
            radius: 0.06,
        };
        Scene {
            width: 1.0,
            texture: Texture::Oak,
            texture_seed: 0,
            objects: vec![o(0.5, 0.5), o(0.8, 0.5)],
            containers: vec![],
            task: Task::PickPlace {
                object: 0,
                container: 0,
            },
        }
    }

    #[test]
    fn grasp_carry_release() {
        let mut w = World::new(&scene());
        let mut e = Effector {
            x: 0.51,
            y: 0.5,
            yaw: 0.0,
            grip: 0.0,
        };
        w.step(&e);
        assert!(w.held.is_none());
        e.grip = 1.0;
        w.step(&e);
        assert_eq!(w.held.map(|h| h.0), Some(0));
        e.x = 0.3;
        e.y = 0.3;
        w.step(&e);
        assert!((w.objects[0].x - 0.29).abs() < 1e-9 && (w.objects[0].y - 0.3).abs() < 1e-9);
        e.grip = 0.0;
        w.step(&e);
        e.x = 0.6;
        w.step(&e);
        assert!(w.held.is_none());
        assert!(
            (w.objects[0].x - 0.29).abs() < 1e-9,
            "released objects stay put"
        );
    }

    #[test]
    fn closed_effector_pushes_and_open_hovers() {
        let mut w = World::new(&scene());
        let mut e = Effector {
            x: 0.3,
            y: 0.5,
            yaw: 0.0,
            grip: 0.0,
        };
        w.step(&e);
        e.x = 0.5; // open: passes over the object
        w.step(&e);
        assert_eq!(w.objects[0].x, 0.5);
        let mut w = World::new(&scene());
        e = Effector {
            x: 0.3,
            y: 0.5,
            yaw: 0.0,
            grip: 1.0,
        };
        w.step(&e);
        for i in 0..10 {
            e.x = 0.3 + 0.02 * f64::from(i);
            w.step(&e);
        }
        assert!(w.held.is_none());
        assert!(
            w.objects[0].x > e.x + 0.08,
            "pushed ahead of the effector: {}",
            w.objects[0].x
        );
    }
}
