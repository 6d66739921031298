//! Evaluation in this process (`imitate eval`): episodes of a checkpoint or an oracle on
//! a [`Rollout`], the figures users read ([`EvalSummary`]), and optionally every step as
//! CSV ([`Trace`]).

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use imitate_envs::{EnvSpec, EvalSummary};
use imitate_expert::Oracle;
use imitate_policy::{ActMode, Policy};
use imitate_protocol::messages::{TransitionLayout, row_flags};

use crate::rollout::{EpisodeList, Rollout, RolloutError, RolloutSettings};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Env(#[from] imitate_envs::EnvError),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    #[error("cannot write the trace {path}: {source}")]
    Trace {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// What acts in the evaluated episodes.
pub enum Subject<'a> {
    /// A policy, with its deterministic action or (`sample`) drawn from its distribution.
    Policy {
        policy: &'a mut Policy,
        sample: bool,
    },
    /// An oracle expert.
    Expert(&'a dyn Oracle),
}

impl<'a> Subject<'a> {
    /// What the rollout acts with: the policy or the expert, beta (1: the expert acts)
    /// and how the policy chooses its action.
    fn parts(self) -> (Option<&'a mut Policy>, Option<&'a dyn Oracle>, f32, ActMode) {
        match self {
            Subject::Policy { policy, sample } => {
                let mode = if sample {
                    ActMode::Sample
                } else {
                    ActMode::Deterministic
                };
                (Some(policy), None, 0.0, mode)
            }
            Subject::Expert(oracle) => (None, Some(oracle), 1.0, ActMode::Deterministic),
        }
    }
}

/// How many episodes, from which seed, on how many envs at once, and where to trace.
#[derive(Clone, Copy)]
pub struct EvalOptions<'a> {
    pub episodes: u32,
    /// Episode seeds derive from [`imitate_protocol::seeds::eval_seed`] of it, as a run's
    /// evaluation does from its `run.seed`.
    pub seed: u64,
    /// Envs stepped together (clamped to 1..=1024).
    pub envs: usize,
    /// A CSV of every step, for plotting trajectories.
    pub trace: Option<&'a Path>,
    /// Keep every state of the first `watch` episodes ([`EvalReport::frames`]), for
    /// pictures (`imitate render`, `eval --gif`).
    pub watch: u32,
    /// Told `(episodes done, episodes)` as episodes end (a progress bar).
    pub progress: Option<&'a dyn Fn(u32, u32)>,
}

/// One state of a watched episode: its reset state (step 0) or the state after a step.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeFrame {
    pub step: u32,
    pub scene: imitate_envs::Scene,
    /// The return so far.
    pub episode_return: f32,
    /// The distance to the goal after the step (NaN for the reset state).
    pub distance: f32,
    /// The episode ended with this step.
    pub done: bool,
    /// The env's `info.success` after the step.
    pub success: bool,
}

impl EpisodeFrame {
    /// The state of slot `slot` of `envs` now; `first`: its reset state (no outcome).
    fn of(envs: &imitate_envs::VecEnv, slot: usize, first: bool) -> Self {
        let outcome = envs.outcome(slot).filter(|_| !first);
        Self {
            step: envs.episode_step(slot),
            scene: envs.scene(slot),
            episode_return: envs.episode_return(slot),
            distance: outcome.map_or(f32::NAN, |o| o.info.distance),
            done: outcome.is_some_and(|o| o.done()),
            success: outcome.is_some_and(|o| o.info.success),
        }
    }
}

/// What evaluation found.
#[derive(Debug, Clone)]
pub struct EvalReport {
    pub spec: EnvSpec,
    pub summary: EvalSummary,
    pub seconds: f64,
    /// Every state of each of the first [`EvalOptions::watch`] episodes, in episode order.
    pub frames: Vec<Vec<EpisodeFrame>>,
}

/// Runs `options.episodes` episodes of `env_id` with `subject` in this process.
pub fn evaluate(
    env_id: &str,
    subject: Subject,
    options: EvalOptions,
) -> Result<EvalReport, EvalError> {
    let mut rollout = Rollout::new(env_id, options.envs.clamp(1, 1024))?;
    let spec = rollout.spec().clone();
    let ids: Vec<u32> = (0..options.episodes).collect();
    let trace_error = |path: &Path| {
        let path = path.to_owned();
        move |source| EvalError::Trace { path, source }
    };
    let create = |path| Trace::create(path, spec.obs_dim, spec.act_dim).map_err(trace_error(path));
    let mut trace = options.trace.map(create).transpose()?;
    let (policy, expert, beta, mode) = subject.parts();
    let layout = rollout.layout();
    let mut results = Vec::new();
    let mut failed = 0;
    let mut write_error = None;
    let start = Instant::now();
    let watched = options.watch.min(options.episodes);
    let mut frames: Vec<Vec<EpisodeFrame>> = vec![Vec::new(); watched as usize];
    let mut watch = |slot: usize, episode: u32, envs: &imitate_envs::VecEnv| {
        if let Some(f) = frames.get_mut(episode as usize) {
            f.push(EpisodeFrame::of(envs, slot, f.is_empty()));
        }
    };
    let settings = RolloutSettings {
        seed: imitate_protocol::seeds::eval_seed(options.seed),
        beta,
        mode,
        record_rows: trace.is_some(),
        round: 0,
        on_policy: false,
        final_obs: false,
    };
    let on_step = |rows: &mut Vec<f32>| {
        if let Some(t) = &mut trace {
            if let Err(e) = t.write(&layout, rows) {
                write_error = Some(e);
                return false;
            }
            rows.clear();
        }
        true
    };
    let on_episode = |rec: crate::EpisodeRecord| {
        match rec.error {
            None => results.push(imitate_envs::EpisodeResult {
                episode_return: rec.end.episode_return,
                final_distance: rec.end.final_distance,
                success: rec.end.success,
                blocked: rec.end.blocked,
            }),
            Some(_) => failed += 1,
        }
        if let Some(p) = options.progress {
            p((results.len() + failed) as u32, options.episodes);
        }
    };
    let mut list = EpisodeList::new(&ids, on_step, on_episode);
    if watched > 0 {
        list = list.watched(&mut watch);
    }
    rollout.run_from(&mut list, settings, policy, expert)?;
    if let (Some(path), Some(e)) = (options.trace, write_error) {
        return Err(trace_error(path)(e));
    }
    if let (Some(path), Some(t)) = (options.trace, trace) {
        t.finish().map_err(trace_error(path))?;
    }
    Ok(EvalReport {
        summary: EvalSummary::new(&spec, &results, failed),
        spec,
        seconds: start.elapsed().as_secs_f64(),
        frames,
    })
}

/// The CSV behind `imitate eval --trace`: one line per step, with the observation the
/// action was taken in, the action as the policy (or expert) gave it, the reward and
/// whether the episode ended there. Envs step together, so episodes interleave: sort by
/// (episode, step) to read one.
pub struct Trace {
    out: BufWriter<std::fs::File>,
}

impl Trace {
    /// Creates `path` with the header `episode,step,obs0..,act0..,reward,terminated,truncated`.
    pub fn create(path: &Path, obs_dim: usize, act_dim: usize) -> std::io::Result<Self> {
        let mut out = BufWriter::new(std::fs::File::create(path)?);
        let obs = (0..obs_dim).map(|i| format!(",obs{i}"));
        let act = (0..act_dim).map(|i| format!(",act{i}"));
        let header: String = obs.chain(act).collect();
        writeln!(out, "episode,step{header},reward,terminated,truncated")?;
        Ok(Self { out })
    }

    /// Appends transition rows (as a [`Rollout`] records them).
    pub fn write(&mut self, layout: &TransitionLayout, rows: &[f32]) -> std::io::Result<()> {
        for row in rows.chunks_exact(layout.stride()) {
            write!(self.out, "{},{}", layout.episode(row), layout.step(row))?;
            for v in layout.obs(row).iter().chain(layout.action(row)) {
                write!(self.out, ",{v}")?;
            }
            let flags = layout.flags(row);
            writeln!(
                self.out,
                ",{},{},{}",
                layout.reward(row),
                (flags & row_flags::TERMINATED != 0) as u8,
                (flags & row_flags::TRUNCATED != 0) as u8
            )?;
        }
        Ok(())
    }

    /// Flushes what is buffered.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
