//! Convolution on the CPU for the feature networks (LPIPS's AlexNet, I3D): Caffe-style im2col
//! into `[K, P]` columns (`K = C_in·kd·kh·kw`, `P` output positions) and one matrix product
//! `W [C_out, K] · cols` per tile of output rows, with faer's multithreaded GEMM, straight into
//! the `[C_out, P]` (NCDHW) output. A 1×1×1 stride-1 convolution is the product with the input
//! itself. Bias is the product's starting value and ReLU runs on the finished tile.
//!
//! burn's CPU convolution runs one single-threaded GEMM per 512-position tile, so a layer with
//! few output positions (I3D's later blocks, AlexNet's conv3–5) keeps one core busy; here every
//! product uses all cores. On other devices (the `wgpu` build) the networks use burn's own.

use burn::tensor::{Device, Tensor, TensorData};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Column floats per tile (16 MiB): bounds the im2col buffer on I3D's first layer.
const TILE_FLOATS: usize = 4 << 20;

/// Whether `device` is burn's CPU backend, where [`CpuConv`] replaces burn's convolution.
pub fn is_cpu(device: &Device) -> bool {
    *device == Device::flex()
}

/// A convolution's weights, laid out for the product: `[C_out, C_in·kd·kh·kw]` row-major (the
/// OIDHW layout flattened), and its bias.
#[derive(Debug, Clone)]
pub struct CpuConv {
    weight: Vec<f32>,
    bias: Vec<f32>,
    cout: usize,
    cin: usize,
    kernel: [usize; 3],
    stride: [usize; 3],
}

impl CpuConv {
    /// `weight` in OIDHW order (`[cout, cin, kd, kh, kw]`), `bias` of `cout` values.
    pub fn new(
        weight: Vec<f32>,
        bias: Vec<f32>,
        cout: usize,
        cin: usize,
        kernel: [usize; 3],
        stride: [usize; 3],
    ) -> CpuConv {
        assert_eq!(weight.len(), cout * cin * kernel.iter().product::<usize>());
        assert_eq!(bias.len(), cout);
        assert!(stride.iter().all(|&s| s > 0));
        CpuConv {
            weight,
            bias,
            cout,
            cin,
            kernel,
            stride,
        }
    }

    /// Output extent of one dimension.
    fn out_size(size: usize, kernel: usize, stride: usize, pad: (usize, usize)) -> usize {
        (size + pad.0 + pad.1).saturating_sub(kernel) / stride + 1
    }

    /// `x [N, C_in, D, H, W]` (row-major) with zero padding `(before, after)` per dimension →
    /// `[N, C_out, D', H', W']` and its spatial extent, optionally through ReLU.
    pub fn forward(
        &self,
        x: &[f32],
        n: usize,
        dims: [usize; 3],
        pads: [(usize, usize); 3],
        relu: bool,
    ) -> (Vec<f32>, [usize; 3]) {
        let [d, h, w] = dims;
        assert_eq!(x.len(), n * self.cin * d * h * w, "input size");
        let [kd, kh, kw] = self.kernel;
        let [sd, sh, sw] = self.stride;
        let od = Self::out_size(d, kd, sd, pads[0]);
        let oh = Self::out_size(h, kh, sh, pads[1]);
        let ow = Self::out_size(w, kw, sw, pads[2]);
        let p = od * oh * ow;
        let k = self.cin * kd * kh * kw;
        let mut out = vec![0.0f32; n * self.cout * p];
        let lhs = MatRef::from_row_major_slice(&self.weight, self.cout, k);
        let par = Par::rayon(0);
        let pointwise = self.kernel == [1, 1, 1]
            && self.stride == [1, 1, 1]
            && pads.iter().all(|&(a, b)| a == 0 && b == 0);
        // Output rows (od, oh) per tile, each of `ow` positions.
        let rows = od * oh;
        let rows_per_tile = (TILE_FLOATS / (k * ow).max(1)).clamp(1, rows.max(1));
        let mut cols = if pointwise {
            Vec::new()
        } else {
            vec![0.0f32; k * rows_per_tile * ow]
        };
        for b in 0..n {
            let input = &x[b * self.cin * d * h * w..(b + 1) * self.cin * d * h * w];
            let dst_all = &mut out[b * self.cout * p..(b + 1) * self.cout * p];
            for (row, &bias) in dst_all.chunks_exact_mut(p).zip(&self.bias) {
                row.fill(bias);
            }
            if pointwise {
                let rhs = MatRef::from_row_major_slice(input, self.cin, p);
                let dst = MatMut::from_row_major_slice_mut(dst_all, self.cout, p);
                matmul(dst, Accum::Add, lhs, rhs, 1.0, par);
                continue;
            }
            for r0 in (0..rows).step_by(rows_per_tile) {
                let r1 = (r0 + rows_per_tile).min(rows);
                let pt = (r1 - r0) * ow;
                let tile = &mut cols[..k * pt];
                // One column row per (c, kd, kh, kw): the input samples of every output position.
                tile.par_chunks_mut(pt).enumerate().for_each(|(ki, col)| {
                    let c = ki / (kd * kh * kw);
                    let rest = ki % (kd * kh * kw);
                    let (zd, zh, zw) = (rest / (kh * kw), rest / kw % kh, rest % kw);
                    let plane = &input[c * d * h * w..(c + 1) * d * h * w];
                    for (r, seg) in (r0..r1).zip(col.chunks_exact_mut(ow)) {
                        let id = ((r / oh) * sd + zd) as isize - pads[0].0 as isize;
                        let ih = ((r % oh) * sh + zh) as isize - pads[1].0 as isize;
                        if id < 0 || id >= d as isize || ih < 0 || ih >= h as isize {
                            seg.fill(0.0);
                            continue;
                        }
                        let line = &plane[(id as usize * h + ih as usize) * w..][..w];
                        // Outputs o with 0 ≤ o·sw + zw − pw < w read the line; the rest are 0.
                        let shift = zw as isize - pads[2].0 as isize;
                        let lo = if shift >= 0 {
                            0
                        } else {
                            ((-shift) as usize).div_ceil(sw)
                        };
                        let hi = if (w as isize) > shift {
                            ((w as isize - 1 - shift) as usize / sw + 1).min(ow)
                        } else {
                            0
                        };
                        let (lo, hi) = (lo.min(hi), hi);
                        seg[..lo].fill(0.0);
                        seg[hi..].fill(0.0);
                        if hi > lo {
                            let src = &line[((lo * sw) as isize + shift) as usize..];
                            if sw == 1 {
                                seg[lo..hi].copy_from_slice(&src[..hi - lo]);
                            } else {
                                for (v, x) in seg[lo..hi].iter_mut().zip(src.iter().step_by(sw)) {
                                    *v = *x;
                                }
                            }
                        }
                    }
                });
                // The tile's outputs are columns r0·ow .. r0·ow + pt of every `[P]` row: as a
                // column-major `[pt, C_out]` view with column stride P, they are
                // `colsᵀ · Wᵀ`. (faer 0.24.4's `from_row_major_slice_with_stride_mut` builds a
                // column-major view and writes out of bounds, so the row-major form is avoided.)
                let rhs = MatRef::from_row_major_slice(tile, k, pt);
                let dst = MatMut::from_column_major_slice_with_stride_mut(
                    &mut dst_all[r0 * ow..],
                    pt,
                    self.cout,
                    p,
                );
                matmul(dst, Accum::Add, rhs.transpose(), lhs.transpose(), 1.0, par);
            }
        }
        if relu {
            out.par_chunks_mut(1 << 14)
                .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
        }
        (out, [od, oh, ow])
    }

    /// The same on a burn tensor `[N, C_in, D, H, W]` (read back from, and returned to, the CPU
    /// device).
    pub fn forward_tensor(&self, x: Tensor<5>, pads: [(usize, usize); 3], relu: bool) -> Tensor<5> {
        let [n, c, d, h, w] = x.dims();
        assert_eq!(c, self.cin, "input channels");
        let device = x.device();
        let values = x
            .into_data()
            .try_into_vec::<f32>()
            .unwrap_or_else(|e| panic!("conv input is not f32: {e:?}")); // the networks make f32 only
        let (out, [od, oh, ow]) = self.forward(&values, n, [d, h, w], pads, relu);
        Tensor::from_data(TensorData::new(out, [n, self.cout, od, oh, ow]), &device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::module::conv3d;
    use burn::tensor::ops::{ConvOptions, PadMode};

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) as f32)
            .map(|v| v / (1 << 24) as f32 - 0.5)
            .collect()
    }

    /// Against burn's convolution on shapes with every path: pointwise, strided, asymmetric
    /// padding, a kernel as large as the input, and tiles (a tiny tile budget is not needed:
    /// I3D's first layer spans several tiles and is covered by the I3D parity test).
    #[test]
    fn equals_burns_convolution() {
        let device = Device::flex();
        type Case = (
            [usize; 5],
            usize,
            [usize; 3],
            [usize; 3],
            [(usize, usize); 3],
        );
        let cases: [Case; 5] = [
            ([2, 5, 3, 6, 7], 4, [1, 1, 1], [1, 1, 1], [(0, 0); 3]),
            (
                [1, 3, 4, 9, 9],
                6,
                [3, 3, 3],
                [2, 2, 2],
                [(1, 2), (1, 1), (0, 1)],
            ),
            (
                [2, 3, 1, 19, 17],
                8,
                [1, 11, 11],
                [1, 4, 4],
                [(0, 0), (2, 2), (2, 2)],
            ),
            (
                [1, 4, 2, 5, 5],
                3,
                [2, 5, 5],
                [1, 1, 1],
                [(0, 0), (0, 0), (0, 0)],
            ),
            (
                [1, 2, 3, 4, 4],
                2,
                [3, 3, 3],
                [1, 1, 1],
                [(1, 1), (1, 1), (1, 1)],
            ),
        ];
        for (shape, cout, kernel, stride, pads) in cases {
            let [n, cin, d, h, w] = shape;
            let x = values(n * cin * d * h * w, 1);
            let wt = values(cout * cin * kernel.iter().product::<usize>(), 2);
            let bias = values(cout, 3);
            let conv = CpuConv::new(wt.clone(), bias.clone(), cout, cin, kernel, stride);
            let tx = Tensor::<5>::from_data(TensorData::new(x, shape), &device);
            let ours = conv.forward_tensor(tx.clone(), pads, true);
            let padded = tx.pad(
                [(0, 0), (0, 0), pads[0], pads[1], pads[2]],
                PadMode::Constant(0.0),
            );
            let weight = Tensor::<5>::from_data(
                TensorData::new(wt, [cout, cin, kernel[0], kernel[1], kernel[2]]),
                &device,
            );
            let reference = burn::tensor::activation::relu(conv3d(
                padded,
                weight,
                Some(Tensor::from_data(TensorData::new(bias, [cout]), &device)),
                ConvOptions::new(stride, [0; 3], [1; 3], 1),
            ));
            assert_eq!(ours.dims(), reference.dims(), "{shape:?} {kernel:?}");
            let diff = (ours - reference).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "{shape:?} {kernel:?}: {diff}");
        }
    }
}
