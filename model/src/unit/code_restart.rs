//! Dead-code restart of the residual VQ (the official `VectorQuantizer`, training only). Each
//! stage counts the codes its rows choose; before every `restart_interval`-th forward call, while
//! fewer than `max_restart_steps` calls have run, the codes no row chose since the last restart
//! are overwritten by distinct random rows of the stage's input, and the counts start over.
//! Without it a fresh codebook collapses in its first steps (one stage-0 code of 128 in this
//! project's first run) and the tokens carry nothing.
//!
//! The official restart runs inside the forward call and samples that call's input. Here the
//! forward is pure, so the restart runs between updates and samples the last call's input (the
//! rows before the update just made): the same codes restart at the same calls, from rows one
//! update older. Data-parallel ranks sum their counts and take rank 0's rows, as the official
//! all-reduce and broadcast do.

use burn::tensor::{Int, Tensor, TensorData};
use wmunit_data::rng::Rng;

use super::UnitError;
use super::codebook_usage::CodebookUsage;
use super::config::VqStage;
use super::rvq::Rvq;
use crate::distributed::Collective;

/// When one stage restarts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageRestart {
    pub enabled: bool,
    pub interval: usize,
    pub until: usize,
}

#[derive(Debug, Clone)]
pub struct CodeRestart {
    stages: Vec<StageRestart>,
    usage: CodebookUsage,
}

impl CodeRestart {
    /// Restarts as the stages' config asks, with empty counts.
    pub fn new(stages: &[VqStage]) -> CodeRestart {
        let sizes: Vec<usize> = stages.iter().map(|s| s.n_e).collect();
        CodeRestart {
            stages: stages
                .iter()
                .map(|s| StageRestart {
                    enabled: s.code_restart && s.restart_interval > 0,
                    interval: s.restart_interval,
                    until: s.max_restart_steps,
                })
                .collect(),
            usage: CodebookUsage::new(&sizes),
        }
    }

    /// The counts since the last restart (saved with a checkpoint so a resumed run restarts the
    /// same codes as an uninterrupted one).
    pub fn usage(&self) -> &CodebookUsage {
        &self.usage
    }

    /// Restores the counts [`usage`](Self::usage) held, one vector per stage.
    pub fn restore_counts(&mut self, counts: Vec<Vec<u64>>) -> Result<(), UnitError> {
        let sizes: Vec<usize> = self.usage.counts().iter().map(Vec::len).collect();
        self.usage = CodebookUsage::from_counts(counts, &sizes)?;
        Ok(())
    }

    /// Counts the codes `indices [B, Q, stages]` of one forward call.
    pub fn observe(&mut self, indices: Tensor<3, Int>) -> Result<(), UnitError> {
        self.usage.add(indices)
    }

    /// Whether `stage` restarts before forward call `call` (1-based, as the official counter).
    fn due(&self, stage: usize, call: usize) -> bool {
        let s = self.stages[stage];
        s.enabled && call.is_multiple_of(s.interval) && call < s.until
    }

    /// Whether any stage restarts before the forward call that follows `calls` calls.
    pub fn any_due(&self, calls: usize) -> bool {
        (0..self.stages.len()).any(|s| self.due(s, calls + 1))
    }

    /// Before forward call `calls + 1`: the dead codes of each due stage overwritten by rows of
    /// `inputs[stage]` (`[N, D]`, the last call's stage inputs) and those stages' counts reset.
    /// Returns the codebook and how many codes each stage restarted.
    pub fn restart(
        &mut self,
        rvq: Rvq,
        inputs: &[Tensor<2>],
        calls: usize,
        rng: &mut Rng,
        collective: &dyn Collective,
    ) -> Result<(Rvq, Vec<usize>), UnitError> {
        let stages = self.stages.len();
        if inputs.len() != stages || rvq.layers.len() != stages {
            return Err(UnitError::Input(format!(
                "`inputs`: {} stage inputs for {} codebook stages ({} configured)",
                inputs.len(),
                rvq.layers.len(),
                stages
            )));
        }
        let due: Vec<bool> = (0..stages).map(|s| self.due(s, calls + 1)).collect();
        // Every rank must restart the same codes: the dead set is read off the summed counts.
        let mut counts: Vec<f32> = self
            .usage
            .counts()
            .iter()
            .flatten()
            .map(|&c| c as f32)
            .collect();
        if collective.world_size() > 1 {
            collective
                .all_reduce_sum(&mut counts)
                .map_err(|e| UnitError::Input(format!("code restart: {e}")))?;
        }
        let mut restarted = vec![0; stages];
        let mut layers = Vec::with_capacity(stages);
        let mut offset = 0;
        for (s, layer) in rvq.layers.into_iter().enumerate() {
            let [n_e, dim] = layer.embedding.weight.dims();
            let dead: Vec<usize> = (0..n_e).filter(|&k| counts[offset + k] < 1.0).collect();
            offset += n_e;
            if !due[s] || dead.is_empty() {
                layers.push(layer);
                continue;
            }
            let rows = replacement_rows(&inputs[s], dead.len(), dim, rng, collective)?;
            let w = layer.embedding.weight.val();
            let (device, grad) = (w.device(), w.is_require_grad());
            let mut values: Vec<f32> = w
                .into_data()
                .try_into_vec_as::<f32>()
                .map_err(|e| UnitError::Input(format!("code restart: codebook {s}: {e:?}")))?;
            for (row, &k) in rows.chunks_exact(dim).zip(&dead) {
                values[k * dim..(k + 1) * dim].copy_from_slice(row);
            }
            let mut layer = layer;
            layer.embedding.weight = layer.embedding.weight.map(|_| {
                Tensor::from_data(TensorData::new(values, [n_e, dim]), &device)
                    .set_require_grad(grad)
            });
            restarted[s] = dead.len();
            layers.push(layer);
        }
        self.usage.reset_stages(&due);
        Ok((Rvq { layers }, restarted))
    }
}

/// `count` rows of `input [N, D]`, distinct where it has that many (else drawn with
/// replacement, as the official `randperm` / `randint`), from rank 0 on every rank.
fn replacement_rows(
    input: &Tensor<2>,
    count: usize,
    dim: usize,
    rng: &mut Rng,
    collective: &dyn Collective,
) -> Result<Vec<f32>, UnitError> {
    let mut rows = vec![0.0f32; count * dim];
    if collective.rank() == 0 {
        let [n, d] = input.dims();
        if n == 0 || d != dim {
            return Err(UnitError::Input(format!(
                "code restart: stage input of {n}×{d} rows, the codebook needs rows of {dim}"
            )));
        }
        let values: Vec<f32> = input
            .clone()
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| UnitError::Input(format!("code restart: {e:?}")))?;
        let picks: Vec<usize> = if n >= count {
            // A partial Fisher–Yates shuffle: `count` distinct rows.
            let mut order: Vec<usize> = (0..n).collect();
            for i in 0..count {
                let j = i + rng.below(n - i);
                order.swap(i, j);
            }
            order.truncate(count);
            order
        } else {
            (0..count).map(|_| rng.below(n)).collect()
        };
        for (out, &p) in rows.chunks_exact_mut(dim).zip(&picks) {
            out.copy_from_slice(&values[p * dim..(p + 1) * dim]);
        }
    }
    if collective.world_size() > 1 {
        collective
            .all_reduce_sum(&mut rows)
            .map_err(|e| UnitError::Input(format!("code restart: {e}")))?;
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::distributed::Single;
    use burn::tensor::Device;

    fn stage(n_e: usize, interval: usize) -> VqStage {
        VqStage {
            n_e,
            e_dim: 2,
            beta: 0.25,
            code_restart: true,
            restart_interval: interval,
            max_restart_steps: 250,
        }
    }

    fn codebook(device: &Device) -> Rvq {
        let mut rvq = super::super::rvq::init(&[stage(4, 100), stage(4, 100)], device);
        for layer in &mut rvq.layers {
            layer.embedding.weight = layer.embedding.weight.clone().map(|_| {
                Tensor::from_data(
                    TensorData::new(vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0], [4, 2]),
                    device,
                )
            });
        }
        rvq
    }

    fn weights(rvq: &Rvq, s: usize) -> Vec<f32> {
        rvq.layers[s]
            .embedding
            .weight
            .val()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap()
    }

    #[test]
    fn restarts_only_unused_codes_at_the_interval_with_distinct_input_rows() {
        let device = Device::default();
        let rvq = codebook(&device);
        let mut restart = CodeRestart::new(&[stage(4, 100), stage(4, 100)]);
        // Stage 0 chose codes 0 and 2, stage 1 only code 3.
        let indices = Tensor::<3, Int>::from_ints([[[0, 3], [2, 3]]], &device);
        restart.observe(indices).unwrap();
        assert!(!restart.any_due(98) && restart.any_due(99) && restart.any_due(199));
        assert!(
            !restart.any_due(249),
            "no restart from call max_restart_steps on"
        );

        let rows: Vec<f32> = (0..12).map(|i| 10.0 + i as f32).collect();
        let input = Tensor::<2>::from_data(TensorData::new(rows.clone(), [6, 2]), &device);
        let mut rng = Rng::new(7);
        let (rvq, restarted) = restart
            .restart(rvq, &[input.clone(), input], 99, &mut rng, &Single)
            .unwrap();
        assert_eq!(restarted, vec![2, 3]);
        let (w0, w1) = (weights(&rvq, 0), weights(&rvq, 1));
        // Used codes keep their rows.
        assert_eq!(&w0[0..2], &[0.0, 0.0]);
        assert_eq!(&w0[4..6], &[0.0, 1.0]);
        assert_eq!(&w1[6..8], &[1.0, 1.0]);
        // Dead ones now hold distinct rows of the stage input.
        let is_row = |r: &[f32]| rows.chunks_exact(2).any(|x| x == r);
        let new: Vec<&[f32]> = vec![&w0[2..4], &w0[6..8], &w1[0..2], &w1[2..4], &w1[4..6]];
        assert!(new.iter().all(|r| is_row(r)), "{w0:?} {w1:?}");
        assert_ne!(&w1[0..2], &w1[2..4]);
        assert_ne!(&w1[2..4], &w1[4..6]);
        assert_ne!(&w1[0..2], &w1[4..6]);
        // The counts start over: every code is dead again.
        assert!(restart.usage().counts().iter().flatten().all(|&c| c == 0));
    }

    #[test]
    fn restored_counts_must_fit_the_codebooks() {
        let mut restart = CodeRestart::new(&[stage(4, 100), stage(4, 100)]);
        restart
            .restore_counts(vec![vec![1, 0, 2, 0], vec![0; 4]])
            .unwrap();
        assert_eq!(restart.usage().counts()[0], vec![1, 0, 2, 0]);
        let e = restart.restore_counts(vec![vec![0; 4]]).unwrap_err();
        assert!(e.to_string().contains("[4, 4]"), "{e}");
    }

    #[test]
    fn a_call_that_is_not_due_or_a_disabled_stage_changes_nothing() {
        let device = Device::default();
        let mut off = stage(4, 100);
        off.code_restart = false;
        let mut restart = CodeRestart::new(&[stage(4, 100), off]);
        let input = Tensor::<2>::zeros([3, 2], &device);
        let mut rng = Rng::new(1);
        let before = (
            weights(&codebook(&device), 0),
            weights(&codebook(&device), 1),
        );
        let (rvq, n) = restart
            .restart(
                codebook(&device),
                &[input.clone(), input.clone()],
                50,
                &mut rng,
                &Single,
            )
            .unwrap();
        assert_eq!(n, vec![0, 0]);
        assert_eq!((weights(&rvq, 0), weights(&rvq, 1)), before);
        // Due for stage 0 only; fewer input rows than dead codes: drawn with replacement.
        let (rvq, n) = restart
            .restart(
                codebook(&device),
                &[input.clone(), input],
                99,
                &mut rng,
                &Single,
            )
            .unwrap();
        assert_eq!(n, vec![4, 0]);
        assert_eq!(weights(&rvq, 0), vec![0.0; 8]);
        assert_eq!(weights(&rvq, 1), before.1);
    }
}
