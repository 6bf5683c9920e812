use std::path::{Path, PathBuf};

/// Everything that can go wrong reading, writing or generating a dataset. Each variant names the
/// file (and, where it applies, the field or row) so a malformed dataset can be fixed by hand.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON{}: {source}", line.map(|l| format!(" on line {l}")).unwrap_or_default())]
    Json {
        path: PathBuf,
        line: Option<usize>,
        source: serde_json::Error,
    },
    #[error("{path}: {source}")]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: field `{field}`: {message}")]
    Malformed {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error(transparent)]
    Video(#[from] wmunit_video::VideoError),
    #[error("{0}")]
    Invalid(String),
}

impl DataError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub fn json(path: &Path, line: Option<usize>, source: serde_json::Error) -> Self {
        DataError::Json {
            path: path.to_path_buf(),
            line,
            source,
        }
    }

    pub fn parquet(path: &Path, source: parquet::errors::ParquetError) -> Self {
        DataError::Parquet {
            path: path.to_path_buf(),
            source,
        }
    }

    pub fn malformed(path: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::Malformed {
            path: path.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn invalid(message: impl Into<String>) -> Self {
        DataError::Invalid(message.into())
    }
}
