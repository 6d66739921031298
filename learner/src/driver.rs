//! The `imitate learner` role: one driver for every algorithm. [`run`] takes the one
//! branch between them (the run's [`imitate_config::Learning`]): DAgger and BC
//! ([`crate::dagger`]) learn from labelled rows, PPO ([`crate::ppo`]) from its own
//! rollouts. Both are an [`Algorithm`], and the driver does the rest the same way for
//! both: check the inputs, find the resume point, open the run's files and the
//! [`RoundService`], connect, publish a resumed run's weights, run the rounds left, and
//! end with `STOP` to every peer whatever happened.

use std::path::Path;
use std::time::Instant;

use imitate_config::{Config, Learning};
use imitate_envs::EnvSpec;
use imitate_protocol::{Service, Wire};
use tracing::info;

use crate::LearnerError;
use crate::algorithm::{Algorithm, RoundContext};
use crate::dagger::Dagger;
use crate::ppo::Ppo;
use crate::resume::{ResumePoint, refuse_finished_rounds};
use crate::run_files::RunFiles;
use crate::service::{Progress, RoundService, RunSummary};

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
