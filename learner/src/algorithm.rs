//! The `imitate learner` role: one driver for every algorithm. [`run`] takes the one
//! branch between them (the run's [`imitate_config::Learning`]): DAgger and BC
//! ([`crate::dagger`]) learn from labelled rows, PPO ([`crate::ppo`]) from its own
//! rollouts. Both implement [`Algorithm`] (build, resume, round, export) and the driver
//! does the rest the same way for both: check the inputs, find the resume point, open
//! the run's files and the [`RoundService`], connect, publish a resumed run's weights,
//! run the rounds left, and end with `STOP` to every peer whatever happened.

use std::path::Path;
use std::time::Instant;

use imitate_config::{Config, Learning};
use imitate_envs::EnvSpec;
use imitate_policy::{Policy, PolicyMeta};
use imitate_protocol::{Service, Wire};
use tracing::info;

use crate::LearnerError;
use crate::dagger::Dagger;
use crate::log::RoundRecord;
use crate::ppo::Ppo;
use crate::resume::{ResumePoint, refuse_finished_rounds};
use crate::run_files::RunFiles;
use crate::service::{Progress, RoundService, RunSummary};

/// What a round of any algorithm works with: the round service, the run's files, the
/// caller's progress, and the run's clock.
pub(crate) struct RoundContext<'r, 'a, S: Service> {
    pub svc: &'r mut RoundService<'a, S>,
    pub files: &'r mut RunFiles,
    pub progress: &'r mut dyn FnMut(Progress),
    start: Instant,
    /// Wall seconds logged before this process started (a resumed run).
    wall_before: f64,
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

/// Runs a whole experiment as the learner of `wire`'s run, writing into `run_dir`; with
/// `resume`, goes on after the last round its log.csv holds (without, a directory that
/// already holds rounds is refused). Whatever ends the run, the learner's last word to
/// its peers is `STOP`.
pub fn run<S: Service>(
    wire: &Wire<S>,
    config: &Config,
    spec: &EnvSpec,
    run_dir: &Path,
    resume: bool,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary, LearnerError> {
    let start = Instant::now();
    // The launcher checks these before it starts anything; a learner started by hand too.
    crate::inputs::check_inputs(config, spec)?;
    let run = Run {
        wire,
        config,
        spec,
        run_dir,
        resume,
        start,
    };
    match config.plan().learning {
        Learning::Imitation => run.drive(Dagger::build(config, spec, progress)?, progress),
        Learning::OnPolicy => run.drive(Ppo::build(config, spec, progress)?, progress),
    }
}

/// [`run`]'s arguments.
struct Run<'a, S: Service> {
    wire: &'a Wire<S>,
    config: &'a Config,
    spec: &'a EnvSpec,
    run_dir: &'a Path,
    resume: bool,
    start: Instant,
}

impl<S: Service> Run<'_, S> {
    fn drive<A: Algorithm>(
        &self,
        mut algorithm: A,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<RunSummary, LearnerError> {
        let (config, spec, plan) = (self.config, self.spec, self.config.plan());
        // Everything is checked before any file of the run is rewritten.
        let resumed = if self.resume {
            ResumePoint::load(self.run_dir, config, spec)?
        } else {
            refuse_finished_rounds(self.run_dir)?;
            None
        };
        let mut files = RunFiles::open(self.run_dir, config, spec, resumed.as_ref())?;
        let probe = algorithm.export(0, 0)?.to_safetensors().len();
        let mut svc = RoundService::open(self.wire, config, spec, probe)?;
        let meta = algorithm.meta();
        progress(Progress::Status(&format!(
            "learner: {} on {}, {} parameters, waiting for {}{} actor(s)",
            algorithm.describe(),
            spec.id,
            meta.parameter_count(),
            if plan.labelled() {
                "the expert and "
            } else {
                ""
            },
            svc.actors
        )));
        let (mut first, mut wall_before) = (0, 0.0);
        if let Some(point) = &resumed {
            let last = point.last();
            svc.resume_after(last);
            algorithm.resume(point, progress)?;
            (first, wall_before) = (last.round + 1, last.wall_seconds);
        }
        let mut ctx = RoundContext {
            svc: &mut svc,
            files: &mut files,
            progress,
            start: self.start,
            wall_before,
        };
        let result = rounds(&mut algorithm, &mut ctx, first, plan.last_round);
        let version = algorithm.version();
        svc.finish(result, plan.last_round, version, &files, self.start)
    }
}

/// Connects, then runs rounds `first..=last`.
fn rounds<S: Service, A: Algorithm>(
    algorithm: &mut A,
    ctx: &mut RoundContext<'_, '_, S>,
    first: u32,
    last: u32,
) -> Result<(), LearnerError> {
    ctx.svc.connect(&mut *ctx.progress)?;
    if first > 0 {
        // Actors acting in the next round need the weights it starts from.
        let policy = algorithm.export(algorithm.version(), first - 1)?;
        ctx.svc.publish(&policy)?;
    }
    for round in first..=last {
        let rec = algorithm.round(ctx, round)?;
        info!(?rec, "round done");
        (ctx.progress)(Progress::Round(&rec));
    }
    Ok(())
}
