//! Drawing a frame: the static background (table texture + containers) is drawn once per
//! episode, then each frame copies it and draws the objects and the agent on top.

use super::physics::World;
use super::raster::{Canvas, Rgb, sdf};
use super::scene::{COLOURS, CONTAINER_COLOURS, ContainerKind, Object, Scene, Shape, Texture};
use crate::rng::Rng;

/// Pixels per world unit (the table is one unit high).
pub fn scale(height: u32) -> f32 {
    height as f32
}

/// Smooth value noise on a lattice, in [0, 1].
struct Noise {
    seed: u64,
}

impl Noise {
    fn lattice(&self, x: i64, y: i64) -> f32 {
        let mut r = Rng::new(
            self.seed
                ^ (x as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
                ^ (y as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f),
        );
        (r.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let (xi, yi) = (x.floor(), y.floor());
        let (fx, fy) = (x - xi, y - yi);
        let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
        let (xi, yi) = (xi as i64, yi as i64);
        let a = self.lattice(xi, yi) + (self.lattice(xi + 1, yi) - self.lattice(xi, yi)) * sx;
        let b = self.lattice(xi, yi + 1)
            + (self.lattice(xi + 1, yi + 1) - self.lattice(xi, yi + 1)) * sx;
        a + (b - a) * sy
    }
}

fn texel(texture: Texture, noise: &Noise, u: f32, v: f32, px: usize, py: usize) -> Rgb {
    let mix = |a: Rgb, b: Rgb, t: f32| {
        [
            a[0] + (b[0] - a[0]) * t,
            a[1] + (b[1] - a[1]) * t,
            a[2] + (b[2] - a[2]) * t,
        ]
    };
    match texture {
        Texture::Oak | Texture::Walnut => {
            let (light, dark, freq) = if texture == Texture::Oak {
                ([190.0, 145.0, 95.0], [150.0, 105.0, 62.0], 26.0)
            } else {
                ([120.0, 80.0, 52.0], [78.0, 48.0, 30.0], 34.0)
            };
            let grain = (v * freq + 5.0 * noise.at(u * 2.5, v * 9.0)).sin() * 0.5 + 0.5;
            mix(
                light,
                dark,
                grain * 0.7 + 0.3 * noise.at(u * 18.0, v * 40.0),
            )
        }
        Texture::Linen => {
            let weave = if (px + py).is_multiple_of(2) {
                5.0
            } else {
                -5.0
            };
            let n = (noise.at(u * 30.0, v * 30.0) - 0.5) * 14.0 + weave;
            [222.0 + n, 212.0 + n, 190.0 + n]
        }
        Texture::Checker => {
            let cell = ((u * 8.0).floor() as i64 + (v * 8.0).floor() as i64).rem_euclid(2);
            if cell == 0 {
                [225.0, 222.0, 205.0]
            } else {
                [60.0, 120.0, 125.0]
            }
        }
        Texture::Marble => {
            let vein = ((u * 5.0 + v * 3.0 + 4.0 * noise.at(u * 4.0, v * 4.0)) * 3.0)
                .sin()
                .abs()
                .powf(0.25);
            mix([120.0, 122.0, 130.0], [236.0, 236.0, 232.0], vein)
        }
    }
}

/// The background of one episode: the table and the containers on it.
pub fn background(scene: &Scene, width: u32, height: u32) -> Canvas {
    let mut canvas = Canvas::new(width as usize, height as usize);
    let noise = Noise {
        seed: scene.texture_seed,
    };
    let px = scale(height);
    for y in 0..height as usize {
        for x in 0..width as usize {
            let c = texel(
                scene.texture,
                &noise,
                (x as f32 + 0.5) / px,
                (y as f32 + 0.5) / px,
                x,
                y,
            );
            let p = &mut canvas.pixels[(y * width as usize + x) * 3..][..3];
            for (d, v) in p.iter_mut().zip(c) {
                *d = v.clamp(0.0, 255.0) as u8;
            }
        }
    }
    for c in &scene.containers {
        let (cx, cy, r) = (c.x as f32 * px, c.y as f32 * px, c.radius as f32 * px);
        let colour = CONTAINER_COLOURS[c.colour].1;
        let inner = [colour[0] * 0.85, colour[1] * 0.85, colour[2] * 0.85];
        let wall = 0.022 * px;
        let bbox = [cx - r - wall, cy - r - wall, cx + r + wall, cy + r + wall];
        match c.kind {
            ContainerKind::Bowl => {
                canvas.fill(bbox, inner, 1.0, |x, y| sdf::circle(x - cx, y - cy, r));
                canvas.fill(bbox, colour, 1.0, |x, y| {
                    sdf::circle(x - cx, y - cy, r).abs() - wall
                });
            }
            ContainerKind::Tray => {
                canvas.fill(bbox, inner, 1.0, |x, y| sdf::rect(x - cx, y - cy, r, r));
                canvas.fill(bbox, colour, 1.0, |x, y| {
                    sdf::rect(x - cx, y - cy, r, r).abs() - wall
                });
            }
        }
    }
    canvas
}

pub fn draw_object(canvas: &mut Canvas, o: &Object, px: f32) {
    let (cx, cy, r) = (o.x as f32 * px, o.y as f32 * px, o.radius as f32 * px);
    let (c, s) = ((o.yaw as f32).cos(), (o.yaw as f32).sin());
    let colour = COLOURS[o.colour].1;
    let edge = [colour[0] * 0.55, colour[1] * 0.55, colour[2] * 0.55];
    let shape = o.shape;
    let dist = move |x: f32, y: f32| {
        let (dx, dy) = (x - cx, y - cy);
        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
        match shape {
            Shape::Block => sdf::rect(lx, ly, r * 0.82, r * 0.82),
            Shape::Ball => sdf::circle(lx, ly, r),
            Shape::Triangle => sdf::triangle(lx, ly, r * 1.05),
            Shape::Hexagon => sdf::hexagon(lx, ly, r * 0.92),
            Shape::Cross => sdf::cross(lx, ly, r),
        }
    };
    let m = r * 1.5;
    let bbox = [cx - m, cy - m, cx + m, cy + m];
    let inset = (0.012 * px).max(0.6);
    canvas.fill(bbox, edge, 1.0, dist);
    canvas.fill(bbox, colour, 1.0, move |x, y| dist(x, y) + inset);
}

/// Objects in the world, the held one last (it is above the others, under the effector).
pub fn draw_objects(canvas: &mut Canvas, world: &World, px: f32) {
    let held = world.held.map(|h| h.0);
    for (i, o) in world.objects.iter().enumerate() {
        if Some(i) != held {
            draw_object(canvas, o, px);
        }
    }
    if let Some(i) = held {
        draw_object(canvas, &world.objects[i], px);
    }
}
