//! Scripted, noisy demonstrations: a plan of effector goals per task, followed with per-episode
//! speed, smooth lateral wander, jittered goals and random dwell times. The script acts on the
//! effector only, so both embodiments execute exactly the same plan.

use super::physics::{CONTACT_RADIUS, Effector, World};
use super::scene::{Scene, Task};
use crate::rng::Rng;

#[derive(Debug, Clone, Copy)]
enum Goal {
    /// An object's current centre plus an offset.
    Object(usize, f64, f64),
    Point(f64, f64),
    /// Push an object's centre to a point, steering behind it every frame (closed loop: a disc
    /// pushed off-centre slides sideways, and the pusher corrects).
    Push(usize, f64, f64),
    /// Stay where the effector is.
    Here,
}

#[derive(Debug, Clone, Copy)]
struct Phase {
    goal: Goal,
    grip: f64,
    dwell: usize,
}

pub struct Script {
    phases: Vec<Phase>,
    current: usize,
    dwelt: usize,
    speed: f64,
    yaw_offset: f64,
    wander: (f64, f64),
    base: (f64, f64),
    bounds: [f64; 4],
}

/// Where the agent's body is (the yaw points away from it).
pub fn body_base(width: f64) -> (f64, f64) {
    (width / 2.0, 1.12)
}

impl Script {
    pub fn plan(scene: &Scene, rng: &mut Rng) -> Script {
        let w = scene.width;
        let retreat = Goal::Point(rng.range(w * 0.3, w * 0.7), rng.range(0.74, 0.84));
        let mut phases = Vec::new();
        match scene.task {
            Task::PickPlace { object, container } => {
                let c = &scene.containers[container];
                let jitter = 0.3 * c.radius;
                let drop = Goal::Point(
                    c.x + rng.range(-jitter, jitter),
                    c.y + rng.range(-jitter, jitter),
                );
                phases.push(Phase {
                    goal: Goal::Object(object, 0.0, 0.0),
                    grip: 0.0,
                    dwell: rng.below(2),
                });
                phases.push(Phase {
                    goal: Goal::Object(object, 0.0, 0.0),
                    grip: 1.0,
                    dwell: 1 + rng.below(2),
                });
                phases.push(Phase {
                    goal: drop,
                    grip: 1.0,
                    dwell: rng.below(2),
                });
                phases.push(Phase {
                    goal: drop,
                    grip: 0.0,
                    dwell: 1 + rng.below(2),
                });
            }
            Task::Push {
                object,
                direction,
                distance,
            } => {
                let o = &scene.objects[object];
                let (dx, dy) = direction.vector();
                let behind = o.radius + CONTACT_RADIUS + 0.03;
                let start = Goal::Point(o.x - dx * behind, o.y - dy * behind);
                let push = Goal::Push(object, o.x + dx * distance, o.y + dy * distance);
                phases.push(Phase {
                    goal: start,
                    grip: 0.0,
                    dwell: rng.below(2),
                });
                phases.push(Phase {
                    goal: start,
                    grip: 1.0,
                    dwell: 1,
                });
                phases.push(Phase {
                    goal: push,
                    grip: 1.0,
                    dwell: 0,
                });
                // Open where the push ended, then retreat.
                phases.push(Phase {
                    goal: Goal::Here,
                    grip: 0.0,
                    dwell: 1,
                });
            }
        }
        phases.push(Phase {
            goal: retreat,
            grip: 0.0,
            dwell: 1 + rng.below(3),
        });
        Script {
            phases,
            current: 0,
            dwelt: 0,
            speed: rng.range(0.03, 0.05),
            yaw_offset: rng.range(-0.25, 0.25),
            wander: (0.0, 0.0),
            base: body_base(w),
            bounds: [0.05, 0.05, w - 0.05, 0.85],
        }
    }

    /// The starting pose: open, near the agent's side of the table.
    pub fn home(&self, rng: &mut Rng) -> Effector {
        let x = self.base.0 + rng.range(-0.15, 0.15);
        let y = rng.range(0.76, 0.84);
        Effector {
            x,
            y,
            yaw: self.yaw_towards(x, y),
            grip: 0.0,
        }
    }

    fn yaw_towards(&self, x: f64, y: f64) -> f64 {
        (y - self.base.1).atan2(x - self.base.0) + self.yaw_offset
    }

    /// The next effector pose, or `None` when the plan is complete.
    pub fn step(&mut self, e: &Effector, world: &World, rng: &mut Rng) -> Option<Effector> {
        let phase = *self.phases.get(self.current)?;
        let mut pushed_home = false;
        let (gx, gy) = match phase.goal {
            Goal::Object(i, dx, dy) => (world.objects[i].x + dx, world.objects[i].y + dy),
            Goal::Point(x, y) => (x, y),
            Goal::Here => (e.x, e.y),
            Goal::Push(i, tx, ty) => {
                let o = &world.objects[i];
                let (vx, vy) = (tx - o.x, ty - o.y);
                let rem = vx.hypot(vy);
                if rem < 0.015 {
                    pushed_home = true;
                    (e.x, e.y)
                } else {
                    // Aim a little inside the contact distance behind the object.
                    let reach = CONTACT_RADIUS + 0.9 * o.radius - rem.min(0.02);
                    (o.x - vx / rem * reach, o.y - vy / rem * reach)
                }
            }
        };
        let (dx, dy) = (gx - e.x, gy - e.y);
        let dist = dx.hypot(dy);
        let speed = self.speed * (1.0 + 0.15 * rng.normal()).max(0.3);
        let travel = dist.min(speed);
        let fade = (dist / 0.1).min(1.0);
        self.wander = (
            0.8 * self.wander.0 + 0.004 * rng.normal(),
            0.8 * self.wander.1 + 0.004 * rng.normal(),
        );
        let (mut x, mut y) = if dist > 1e-12 {
            (e.x + dx / dist * travel, e.y + dy / dist * travel)
        } else {
            (e.x, e.y)
        };
        x += self.wander.0 * fade;
        y += self.wander.1 * fade;
        let [x0, y0, x1, y1] = self.bounds;
        x = x.clamp(x0, x1);
        y = y.clamp(y0, y1);
        let grip_step = 0.35;
        let grip = e.grip + (phase.grip - e.grip).clamp(-grip_step, grip_step);
        let target_yaw = self.yaw_towards(x, y);
        let yaw = e.yaw + (target_yaw - e.yaw).clamp(-0.12, 0.12);
        let reached = match phase.goal {
            Goal::Push(..) => pushed_home,
            _ => (gx - x).hypot(gy - y) < 0.01,
        };
        let arrived = reached && (grip - phase.grip).abs() < 1e-9;
        if arrived {
            if self.dwelt >= phase.dwell {
                self.current += 1;
                self.dwelt = 0;
            } else {
                self.dwelt += 1;
            }
        }
        Some(Effector { x, y, yaw, grip })
    }
}
