//! What an exact `--resume` needs besides the published checkpoint: the raw (trained, not EMA)
//! weights *with their parameter ids*, and AdamW's moments, which burn keys by those ids.
//! Safetensors carries no parameter identity, so both go to burnpack files next to the
//! checkpoint. A checkpoint from before these files existed resumes with fresh moments (the
//! trainers say so).

use std::path::Path;

use anyhow::Context;
use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::Bytes;

/// Raw weights with parameter ids.
pub const RAW_FILE: &str = "train_raw.bpk";
/// The optimizer state, keyed by the parameter ids of [`RAW_FILE`].
pub const OPTIMIZER_FILE: &str = "optimizer.bpk";

/// Writes `out/RAW_FILE` and `out/OPTIMIZER_FILE`, each through a temporary file and a rename.
pub fn save<M: Module>(out: &Path, raw: &M, optim: &ModuleOptimizer) -> anyhow::Result<()> {
    let path = out.join(RAW_FILE);
    let tmp = out.join(".train_raw.bpk.partial");
    let mut store = BurnpackStore::from_file(&tmp)
        .auto_extension(false)
        .overwrite(true);
    raw.save_into(&mut store)
        .map_err(|e| anyhow::anyhow!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))?;
    let bytes = optim
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("optimizer state: {e}"))?;
    crate::write_atomic(&out.join(OPTIMIZER_FILE), &bytes)
}

/// What [`restore`] found in a checkpoint directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restored {
    /// No `RAW_FILE` (a checkpoint written before it): the caller loads weights its own way.
    Nothing,
    /// Weights and ids, but no optimizer state: AdamW's moments restart.
    Weights,
    /// Weights, ids and AdamW's moments: the run continues exactly.
    Exact,
}

impl Restored {
    /// The trainers' "resuming ..." line, on stderr.
    pub fn announce(self, out: &Path, step: usize) {
        let moments = match self {
            Restored::Exact => "AdamW's moments restored",
            _ => "no optimizer state in the checkpoint: AdamW's moments restart",
        };
        eprintln!("resuming {} at step {step} ({moments})", out.display());
    }
}

/// Loads `out/RAW_FILE` into `raw` (weights and parameter ids) and then, keyed by those ids,
/// `out/OPTIMIZER_FILE` into `optim`; each only where the file exists.
pub fn restore<M: Module>(
    out: &Path,
    raw: &mut M,
    optim: ModuleOptimizer,
) -> anyhow::Result<(ModuleOptimizer, Restored)> {
    let path = out.join(RAW_FILE);
    if !path.is_file() {
        return Ok((optim, Restored::Nothing));
    }
    let mut store = BurnpackStore::from_file(&path).auto_extension(false);
    raw.load_from(&mut store)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let path = out.join(OPTIMIZER_FILE);
    if !path.is_file() {
        return Ok((optim, Restored::Weights));
    }
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let optim = optim
        .from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok((optim, Restored::Exact))
}
