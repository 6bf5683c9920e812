//! What is on the table: objects, containers, the table's texture, and the task, sampled per
//! episode from the split's variation axes.

use serde::{Deserialize, Serialize};

use super::split::Split;
use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    Block,
    Ball,
    Triangle,
    /// Held out: only in the `unseen-shape` split.
    Hexagon,
    /// Held out: only in the `unseen-shape` split.
    Cross,
}

impl Shape {
    pub const SEEN: [Shape; 3] = [Shape::Block, Shape::Ball, Shape::Triangle];
    pub const UNSEEN: [Shape; 2] = [Shape::Hexagon, Shape::Cross];

    pub fn name(self) -> &'static str {
        match self {
            Shape::Block => "block",
            Shape::Ball => "ball",
            Shape::Triangle => "triangle",
            Shape::Hexagon => "hexagon",
            Shape::Cross => "cross",
        }
    }
}

/// Object colours: the first six are seen in training, the last two only in `unseen-colour`.
pub const COLOURS: [(&str, [f32; 3]); 8] = [
    ("red", [205.0, 45.0, 40.0]),
    ("green", [40.0, 165.0, 65.0]),
    ("blue", [40.0, 85.0, 205.0]),
    ("yellow", [235.0, 205.0, 40.0]),
    ("purple", [135.0, 60.0, 175.0]),
    ("orange", [245.0, 135.0, 30.0]),
    ("cyan", [40.0, 195.0, 205.0]),
    ("pink", [245.0, 125.0, 175.0]),
];
pub const SEEN_COLOURS: usize = 6;

pub const CONTAINER_COLOURS: [(&str, [f32; 3]); 4] = [
    ("white", [240.0, 240.0, 235.0]),
    ("black", [35.0, 35.0, 40.0]),
    ("brown", [120.0, 75.0, 40.0]),
    ("gray", [140.0, 140.0, 145.0]),
];

/// (object colour, container colour) pairs never asked for in training: one per container
/// colour, so every colour and every container is still seen, just not together.
pub fn held_out_combo(colour: usize, container_colour: usize) -> bool {
    (colour + 3 * container_colour) % SEEN_COLOURS == 1
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContainerKind {
    Bowl,
    Tray,
}

impl ContainerKind {
    pub fn name(self) -> &'static str {
        match self {
            ContainerKind::Bowl => "bowl",
            ContainerKind::Tray => "tray",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Texture {
    Oak,
    Linen,
    Walnut,
    /// Held out: only in `unseen-texture`.
    Checker,
    /// Held out: only in `unseen-texture`.
    Marble,
}

impl Texture {
    pub const SEEN: [Texture; 3] = [Texture::Oak, Texture::Linen, Texture::Walnut];
    pub const UNSEEN: [Texture; 2] = [Texture::Checker, Texture::Marble];
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub shape: Shape,
    pub colour: usize,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub radius: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Container {
    pub kind: ContainerKind,
    pub colour: usize,
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

impl Container {
    pub fn contains(&self, x: f64, y: f64) -> bool {
        match self.kind {
            ContainerKind::Bowl => (x - self.x).hypot(y - self.y) < self.radius,
            ContainerKind::Tray => {
                (x - self.x).abs() < self.radius && (y - self.y).abs() < self.radius
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    Left,
    Right,
    Forward,
    Backward,
}

impl Direction {
    pub const ALL: [Direction; 4] = [
        Direction::Left,
        Direction::Right,
        Direction::Forward,
        Direction::Backward,
    ];

    /// Unit vector in table coordinates (x right, y towards the agent).
    pub fn vector(self) -> (f64, f64) {
        match self {
            Direction::Left => (-1.0, 0.0),
            Direction::Right => (1.0, 0.0),
            Direction::Forward => (0.0, -1.0),
            Direction::Backward => (0.0, 1.0),
        }
    }

    pub fn phrase(self) -> &'static str {
        match self {
            Direction::Left => "to the left",
            Direction::Right => "to the right",
            Direction::Forward => "away from you",
            Direction::Backward => "towards you",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Task {
    /// Put object `object` into container `container`.
    PickPlace { object: usize, container: usize },
    /// Push object `object` by `distance` in `direction`.
    Push {
        object: usize,
        direction: Direction,
        distance: f64,
    },
}

/// A whole episode's initial world, everything the renderer and the physics need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Table size in world units: height 1, width = image width / image height.
    pub width: f64,
    pub texture: Texture,
    /// Seed of the texture's noise.
    pub texture_seed: u64,
    pub objects: Vec<Object>,
    pub containers: Vec<Container>,
    pub task: Task,
}

/// The region where objects and containers are placed (reachable by both embodiments).
pub fn placement_box(width: f64) -> [f64; 4] {
    [0.12, 0.1, width - 0.12, 0.72]
}

impl Scene {
    pub fn describe(&self) -> String {
        let obj = |i: usize| {
            let o = &self.objects[i];
            format!("the {} {}", COLOURS[o.colour].0, o.shape.name())
        };
        match self.task {
            Task::PickPlace { object, container } => {
                let c = &self.containers[container];
                format!(
                    "put {} in the {} {}",
                    obj(object),
                    CONTAINER_COLOURS[c.colour].0,
                    c.kind.name()
                )
            }
            Task::Push {
                object, direction, ..
            } => format!("push {} {}", obj(object), direction.phrase()),
        }
    }

    /// Samples a scene for `split` (see [`Split`] for what each one varies).
    pub fn sample(rng: &mut Rng, split: Split, width: f64) -> Scene {
        let texture = if split == Split::UnseenTexture {
            *rng.pick(&Texture::UNSEEN)
        } else {
            *rng.pick(&Texture::SEEN)
        };
        let pick_place = split == Split::UnseenCombo || rng.chance(0.6);
        let [x0, y0, x1, y1] = placement_box(width);
        let mut taken: Vec<(f64, f64, f64)> = Vec::new();
        let mut place = |rng: &mut Rng, r: f64| -> (f64, f64) {
            for _ in 0..200 {
                let (x, y) = (rng.range(x0 + r, x1 - r), rng.range(y0 + r, y1 - r));
                if taken
                    .iter()
                    .all(|&(tx, ty, tr)| (x - tx).hypot(y - ty) > r + tr + 0.03)
                {
                    taken.push((x, y, r));
                    return (x, y);
                }
            }
            // Crowded: accept an overlap rather than loop forever (rare at these densities).
            let (x, y) = (rng.range(x0 + r, x1 - r), rng.range(y0 + r, y1 - r));
            taken.push((x, y, r));
            (x, y)
        };
        let mut containers = Vec::new();
        let n_containers = if pick_place {
            1 + usize::from(rng.chance(0.5))
        } else {
            usize::from(rng.chance(0.3))
        };
        for _ in 0..n_containers {
            let r = rng.range(0.12, 0.14);
            let (x, y) = place(rng, r);
            containers.push(Container {
                kind: if rng.chance(0.5) {
                    ContainerKind::Bowl
                } else {
                    ContainerKind::Tray
                },
                colour: rng.below(CONTAINER_COLOURS.len()),
                x,
                y,
                radius: r,
            });
        }
        // Distinct container colours, so the instruction names one container.
        if containers.len() == 2 && containers[0].colour == containers[1].colour {
            containers[1].colour = (containers[1].colour + 1) % CONTAINER_COLOURS.len();
        }
        let target_shape = if split == Split::UnseenShape {
            *rng.pick(&Shape::UNSEEN)
        } else {
            *rng.pick(&Shape::SEEN)
        };
        let target_colour = if split == Split::UnseenColour {
            SEEN_COLOURS + rng.below(COLOURS.len() - SEEN_COLOURS)
        } else if pick_place {
            // Respect the combination axis: held-out pairs only in `unseen-combo`.
            let want_held_out = split == Split::UnseenCombo;
            let cc = containers[0].colour;
            let options: Vec<usize> = (0..SEEN_COLOURS)
                .filter(|&c| held_out_combo(c, cc) == want_held_out)
                .collect();
            *rng.pick(&options)
        } else {
            rng.below(SEEN_COLOURS)
        };
        let mut objects = Vec::new();
        let n_distractors = 1 + rng.below(3);
        for i in 0..=n_distractors {
            let r = rng.range(0.06, 0.075);
            let (x, y) = place(rng, r);
            let (shape, colour) = if i == 0 {
                (target_shape, target_colour)
            } else {
                // Distractors never share the target's colour and shape, so the task names one object.
                loop {
                    let s = *rng.pick(&Shape::SEEN);
                    let c = rng.below(SEEN_COLOURS);
                    if c != target_colour {
                        break (s, c);
                    }
                }
            };
            objects.push(Object {
                shape,
                colour,
                x,
                y,
                yaw: rng.range(-0.5, 0.5),
                radius: r,
            });
        }
        let task = if pick_place {
            Task::PickPlace {
                object: 0,
                container: 0,
            }
        } else {
            // Push directions that keep the object on the table.
            let o = &objects[0];
            let distance = rng.range(0.16, 0.24);
            let ok: Vec<Direction> = Direction::ALL
                .into_iter()
                .filter(|d| {
                    let (dx, dy) = d.vector();
                    let (x, y) = (o.x + dx * distance, o.y + dy * distance);
                    x > x0 && x < x1 && y > y0 && y < y1 + 0.1
                })
                .collect();
            let direction = if ok.is_empty() {
                Direction::Forward
            } else {
                *rng.pick(&ok)
            };
            Task::Push {
                object: 0,
                direction,
                distance,
            }
        };
        Scene {
            width,
            texture,
            texture_seed: rng.next_u64(),
            objects,
            containers,
            task,
        }
    }
}
