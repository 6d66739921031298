//! What every learning algorithm is to the learner's driver ([`crate::driver`]): an
//! [`Algorithm`] (build, resume, round, export) whose rounds run in a [`RoundContext`]
//! (the round service, the run's files, progress, the clock). DAgger and BC
//! ([`crate::dagger`]) and PPO ([`crate::ppo`]) implement it.

use std::time::Instant;

use imitate_policy::{Policy, PolicyMeta};
use imitate_protocol::Service;

use crate::LearnerError;
use crate::log::RoundRecord;
use crate::resume::ResumePoint;
use crate::run_files::RunFiles;
use crate::service::{Progress, RoundService};

/// What a round of any algorithm works with: the round service, the run's files, the
/// caller's progress, and the run's clock.
pub(crate) struct RoundContext<'r, 'a, S: Service> {
    pub svc: &'r mut RoundService<'a, S>,
    pub files: &'r mut RunFiles,
    pub progress: &'r mut dyn FnMut(Progress),
    pub(crate) start: Instant,
    /// Wall seconds logged before this process started (a resumed run).
    pub(crate) wall_before: f64,
}

impl<S: Service> RoundContext<'_, '_, S> {
    /// The run's wall time so far, earlier processes' included.
    pub fn wall_seconds(&self) -> f64 {
        self.wall_before + self.start.elapsed().as_secs_f64()
    }
}

/// One learning algorithm, as the driver runs it.
pub(crate) trait Algorithm {
    /// The policy it trains (for the status line).
    fn meta(&self) -> &PolicyMeta;

    /// What the status line calls it: the policy, and the algorithm where it is not BC or
    /// DAgger.
    fn describe(&self) -> String;

    /// Weights version of the newest published policy (0: none yet).
    fn version(&self) -> u64;

    /// The policy as version `version` after `round` (what a resumed run publishes
    /// first, and the size the weights service is made for).
    fn export(&self, version: u64, round: u32) -> Result<Policy, LearnerError>;

    /// Goes on after `point`'s last round exactly as if the run had not stopped: the
    /// model, its optimisers and statistics, the weights version, the dataset.
    fn resume(
        &mut self,
        point: &ResumePoint,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(), LearnerError>;

    /// Runs round `round` to its end: its rows, its update, the new weights published
    /// and checkpointed (with everything the next round needs), their evaluation, and the
    /// round's log line (which completes it).
    fn round<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<RoundRecord, LearnerError>;
}
