//! Blocks shared by the tokenizer and the world model, written once.

pub mod mformer;
pub mod vit;

pub use mformer::{MFormer, MFormerConfig};
pub use vit::{VitConfig, VitEncoder, VitLayer};
