//! Reductions over f32 slices in eight lanes, so the loops vectorise (a single accumulator is a
//! dependency chain the compiler may not reorder).

/// `Σ f(xᵢ)`, accumulated per lane in f32 and across lanes in f64.
#[inline]
pub fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut lanes = [0.0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for l in 0..8 {
            lanes[l] += f(c[l]);
        }
    }
    let rest: f64 = chunks.remainder().iter().map(|&v| f64::from(f(v))).sum();
    lanes.iter().map(|&v| f64::from(v)).sum::<f64>() + rest
}

/// `max xᵢ` (−∞ for an empty slice; NaNs are skipped).
#[inline]
pub fn lane_max(x: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for l in 0..8 {
            lanes[l] = if c[l] > lanes[l] { c[l] } else { lanes[l] };
        }
    }
    chunks
        .remainder()
        .iter()
        .chain(&lanes)
        .copied()
        .fold(f32::NEG_INFINITY, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_to_plain_reductions() {
        for n in [0, 1, 7, 8, 9, 30] {
            let x: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32) - 4.0).collect();
            let sum: f64 = x.iter().map(|&v| f64::from(v * v)).sum();
            assert!((lane_sum(&x, |v| v * v) - sum).abs() < 1e-9, "{n}");
            assert_eq!(
                lane_max(&x),
                x.iter().copied().fold(f32::NEG_INFINITY, f32::max)
            );
        }
    }
}
