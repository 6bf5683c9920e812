//! UniT: the tri-branch action tokenizer (vision, action, fused) with a shared residual-VQ
//! codebook, in the official architecture and parameter names (see the project's UniT spec).

pub mod action_branch;
pub mod action_decoder;
pub mod alexnet;
pub mod backbone;
pub mod checkpoint;
pub mod code_restart;
pub mod codebook_usage;
pub mod config;
pub mod cs;
pub mod dinov2;
pub mod fusion;
pub mod rvq;
pub mod tokenizer;
pub mod train;
pub mod vision_branch;
pub mod vision_decoder;

pub use config::UnitConfig;
pub use fusion::Presence;
pub use tokenizer::{TokenizerInput, TokenizerLosses, TokenizerOutput, UnitTokenizer};

#[derive(Debug, thiserror::Error)]
pub enum UnitError {
    #[error("{0}")]
    Config(String),
    #[error("invalid input: {0}")]
    Input(String),
    #[error("{path}: {message}")]
    Checkpoint {
        path: std::path::PathBuf,
        message: String,
    },
}
