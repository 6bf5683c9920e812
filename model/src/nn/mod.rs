//! Blocks shared by the tokenizer and the world model, written once.

pub mod attention;
pub mod dropout;
pub mod mformer;
pub mod rope;
pub mod vit;

pub use attention::Attention;
pub use mformer::{MFormer, MFormerConfig};
pub use rope::Rope;
pub use vit::{VitConfig, VitEncoder, VitLayer};
