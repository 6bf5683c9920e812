//! The latent positions the benchmark's objects cover, for `train wm --object-weight`: each
//! training episode's exact object masks (regenerated from its scene record) reduced to the
//! latent grid, a cell being the objects' when any of its pixels shows an object the agent does
//! not cover. A generated latent frame of a group of `g` frames takes the union of its frames'
//! cells, since the autoencoder codes the group's motion into that one latent.

use std::path::Path;

use anyhow::bail;
use wmunit_data::LoadedEpisode;
use wmunit_data::tabletop::{FrameMasks, SCENES_FILE};

use crate::tabletop_truth::Tabletop;

/// One dataset's object cells: `[episode][frame]`, `lh·lw` flags each.
pub struct ObjectCells {
    cells: usize,
    episodes: Vec<Vec<Vec<bool>>>,
}

impl ObjectCells {
    /// The cells of every episode of the dataset at `path` (frames `w × h`, latent grid
    /// `lh × lw`); refused for a dataset without the benchmark's scene records.
    pub fn load(
        path: &Path,
        episodes: &[LoadedEpisode],
        (w, h): (u32, u32),
        (lh, lw): (usize, usize),
    ) -> anyhow::Result<ObjectCells> {
        let Some(tabletop) = Tabletop::open(path)? else {
            bail!(
                "{}: --object-weight needs the benchmark's object masks, and this dataset has no \
                 meta/{SCENES_FILE} to render them from",
                path.display()
            );
        };
        let (w, h) = (w as usize, h as usize);
        if lh == 0 || lw == 0 || h % lh != 0 || w % lw != 0 {
            bail!(
                "{}: {w}x{h} frames do not divide into the {lw}x{lh} latent grid",
                path.display()
            );
        }
        let episodes = episodes
            .iter()
            .map(|ep| {
                let masks = tabletop.masks(ep.episode.index, &ep.episode.state)?;
                Ok(masks
                    .iter()
                    .map(|m| object_cells(m, (w, h), (lh, lw)))
                    .collect())
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(ObjectCells {
            cells: lh * lw,
            episodes,
        })
    }

    /// Appends the cells of the `horizon / g` generated latent frames of episode `e`'s chunk at
    /// frame `t` (latent `j` codes frames `t + 1 + j·g ..`), 1 where an object is, else 0.
    pub fn chunk(&self, e: usize, t: usize, horizon: usize, g: usize, out: &mut Vec<f32>) {
        let frames = &self.episodes[e];
        for j in 0..horizon / g {
            let first = t + 1 + j * g;
            let mut union = vec![false; self.cells];
            for f in frames.iter().skip(first).take(g) {
                for (u, &c) in union.iter_mut().zip(f) {
                    *u |= c;
                }
            }
            out.extend(union.iter().map(|&c| f32::from(u8::from(c))));
        }
    }
}

/// The latent cells (`lh × lw`, row-major) with at least one visible object pixel of a
/// `w × h` frame's masks.
fn object_cells(m: &FrameMasks, (w, h): (usize, usize), (lh, lw): (usize, usize)) -> Vec<bool> {
    let (sy, sx) = (h / lh, w / lw);
    let mut cells = vec![false; lh * lw];
    for (i, (&object, &agent)) in m.objects.iter().zip(&m.effector).enumerate() {
        if object && !agent {
            let (x, y) = (i % w, i / w);
            cells[(y / sy) * lw + x / sx] = true;
        }
    }
    cells
}

#[cfg(test)]
mod tests {
    use super::*;

    fn masks(
        w: usize,
        h: usize,
        objects: &[(usize, usize)],
        agent: &[(usize, usize)],
    ) -> FrameMasks {
        let mut m = FrameMasks {
            effector: vec![false; w * h],
            objects: vec![false; w * h],
            without_agent: Vec::new(),
        };
        for &(x, y) in objects {
            m.objects[y * w + x] = true;
        }
        for &(x, y) in agent {
            m.effector[y * w + x] = true;
        }
        m
    }

    #[test]
    fn a_cell_is_the_objects_where_an_uncovered_object_pixel_is() {
        // 8×8 frame, 2×2 grid of 4×4 cells: an object pixel in the top-left cell, another in the
        // bottom-right one under the agent.
        let m = masks(8, 8, &[(1, 2), (6, 6)], &[(6, 6), (5, 1)]);
        assert_eq!(
            object_cells(&m, (8, 8), (2, 2)),
            vec![true, false, false, false]
        );
    }

    #[test]
    fn a_dataset_without_scene_records_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let err = ObjectCells::load(dir.path(), &[], (64, 64), (16, 16))
            .err()
            .expect("refused");
        let msg = format!("{err:#}");
        assert!(
            msg.contains("--object-weight") && msg.contains(SCENES_FILE),
            "{msg}"
        );
    }

    #[test]
    fn a_latent_takes_the_union_of_its_groups_frames() {
        let cell = |k: usize| {
            let mut v = vec![false; 4];
            v[k] = true;
            v
        };
        let cells = ObjectCells {
            cells: 4,
            episodes: vec![vec![cell(0), cell(1), cell(2), cell(3), cell(0)]],
        };
        let mut out = Vec::new();
        // The chunk at frame 0, groups of 2: latent 0 codes frames 1-2, latent 1 frames 3-4.
        cells.chunk(0, 0, 4, 2, &mut out);
        assert_eq!(out, vec![0., 1., 1., 0., 1., 0., 0., 1.]);
        // One frame per latent: the frames themselves.
        out.clear();
        cells.chunk(0, 2, 2, 1, &mut out);
        assert_eq!(out, vec![0., 0., 0., 1., 1., 0., 0., 0.]);
    }
}
