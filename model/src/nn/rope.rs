//! Rotary position embeddings over a (T, H, W) token grid on burn tensors (differentiable, for
//! training and other devices); the tables come from `wmunit_kernels::rope`. Pairs are adjacent
//! channels `(2j, 2j + 1)`, so one reshape rotates every section at once.

use burn::tensor::{Device, Tensor, TensorData};

pub use wmunit_kernels::rope::sections;

/// cos/sin tables `[S, head_dim]` for tokens in (t, h, w) row-major order.
#[derive(Debug, Clone)]
pub struct Rope {
    cos: Tensor<2>,
    sin: Tensor<2>,
}

impl Rope {
    pub fn grid(grid: [usize; 3], head_dim: usize, theta: f64, device: &Device) -> Rope {
        let (cos, sin) = wmunit_kernels::rope::tables(grid, head_dim, theta);
        let n = grid.iter().product::<usize>();
        let table = |v: Vec<f32>| Tensor::from_data(TensorData::new(v, [n, head_dim]), device);
        Rope {
            cos: table(cos),
            sin: table(sin),
        }
    }

    /// Rotates `x [B, heads, S, head_dim]`: `x·cos + rot(x)·sin`, `rot(a, b) = (−b, a)` per pair.
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, h, s, d] = x.dims();
        let pairs = x.clone().reshape([b, h, s, d / 2, 2]);
        let even = pairs.clone().narrow(4, 0, 1);
        let odd = pairs.narrow(4, 1, 1);
        let rotated = Tensor::cat(vec![odd.neg(), even], 4).reshape([b, h, s, d]);
        let cos = self.cos.clone().unsqueeze::<4>();
        let sin = self.sin.clone().unsqueeze::<4>();
        x * cos + rotated * sin
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_keeps_norms_and_scores_depend_on_offsets_only() {
        let device = Device::flex();
        let rope = Rope::grid([3, 2, 2], 12, 10_000.0, &device);
        let v = Tensor::<4>::random(
            [1, 1, 1, 12],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let x = v.clone().repeat_dim(2, 12);
        let r = rope.apply(x.clone());
        let norm = |t: Tensor<4>| t.square().sum_dim(3);
        let dn = (norm(r.clone()) - norm(x)).abs().max().into_scalar::<f32>();
        assert!(dn < 1e-4, "{dn}");
        // Position 0 is not rotated.
        let d0 = (r.clone().narrow(2, 0, 1) - v)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d0 < 1e-6, "{d0}");
        // <R(p)q, R(p')q> depends on p' − p: tokens (t=0,h=0,w=0)·(t=1,…) equals (t=1)·(t=2).
        let dot = |i: usize, j: usize| {
            (r.clone().narrow(2, i, 1) * r.clone().narrow(2, j, 1))
                .sum()
                .into_scalar::<f32>()
        };
        assert!((dot(0, 4) - dot(4, 8)).abs() < 1e-4);
        assert!((dot(0, 1) - dot(2, 3)).abs() < 1e-4);
        assert_eq!(sections(32), [12, 10, 10]);
    }
}
