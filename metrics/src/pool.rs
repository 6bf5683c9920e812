//! 3-D max-pool on the CPU for I3D: a box max is separable, so it runs as three 1-D sliding
//! maxima (over W, then H, then T), each parallel over lines. Padding counts as −∞ (TensorFlow's
//! "SAME" max-pool), so a window only looks at the samples inside the input. burn's CPU
//! max-pool also computes argmax indices, which made it a quarter of I3D's time.

use rayon::prelude::*;

/// One axis: `(size, kernel, stride, (pad before, pad after))`.
type Axis = (usize, usize, usize, (usize, usize));

fn out_len((size, kernel, stride, (before, after)): Axis) -> usize {
    (size + before + after).saturating_sub(kernel) / stride + 1
}

/// Max over `[o·s − before, o·s − before + k)` clipped to the line, for every output `o`.
fn pool_line(line: &[f32], out: &mut [f32], (size, kernel, stride, (before, _)): Axis) {
    for (o, v) in out.iter_mut().enumerate() {
        let start = (o * stride) as isize - before as isize;
        let lo = start.max(0) as usize;
        let hi = ((start + kernel as isize).max(0) as usize).min(size);
        *v = line[lo..hi.max(lo)]
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
    }
}

/// Pools axis `inner` of `x` viewed as `[outer, size, inner]` → `[outer, out, inner]`.
fn pool_axis(x: &[f32], outer: usize, inner: usize, axis: Axis) -> Vec<f32> {
    let size = axis.0;
    let n = out_len(axis);
    let mut out = vec![0.0f32; outer * n * inner];
    if inner == 1 {
        out.par_chunks_mut(n)
            .zip(x.par_chunks(size))
            .for_each(|(o, line)| pool_line(line, o, axis));
        return out;
    }
    // A strided axis: each output row is the elementwise max of its window's input rows.
    let (kernel, stride, before) = (axis.1, axis.2, (axis.3).0);
    out.par_chunks_mut(n * inner)
        .zip(x.par_chunks(size * inner))
        .for_each(|(o, block)| {
            for (s, row) in o.chunks_exact_mut(inner).enumerate() {
                let start = (s * stride) as isize - before as isize;
                let lo = start.max(0) as usize;
                let hi = ((start + kernel as isize).max(0) as usize).min(size);
                row.fill(f32::NEG_INFINITY);
                for r in lo..hi {
                    for (v, x) in row.iter_mut().zip(&block[r * inner..(r + 1) * inner]) {
                        *v = v.max(*x);
                    }
                }
            }
        });
    out
}

/// Max-pool of `planes` volumes `[T, H, W]` (row-major) with `kernel`, `stride` and `(before,
/// after)` padding per axis: the pooled volumes and their extent.
pub fn max_pool3d(
    x: &[f32],
    planes: usize,
    dims: [usize; 3],
    kernel: [usize; 3],
    stride: [usize; 3],
    pads: [(usize, usize); 3],
) -> (Vec<f32>, [usize; 3]) {
    let [t, h, w] = dims;
    assert_eq!(x.len(), planes * t * h * w, "input size");
    let ax = |i: usize| (dims[i], kernel[i], stride[i], pads[i]);
    let (ot, oh, ow) = (out_len(ax(0)), out_len(ax(1)), out_len(ax(2)));
    let identity = |i: usize| kernel[i] == 1 && stride[i] == 1;
    let y = if identity(2) {
        x.to_vec()
    } else {
        pool_axis(x, planes * t * h, 1, ax(2))
    };
    let y = if identity(1) {
        y
    } else {
        pool_axis(&y, planes * t, ow, ax(1))
    };
    let y = if identity(0) {
        y
    } else {
        pool_axis(&y, planes, oh * ow, ax(0))
    };
    (y, [ot, oh, ow])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the definition, window by window, with asymmetric padding and strides.
    #[test]
    fn equals_the_windowed_maximum() {
        let (planes, dims) = (2, [5, 6, 7]);
        let x: Vec<f32> = (0..planes * 5 * 6 * 7)
            .map(|i| ((i * 7919) % 101) as f32 - 50.0)
            .collect();
        for (kernel, stride, pads) in [
            ([3, 3, 3], [1, 1, 1], [(1, 1), (1, 1), (1, 1)]),
            ([1, 3, 3], [1, 2, 2], [(0, 0), (0, 1), (1, 1)]),
            ([2, 2, 2], [2, 2, 2], [(0, 1), (0, 0), (0, 1)]),
        ] {
            let (y, [ot, oh, ow]) = max_pool3d(&x, planes, dims, kernel, stride, pads);
            let mut expected = Vec::new();
            for p in 0..planes {
                for a in 0..ot {
                    for b in 0..oh {
                        for c in 0..ow {
                            let mut m = f32::NEG_INFINITY;
                            for i in 0..kernel[0] {
                                for j in 0..kernel[1] {
                                    for k in 0..kernel[2] {
                                        let (zt, zh, zw) = (
                                            (a * stride[0] + i) as isize - pads[0].0 as isize,
                                            (b * stride[1] + j) as isize - pads[1].0 as isize,
                                            (c * stride[2] + k) as isize - pads[2].0 as isize,
                                        );
                                        let inside = [zt, zh, zw]
                                            .iter()
                                            .zip(dims)
                                            .all(|(&z, n)| z >= 0 && (z as usize) < n);
                                        if inside {
                                            let idx = ((p * 5 + zt as usize) * 6 + zh as usize) * 7
                                                + zw as usize;
                                            m = m.max(x[idx]);
                                        }
                                    }
                                }
                            }
                            expected.push(m);
                        }
                    }
                }
            }
            assert_eq!(y, expected, "{kernel:?} {stride:?} {pads:?}");
        }
    }
}
