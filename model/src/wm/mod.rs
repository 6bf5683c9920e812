//! WM-UniT, the action-conditioned latent video world model. So far: the video autoencoder.

pub mod autoencoder;

pub use autoencoder::{Autoencoder, AutoencoderConfig};
