//! Policies that act from what they see: given the frame in front of them and the body's state,
//! the next chunk of raw actions. The tabletop benchmark's policies are its scripted demonstrator
//! made closed-loop — it finds the task's object in the frame it is given with the object
//! detector ([`centroid`]), never in the simulator's state — and degraded variants of it with
//! clearly different success rates, so that a world model's ranking of them can be checked
//! against the simulator's.
//!
//! What a tabletop policy is told with its task (as an instruction would): the table's layout at
//! the start (containers and the other objects) and which object to move, by colour. What it
//! perceives: the task object's position, in every frame it is given. Between two frames it
//! predicts the object with the benchmark's physics from its own motion (a carried object moves
//! with the gripper; a pushed one is shoved), and each new frame corrects the prediction.

use anyhow::bail;
use wmunit_data::rng::Rng;
use wmunit_data::tabletop::{Agent, Effector, Scene, Script, Task, World, scale};
use wmunit_video::Frame;

use crate::object_position::{centroid, task_colour};

/// A policy: the next `horizon` actions (`[horizon, action_dim]`, the embodiment's raw units)
/// from the frame it sees and the body's state.
pub trait Policy {
    fn name(&self) -> &str;
    fn act(&mut self, frame: &Frame, state: &[f32], horizon: usize) -> Vec<f32>;
}

/// How a tabletop policy departs from the demonstrator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Variant {
    /// The demonstrator itself.
    Scripted,
    /// Its motion plus a slowly varying random drift (standard deviation of the drift's steps,
    /// table units per frame).
    Noisy(f64),
    /// It perceives the task object this far (table units) from where it is: it reaches, grasps
    /// and pushes at the wrong place.
    Biased(f64),
    /// It stops moving after this many frames, wherever it is.
    Lazy(usize),
}

/// The tabletop policies by name, as `wmunit eval policy --policy` and `wmunit interact` take them.
pub const TABLETOP_POLICIES: &[(&str, Variant, &str)] = &[
    (
        "scripted",
        Variant::Scripted,
        "the closed-loop demonstrator",
    ),
    (
        "noisy",
        Variant::Noisy(0.01),
        "the demonstrator with a random drift",
    ),
    (
        "biased",
        Variant::Biased(0.08),
        "the demonstrator misjudging the object's position by 0.08",
    ),
    (
        "lazy",
        Variant::Lazy(16),
        "the demonstrator stopping after 16 frames",
    ),
];

/// The variant called `name`; an error lists the known ones.
pub fn variant(name: &str) -> anyhow::Result<Variant> {
    match TABLETOP_POLICIES.iter().find(|(n, ..)| *n == name) {
        Some((_, v, _)) => Ok(*v),
        None => bail!(
            "policy `{name}`: expected one of {}",
            TABLETOP_POLICIES
                .iter()
                .map(|(n, _, what)| format!("`{n}` ({what})"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn task_object(scene: &Scene) -> usize {
    match scene.task {
        Task::PickPlace { object, .. } | Task::Push { object, .. } => object,
    }
}

/// A tabletop policy for one episode.
pub struct TabletopPolicy {
    name: String,
    variant: Variant,
    agent: Agent,
    /// The layout the policy was told, with the task object where it perceived it.
    scene: Scene,
    object: usize,
    colour: [f32; 3],
    px: f64,
    script: Option<Script>,
    belief: Option<World>,
    rng: Rng,
    frames: usize,
    drift: (f64, f64),
}

impl TabletopPolicy {
    /// The policy `name` for an episode of `scene` performed by `agent`, at `height`-pixel
    /// frames; `seed` drives its own randomness (the demonstrator's speed, dwell, noise).
    pub fn new(
        name: &str,
        scene: &Scene,
        agent: Agent,
        height: u32,
        seed: u64,
    ) -> anyhow::Result<TabletopPolicy> {
        Ok(TabletopPolicy {
            name: name.to_string(),
            variant: variant(name)?,
            agent,
            scene: scene.clone(),
            object: task_object(scene),
            colour: task_colour(scene),
            px: f64::from(scale(height)),
            script: None,
            belief: None,
            rng: Rng::derive(seed, &format!("policy/{name}"), 0),
            frames: 0,
            drift: (0.0, 0.0),
        })
    }

    /// Where the task object is in `frame`, in table units (biased for that variant).
    fn perceive(&self, frame: &Frame) -> Option<(f64, f64)> {
        let (x, y) = centroid(frame, self.colour)?;
        let (x, y) = ((x + 0.5) / self.px, (y + 0.5) / self.px);
        Some(match self.variant {
            Variant::Biased(b) => (x + b, y + 0.5 * b),
            _ => (x, y),
        })
    }
}

impl Policy for TabletopPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, frame: &Frame, state: &[f32], horizon: usize) -> Vec<f32> {
        let mut e = self.agent.effector(state);
        let seen = self.perceive(frame);
        let object = self.object;
        if self.script.is_none() {
            // The plan is made from the first frame: where the object was seen.
            if let Some((x, y)) = seen {
                self.scene.objects[object].x = x;
                self.scene.objects[object].y = y;
            }
            self.script = Some(Script::plan(&self.scene, &mut self.rng));
            let mut world = World::new(&self.scene);
            world.step(&e);
            self.belief = Some(world);
        }
        let (Some(script), Some(belief)) = (self.script.as_mut(), self.belief.as_mut()) else {
            return Vec::new();
        };
        if let Some((x, y)) = seen {
            let held = belief.held.is_some_and(|h| h.0 == object);
            let o = &mut belief.objects[object];
            // A held object is where the gripper is; one seen far from it was not grasped.
            if !held || (o.x - x).hypot(o.y - y) > 2.0 * o.radius {
                if held {
                    belief.held = None;
                }
                o.x = x;
                o.y = y;
            }
        }
        let mut out = Vec::with_capacity(horizon * self.agent.kind().dim());
        for _ in 0..horizon {
            let stopped = matches!(self.variant, Variant::Lazy(n) if self.frames >= n);
            let mut next = if stopped {
                e
            } else {
                script.step(&e, belief, &mut self.rng).unwrap_or(e)
            };
            if let Variant::Noisy(sigma) = self.variant {
                self.drift = (
                    0.9 * self.drift.0 + sigma * self.rng.normal(),
                    0.9 * self.drift.1 + sigma * self.rng.normal(),
                );
                next = Effector {
                    x: next.x + self.drift.0,
                    y: next.y + self.drift.1,
                    ..next
                };
            }
            belief.step(&next);
            e = next;
            out.extend(self.agent.vector(&e));
            self.frames += 1;
        }
        out
    }
}
