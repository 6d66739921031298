//! The learner: DAgger rounds (BC is DAgger with no rounds after round 0), dataset
//! aggregation, training, weight broadcast, evaluation bookkeeping, logs and checkpoints.
//!
//! - [`dataset`]: the aggregated labelled rows and their accounting.
//! - [`log`]: `log.csv`, one row per round.
//! - [`curve`]: `curve.svg`, the learning curve, redrawn after every round.
//! - [`shards`]: `dataset/`, every round's rows on disk (and `--dataset` to train on them).
//! - [`role`]: the `imitate learner` process loop.

pub mod curve;
pub mod dataset;
pub mod log;
pub mod role;
pub mod shards;

pub use dataset::{Dataset, RoundRows, RowAccounting};
pub use log::{RoundRecord, RunLog};
pub use role::{LearnerError, RunSummary};
