use std::path::{Path, PathBuf};

/// Every error names the file it is about.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

impl VideoError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        VideoError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub fn invalid(path: &Path, message: impl std::fmt::Display) -> Self {
        VideoError::Invalid {
            path: path.to_path_buf(),
            message: message.to_string(),
        }
    }
}
