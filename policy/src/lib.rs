//! Policies: the networks, their normalisers, the checkpoint format, inference and training.
//!
//! - [`PolicyMeta`]: what a checkpoint is (format version, env, dims, kind and sizes,
//!   weights version); stored as JSON in the safetensors metadata.
//! - [`Policy`]: inference without autograd on plain `f32` buffers, used by actors and
//!   evaluation; loaded from and saved to safetensors ([`checkpoint`]).
//! - [`Trainer`]: the learner's model and Adam state, on the native backend (every
//!   family) or, with the cargo feature `candle`, candle autograd (the MLP kinds: the
//!   reference the native step is tested against); exports a [`Policy`] with identical
//!   outputs.
//! - [`Normaliser`], [`ActionScale`]: observation whitening and action-bound mapping; the
//!   network sees normalised observations and predicts actions in [-1, 1] units.
//!
//! This crate knows nothing of processes or the wire.

#[cfg(feature = "candle")]
mod candle;
pub mod checkpoint;
pub mod diffusion;
pub mod init;
pub mod kernel;
mod meta;
mod mlp;
mod native;
pub mod ppo_model;
mod rows;
pub mod state;
mod train;

pub use checkpoint::CheckpointError;
pub use meta::{
    ActionScale, DiffusionMeta, FORMAT_VERSION, Normaliser, PolicyMeta, gaussian_log_prob,
};
pub use mlp::{ActMode, Policy, inference_kernel};
pub use rows::{Flat, RowSource, Rows, Strided};
pub use state::{NetState, TrainerState};
pub use train::{EVAL_BATCH, HAS_CANDLE, NO_CANDLE, TrainBackend, TrainError, TrainStats, Trainer};

#[cfg(test)]
mod tests;
