//! WM-UniT, the action-conditioned latent video world model: the video autoencoder, the DiT,
//! its three condition modes, flow matching, samplers, the checkpoint (`WorldModel`) and
//! autoregressive rollouts.

pub mod autoencoder;
pub mod codec;
pub mod condition;
pub mod controllability;
pub mod dit;
pub mod dit_cpu;
pub mod error;
pub mod flow;
pub mod frames;
pub mod pipeline;
pub mod readout;
pub mod ridge;
pub mod rollout;
pub mod sampler;
pub mod tiny;
pub mod train;

pub use autoencoder::{Autoencoder, AutoencoderConfig};
pub use condition::{ChunkBatch, CondMode, UnitFeatures};
pub use dit::{Dit, DitCondition, DitConfig};
pub use error::WmError;
pub use pipeline::{ActionEncoding, EmbodimentInfo, ModelInfo, WmConfig, WorldModel};
pub use rollout::{ContextSource, Rollout, RolloutSpec, SceneState, SessionSpec};
pub use sampler::{Method, SamplerConfig};
