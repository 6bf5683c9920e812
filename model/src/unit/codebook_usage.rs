//! Codebook usage of the residual VQ, per stage: how many of a stage's codes the batches since
//! the last report chose, and the perplexity `exp(H)` of their histogram. A VQ that collapses
//! shows it here long before the losses do (few codes used, perplexity near 1).

use burn::tensor::{Int, Tensor};

use super::UnitError;

#[derive(Debug, Clone)]
pub struct CodebookUsage {
    /// `counts[stage][code]`: how often the code was chosen since the last reset.
    counts: Vec<Vec<u64>>,
}

/// One stage's usage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageUsage {
    pub used: usize,
    pub size: usize,
    pub perplexity: f64,
}

impl CodebookUsage {
    /// Empty counts for stages of `sizes` codes.
    pub fn new(sizes: &[usize]) -> CodebookUsage {
        CodebookUsage {
            counts: sizes.iter().map(|&n| vec![0; n]).collect(),
        }
    }

    /// Counts the codes of `indices [B, Q, stages]`.
    pub fn add(&mut self, indices: Tensor<3, Int>) -> Result<(), UnitError> {
        let [_, _, stages] = indices.dims();
        if stages != self.counts.len() {
            return Err(UnitError::Input(format!(
                "`indices`: {stages} stages, but the codebook has {}",
                self.counts.len()
            )));
        }
        let values = indices
            .into_data()
            .try_into_vec_as::<i64>()
            .map_err(|e| UnitError::Input(format!("`indices`: {e:?}")))?;
        for row in values.chunks_exact(stages) {
            for (counts, &code) in self.counts.iter_mut().zip(row) {
                let size = counts.len();
                let slot = usize::try_from(code)
                    .ok()
                    .and_then(|c| counts.get_mut(c))
                    .ok_or_else(|| {
                        UnitError::Input(format!(
                            "`indices`: code {code} outside a codebook of {size}"
                        ))
                    })?;
                *slot += 1;
            }
        }
        Ok(())
    }

    pub fn stages(&self) -> Vec<StageUsage> {
        self.counts
            .iter()
            .map(|c| {
                let total: u64 = c.iter().sum();
                let entropy: f64 = c
                    .iter()
                    .filter(|&&n| n > 0)
                    .map(|&n| {
                        let p = n as f64 / total as f64;
                        -p * p.ln()
                    })
                    .sum();
                StageUsage {
                    used: c.iter().filter(|&&n| n > 0).count(),
                    size: c.len(),
                    perplexity: if total == 0 { 0.0 } else { entropy.exp() },
                }
            })
            .collect()
    }

    /// `used/size (perplexity)` per stage, for progress lines.
    pub fn summary(&self) -> String {
        self.stages()
            .iter()
            .map(|s| format!("{}/{} ({:.1})", s.used, s.size, s.perplexity))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// `counts[stage][code]` since the last reset.
    pub fn counts(&self) -> &[Vec<u64>] {
        &self.counts
    }

    /// Counts saved with [`Self::counts`], checked against stages of `sizes` codes.
    pub fn from_counts(counts: Vec<Vec<u64>>, sizes: &[usize]) -> Result<Self, UnitError> {
        let got: Vec<usize> = counts.iter().map(Vec::len).collect();
        if got != sizes {
            return Err(UnitError::Input(format!(
                "codebook usage counts of sizes {got:?}, the codebook has {sizes:?}"
            )));
        }
        Ok(CodebookUsage { counts })
    }

    /// Clears the counts of the stages marked in `which`.
    pub fn reset_stages(&mut self, which: &[bool]) {
        for (c, _) in self.counts.iter_mut().zip(which).filter(|(_, w)| **w) {
            c.fill(0);
        }
    }

    pub fn reset(&mut self) {
        for c in &mut self.counts {
            c.fill(0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn indices(values: Vec<i64>, shape: [usize; 3]) -> Tensor<3, Int> {
        Tensor::from_data(TensorData::new(values, shape), &Device::flex())
    }

    #[test]
    fn counts_codes_per_stage_and_their_perplexity() {
        let mut usage = CodebookUsage::new(&[8, 4]);
        // Stage 0 uses codes 0..4 once each (perplexity 4); stage 1 always code 3 (perplexity 1).
        usage
            .add(indices(vec![0, 3, 1, 3, 2, 3, 3, 3], [2, 2, 2]))
            .unwrap();
        let s = usage.stages();
        assert_eq!((s[0].used, s[0].size), (4, 8));
        assert!((s[0].perplexity - 4.0).abs() < 1e-12);
        assert_eq!((s[1].used, s[1].size), (1, 4));
        assert!((s[1].perplexity - 1.0).abs() < 1e-12);
        assert_eq!(usage.summary(), "4/8 (4.0) 1/4 (1.0)");
        usage.reset();
        assert_eq!(usage.stages()[0].used, 0);
    }

    #[test]
    fn rejects_indices_that_do_not_fit() {
        let mut usage = CodebookUsage::new(&[4]);
        let err = usage.add(indices(vec![4], [1, 1, 1])).unwrap_err();
        assert!(err.to_string().contains("outside a codebook of 4"), "{err}");
        let err = usage.add(indices(vec![0, 0], [1, 1, 2])).unwrap_err();
        assert!(err.to_string().contains("2 stages"), "{err}");
    }
}
