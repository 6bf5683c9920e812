use std::path::{Path, PathBuf};

use crate::DataError;

/// Runs `write` on a temporary sibling of `path`, then renames it into place: readers never see
/// a half-written file under the final name.
pub fn atomic_write(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), DataError>,
) -> Result<(), DataError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let tmp = temp_sibling(path);
    match write(&tmp) {
        Ok(()) => std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e)),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

pub fn write_string(path: &Path, text: &str) -> Result<(), DataError> {
    atomic_write(path, |tmp| {
        std::fs::write(tmp, text).map_err(|e| DataError::io(tmp, e))
    })
}

fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}
