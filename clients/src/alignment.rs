//! How well two embodiments' features of the same motions share one space. `a[i]` and `b[i]`
//! describe the same motion performed by each embodiment.
//! - k-NN mixing: over all points, the fraction of each point's k nearest neighbours (Euclidean,
//!   itself excluded) from the other embodiment, divided by that fraction under perfect mixing
//!   (n_other / (n − 1)): 0 = two separate clouds, ≈ 1 = indistinguishable.
//! - Paired retrieval: how often a point's nearest neighbour among the other embodiment's points
//!   is its own counterpart (top-1), or among the 5 nearest (top-5), both directions averaged;
//!   chance is 1/n.
//! - `standardise_each`: each set's features z-scored on its own statistics (per dimension), so
//!   the alignment can be read with the embodiments' first two moments matched (no pairing used).
//! - `pca2`: the points' coordinates on their two principal axes, for scatter plots.

use serde::Serialize;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Alignment {
    pub knn_mixing: f64,
    pub top1: f64,
    pub top5: f64,
    pub chance_top1: f64,
}

fn dist2(x: &[f32], y: &[f32]) -> f64 {
    x.iter().zip(y).map(|(p, q)| f64::from(p - q).powi(2)).sum()
}

/// Rank (0 = nearest) of `queries[i]`'s counterpart `keys[i]` among all `keys`.
fn ranks(queries: &[Vec<f32>], keys: &[Vec<f32>]) -> Vec<usize> {
    queries
        .iter()
        .enumerate()
        .map(|(i, q)| {
            let own = dist2(q, &keys[i]);
            keys.iter().filter(|k| dist2(q, k) < own).count()
        })
        .collect()
}

pub fn alignment(a: &[Vec<f32>], b: &[Vec<f32>], k: usize) -> Alignment {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let points: Vec<(&Vec<f32>, usize)> = a
        .iter()
        .map(|p| (p, 0))
        .chain(b.iter().map(|p| (p, 1)))
        .collect();
    let total = points.len();
    let k = k.min(total.saturating_sub(1)).max(1);
    let mut mixing = 0.0;
    for (i, (p, side)) in points.iter().enumerate() {
        let mut d: Vec<(f64, usize)> = points
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, (q, s))| (dist2(p, q), *s))
            .collect();
        d.sort_by(|x, y| x.0.total_cmp(&y.0));
        let other = d.iter().take(k).filter(|(_, s)| s != side).count();
        mixing += other as f64 / k as f64;
    }
    let expected = n as f64 / (total - 1).max(1) as f64;
    let r: Vec<usize> = ranks(a, b).into_iter().chain(ranks(b, a)).collect();
    let frac = |f: &dyn Fn(usize) -> bool| {
        r.iter().filter(|&&x| f(x)).count() as f64 / r.len().max(1) as f64
    };
    Alignment {
        knn_mixing: mixing / total.max(1) as f64 / expected,
        top1: frac(&|x| x == 0),
        top5: frac(&|x| x < 5),
        chance_top1: 1.0 / n.max(1) as f64,
    }
}

/// `points` z-scored per dimension on their own mean and deviation (a constant dimension, such as
/// padding, becomes 0).
pub fn standardise_each(points: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let n = points.len().max(1) as f64;
    let d = points.first().map_or(0, Vec::len);
    let mean: Vec<f64> = (0..d)
        .map(|j| points.iter().map(|p| f64::from(p[j])).sum::<f64>() / n)
        .collect();
    let std: Vec<f64> = (0..d)
        .map(|j| {
            let v = points
                .iter()
                .map(|p| (f64::from(p[j]) - mean[j]).powi(2))
                .sum::<f64>()
                / n;
            v.sqrt()
        })
        .collect();
    points
        .iter()
        .map(|p| {
            (0..d)
                .map(|j| {
                    if std[j] > 1e-12 {
                        ((f64::from(p[j]) - mean[j]) / std[j]) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect()
}

/// Coordinates of each point on the first two principal axes (power iteration on the centred
/// data, the second axis kept orthogonal to the first).
pub fn pca2(points: &[Vec<f32>]) -> Vec<[f64; 2]> {
    let n = points.len();
    let d = points.first().map_or(0, Vec::len);
    if n == 0 || d == 0 {
        return vec![[0.0; 2]; n];
    }
    let mut mean = vec![0.0f64; d];
    for p in points {
        for (m, x) in mean.iter_mut().zip(p) {
            *m += f64::from(*x) / n as f64;
        }
    }
    let x: Vec<Vec<f64>> = points
        .iter()
        .map(|p| {
            p.iter()
                .zip(&mean)
                .map(|(v, m)| f64::from(*v) - m)
                .collect()
        })
        .collect();
    let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(p, q)| p * q).sum::<f64>();
    let mut axes: Vec<Vec<f64>> = Vec::new();
    for c in 0..2 {
        // A deterministic start that is not orthogonal to typical data.
        let mut v: Vec<f64> = (0..d)
            .map(|j| 1.0 + ((j * 7 + c * 13) % 11) as f64)
            .collect();
        for _ in 0..200 {
            // v ← Xᵀ X v, minus its parts along earlier axes.
            let xv: Vec<f64> = x.iter().map(|row| dot(row, &v)).collect();
            let mut next = vec![0.0; d];
            for (row, s) in x.iter().zip(&xv) {
                for (nv, r) in next.iter_mut().zip(row) {
                    *nv += r * s;
                }
            }
            for axis in &axes {
                let p = dot(&next, axis);
                for (nv, a) in next.iter_mut().zip(axis) {
                    *nv -= p * a;
                }
            }
            let norm = dot(&next, &next).sqrt();
            if norm < 1e-300 {
                break;
            }
            v = next.into_iter().map(|e| e / norm).collect();
        }
        axes.push(v);
    }
    x.iter()
        .map(|row| [dot(row, &axes[0]), dot(row, &axes[1])])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(offset: f32) -> Vec<Vec<f32>> {
        (0..20)
            .map(|i| vec![offset + (i % 5) as f32, (i / 5) as f32])
            .collect()
    }

    #[test]
    fn counterparts_at_the_same_place_are_found_and_mixed() {
        // b is a copy of a, nudged: every point's counterpart is its nearest neighbour.
        let a = grid(0.0);
        let b: Vec<Vec<f32>> = a.iter().map(|p| vec![p[0] + 0.01, p[1]]).collect();
        let al = alignment(&a, &b, 4);
        assert_eq!(al.top1, 1.0);
        assert_eq!(al.top5, 1.0);
        assert!(al.knn_mixing > 0.8, "{al:?}");
        assert_eq!(al.chance_top1, 0.05);
    }

    #[test]
    fn standardising_each_set_undoes_a_per_set_scale_and_shift() {
        // b is a scaled and shifted copy of a with a constant (padding) dimension: standardised
        // on their own statistics the two coincide, and every counterpart is found.
        let a: Vec<Vec<f32>> = grid(0.0)
            .into_iter()
            .map(|p| vec![p[0], p[1], 0.0])
            .collect();
        let b: Vec<Vec<f32>> = a
            .iter()
            .map(|p| vec![3.0 * p[0] + 50.0, 0.5 * p[1] - 7.0, 2.0])
            .collect();
        assert_eq!(alignment(&a, &b, 4).knn_mixing, 0.0);
        let (sa, sb) = (standardise_each(&a), standardise_each(&b));
        for (x, y) in sa.iter().zip(&sb) {
            assert!(
                x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-5),
                "{x:?} {y:?}"
            );
            assert_eq!(x[2], 0.0, "a constant dimension becomes 0");
        }
        let mean: f32 = sa.iter().map(|p| p[0]).sum::<f32>() / 20.0;
        let var: f32 = sa.iter().map(|p| p[0] * p[0]).sum::<f32>() / 20.0;
        assert!(
            mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-4,
            "{mean} {var}"
        );
        assert!(alignment(&sa, &sb, 4).knn_mixing > 0.8);
    }

    #[test]
    fn separate_clouds_do_not_mix() {
        let (a, b) = (grid(0.0), grid(100.0));
        let al = alignment(&a, &b, 4);
        assert_eq!(al.knn_mixing, 0.0);
        // Euclidean retrieval is not shift-invariant: 100 to the right, every point's nearest
        // is in the other cloud's near column, so only that column's 4 of 20 find their own.
        assert_eq!(al.top1, 0.2);
    }

    #[test]
    fn pca_finds_the_direction_of_largest_spread() {
        // Points along (1, 1, 0) with small noise along z: the first axis carries the spread.
        let points: Vec<Vec<f32>> = (0..50)
            .map(|i| {
                let t = i as f32 - 25.0;
                vec![t, t, 0.01 * ((i % 3) as f32 - 1.0)]
            })
            .collect();
        let xy = pca2(&points);
        let var = |k: usize| xy.iter().map(|q| q[k] * q[k]).sum::<f64>() / 50.0;
        assert!(
            var(0) > 100.0 * var(1).max(1e-12),
            "{} vs {}",
            var(0),
            var(1)
        );
        // The projection preserves the spread: |coordinate| = √2·|t − mean t| = √2·24.5.
        assert!(
            (xy[0][0].abs() - 24.5 * 2f64.sqrt()).abs() < 1e-6,
            "{:?}",
            xy[0]
        );
    }
}
