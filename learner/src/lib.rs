//! The learner: DAgger rounds (BC is DAgger with no rounds after round 0), dataset
//! aggregation, training, PPO updates, weight broadcast, evaluation bookkeeping, logs
//! and checkpoints.
//!
//! - [`role`]: the `imitate learner` loop, generic over the transport (processes or
//!   threads): connect, then rounds of gather, aggregate, train, publish, evaluate.
//! - [`ppo`]: the same role for `algorithm.kind = "ppo"`: rounds of on-policy rollout,
//!   GAE, one PPO update, publish, evaluate.
//! - [`advantage`]: GAE with truncation bootstrapping.
//! - [`inputs`]: the policy a config describes, and the checks of `--dataset` and
//!   `--init-from` before anything starts.
//! - [`resume`]: where an interrupted run goes on, checked once for the learner and the
//!   launcher.
//! - [`run_files`]: the learner's files in the run directory.
//! - [`dataset`]: the aggregated labelled rows and their accounting.
//! - [`log`]: `log.csv`, one row per round, and its reader.
//! - [`curve`]: `curve.png` and `curve.svg`, the learning curve, redrawn as rounds finish.
//! - [`shards`]: `dataset/`, every round's rows on disk (and `--dataset` to train on them).

pub mod advantage;
pub mod claims;
pub mod curve;
pub mod dataset;
pub mod inputs;
pub mod log;
pub mod ppo;
pub mod resume;
pub mod role;
pub mod run_files;
pub mod shards;

pub use dataset::{Dataset, RoundRows, RowAccounting};
pub use inputs::{check_inputs, policy_meta};
pub use log::{RoundRecord, RunLog};
pub use resume::ResumePoint;
pub use role::{LearnerError, Progress, RunSummary, VALIDATION_ROWS};
pub use run_files::RunFiles;
