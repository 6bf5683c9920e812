//! How linearly a target can be read from features: ridge regression fitted on one half of the
//! groups of rows (episodes), R² on the other. `tokenizer report` asks it whether UniT's features carry the absolute
//! pose (the state, a window's last action) or only the motion (last action − state), the
//! question behind `unit` trailing `raw` as a world-model condition.

use wmunit_model::wm::ridge::{Ridge, r_squared};

/// Ridge weight relative to the mean diagonal of `XᵀX` (scale-free, small: a probe, not a model).
const RIDGE: f64 = 1e-3;

/// R² of a ridge fit of `targets` (one row per feature row, each `k` wide) from `features`,
/// fitted on the rows of even `groups` and scored on those of odd ones, over all `k` outputs
/// pooled (1 − Σ residual² / Σ (y − mean)²). Rows of one group (the overlapping windows of one
/// episode) are near-duplicates: split by row, the fit would see the test rows' twins. `None`
/// with fewer than 2 rows on either side or a constant target.
pub fn held_out_r2(features: &[Vec<f32>], targets: &[Vec<f32>], groups: &[usize]) -> Option<f64> {
    let n = features.len().min(targets.len()).min(groups.len());
    let (fit, test): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| groups[i].is_multiple_of(2));
    if fit.len() < 2 || test.len() < 2 {
        return None;
    }
    let pick = |rows: &[Vec<f32>]| fit.iter().map(|&i| rows[i].clone()).collect::<Vec<_>>();
    let ridge = Ridge::fit(&pick(features), &pick(targets), None, RIDGE).ok()?;
    let predictions: Vec<Vec<f64>> = test.iter().map(|&i| ridge.predict(&features[i])).collect();
    let truth: Vec<Vec<f32>> = test.iter().map(|&i| targets[i].clone()).collect();
    r_squared(&predictions, &truth, None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmunit_data::rng::Rng;

    fn rows(n: usize, d: usize, rng: &mut Rng) -> Vec<Vec<f32>> {
        (0..n)
            .map(|_| (0..d).map(|_| rng.normal() as f32).collect())
            .collect()
    }

    #[test]
    fn a_linear_target_is_read_and_noise_is_not() {
        let mut rng = Rng::new(1);
        let x = rows(4000, 6, &mut rng);
        let each: Vec<usize> = (0..4000).collect();
        let linear: Vec<Vec<f32>> = x
            .iter()
            .map(|r| vec![2.0 * r[0] - r[3] + 0.5, r[1] + r[2]])
            .collect();
        let r2 = held_out_r2(&x, &linear, &each).unwrap();
        assert!(r2 > 0.999, "{r2}");
        let unrelated = rows(4000, 2, &mut rng);
        let r2 = held_out_r2(&x, &unrelated, &each).unwrap();
        assert!(r2 < 0.01, "{r2}");
        // Half the variance explained: y = x₀ + independent noise of the same size.
        let half: Vec<Vec<f32>> = x.iter().map(|r| vec![r[0] + rng.normal() as f32]).collect();
        let r2 = held_out_r2(&x, &half, &each).unwrap();
        assert!((r2 - 0.5).abs() < 0.05, "{r2}");
        assert_eq!(held_out_r2(&x[..3], &linear[..3], &each[..3]), None);
        assert_eq!(
            held_out_r2(&x, &linear, &vec![2; 4000]),
            None,
            "no test rows"
        );
    }

    /// 40 groups of 10 near-identical rows, each group's target drawn at random: 61 coefficients
    /// memorise the 40 targets, so a split by row scores the twins of fitted rows (R² ≈ 1);
    /// split by group, the probe sees that nothing is linear (R² ≤ 0).
    #[test]
    fn rows_of_one_group_never_straddle_the_split() {
        let mut rng = Rng::new(2);
        let centres = rows(40, 60, &mut rng);
        let values = rows(40, 1, &mut rng);
        let (mut x, mut y, mut group) = (Vec::new(), Vec::new(), Vec::new());
        for g in 0..40 {
            for _ in 0..10 {
                x.push(
                    centres[g]
                        .iter()
                        .map(|c| c + 0.01 * rng.normal() as f32)
                        .collect::<Vec<f32>>(),
                );
                y.push(values[g].clone());
                group.push(g);
            }
        }
        let by_row: Vec<usize> = (0..x.len()).collect();
        let leaky = held_out_r2(&x, &y, &by_row).unwrap();
        assert!(leaky > 0.9, "{leaky}");
        let honest = held_out_r2(&x, &y, &group).unwrap();
        assert!(honest < 0.1, "{honest}");
    }
}
