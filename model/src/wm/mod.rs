//! WM-UniT, the action-conditioned latent video world model. So far: the video autoencoder,
//! flow matching and the samplers.

pub mod autoencoder;
pub mod flow;
pub mod sampler;

pub use autoencoder::{Autoencoder, AutoencoderConfig};
