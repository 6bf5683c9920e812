//! Episodes from seeds: simulate once (embodiment-agnostic), then render any embodiment doing it.

use serde::{Deserialize, Serialize};
use wmunit_video::Frame;

use super::agent::{Agent, Kind};
use super::physics::{Effector, World};
use super::raster::Canvas;
use super::render::{background, draw_objects, scale};
use super::scene::{Scene, Task};
use super::script::Script;
use super::split::Split;
use crate::rng::Rng;

pub const MAX_SIZE: u32 = 320;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub height: u32,
    pub width: u32,
    pub fps: f64,
    /// Episodes end when the plan completes or after this many frames.
    pub max_frames: usize,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            height: 64,
            width: 64,
            fps: 10.0,
            max_frames: 120,
        }
    }
}

impl Config {
    /// Parses `HxW` (height × width, as tensor shapes are written), e.g. `64x64` or `192x320`.
    pub fn with_size(mut self, size: &str) -> Result<Config, String> {
        let err = || {
            format!(
                "size `{size}`: expected HEIGHTxWIDTH with even sides from 32 to {MAX_SIZE}, e.g. 64x64"
            )
        };
        let (h, w) = size.split_once(['x', 'X']).ok_or_else(err)?;
        let (h, w): (u32, u32) = (
            h.trim().parse().map_err(|_| err())?,
            w.trim().parse().map_err(|_| err())?,
        );
        // Even sides for 4:2:0 video; the arm reaches tables up to 2:1 wide.
        if !(32..=MAX_SIZE).contains(&h)
            || !(32..=MAX_SIZE).contains(&w)
            || h % 2 == 1
            || w % 2 == 1
            || w > 2 * h
            || h > 2 * w
        {
            return Err(err());
        }
        self.height = h;
        self.width = w;
        Ok(self)
    }

    /// Table width in world units (the height is 1).
    pub fn table_width(&self) -> f64 {
        f64::from(self.width) / f64::from(self.height)
    }
}

/// What happened in one episode, independent of who did it.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub scene: Scene,
    pub effectors: Vec<Effector>,
    /// The world after each frame's effector pose was applied.
    pub worlds: Vec<World>,
    pub success: bool,
}

/// The random stream that decides the scene and the script of an episode.
pub fn episode_rng(seed: u64, split: Split, index: usize) -> Rng {
    Rng::derive(seed, split.name(), index as u64)
}

/// Rolls the scripted plan of episode `index` of `split` forward.
pub fn simulate(seed: u64, split: Split, index: usize, config: &Config) -> Trajectory {
    let mut rng = episode_rng(seed, split, index);
    let scene = Scene::sample(&mut rng, split, config.table_width());
    let mut script = Script::plan(&scene, &mut rng);
    let mut e = script.home(&mut rng);
    let mut world = World::new(&scene);
    world.step(&e);
    let mut effectors = vec![e];
    while effectors.len() < config.max_frames {
        let Some(next) = script.step(&e, &world, &mut rng) else {
            break;
        };
        e = next;
        world.step(&e);
        effectors.push(e);
    }
    replay(scene, effectors)
}

/// Runs the physics along any effector path (a recorded one, or one recovered from another
/// embodiment's states): the ground truth of what that motion does to this scene.
pub fn replay(scene: Scene, effectors: Vec<Effector>) -> Trajectory {
    let mut world = World::new(&scene);
    let mut worlds = Vec::with_capacity(effectors.len());
    for e in &effectors {
        world.step(e);
        worlds.push(world.clone());
    }
    let success = worlds.last().is_some_and(|w| task_done(&scene, w));
    Trajectory {
        scene,
        effectors,
        worlds,
        success,
    }
}

/// The task's success rule on a world: the object in its container and released, or pushed at
/// least 0.6 of the asked distance along the asked direction.
pub fn task_done(scene: &Scene, world: &World) -> bool {
    match scene.task {
        Task::PickPlace { object, container } => {
            let o = &world.objects[object];
            world.held.is_none() && scene.containers[container].contains(o.x, o.y)
        }
        Task::Push {
            object,
            direction,
            distance,
        } => {
            let (dx, dy) = direction.vector();
            let (a, b) = (&scene.objects[object], &world.objects[object]);
            (b.x - a.x) * dx + (b.y - a.y) * dy >= 0.6 * distance
        }
    }
}

/// One embodiment's recording of a trajectory.
#[derive(Debug, Clone)]
pub struct Episode {
    pub trajectory: Trajectory,
    pub kind: Kind,
    /// `[frames, dim]`: the agent's state at each frame.
    pub states: Vec<f32>,
    /// `[frames, dim]`: the command at each frame (the next frame's state; the last repeats).
    pub actions: Vec<f32>,
    pub frames: Vec<Frame>,
}

/// Renders `agent` performing `trajectory`.
pub fn record(trajectory: Trajectory, agent: &Agent, config: &Config) -> Episode {
    let n = trajectory.effectors.len();
    let vectors: Vec<Vec<f32>> = trajectory
        .effectors
        .iter()
        .map(|e| agent.vector(e))
        .collect();
    let mut actions = Vec::with_capacity(n * agent.kind().dim());
    for t in 0..n {
        actions.extend_from_slice(&vectors[(t + 1).min(n - 1)]);
    }
    let frames = render_frames(&trajectory, agent, &vectors, config);
    Episode {
        kind: agent.kind(),
        states: vectors.concat(),
        actions,
        frames,
        trajectory,
    }
}

pub fn render_frames(
    trajectory: &Trajectory,
    agent: &Agent,
    vectors: &[Vec<f32>],
    config: &Config,
) -> Vec<Frame> {
    let bg = background(&trajectory.scene, config.width, config.height);
    let px = scale(config.height);
    let mut canvas = Canvas::new(config.width as usize, config.height as usize);
    trajectory
        .worlds
        .iter()
        .zip(vectors)
        .map(|(world, v)| {
            canvas.copy_from(&bg);
            draw_objects(&mut canvas, world, px);
            agent.render(&mut canvas, v, px);
            Frame::from_raw(config.width, config.height, canvas.pixels.clone()).unwrap_or_default()
        })
        .collect()
}

/// The appearance stream of an episode's agent (separate from the scene's, so the two
/// embodiments see identical scenes and plans).
pub fn agent_for(kind: Kind, seed: u64, split: Split, index: usize, config: &Config) -> Agent {
    let mut rng = Rng::derive(
        seed,
        &format!("agent/{}/{}", kind.name(), split.name()),
        index as u64,
    );
    Agent::new(kind, config.table_width(), &mut rng)
}

/// Episode `index` of `split` performed by `kind`.
pub fn generate(seed: u64, split: Split, index: usize, kind: Kind, config: &Config) -> Episode {
    let trajectory = simulate(seed, split, index, config);
    record(
        trajectory,
        &agent_for(kind, seed, split, index, config),
        config,
    )
}

/// The counterfactual of an episode: the other embodiment performing the same effector path
/// in the same scene (recovered from the recorded states, so it also works on episodes read
/// back from a dataset).
pub fn counterfactual(
    scene: &Scene,
    states: &[f32],
    from: &Agent,
    to: &Agent,
    config: &Config,
) -> Episode {
    let effectors = states
        .chunks_exact(from.kind().dim())
        .map(|v| from.effector(v))
        .collect();
    record(replay(scene.clone(), effectors), to, config)
}
