//! The tabletop benchmark: a deterministic top-down table on which a human hand and a humanoid
//! arm do the same pick-and-place and push tasks with the same effect on the objects, so the
//! other embodiment's video of any episode is known exactly (a ground-truth counterfactual).
//!
//! Pipeline: [`Scene::sample`] (objects, containers, texture, task for a split) →
//! [`simulate`] (scripted noisy effector path + shared physics, embodiment-agnostic) →
//! [`record`] (one embodiment's states, actions and rendered frames) → [`write_dataset`].

mod agent;
mod dataset;
mod generate;
mod hand;
mod humanoid;
mod masks;
mod physics;
mod raster;
mod render;
mod scene;
mod script;
mod sim;
mod split;

pub use agent::{Agent, Kind};
pub use dataset::{
    CounterfactualRequest, EpisodeRecord, GenReport, GenRequest, SCENES_FILE, VIDEO_KEY,
    read_records, write_counterfactual, write_dataset,
};
pub use generate::{
    Config, Episode, Trajectory, agent_for, counterfactual, episode_rng, generate, record,
    render_frames, replay, simulate, task_done,
};
pub use hand::Hand;
pub use humanoid::Arm;
pub use masks::{FrameMasks, render_masks};
pub use physics::{Effector, World};
pub use render::scale;
pub use scene::{
    COLOURS, CONTAINER_COLOURS, Container, ContainerKind, Direction, Object, Scene, Shape, Task,
    Texture,
};
pub use script::Script;
pub use sim::Sim;
pub use split::Split;
