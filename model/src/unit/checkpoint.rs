//! Official checkpoints: a directory with `config.json` and `model.safetensors` (f32 or bf16,
//! official key names). Loading needs no conversion step; saving writes the same format.

use std::path::{Path, PathBuf};

use burn::store::{
    BurnToPyTorchAdapter, FloatCastAdapter, ModuleAdapter, ModuleSnapshot, PyTorchToBurnAdapter,
    SafetensorsStore,
};
use burn::tensor::{DType, Device};

use super::{UnitConfig, UnitError, UnitTokenizer};

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Official prefix of the DINOv2 weights stored inside the tokenizer checkpoint.
pub const DINOV2_PREFIX: &str = "vision_branch.vision_model.model.";

/// Official names that differ from the module tree (`nn.Sequential` indices), official → ours.
const RENAMES: [(&str, &str); 5] = [
    (r"^vq_down_resampler\.0\.", "vq_down_resampler."),
    (r"^bridge_projector\.0\.", "bridge_projector."),
    (
        r"^fusion\.shared_projection\.0\.",
        "fusion.shared_projection.",
    ),
    (r"^fusion\.(align_\w+)\.0\.", "fusion.$1.norm."),
    (r"^fusion\.(align_\w+)\.1\.", "fusion.$1.linear."),
];

/// Ours → official, for saving.
const RENAMES_BACK: [(&str, &str); 5] = [
    (
        r"^vq_down_resampler\.(weight|bias)$",
        "vq_down_resampler.0.$1",
    ),
    (
        r"^bridge_projector\.(weight|bias)$",
        "bridge_projector.0.$1",
    ),
    (
        r"^fusion\.shared_projection\.(weight|bias)$",
        "fusion.shared_projection.0.$1",
    ),
    (r"^fusion\.(align_\w+)\.norm\.", "fusion.$1.0."),
    (r"^fusion\.(align_\w+)\.linear\.", "fusion.$1.1."),
];

fn err(path: &Path, message: impl Into<String>) -> UnitError {
    UnitError::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

pub fn read_config(dir: &Path) -> Result<UnitConfig, UnitError> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| err(&path, e.to_string()))?;
    let config = UnitConfig::from_json(&text)
        .map_err(|e| err(&path, format!("not a UniT tokenizer config: {e}")))?;
    config.validate().map_err(|e| err(&path, e))?;
    Ok(config)
}

/// Shape of one tensor in a safetensors file, read from its header only.
pub fn tensor_shape(path: &Path, name: &str) -> Result<Option<Vec<usize>>, UnitError> {
    let bytes = std::fs::read(path).map_err(|e| err(path, e.to_string()))?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| err(path, e.to_string()))?;
    Ok(meta.tensors().get(name).map(|t| t.shape.clone()))
}

/// What loading a checkpoint did.
#[derive(Debug, Clone)]
pub struct LoadReport {
    pub applied: usize,
    /// Tensors in the file that the tokenizer does not hold (the DINOv2 backbone's, loaded by
    /// the backbone itself).
    pub unused: Vec<String>,
}

impl UnitTokenizer {
    /// Loads `dir/config.json` + `dir/model.safetensors`. Every tokenizer parameter must be in the
    /// file with its shape; bf16/f16 tensors are cast to f32.
    pub fn load(dir: &Path, device: &Device) -> Result<(UnitTokenizer, LoadReport), UnitError> {
        let config = read_config(dir)?;
        let weights = dir.join(WEIGHTS_FILE);
        if !weights.is_file() {
            return Err(err(
                &weights,
                "missing (expected the tokenizer's safetensors next to config.json)",
            ));
        }
        // The backbone's feature width and patch count are fixed by the checkpoint's shapes.
        let proj = tensor_shape(
            &weights,
            "vision_branch.m_former.embeddings.projection.weight",
        )?
        .ok_or_else(|| {
            err(
                &weights,
                "no vision_branch.m_former.embeddings.projection.weight",
            )
        })?;
        let patches = tensor_shape(
            &weights,
            "vision_decoder.transformer.embeddings.position_embeddings",
        )?
        .and_then(|s| s.get(1).copied())
        .unwrap_or(config.vision_decoder_cfg.num_patches);
        let mut model = UnitTokenizer::init(&config, proj[1], patches, device)?;
        let adapter = PyTorchToBurnAdapter.chain(FloatCastAdapter::to(DType::F32));
        let mut store = SafetensorsStore::from_file(&weights)
            .with_from_adapter(adapter)
            .allow_partial(true);
        for (from, to) in RENAMES {
            store = store.with_key_remapping(from, to);
        }
        let result = model
            .load_from(&mut store)
            .map_err(|e| err(&weights, e.to_string()))?;
        if !result.errors.is_empty() {
            let first: Vec<String> = result
                .errors
                .iter()
                .take(5)
                .map(|e| format!("{e:?}"))
                .collect();
            return Err(err(
                &weights,
                format!(
                    "{} tensors do not fit: {}",
                    result.errors.len(),
                    first.join("; ")
                ),
            ));
        }
        if !result.missing.is_empty() {
            let first: Vec<&str> = result
                .missing
                .iter()
                .take(8)
                .map(|(p, _)| p.as_str())
                .collect();
            return Err(err(
                &weights,
                format!(
                    "{} tokenizer tensors are missing, e.g. {}",
                    result.missing.len(),
                    first.join(", ")
                ),
            ));
        }
        let unexpected: Vec<&String> = result
            .unused
            .iter()
            .filter(|k| !k.starts_with(DINOV2_PREFIX))
            .collect();
        if !unexpected.is_empty() {
            let first: Vec<&str> = unexpected.iter().take(8).map(|s| s.as_str()).collect();
            return Err(err(
                &weights,
                format!(
                    "{} tensors are not tokenizer parameters, e.g. {}",
                    unexpected.len(),
                    first.join(", ")
                ),
            ));
        }
        Ok((
            model,
            LoadReport {
                applied: result.applied.len(),
                unused: result.unused,
            },
        ))
    }

    /// Writes `dir/config.json` and `dir/model.safetensors` in the official layout (f32).
    pub fn save(&self, dir: &Path) -> Result<PathBuf, UnitError> {
        std::fs::create_dir_all(dir).map_err(|e| err(dir, e.to_string()))?;
        let weights = dir.join(WEIGHTS_FILE);
        let tmp = dir.join(format!(".{WEIGHTS_FILE}.partial"));
        let mut store = SafetensorsStore::from_file(&tmp).with_to_adapter(BurnToPyTorchAdapter);
        for (from, to) in RENAMES_BACK {
            store = store.with_key_remapping(from, to);
        }
        self.save_into(&mut store)
            .map_err(|e| err(&weights, e.to_string()))?;
        crate::canonical_safetensors::canonicalise(&tmp).map_err(|e| err(&tmp, e.to_string()))?;
        std::fs::rename(&tmp, &weights).map_err(|e| err(&weights, e.to_string()))?;
        let config =
            serde_json::to_string_pretty(&self.config).map_err(|e| err(dir, e.to_string()))?;
        std::fs::write(dir.join(CONFIG_FILE), config + "\n")
            .map_err(|e| err(dir, e.to_string()))?;
        Ok(dir.to_path_buf())
    }
}
