//! Actors: K envs stepped together, a policy at a known weights version, the expert for
//! beta mixing, and the loop of the `imitate actor` role.
//!
//! - [`rollout`]: runs a set of episodes on a [`imitate_envs::VecEnv`] with batched
//!   inference; shared by the actor role and by `imitate eval`.
//! - [`role`]: the actor process: follows the learner's commands, publishes transition
//!   rows and episode reports, swaps weights between phases.

pub mod role;
pub mod rollout;

pub use role::{ActorError, ActorSummary};
pub use rollout::{EpisodeRecord, Rollout, RolloutError, RolloutSettings};
