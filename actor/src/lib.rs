//! Actors: K envs stepped together, a policy at a known weights version, the expert for
//! beta mixing, and the loop of the `imitate actor` role.
//!
//! - [`rollout`]: runs a set of episodes on a [`imitate_envs::VecEnv`] with batched
//!   inference; shared by the actor role and by evaluation.
//! - [`role`]: the actor loop (generic over the transport): follows the learner's
//!   commands, publishes transition rows and episode reports, swaps weights between
//!   phases.
//! - [`weights`]: the policy an actor holds, updated in place from each broadcast.
//! - [`eval`]: evaluation in this process (`imitate eval`), and its step trace.

pub mod eval;
pub mod role;
pub mod rollout;
pub mod weights;

pub use eval::{EpisodeFrame, EvalError, EvalOptions, EvalReport, Subject, Trace, evaluate};
pub use role::{ActorError, ActorSummary};
pub use rollout::{
    EpisodeList, EpisodeRecord, Feed, Rollout, RolloutError, RolloutSettings, Watcher,
};
pub use weights::{HeldPolicy, WeightsError};
