//! The learner's errors: what stops a run, each with the message a user acts on.

use imitate_protocol::{StopCause, WireError};

use crate::shards::ShardError;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Train(#[from] imitate_policy::TrainError),
    #[error(transparent)]
    Checkpoint(#[from] imitate_policy::CheckpointError),
    #[error("learner: cannot write {what} in the run directory: {source}")]
    Io {
        what: &'static str,
        source: std::io::Error,
    },
    #[error(
        "learner: round {round} has no training rows ({rows} rows in all): every episode fell \
         in the validation split; lower train.validation_fraction or collect more episodes"
    )]
    NothingToTrain { round: u32, rows: usize },
    /// A PPO rollout that cannot be trained on.
    #[error("learner: round {round}: {message}")]
    Rollout { round: u32, message: String },
    #[error("learner: dataset: {0}")]
    Dataset(#[from] ShardError),
    /// A run input (`--dataset`, `--init-from`) that cannot be used.
    #[error("{message}")]
    Input { message: String },
    #[error("learner: cannot resume: {message}")]
    Resume { message: String },
    #[error(
        "learner: nothing to resume: {dir} finished all its rounds (last: {rounds}); start a \
         new run"
    )]
    AlreadyFinished {
        rounds: u32,
        dir: std::path::PathBuf,
    },
    /// The run stopped early: a signal or a request ([`StopCause::Signal`],
    /// [`StopCause::Requested`]), or a peer that left ([`StopCause::PeerGone`]).
    #[error("learner: {cause} during round {round} ({stage})")]
    Stopped {
        round: u32,
        stage: &'static str,
        cause: StopCause,
    },
    /// A block whose rows keep coming malformed or non-finite: redoing it would not end.
    #[error(
        "learner: round {round}: the rows of block {block} were refused {times} times (the \
         last: {why}); an actor or a joined host keeps sending rows the run cannot use (see \
         the logs folder)"
    )]
    RefusedRows {
        round: u32,
        block: u32,
        times: u32,
        why: String,
    },
    #[error(
        "learner: no {missing} after {seconds} s; is every role running? (see the logs folder)"
    )]
    PeersMissing { missing: String, seconds: u64 },
}
