//! CPU kernels used where burn's CPU backend (Flex) is slow for our shapes: the feature networks
//! of the metrics (LPIPS, I3D), and the video autoencoder and the DiT at inference. Other devices
//! keep burn's own operations. `peak` measures the machine's FMA rate for the benchmarks.

pub mod activation;
pub mod attention;
pub mod conv;
pub mod dit;
pub mod group_norm;
pub mod layer_norm;
pub mod linear;
pub mod peak;
pub mod reduce;
pub mod rope;
pub mod upsample;

pub use conv::{CpuConv, is_cpu};
