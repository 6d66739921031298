//! The learner: DAgger rounds (BC is DAgger with no rounds after round 0), dataset
//! aggregation, training, PPO updates, weight broadcast, evaluation bookkeeping, logs
//! and checkpoints.
//!
//! - [`driver`]: the `imitate learner` role, generic over the transport (processes or
//!   threads): one driver for every algorithm (inputs, resume point, files, connect,
//!   rounds, `STOP`).
//! - [`algorithm`]: the [`algorithm::Algorithm`] interface the algorithms implement.
//! - [`dagger`]: DAgger and BC rounds: gather labelled rows, aggregate, train, publish,
//!   evaluate.
//! - [`ppo`]: PPO rounds: on-policy rollout, GAE, one PPO update, publish, evaluate.
//! - [`service`]: the round service both run on: commands, gathering a command's blocks
//!   from the actors, evaluation, weight broadcast.
//! - [`claims`]: the book of a command's blocks (claims, grants, attempts) and the roster
//!   of peers.
//! - [`advantage`]: GAE with truncation bootstrapping.
//! - [`inputs`]: the policy a config describes, and the checks of `--dataset` and
//!   `--init-from` before anything starts.
//! - [`resume`]: where an interrupted run goes on, checked once for the learner and the
//!   launcher.
//! - [`paths`]: where the learner's files are in a run directory.
//! - [`run_files`]: the learner's files, written.
//! - [`dataset`]: the aggregated labelled rows and their accounting.
//! - [`log`]: `log.csv`, one row per round, and its reader.
//! - [`curve`]: `curve.png` and `curve.svg`, the learning curve, redrawn as rounds finish.
//! - [`shards`]: `dataset/`, every round's rows on disk (and `--dataset` to train on them).
//! - [`error`]: what stops a run.

pub mod advantage;
pub mod algorithm;
pub mod claims;
pub mod curve;
pub mod dagger;
pub mod dataset;
pub mod driver;
pub mod error;
pub mod inputs;
pub mod log;
pub mod paths;
pub mod ppo;
pub mod resume;
pub mod run_files;
pub mod service;
pub mod shards;
pub mod tensorboard;

pub use dagger::VALIDATION_ROWS;
pub use dataset::{Dataset, RoundRows, RowAccounting};
pub use driver::run;
pub use error::LearnerError;
pub use inputs::{check_inputs, policy_meta};
pub use log::{RoundRecord, RunLog};
pub use paths::RunPaths;
pub use resume::ResumePoint;
pub use run_files::RunFiles;
pub use service::{CONNECT_TIMEOUT, Progress, RunSummary};
