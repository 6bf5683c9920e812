//! CPU kernels used where burn's CPU backend (Flex) is slow for our shapes: the feature networks
//! of the metrics (LPIPS, I3D) and the video autoencoder at inference. Other devices keep burn's
//! own operations.

pub mod activation;
pub mod conv;
pub mod group_norm;
pub mod upsample;

pub use conv::{CpuConv, is_cpu};
