//! Ridge regression in closed form, with a weight on every target element, and its
//! reduced-rank form. `tokenizer report`'s linear probes are ridge fits, and the `unit`
//! condition bottleneck can start as the reduced-rank fit of each frame's actions from its
//! condition ([`super::dit::Dit::with_bottleneck_fit`]): gradient descent reads UniT's
//! correlated features slowly, where the normal equations read them at once.

use std::collections::HashMap;

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

use super::error::WmError;

/// A linear map with an intercept, `ŷ = [x, 1] · coef`.
#[derive(Debug, Clone)]
pub struct Ridge {
    /// Input width, without the intercept.
    pub inputs: usize,
    pub outputs: usize,
    /// `[(inputs + 1) × outputs]` row-major; the last row is the intercept.
    pub coef: Vec<f64>,
}

impl Ridge {
    /// Fits `targets` (`n` rows, each `k` wide) from `rows` (`n` rows, each `d` wide) with an
    /// intercept, minimising for each output `c`
    /// `Σ_i w_ic (y_ic − ŷ_ic)² + λ_c ‖β_c‖²`, the intercept unpenalised, where `λ_c` is
    /// `shrink` times the mean diagonal of that output's weighted `XᵀX` (scale-free).
    /// `weights` (`None`: 1 everywhere) lets an output be scored only on the rows where it
    /// means something — an embodiment's own action dimensions; outputs with the same weight
    /// column share one factorisation, and an output of weight 0 everywhere gets a zero map.
    pub fn fit(
        rows: &[Vec<f32>],
        targets: &[Vec<f32>],
        weights: Option<&[Vec<f32>]>,
        shrink: f64,
    ) -> Result<Ridge, WmError> {
        let n = rows.len();
        let d = rows.first().map_or(0, Vec::len);
        let k = targets.first().map_or(0, Vec::len);
        if n == 0 || d == 0 || k == 0 {
            return Err(WmError::invalid(
                "ridge rows",
                format!("at least one row of inputs and targets, got {n} rows of {d} → {k}"),
            ));
        }
        if targets.len() != n || rows.iter().any(|r| r.len() != d) {
            return Err(WmError::invalid(
                "ridge rows",
                format!("{n} input rows of width {d} and as many target rows"),
            ));
        }
        if targets.iter().any(|t| t.len() != k) {
            return Err(WmError::invalid(
                "ridge targets",
                format!("every row {k} wide"),
            ));
        }
        if let Some(w) = weights
            && (w.len() != n || w.iter().any(|r| r.len() != k || r.iter().any(|&v| v < 0.0)))
        {
            return Err(WmError::invalid(
                "ridge weights",
                format!("{n} rows of {k} non-negative weights, one per target element"),
            ));
        }
        let weight = |i: usize, c: usize| weights.map_or(1.0, |w| f64::from(w[i][c]));
        // Outputs grouped by their weight column.
        let mut groups: HashMap<Vec<u64>, Vec<usize>> = HashMap::new();
        for c in 0..k {
            let key = (0..n).map(|i| weight(i, c).to_bits()).collect();
            groups.entry(key).or_default().push(c);
        }
        let mut coef = vec![0.0f64; (d + 1) * k];
        for outputs in groups.values() {
            let w: Vec<f64> = (0..n).map(|i| weight(i, outputs[0])).collect();
            if w.iter().all(|&v| v == 0.0) {
                continue;
            }
            let x = Mat::<f64>::from_fn(n, d + 1, |i, a| {
                let v = if a < d { f64::from(rows[i][a]) } else { 1.0 };
                v * w[i].sqrt()
            });
            let y = Mat::<f64>::from_fn(n, outputs.len(), |i, c| {
                f64::from(targets[i][outputs[c]]) * w[i].sqrt()
            });
            let mut gram = x.transpose() * &x;
            let diag = (0..d).map(|a| gram[(a, a)]).sum::<f64>() / d as f64;
            // A tiny floor keeps the intercept's row solvable when a group has one row.
            for a in 0..=d {
                gram[(a, a)] += if a < d {
                    shrink * diag.max(1e-12)
                } else {
                    1e-9 * diag.max(1e-12)
                };
            }
            let rhs = x.transpose() * &y;
            let beta = gram
                .llt(Side::Lower)
                .map_err(|e| WmError::Internal(format!("ridge normal equations: {e:?}")))?
                .solve(&rhs);
            for a in 0..=d {
                for (j, &c) in outputs.iter().enumerate() {
                    coef[a * k + c] = beta[(a, j)];
                }
            }
        }
        Ok(Ridge {
            inputs: d,
            outputs: k,
            coef,
        })
    }

    /// `ŷ` for one input row.
    pub fn predict(&self, x: &[f32]) -> Vec<f64> {
        let k = self.outputs;
        let mut y = self.coef[self.inputs * k..].to_vec();
        for (a, &v) in x.iter().enumerate().take(self.inputs) {
            for (c, out) in y.iter_mut().enumerate() {
                *out += f64::from(v) * self.coef[a * k + c];
            }
        }
        y
    }

    /// The best rank-`rank` factorisation of this fit on `rows`, `ŷ ≈ (x·A + a)·Bᵀ` with `A`
    /// `[inputs × rank]`, `a [rank]` and `B [outputs × rank]` orthonormal: `B` spans the top
    /// principal directions of the fitted values (element weights applied, as the fit scored
    /// them), so the rank-`rank` code keeps as much of the predicted variance as any can.
    pub fn reduced(
        &self,
        rows: &[Vec<f32>],
        weights: Option<&[Vec<f32>]>,
        rank: usize,
    ) -> Result<ReducedRank, WmError> {
        let (d, k) = (self.inputs, self.outputs);
        if rank == 0 || rank > k {
            return Err(WmError::invalid(
                "reduced rank",
                format!("between 1 and the {k} outputs, got {rank}"),
            ));
        }
        let mut fitted = Mat::<f64>::zeros(rows.len(), k);
        for (i, r) in rows.iter().enumerate() {
            for (c, v) in self.predict(r).into_iter().enumerate() {
                let w = weights.map_or(1.0, |w| f64::from(w[i][c]));
                fitted[(i, c)] = v * w.sqrt();
            }
        }
        let scatter = fitted.transpose() * &fitted;
        let eig = scatter
            .self_adjoint_eigen(Side::Lower)
            .map_err(|e| WmError::Internal(format!("fitted values' scatter: {e:?}")))?;
        let (vals, vecs) = (eig.S().column_vector(), eig.U());
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&p, &q| vals[q].total_cmp(&vals[p]));
        let total: f64 = (0..k).map(|j| vals[j].max(0.0)).sum();
        let kept: f64 = order[..rank].iter().map(|&j| vals[j].max(0.0)).sum();
        let basis: Vec<f64> = (0..k)
            .flat_map(|c| order[..rank].iter().map(move |&j| (c, j)))
            .map(|(c, j)| vecs[(c, j)])
            .collect();
        // A = β·B (with the intercept row giving a).
        let mut map = vec![0.0f64; (d + 1) * rank];
        for a in 0..=d {
            for r in 0..rank {
                map[a * rank + r] = (0..k)
                    .map(|c| self.coef[a * k + c] * basis[c * rank + r])
                    .sum();
            }
        }
        Ok(ReducedRank {
            inputs: d,
            outputs: k,
            rank,
            map,
            basis,
            explained: if total > 0.0 { kept / total } else { 1.0 },
        })
    }
}

/// A rank-limited linear map `ŷ = (x·A + a)·Bᵀ` ([`Ridge::reduced`]).
#[derive(Debug, Clone)]
pub struct ReducedRank {
    pub inputs: usize,
    pub outputs: usize,
    pub rank: usize,
    /// `[(inputs + 1) × rank]` row-major: `A`, then the intercept `a`.
    pub map: Vec<f64>,
    /// `[outputs × rank]` row-major, orthonormal columns: `B`.
    pub basis: Vec<f64>,
    /// Share of the fitted values' (weighted) variance about zero the rank keeps.
    pub explained: f64,
}

impl ReducedRank {
    /// `ŷ` for one input row.
    pub fn predict(&self, x: &[f32]) -> Vec<f64> {
        let r = self.rank;
        let mut code = self.map[self.inputs * r..].to_vec();
        for (a, &v) in x.iter().enumerate().take(self.inputs) {
            for (j, out) in code.iter_mut().enumerate() {
                *out += f64::from(v) * self.map[a * r + j];
            }
        }
        (0..self.outputs)
            .map(|c| (0..r).map(|j| code[j] * self.basis[c * r + j]).sum())
            .collect()
    }
}

/// R² of `predictions` of `targets` (one row each, `k` wide) over the weighted elements (every
/// element with `weights` `None`), each output against its own weighted mean, pooled over the
/// outputs: `1 − Σ w (y − ŷ)² / Σ w (y − ȳ)²`. `None` for no rows or a constant target.
pub fn r_squared(
    predictions: &[Vec<f64>],
    targets: &[Vec<f32>],
    weights: Option<&[Vec<f32>]>,
) -> Option<f64> {
    let k = targets.first()?.len();
    let w = |i: usize, c: usize| weights.map_or(1.0, |w| f64::from(w[i][c]));
    let (mut sum, mut count) = (vec![0.0f64; k], vec![0.0f64; k]);
    for (i, y) in targets.iter().enumerate() {
        for c in 0..k {
            sum[c] += w(i, c) * f64::from(y[c]);
            count[c] += w(i, c);
        }
    }
    let (mut residual, mut total) = (0.0f64, 0.0f64);
    for (i, (y, p)) in targets.iter().zip(predictions).enumerate() {
        for c in 0..k {
            let v = f64::from(y[c]);
            residual += w(i, c) * (v - p[c]).powi(2);
            total += w(i, c) * (v - sum[c] / count[c].max(1e-12)).powi(2);
        }
    }
    (total > 1e-12).then(|| 1.0 - residual / total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmunit_data::rng::Rng;

    fn normal(rng: &mut Rng) -> f32 {
        rng.normal() as f32
    }

    /// A linear target with an intercept is recovered; an output weighted only on some rows is
    /// fitted on those rows alone (the others hold a different relation that would bias it).
    #[test]
    fn a_weighted_fit_recovers_each_outputs_own_relation() {
        let mut rng = Rng::new(1);
        let rows: Vec<Vec<f32>> = (0..400)
            .map(|_| (0..3).map(|_| normal(&mut rng)).collect())
            .collect();
        let first = |x: &[f32]| 2.0 * x[0] - x[2] + 0.5;
        let targets: Vec<Vec<f32>> = rows
            .iter()
            .enumerate()
            .map(|(i, x)| {
                // Output 1 is meaningful on even rows (3·x1) and garbage on odd ones.
                let second = if i % 2 == 0 {
                    3.0 * x[1]
                } else {
                    -7.0 * x[0] + 4.0
                };
                vec![first(x), second]
            })
            .collect();
        let weights: Vec<Vec<f32>> = (0..400)
            .map(|i| vec![1.0, if i % 2 == 0 { 1.0 } else { 0.0 }])
            .collect();
        let fit = Ridge::fit(&rows, &targets, Some(&weights), 1e-6).unwrap();
        let want = [[2.0, 0.0], [0.0, 3.0], [-1.0, 0.0], [0.5, 0.0]];
        for (a, row) in want.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                let got = fit.coef[a * 2 + c];
                assert!((got - v).abs() < 1e-3, "coef[{a}][{c}] = {got}, want {v}");
            }
        }
        // Unweighted, the garbage rows pull output 1 off.
        let plain = Ridge::fit(&rows, &targets, None, 1e-6).unwrap();
        assert!((plain.coef[3] - 3.0).abs() > 0.5, "{}", plain.coef[3]);
        // An output weighted nowhere gets the zero map.
        let none: Vec<Vec<f32>> = (0..400).map(|_| vec![1.0, 0.0]).collect();
        let fit = Ridge::fit(&rows, &targets, Some(&none), 1e-6).unwrap();
        assert!((0..4).all(|a| fit.coef[a * 2 + 1] == 0.0));
    }

    /// Targets that are 2 independent signals spread over 6 outputs are kept whole at rank 2
    /// and lose one signal at rank 1; bad shapes are errors naming the input.
    #[test]
    fn the_reduced_rank_keeps_the_fitted_values_main_directions() {
        let mut rng = Rng::new(2);
        let rows: Vec<Vec<f32>> = (0..300)
            .map(|_| (0..4).map(|_| normal(&mut rng)).collect())
            .collect();
        let mix = [
            [1.0, 0.0],
            [0.5, 0.5],
            [0.0, 1.0],
            [2.0, -1.0],
            [0.0, 0.0],
            [1.0, 1.0],
        ];
        let targets: Vec<Vec<f32>> = rows
            .iter()
            .map(|x| {
                let (s, t) = (x[0] + x[3], 2.0 * x[1]);
                mix.iter().map(|m| m[0] * s + m[1] * t).collect()
            })
            .collect();
        let fit = Ridge::fit(&rows, &targets, None, 1e-6).unwrap();
        let two = fit.reduced(&rows, None, 2).unwrap();
        assert!(two.explained > 0.999_999, "{}", two.explained);
        let one = fit.reduced(&rows, None, 1).unwrap();
        assert!(one.explained < 0.95, "{}", one.explained);
        for x in rows.iter().take(20) {
            let (full, low) = (fit.predict(x), two.predict(x));
            for (a, b) in full.iter().zip(&low) {
                assert!((a - b).abs() < 1e-3, "{a} against {b}");
            }
        }
        // B's columns are orthonormal.
        for p in 0..2 {
            for q in 0..2 {
                let dot: f64 = (0..6)
                    .map(|c| two.basis[c * 2 + p] * two.basis[c * 2 + q])
                    .sum();
                assert!((dot - f64::from(u8::from(p == q))).abs() < 1e-9);
            }
        }
        let err = fit.reduced(&rows, None, 7).unwrap_err().to_string();
        assert!(err.contains("reduced rank"), "{err}");
        let err = Ridge::fit(&rows, &targets[..10], None, 1e-6)
            .unwrap_err()
            .to_string();
        assert!(err.contains("ridge rows"), "{err}");
    }

    /// R² is 1 for exact predictions, 0 for each output's own mean, and ignores elements of
    /// weight zero.
    #[test]
    fn r_squared_scores_exact_mean_and_masked_predictions() {
        let targets = vec![vec![1.0, 10.0], vec![3.0, 20.0], vec![5.0, 60.0]];
        let exact: Vec<Vec<f64>> = targets
            .iter()
            .map(|r| r.iter().map(|&x| f64::from(x)).collect())
            .collect();
        assert!((r_squared(&exact, &targets, None).unwrap() - 1.0).abs() < 1e-12);
        let mean = vec![vec![3.0, 30.0]; 3];
        assert!(r_squared(&mean, &targets, None).unwrap().abs() < 1e-12);
        // Output 1 wrong everywhere but weighted nowhere: only output 0 counts.
        let wrong: Vec<Vec<f64>> = exact.iter().map(|r| vec![r[0], -99.0]).collect();
        let weights = vec![vec![1.0, 0.0]; 3];
        assert!((r_squared(&wrong, &targets, Some(&weights)).unwrap() - 1.0).abs() < 1e-12);
        assert!(r_squared(&wrong, &targets, None).unwrap() < 0.0);
        assert_eq!(
            r_squared(&mean, &[vec![2.0], vec![2.0], vec![2.0]], None),
            None
        );
    }
}
