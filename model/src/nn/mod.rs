//! Blocks shared by the tokenizer and the world model, written once.

pub mod activation;
pub mod attention;
pub mod conv;
pub(crate) mod cpu;
pub mod dropout;
pub mod group_norm;
pub mod mformer;
pub mod rope;
pub mod upsample;
pub mod vit;

pub use activation::{gelu, silu};
pub use attention::Attention;
pub use conv::conv2d;
pub use group_norm::group_norm_silu;
pub use mformer::{MFormer, MFormerConfig};
pub use rope::Rope;
pub use upsample::upsample2;
pub use vit::{VitConfig, VitEncoder, VitLayer};
