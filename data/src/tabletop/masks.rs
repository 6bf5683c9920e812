//! Exact masks of what moves in a frame: the pixels the renderer paints for the objects and for
//! the agent (arm links and gripper, or sleeve, palm and fingers). They come from the renderer
//! itself — a pixel belongs to a layer when drawing that layer changes it — so they need no
//! threshold and hold for any table texture.

use super::agent::Agent;
use super::generate::{Config, Trajectory};
use super::raster::Canvas;
use super::render::{background, draw_objects, scale};

/// One frame's layers, one flag per pixel (row-major).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameMasks {
    /// Pixels the agent covers.
    pub effector: Vec<bool>,
    /// Pixels the objects cover (under the agent too).
    pub objects: Vec<bool>,
    /// The frame without the agent (RGB8, row-major): what a locator must not mistake for it.
    pub without_agent: Vec<u8>,
}

fn changed(before: &Canvas, after: &Canvas) -> Vec<bool> {
    before
        .pixels
        .chunks_exact(3)
        .zip(after.pixels.chunks_exact(3))
        .map(|(a, b)| a != b)
        .collect()
}

/// The masks of every frame of `trajectory` as `agent` performs it (`vectors`: the agent's state
/// per frame, as [`super::render_frames`] takes them).
pub fn render_masks(
    trajectory: &Trajectory,
    agent: &Agent,
    vectors: &[Vec<f32>],
    config: &Config,
) -> Vec<FrameMasks> {
    let bg = background(&trajectory.scene, config.width, config.height);
    let px = scale(config.height);
    let mut with_objects = Canvas::new(config.width as usize, config.height as usize);
    let mut with_agent = with_objects.clone();
    trajectory
        .worlds
        .iter()
        .zip(vectors)
        .map(|(world, v)| {
            with_objects.copy_from(&bg);
            draw_objects(&mut with_objects, world, px);
            with_agent.copy_from(&with_objects);
            agent.render(&mut with_agent, v, px);
            FrameMasks {
                effector: changed(&with_objects, &with_agent),
                objects: changed(&bg, &with_objects),
                without_agent: with_objects.pixels.clone(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tabletop::{Kind, Split, generate};

    #[test]
    fn masks_cover_the_agent_and_the_objects_and_nothing_else() {
        let config = Config::default();
        for kind in [Kind::Humanoid, Kind::Human] {
            let ep = generate(0, Split::Test, 1, kind, &config);
            let agent = crate::tabletop::agent_for(kind, 0, Split::Test, 1, &config);
            let vectors: Vec<Vec<f32>> = ep
                .states
                .chunks_exact(kind.dim())
                .map(<[f32]>::to_vec)
                .collect();
            let masks = render_masks(&ep.trajectory, &agent, &vectors, &config);
            assert_eq!(masks.len(), ep.frames.len());
            let bg = background(&ep.trajectory.scene, config.width, config.height);
            for (m, frame) in masks.iter().zip(&ep.frames) {
                let n = m.effector.len();
                let agent_share = m.effector.iter().filter(|&&b| b).count() as f64 / n as f64;
                let object_share = m.objects.iter().filter(|&&b| b).count() as f64 / n as f64;
                // The agent and the objects are a few percent of the table each.
                assert!(
                    (0.005..0.3).contains(&agent_share),
                    "{kind:?}: {agent_share}"
                );
                assert!(
                    (0.002..0.2).contains(&object_share),
                    "{kind:?}: {object_share}"
                );
                // Outside both masks the frame is the background, exactly.
                for (i, (p, b)) in frame
                    .as_raw()
                    .chunks_exact(3)
                    .zip(bg.pixels.chunks_exact(3))
                    .enumerate()
                {
                    if !m.effector[i] && !m.objects[i] {
                        assert_eq!(p, b, "{kind:?} pixel {i}");
                    }
                }
            }
        }
    }
}
