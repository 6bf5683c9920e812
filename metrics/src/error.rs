/// Errors of the metric functions. The batch job adds the file names.
#[derive(Debug, thiserror::Error)]
pub enum MetricError {
    #[error("{0}")]
    Invalid(String),
    #[error("weights {path}: {message}")]
    Weights { path: String, message: String },
}

pub(crate) fn invalid(message: impl Into<String>) -> MetricError {
    MetricError::Invalid(message.into())
}

pub type Result<T> = std::result::Result<T, MetricError>;
