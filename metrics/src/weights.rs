//! Reading the shipped safetensors files into burn tensors, with errors that name the file, the
//! key and both shapes.

use crate::error::{MetricError, Result};
use burn::tensor::{Device, Tensor, TensorData};
use std::path::{Path, PathBuf};

/// The folders searched for shipped weights, in order. `$WMUNIT_WEIGHTS_DIR` alone when it is
/// set (an explicit choice is never second-guessed); otherwise `weights/` beside the executable
/// (a container or an unpacked release), `share/wmunit/weights` under the executable's prefix
/// (`bin/../share/...`, an installed binary), and last the source tree this crate was built
/// from (a `cargo run` in a clone).
pub fn weights_dirs() -> Vec<PathBuf> {
    if let Some(dir) = std::env::var_os("WMUNIT_WEIGHTS_DIR") {
        return vec![PathBuf::from(dir)];
    }
    let mut dirs = Vec::new();
    if let Some(bin) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        dirs.push(bin.join("weights"));
        dirs.push(bin.join("..").join("share").join("wmunit").join("weights"));
    }
    dirs.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("weights"),
    );
    dirs
}

/// The first of [`weights_dirs`] that holds `name` (a file or a checkpoint folder), or an error
/// listing every place looked in.
pub fn shipped(name: &str) -> std::result::Result<PathBuf, String> {
    let dirs = weights_dirs();
    if let Some(found) = dirs.iter().map(|d| d.join(name)).find(|p| p.exists()) {
        return Ok(found);
    }
    let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
    Err(format!(
        "shipped weights `{name}` not found; looked in {}; set WMUNIT_WEIGHTS_DIR to the folder \
         holding the repository's weights/, or pass the path explicitly",
        looked.join(", ")
    ))
}

/// [`shipped`] as a metric error.
pub fn shipped_file(name: &str) -> Result<PathBuf> {
    shipped(name).map_err(|message| MetricError::Weights {
        path: name.to_string(),
        message,
    })
}

/// A loaded safetensors file whose tensors are taken out by name.
pub struct WeightFile {
    path: String,
    bytes: Vec<u8>,
}

impl WeightFile {
    pub fn open(path: &Path) -> Result<WeightFile> {
        let bytes = std::fs::read(path).map_err(|e| MetricError::Weights {
            path: path.display().to_string(),
            message: format!("cannot read ({e}); ship it in weights/ or set WMUNIT_WEIGHTS_DIR"),
        })?;
        let file = WeightFile {
            path: path.display().to_string(),
            bytes,
        };
        file.tensors()?; // validate the header once
        Ok(file)
    }

    fn error(&self, message: impl Into<String>) -> MetricError {
        MetricError::Weights {
            path: self.path.clone(),
            message: message.into(),
        }
    }

    fn tensors(&self) -> Result<safetensors::SafeTensors<'_>> {
        safetensors::SafeTensors::deserialize(&self.bytes)
            .map_err(|e| self.error(format!("not a safetensors file: {e}")))
    }

    /// The f32 values of `key`, checked against the expected shape.
    pub fn values(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let tensors = self.tensors()?;
        let view = tensors
            .tensor(key)
            .map_err(|_| self.error(format!("missing tensor `{key}`")))?;
        if view.shape() != shape {
            return Err(self.error(format!(
                "tensor `{key}` has shape {:?}, expected {shape:?}",
                view.shape()
            )));
        }
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(self.error(format!(
                "tensor `{key}` is {:?}, expected F32",
                view.dtype()
            )));
        }
        Ok(view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }

    /// The tensor `key` on `device`, checked against the expected shape.
    pub fn tensor<const D: usize>(
        &self,
        key: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<Tensor<D>> {
        let values = self.values(key, &shape)?;
        Ok(Tensor::from_data(TensorData::new(values, shape), device))
    }
}
