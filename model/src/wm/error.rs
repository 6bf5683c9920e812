//! Errors of the world model: a bad request (naming the field and what was expected), a bad
//! checkpoint, or a failure inside the engine.

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WmError {
    #[error("`{field}`: expected {expected}")]
    Invalid { field: String, expected: String },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("internal: {0}")]
    Internal(String),
}

impl WmError {
    pub fn invalid(field: impl Into<String>, expected: impl Into<String>) -> WmError {
        WmError::Invalid {
            field: field.into(),
            expected: expected.into(),
        }
    }

    /// The same error with a bad-request's field named `field` (an input nested in a request).
    pub fn in_field(self, field: &str) -> WmError {
        match self {
            WmError::Invalid { expected, .. } => WmError::invalid(field, expected),
            other => other,
        }
    }

    pub fn checkpoint(message: impl std::fmt::Display) -> WmError {
        WmError::Checkpoint(message.to_string())
    }
}
