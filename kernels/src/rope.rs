//! Rotary position tables over a (T, H, W) token grid, and the rotation itself on plain slices.
//! The head dimension is split into a temporal and two spatial sections, each rotating its pairs
//! of adjacent channels `(2j, 2j + 1)` by `pos · θ^(-2i/width)` of its own axis. The model's
//! `Rope` (burn tensors, for training) and the CPU DiT kernel share these tables.

/// Channel widths of the (t, h, w) sections of a head of width `head_dim` (each even).
pub fn sections(head_dim: usize) -> [usize; 3] {
    let s = (head_dim / 3) & !1;
    [head_dim - 2 * s, s, s]
}

/// cos and sin tables, each `[T·H·W, head_dim]` for tokens in (t, h, w) row-major order, every
/// pair's value written to both of its channels.
pub fn tables(grid: [usize; 3], head_dim: usize, theta: f64) -> (Vec<f32>, Vec<f32>) {
    assert!(
        head_dim.is_multiple_of(2),
        "RoPE needs an even head width, got {head_dim}"
    );
    // Per channel pair: its axis and its frequency.
    let mut pairs = Vec::with_capacity(head_dim / 2);
    for (axis, &width) in sections(head_dim).iter().enumerate() {
        for i in 0..width / 2 {
            pairs.push((axis, theta.powf(-2.0 * i as f64 / width as f64)));
        }
    }
    let [t, h, w] = grid;
    let n = t * h * w;
    let (mut cos, mut sin) = (
        Vec::with_capacity(n * head_dim),
        Vec::with_capacity(n * head_dim),
    );
    for ti in 0..t {
        for hi in 0..h {
            for wi in 0..w {
                let pos = [ti, hi, wi];
                for &(axis, freq) in &pairs {
                    let (s, c) = (pos[axis] as f64 * freq).sin_cos();
                    cos.extend([c as f32, c as f32]);
                    sin.extend([s as f32, s as f32]);
                }
            }
        }
    }
    (cos, sin)
}

/// Rotates one head's channels `x` in place with its token's `cos`, `sin` rows:
/// `(a, b) → (a·cos − b·sin, b·cos + a·sin)` per pair.
#[inline]
pub fn rotate(x: &mut [f32], cos: &[f32], sin: &[f32]) {
    for ((pair, c), s) in x
        .chunks_exact_mut(2)
        .zip(cos.chunks_exact(2))
        .zip(sin.chunks_exact(2))
    {
        let (a, b) = (pair[0], pair[1]);
        pair[0] = a * c[0] - b * s[0];
        pair[1] = b * c[1] + a * s[1];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_keeps_norms_and_leaves_the_origin() {
        let (cos, sin) = tables([2, 3, 3], 12, 10_000.0);
        assert_eq!(cos.len(), 18 * 12);
        let v: Vec<f32> = (0..12).map(|i| (i as f32 * 0.7).sin()).collect();
        for token in 0..18 {
            let mut x = v.clone();
            let row = token * 12..(token + 1) * 12;
            rotate(&mut x, &cos[row.clone()], &sin[row]);
            let norm = |x: &[f32]| x.iter().map(|a| a * a).sum::<f32>();
            assert!((norm(&x) - norm(&v)).abs() < 1e-5, "token {token}");
            if token == 0 {
                assert_eq!(x, v);
            }
        }
        assert_eq!(sections(32), [12, 10, 10]);
    }
}
