//! Dense TV-L1 optical flow, equal to `skimage.registration.optical_flow_tvl1` with its defaults
//! (attachment 15, tightness 0.3, 5 warps, 10 iterations, tol 1e-4, no prefilter, float32).
//!
//! Coarse to fine over a pyramid (Gaussian σ = 2/3 with reflect borders, then half-pixel bilinear
//! downsampling to ⌈n/2⌉, down to a smallest side of at most 32); on each level the solver of
//! Zach, Pock and Bischof (2007) with the same fixed-point updates as skimage. Two details of
//! skimage are kept on purpose because they change the numbers: the dual variables restart at
//! zero on every pyramid level, and the stopping test compares the final flow of a warp with the
//! flow after the *first* data step of that warp (numpy aliasing in the reference).
//!
//! The flow is returned as `(dx, dy)` with `frame0(y, x) ≈ frame1(y + dy, x + dx)`.

use crate::error::{Result, invalid};
use rayon::prelude::*;

/// Parameters of the solver; [`Default`] gives skimage's defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tvl1Params {
    pub attachment: f32,
    pub tightness: f32,
    pub num_warp: usize,
    pub num_iter: usize,
    pub tol: f32,
}

impl Default for Tvl1Params {
    fn default() -> Self {
        Tvl1Params {
            attachment: 15.0,
            tightness: 0.3,
            num_warp: 5,
            num_iter: 10,
            tol: 1e-4,
        }
    }
}

/// A grayscale image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// A dense flow field: per pixel displacement `(dx, dy)` into the second frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Flow {
    pub width: usize,
    pub height: usize,
    pub dx: Vec<f32>,
    pub dy: Vec<f32>,
}

impl Flow {
    fn zeros(width: usize, height: usize) -> Flow {
        Flow {
            width,
            height,
            dx: vec![0.0; width * height],
            dy: vec![0.0; width * height],
        }
    }

    /// Mean endpoint error `mean ‖self − other‖₂` over all pixels.
    pub fn mean_endpoint_error(&self, other: &Flow) -> f64 {
        let n = self.dx.len();
        let mut sum = 0.0f64;
        for i in 0..n {
            let ex = self.dx[i] - other.dx[i];
            let ey = self.dy[i] - other.dy[i];
            sum += f64::from((ex * ex + ey * ey).sqrt());
        }
        sum / n as f64
    }
}

/// Smallest side a pyramid level may be reduced from (skimage: `size > downscale * min_size`).
const PYRAMID_MIN: usize = 32;

/// TV-L1 flow from `frame0` (reference) to `frame1` (moving).
pub fn optical_flow_tvl1(frame0: &Gray, frame1: &Gray, params: &Tvl1Params) -> Result<Flow> {
    if (frame0.width, frame0.height) != (frame1.width, frame1.height) {
        return Err(invalid(format!(
            "flow frames differ in size: {}x{} and {}x{}",
            frame0.width, frame0.height, frame1.width, frame1.height
        )));
    }
    if frame0.width < 2 || frame0.height < 2 {
        return Err(invalid("flow frames must be at least 2x2"));
    }
    let p0 = pyramid(frame0);
    let p1 = pyramid(frame1);
    let mut flow = Flow::zeros(p0[0].width, p0[0].height);
    for (level, (a, b)) in p0.iter().zip(&p1).enumerate() {
        if level > 0 {
            flow = resize_flow(&flow, a.width, a.height);
        }
        flow = solve(a, b, flow, params);
    }
    Ok(flow)
}

/// Coarse-to-fine list of images, the input last.
fn pyramid(image: &Gray) -> Vec<Gray> {
    let mut levels = vec![image.clone()];
    let mut size = image.width.min(image.height);
    while levels.len() < 10 && size > PYRAMID_MIN {
        let next = reduce(levels.last().unwrap_or(image));
        size = next.width.min(next.height);
        levels.push(next);
    }
    levels.reverse();
    levels
}

/// `skimage.transform.pyramid_reduce(image, 2)`: Gaussian σ = 2/3 (truncate 4, mode reflect),
/// then `ndi.zoom(order=1, grid_mode=True)` to `⌈n/2⌉`.
fn reduce(image: &Gray) -> Gray {
    let sigma = 2.0f64 / 3.0;
    let radius = (4.0 * sigma + 0.5) as i64;
    let mut kernel: Vec<f64> = (-radius..=radius)
        .map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp())
        .collect();
    let s: f64 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= s);
    let (w, h) = (image.width, image.height);
    // scipy 'reflect': (d c b a | a b c d | d c b a)
    let reflect = |i: i64, n: usize| -> usize {
        let n = n as i64;
        let period = 2 * n;
        let mut j = i.rem_euclid(period);
        if j >= n {
            j = period - 1 - j;
        }
        j as usize
    };
    let mut tmp = vec![0.0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (k, &g) in kernel.iter().enumerate() {
                let yy = reflect(y as i64 + k as i64 - radius, h);
                acc += g * f64::from(image.data[yy * w + x]);
            }
            tmp[y * w + x] = acc;
        }
    }
    let mut smooth = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (k, &g) in kernel.iter().enumerate() {
                let xx = reflect(x as i64 + k as i64 - radius, w);
                acc += g * tmp[y * w + xx];
            }
            smooth[y * w + x] = acc as f32;
        }
    }
    let (ow, oh) = (w.div_ceil(2), h.div_ceil(2));
    let taps = |n: usize, m: usize| -> Vec<(usize, usize, f64)> {
        let zoom = n as f64 / m as f64;
        (0..m)
            .map(|o| {
                let p = ((o as f64 + 0.5) * zoom - 0.5).clamp(0.0, (n - 1) as f64);
                let i = p.floor() as usize;
                (i, (i + 1).min(n - 1), p - i as f64)
            })
            .collect()
    };
    let tx = taps(w, ow);
    let ty = taps(h, oh);
    let mut data = vec![0.0f32; ow * oh];
    for (oy, &(y0, y1, fy)) in ty.iter().enumerate() {
        for (ox, &(x0, x1, fx)) in tx.iter().enumerate() {
            let v = |yy: usize, xx: usize| f64::from(smooth[yy * w + xx]);
            let top = (1.0 - fx) * v(y0, x0) + fx * v(y0, x1);
            let bottom = (1.0 - fx) * v(y1, x0) + fx * v(y1, x1);
            data[oy * ow + ox] = ((1.0 - fy) * top + fy * bottom) as f32;
        }
    }
    Gray {
        width: ow,
        height: oh,
        data,
    }
}

/// skimage `_resize_flow`: nearest-neighbour `ndi.zoom` (corner-aligned), values scaled by the
/// size ratio.
fn resize_flow(flow: &Flow, width: usize, height: usize) -> Flow {
    let map = |n: usize, m: usize| -> Vec<usize> {
        let zoom = if m > 1 {
            (n - 1) as f64 / (m - 1) as f64
        } else {
            0.0
        };
        (0..m)
            .map(|o| ((o as f64 * zoom + 0.5).floor() as usize).min(n - 1))
            .collect()
    };
    let mx = map(flow.width, width);
    let my = map(flow.height, height);
    let sx = width as f32 / flow.width as f32;
    let sy = height as f32 / flow.height as f32;
    let mut out = Flow::zeros(width, height);
    for (y, &iy) in my.iter().enumerate() {
        for (x, &ix) in mx.iter().enumerate() {
            out.dx[y * width + x] = sx * flow.dx[iy * flow.width + ix];
            out.dy[y * width + x] = sy * flow.dy[iy * flow.width + ix];
        }
    }
    out
}

/// Bilinear sample of `image` at `(y + dy, x + dx)` with edge clamping (scipy mode 'nearest').
fn warp(image: &Gray, flow: &Flow) -> Vec<f32> {
    let (w, h) = (image.width, image.height);
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let py = (y as f64 + f64::from(flow.dy[i])).clamp(0.0, (h - 1) as f64);
            let px = (x as f64 + f64::from(flow.dx[i])).clamp(0.0, (w - 1) as f64);
            let (y0, x0) = (py.floor() as usize, px.floor() as usize);
            let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
            let (fy, fx) = (py - y0 as f64, px - x0 as f64);
            let v = |yy: usize, xx: usize| f64::from(image.data[yy * w + xx]);
            let top = (1.0 - fx) * v(y0, x0) + fx * v(y0, x1);
            let bottom = (1.0 - fx) * v(y1, x0) + fx * v(y1, x1);
            out[i] = ((1.0 - fy) * top + fy * bottom) as f32;
        }
    }
    out
}

/// `np.gradient` along x and y: central differences inside, one-sided at the borders.
fn gradient(image: &[f32], w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    for y in 0..h {
        let row = &image[y * w..(y + 1) * w];
        let out = &mut gx[y * w..(y + 1) * w];
        out[0] = row[1] - row[0];
        for x in 1..w - 1 {
            out[x] = (row[x + 1] - row[x - 1]) / 2.0;
        }
        out[w - 1] = row[w - 1] - row[w - 2];
    }
    for y in 0..h {
        let (up, down, scale) = match y {
            0 => (0, 1, 1.0),
            _ if y == h - 1 => (h - 2, h - 1, 1.0),
            _ => (y - 1, y + 1, 0.5),
        };
        for x in 0..w {
            let d = image[down * w + x] - image[up * w + x];
            gy[y * w + x] = if scale == 1.0 { d } else { d / 2.0 };
        }
    }
    (gx, gy)
}

/// Dual variable of one flow component: `p = (p_y, p_x)`.
struct Dual {
    py: Vec<f32>,
    px: Vec<f32>,
}

/// Levels at least this large use all cores: the data step's rows in parallel, the two flow
/// components' regularisation side by side.
const PARALLEL_PIXELS: usize = 128 * 128;

/// One projection step of the dual variable of `cur` (skimage's `reg_num_iter` loop body):
/// `p ← (p − dt·∇cur) / (1 + (dt/θ)|∇cur|)` with forward differences (zero on the last row and
/// column), then `cur ← base − div p` with backward differences and `p = 0` outside.
fn dual_step(dual: &mut Dual, cur: &mut [f32], base: &[f32], w: usize, h: usize, dt: f32, f1: f32) {
    // Branch-free inner loops (so they vectorise): the last column and last row, whose forward
    // differences are zero, are handled apart.
    let update = |y: usize, py: &mut [f32], px: &mut [f32], cur: &[f32]| {
        let row = &cur[y * w..(y + 1) * w];
        let step = |p: &mut f32, q: &mut f32, gy: f32, gx: f32| {
            // One division per pixel instead of two (within 1 ulp of dividing each).
            let inv = 1.0 / (1.0 + f1 * (gy * gy + gx * gx).sqrt());
            *p = (*p - dt * gy) * inv;
            *q = (*q - dt * gx) * inv;
        };
        if y + 1 < h {
            let below = &cur[(y + 1) * w..(y + 2) * w];
            for x in 0..w - 1 {
                step(
                    &mut py[x],
                    &mut px[x],
                    below[x] - row[x],
                    row[x + 1] - row[x],
                );
            }
            step(
                &mut py[w - 1],
                &mut px[w - 1],
                below[w - 1] - row[w - 1],
                0.0,
            );
        } else {
            for x in 0..w - 1 {
                step(&mut py[x], &mut px[x], 0.0, row[x + 1] - row[x]);
            }
            step(&mut py[w - 1], &mut px[w - 1], 0.0, 0.0);
        }
    };
    for (y, (py, px)) in dual.py.chunks_mut(w).zip(dual.px.chunks_mut(w)).enumerate() {
        update(y, py, px, cur);
    }
    let (py, px) = (&dual.py, &dual.px);
    for (y, out) in cur.chunks_mut(w).enumerate() {
        let i0 = y * w;
        let (pyr, pxr, br) = (&py[i0..i0 + w], &px[i0..i0 + w], &base[i0..i0 + w]);
        out[0] = br[0] - (pyr[0] + pxr[0]);
        for x in 1..w {
            out[x] = br[x] - (pyr[x] + pxr[x]) + pxr[x - 1];
        }
        if y > 0 {
            let up = &py[i0 - w..i0];
            for x in 0..w {
                out[x] += up[x];
            }
        }
    }
}

/// One pyramid level of skimage's `_tvl1`.
fn solve(reference: &Gray, moving: &Gray, mut flow: Flow, params: &Tvl1Params) -> Flow {
    let (w, h) = (reference.width, reference.height);
    let n = w * h;
    let dt = 0.5f32 / 2.0;
    let f0 = params.attachment * params.tightness;
    let f1 = dt / params.tightness;
    let tol = params.tol * n as f32;
    let mut duals = [
        Dual {
            py: vec![0.0; n],
            px: vec![0.0; n],
        },
        Dual {
            py: vec![0.0; n],
            px: vec![0.0; n],
        },
    ];
    let mut aux = Flow::zeros(w, h);
    let mut first_aux = Flow::zeros(w, h);

    for _ in 0..params.num_warp {
        let warped = warp(moving, &flow);
        let (gx, gy) = gradient(&warped, w, h);
        let ni: Vec<f32> = gx
            .iter()
            .zip(&gy)
            .map(|(a, b)| {
                let v = a * a + b * b;
                if v == 0.0 { 1.0 } else { v }
            })
            .collect();
        let rho0: Vec<f32> = (0..n)
            .map(|i| warped[i] - reference.data[i] - (gy[i] * flow.dy[i] + gx[i] * flow.dx[i]))
            .collect();

        for iter in 0..params.num_iter {
            // Data term: pointwise thresholding step (skimage's two masked updates, as one select).
            let data_step = |i0: usize, ady: &mut [f32], adx: &mut [f32]| {
                for (j, (ay, ax)) in ady.iter_mut().zip(adx.iter_mut()).enumerate() {
                    let i = i0 + j;
                    let rho = rho0[i] + (gy[i] * flow.dy[i] + gx[i] * flow.dx[i]);
                    let (ty, tx) = if rho.abs() <= f0 * ni[i] {
                        (rho * gy[i] / ni[i], rho * gx[i] / ni[i])
                    } else {
                        let s = f0 * sign(rho);
                        (s * gy[i], s * gx[i])
                    };
                    *ay = flow.dy[i] - ty;
                    *ax = flow.dx[i] - tx;
                }
            };
            if n >= PARALLEL_PIXELS {
                aux.dy
                    .par_chunks_mut(w)
                    .zip(aux.dx.par_chunks_mut(w))
                    .enumerate()
                    .for_each(|(y, (ady, adx))| data_step(y * w, ady, adx));
            } else {
                data_step(0, &mut aux.dy, &mut aux.dx);
            }
            if iter == 0 {
                first_aux.dx.copy_from_slice(&aux.dx);
                first_aux.dy.copy_from_slice(&aux.dy);
            }
            // Regularisation: two projection steps per component. The components are
            // independent, so on large levels they run side by side (one task each, rather than
            // splitting every step's rows across the cores).
            let [dual_y, dual_x] = &mut duals;
            let regularise = |dual: &mut Dual, base: &[f32], cur: &mut [f32]| {
                cur.copy_from_slice(base);
                for _ in 0..2 {
                    dual_step(dual, cur, base, w, h, dt, f1);
                }
            };
            if n >= PARALLEL_PIXELS {
                rayon::join(
                    || regularise(dual_y, &aux.dy, &mut flow.dy),
                    || regularise(dual_x, &aux.dx, &mut flow.dx),
                );
            } else {
                regularise(dual_y, &aux.dy, &mut flow.dy);
                regularise(dual_x, &aux.dx, &mut flow.dx);
            }
        }
        let mut change = 0.0f64;
        for i in 0..n {
            let ey = first_aux.dy[i] - flow.dy[i];
            let ex = first_aux.dx[i] - flow.dx[i];
            change += f64::from(ey * ey + ex * ex);
        }
        if change < f64::from(tol) {
            break;
        }
    }
    flow
}

fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: usize, h: usize, shift_x: f32, shift_y: f32) -> Gray {
        let data = (0..h)
            .flat_map(|y| {
                (0..w).map(move |x| {
                    let (fx, fy) = (x as f32 + shift_x, y as f32 + shift_y);
                    0.5 + 0.25 * (fx * 0.31).sin() * (fy * 0.23).cos()
                        + 0.2 * ((fx + fy) * 0.11).sin()
                })
            })
            .collect();
        Gray {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn recovers_a_smooth_translation() {
        // frame1(y, x) = frame0(y - 0.5, x - 0.75)  =>  flow = (0.75, 0.5)
        let a = pattern(48, 40, 0.0, 0.0);
        let b = pattern(48, 40, -0.75, -0.5);
        let flow = optical_flow_tvl1(&a, &b, &Tvl1Params::default()).unwrap();
        let mut err = 0.0;
        let mut count = 0;
        for y in 8..32 {
            for x in 8..40 {
                let i = y * 48 + x;
                err += ((flow.dx[i] - 0.75).powi(2) + (flow.dy[i] - 0.5).powi(2)).sqrt();
                count += 1;
            }
        }
        assert!(
            err / (count as f32) < 0.1,
            "mean error {}",
            err / count as f32
        );
    }

    #[test]
    fn pyramid_sizes_follow_skimage() {
        let sizes: Vec<usize> = pyramid(&pattern(96, 96, 0.0, 0.0))
            .iter()
            .map(|g| g.width)
            .collect();
        assert_eq!(sizes, vec![24, 48, 96]);
        let sizes: Vec<usize> = pyramid(&pattern(64, 64, 0.0, 0.0))
            .iter()
            .map(|g| g.width)
            .collect();
        assert_eq!(sizes, vec![32, 64]);
    }
}
