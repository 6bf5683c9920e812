//! Nearest-neighbour 2× upsampling of `[N·C, H, W]` planes, one plane per task. burn-flex builds
//! it from `expand` and `reshape` through a strided element iterator.

use rayon::prelude::*;

/// `[planes, h, w]` → `[planes, 2h, 2w]`, each value repeated into its 2×2 block.
pub fn upsample2_nearest(values: &[f32], h: usize, w: usize) -> Vec<f32> {
    assert!(
        h > 0 && w > 0 && values.len().is_multiple_of(h * w),
        "{} values are not planes of {h}×{w}",
        values.len()
    );
    let mut out = vec![0.0f32; values.len() * 4];
    out.par_chunks_mut(4 * h * w)
        .zip(values.par_chunks(h * w))
        .for_each(|(dst, src)| {
            for (row, pair) in src.chunks_exact(w).zip(dst.chunks_exact_mut(4 * w)) {
                let (top, bottom) = pair.split_at_mut(2 * w);
                for (x, d) in row.iter().zip(top.chunks_exact_mut(2)) {
                    d[0] = *x;
                    d[1] = *x;
                }
                bottom.copy_from_slice(top);
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeats_each_value_into_a_2x2_block() {
        let x: Vec<f32> = (0..2 * 2 * 3).map(|i| i as f32).collect();
        let y = upsample2_nearest(&x, 2, 3);
        for p in 0..2 {
            for i in 0..4 {
                for j in 0..6 {
                    assert_eq!(y[(p * 4 + i) * 6 + j], x[(p * 2 + i / 2) * 3 + j / 2]);
                }
            }
        }
    }
}
