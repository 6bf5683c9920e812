//! The benchmark as an environment a policy acts in: from an episode's first frame, every action
//! (the embodiment's next state) moves the effector, the shared physics moves the objects, and the
//! renderer draws the frame the policy sees next. Run with an episode's own recorded actions it
//! reproduces that episode's frames exactly.

use wmunit_video::Frame;

use super::agent::Agent;
use super::generate::{Config, task_done};
use super::physics::World;
use super::raster::Canvas;
use super::render::{background, draw_objects, scale};
use super::scene::Scene;

pub struct Sim {
    scene: Scene,
    agent: Agent,
    config: Config,
    world: World,
    state: Vec<f32>,
    background: Canvas,
    canvas: Canvas,
    frame: Frame,
}

impl Sim {
    /// The world of `scene` with `agent` at `state` (its first frame is rendered at once).
    pub fn new(scene: Scene, agent: Agent, config: Config, state: &[f32]) -> Sim {
        let mut world = World::new(&scene);
        world.step(&agent.effector(state));
        let background = background(&scene, config.width, config.height);
        let canvas = Canvas::new(config.width as usize, config.height as usize);
        let mut sim = Sim {
            scene,
            agent,
            config,
            world,
            state: state.to_vec(),
            background,
            canvas,
            frame: Frame::default(),
        };
        sim.frame = sim.render();
        sim
    }

    fn render(&mut self) -> Frame {
        let px = scale(self.config.height);
        self.canvas.copy_from(&self.background);
        draw_objects(&mut self.canvas, &self.world, px);
        self.agent.render(&mut self.canvas, &self.state, px);
        Frame::from_raw(
            self.config.width,
            self.config.height,
            self.canvas.pixels.clone(),
        )
        .unwrap_or_default()
    }

    /// Applies `actions` (`[n, dim]` rows, each the next state) one frame each; returns the
    /// frames they produce.
    pub fn step(&mut self, actions: &[f32]) -> Vec<Frame> {
        let dim = self.agent.kind().dim();
        actions
            .chunks_exact(dim)
            .map(|a| {
                self.state = a.to_vec();
                self.world.step(&self.agent.effector(a));
                self.frame = self.render();
                self.frame.clone()
            })
            .collect()
    }

    /// The frame the policy sees now.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    pub fn state(&self) -> &[f32] {
        &self.state
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The task's success rule on the true world (the object in its container and released, or
    /// pushed far enough).
    pub fn success(&self) -> bool {
        task_done(&self.scene, &self.world)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tabletop::{Kind, Split, agent_for, generate};

    #[test]
    fn replaying_an_episode_reproduces_its_frames_and_outcome() {
        let config = Config::default();
        for (index, kind) in [(0, Kind::Humanoid), (3, Kind::Human)] {
            let ep = generate(5, Split::Test, index, kind, &config);
            let agent = agent_for(kind, 5, Split::Test, index, &config);
            let dim = kind.dim();
            let mut sim = Sim::new(
                ep.trajectory.scene.clone(),
                agent,
                config,
                &ep.states[..dim],
            );
            assert_eq!(sim.frame(), &ep.frames[0]);
            let n = ep.frames.len();
            // The action at frame t is the state at t + 1.
            let frames = sim.step(&ep.actions[..(n - 1) * dim]);
            assert_eq!(frames.as_slice(), &ep.frames[1..]);
            assert_eq!(sim.success(), ep.trajectory.success);
            assert_eq!(sim.state(), &ep.states[(n - 1) * dim..]);
        }
    }
}
