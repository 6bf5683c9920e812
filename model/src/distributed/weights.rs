//! Replicas must start from the same weights: [`check_identical`] compares a fingerprint of every
//! rank's parameters and names the ranks that differ.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;

use super::collective::{Collective, CollectiveError};

/// FNV-1a over every float parameter's bytes, in the module's order.
struct Fingerprint(u64);

impl ModuleVisitor for Fingerprint {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let values: Vec<f32> = param
            .val()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap_or_default();
        for v in values {
            for b in v.to_bits().to_le_bytes() {
                self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
}

pub fn fingerprint<M: Module>(module: &M) -> u64 {
    let mut f = Fingerprint(0xcbf2_9ce4_8422_2325);
    module.visit(&mut f);
    f.0
}

/// Succeeds when every rank's `module` has the same weights; otherwise names the ranks whose
/// weights differ from rank 0's.
pub fn check_identical<M: Module>(
    module: &M,
    collective: &dyn Collective,
) -> Result<(), CollectiveError> {
    let world = collective.world_size();
    if world == 1 {
        return Ok(());
    }
    // Each rank writes its fingerprint as four 16-bit pieces (exact in f32) into its own slots.
    let f = fingerprint(module);
    let mut buf = vec![0.0f32; world * 4];
    for k in 0..4 {
        buf[collective.rank() * 4 + k] = ((f >> (16 * k)) & 0xffff) as f32;
    }
    collective.all_reduce_sum(&mut buf)?;
    let of = |r: usize| (0..4).fold(0u64, |acc, k| acc | ((buf[r * 4 + k] as u64) << (16 * k)));
    let differ: Vec<String> = (1..world)
        .filter(|&r| of(r) != of(0))
        .map(|r| r.to_string())
        .collect();
    if differ.is_empty() {
        Ok(())
    } else {
        Err(CollectiveError::Setup(format!(
            "ranks {} start from other weights than rank 0: start every rank from the same \
             --init or --resume checkpoint, or with the same --seed and build",
            differ.join(", ")
        )))
    }
}
