//! The `imitate actor` role: follow the learner's commands until `STOP`.
//!
//! Each command runs to completion before the next is read, and weights are swapped only
//! between commands, so every row of a phase was produced by one known weights version.

use std::time::Duration;

use imitate_config::{AlgorithmKind, Config, RolloutActions};
use imitate_expert::Oracle;
use imitate_policy::ActMode;
use imitate_protocol::messages::{
    ActorReport, BatchHeader, RoundCommand, WeightsHeader, batch_kind, phase, report_kind,
};
use imitate_protocol::{Receiver, Role, Sender, Service, StopCause, WaitOutcome, Wire, WireError};
use tracing::{debug, info, warn};

use crate::rollout::{EpisodeRecord, Rollout, RolloutError, RolloutSettings};
use crate::weights::{HeldPolicy, WeightsError};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Env(#[from] imitate_envs::EnvError),
    #[error("actor {actor}: {source}")]
    Weights { actor: u32, source: WeightsError },
    #[error("actor {actor}: {source}")]
    Rollout { actor: u32, source: RolloutError },
}

impl ActorError {
    fn stop_cause(&self) -> Option<&StopCause> {
        match self {
            ActorError::Wire(e)
            | ActorError::Weights {
                source: WeightsError::Wire(e),
                ..
            } => e.stop_cause(),
            _ => None,
        }
    }
}

/// What an actor did, returned when it leaves.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActorSummary {
    pub commands: u32,
    pub episodes: u64,
    pub rows: u64,
    pub failed_episodes: u64,
    pub env_steps: u64,
    /// Why the actor stopped before the learner's `STOP` (`None`: it was told to).
    pub stopped: Option<StopCause>,
}

/// One actor's ports, envs and held policy.
struct Actor<'a, S: Service> {
    wire: &'a Wire<S>,
    index: u32,
    expert: Option<&'a dyn Oracle>,
    rollout: Rollout,
    held: HeldPolicy,
    control: Receiver<S, RoundCommand, ()>,
    weights: Receiver<S, [u8], WeightsHeader>,
    transitions: Sender<S, [f32], BatchHeader>,
    reports: Sender<S, ActorReport, ()>,
    batch_rows: usize,
    rollout_actions: RolloutActions,
    summary: ActorSummary,
}

/// Runs actor `index` of `config`'s run, executing `expert` where beta says so (PPO runs
/// have none: their actors only act with the policy), until
/// the learner says stop or the role must stop ([`imitate_protocol::Shutdown`]).
pub fn run<S: Service>(
    wire: &Wire<S>,
    config: &Config,
    index: u32,
    expert: Option<&dyn Oracle>,
) -> Result<ActorSummary, ActorError> {
    let rollout = Rollout::new(&config.env.id, config.actor.envs_per_actor)?;
    let stride = rollout.layout().stride();
    let mut actor = Actor {
        wire,
        index,
        expert,
        held: HeldPolicy::new(Some(&config.env.id)),
        control: wire.control_receiver()?,
        weights: wire.weights_receiver()?,
        transitions: if config.algorithm.kind == AlgorithmKind::Ppo {
            wire.on_policy_sender(config.actor.batch_rows * stride)?
        } else {
            wire.transitions_sender(config.actor.batch_rows * stride)?
        },
        reports: wire.reports_sender()?,
        batch_rows: config.actor.batch_rows,
        rollout_actions: config.algorithm.rollout_actions,
        rollout,
        summary: ActorSummary::default(),
    };
    info!(actor = index, env = %config.env.id, k = config.actor.envs_per_actor, "actor ready");
    // An early hello (answering no command) wakes a learner that is waiting for its peers,
    // so it hands this actor the command it missed at once.
    actor.report(&RoundCommand::default(), report_kind::HELLO, 0)?;
    let result = actor.serve();
    match result {
        Ok(()) => info!(actor = index, "stop requested by the learner"),
        Err(e) => match e.stop_cause() {
            Some(cause) => {
                info!(actor = index, %cause, "stopping");
                actor.summary.stopped = Some(cause.clone());
            }
            None => return Err(e),
        },
    }
    // Leaving: tell the learner, which is waiting on this actor only if a command is open.
    let _ = actor.report(&RoundCommand::default(), report_kind::BYE, 0);
    Ok(actor.summary)
}

impl<S: Service> Actor<'_, S> {
    /// Until the learner's `STOP` (Ok) or a stop of this role (an error whose
    /// `stop_cause` says why).
    fn serve(&mut self) -> Result<(), ActorError> {
        let mut last_seq = 0u64;
        let mut pending: Option<RoundCommand> = None;
        loop {
            // Newest weights first: a command may require them.
            if let Some(version) =
                self.held
                    .take_newest(&self.weights)
                    .map_err(|source| ActorError::Weights {
                        actor: self.index,
                        source,
                    })?
            {
                debug!(actor = self.index, version, "weights updated");
            }
            self.control.drain(|c| {
                if c.seq > last_seq && pending.is_none_or(|p| c.seq > p.seq) {
                    pending = Some(c);
                }
            })?;
            if let Some(cmd) = pending {
                let needs_policy = cmd.phase == phase::EVALUATE || cmd.beta < 1.0;
                match cmd.phase {
                    // A signal of our own that came with the learner's STOP is the cause.
                    phase::STOP if self.wire.stop_requested() => {
                        return Err(self.wire.stopped().into());
                    }
                    phase::STOP => return Ok(()),
                    phase::IDLE => {
                        // The learner is up: from now on its leaving stops this role too.
                        self.wire.watch(Role::Learner);
                        self.report(&cmd, report_kind::HELLO, 0)?;
                        (last_seq, pending) = (cmd.seq, None);
                        continue;
                    }
                    _ if !needs_policy || self.held.version() >= cmd.weights_version => {
                        (last_seq, pending) = (cmd.seq, None);
                        self.summary.commands += 1;
                        self.run_command(&cmd)?;
                        continue;
                    }
                    // Wait for the weights this command needs.
                    _ => {}
                }
            }
            if self.wire.wait(Duration::from_millis(200)) == WaitOutcome::Stop {
                return Err(self.wire.stopped().into());
            }
        }
    }

    fn report(&self, cmd: &RoundCommand, kind: u32, rows: u64) -> Result<(), WireError> {
        self.reports.send(ActorReport {
            seq: cmd.seq,
            rows,
            kind,
            actor: self.index,
            round: cmd.round,
            phase: cmd.phase,
            weights_us: self.held.broadcast_us(),
            ..Default::default()
        })?;
        Ok(())
    }

    /// Runs this actor's share of one COLLECT or EVALUATE command: episodes `j` with
    /// `j % actors == index`, rows published in batches (collection), one report per
    /// episode, then the end-of-round marker and `DONE`.
    fn run_command(&mut self, cmd: &RoundCommand) -> Result<(), ActorError> {
        let index = self.index;
        let collect = matches!(cmd.phase, phase::COLLECT | phase::ROLLOUT);
        let actors = cmd.actors.max(1);
        let mine: Vec<u32> = (0..cmd.episodes).filter(|j| j % actors == index).collect();
        let settings = rollout_settings(cmd, self.rollout_actions);
        let header = BatchHeader {
            kind: batch_kind::ROWS,
            actor: index,
            round: cmd.round,
            weights_version: if cmd.beta >= 1.0 {
                0
            } else {
                self.held.version()
            },
            ..Default::default()
        };
        let stride = self.rollout.layout().stride();
        let mut batches = RowBatches {
            transitions: &self.transitions,
            header,
            stride,
            batch_floats: stride * self.batch_rows,
            sent: 0,
            error: None,
        };
        let mut report_error: Option<WireError> = None;
        let (mut episodes, mut failed, mut steps) = (0u64, 0u64, 0u64);
        let mut polls = 0u32;
        let (wire, reports) = (self.wire, &self.reports);
        let finished = self
            .rollout
            .run(
                &mine,
                settings,
                self.held.policy_mut(),
                self.expert,
                |buf| {
                    // The stop check may be a syscall: once per batch-sized stretch of steps.
                    polls += 1;
                    batches.flush(buf, false)
                        && (!polls.is_multiple_of(32) || !wire.stop_requested())
                },
                |rec| {
                    episodes += 1;
                    steps += rec.end.length as u64;
                    if let Some(kind) = rec.error {
                        failed += 1;
                        warn!(
                            actor = index,
                            episode = rec.episode,
                            ?kind,
                            "episode failed"
                        );
                    }
                    // Quietly: the command's DONE, sent after it, wakes the learner.
                    if let Err(e) = reports.send_quietly(episode_report(cmd, index, &rec)) {
                        report_error.get_or_insert(e);
                    }
                },
            )
            .map_err(|source| ActorError::Rollout {
                actor: index,
                source,
            })?;
        // Flush the tail in place: the buffer keeps its capacity for the next command.
        let flushed = finished && batches.flush(&mut self.rollout.rows, true);
        self.rollout.rows.clear();
        let rows_sent = batches.sent;
        if let Some(e) = batches.error.or(report_error) {
            return Err(e.into());
        }
        if !flushed {
            return Err(self.wire.stopped().into());
        }
        let s = &mut self.summary;
        s.episodes += episodes;
        s.failed_episodes += failed;
        s.rows += rows_sent;
        s.env_steps += steps;
        if collect {
            self.transitions.send(
                BatchHeader {
                    kind: batch_kind::END_OF_ROUND,
                    actor: index,
                    round: cmd.round,
                    total_rows: rows_sent,
                    ..Default::default()
                },
                &[],
            )?;
        }
        self.report(cmd, report_kind::DONE, rows_sent)?;
        debug!(
            actor = index,
            seq = cmd.seq,
            phase = phase::name(cmd.phase),
            episodes,
            rows_sent,
            "command done"
        );
        Ok(())
    }
}

/// How a command's episodes run: collection mixes the expert in with the command's beta
/// and records rows (sampled or mean policy actions, as configured); evaluation acts
/// deterministically with the policy alone.
fn rollout_settings(cmd: &RoundCommand, actions: RolloutActions) -> RolloutSettings {
    let collect = cmd.phase == phase::COLLECT;
    let on_policy = cmd.phase == phase::ROLLOUT;
    RolloutSettings {
        seed: cmd.seed,
        beta: if collect { cmd.beta } else { 0.0 },
        mode: match (collect, actions) {
            _ if on_policy => ActMode::Sample,
            (true, RolloutActions::Sample) => ActMode::Sample,
            _ => ActMode::Deterministic,
        },
        record_rows: collect || on_policy,
        round: cmd.round,
        on_policy,
    }
}

/// The report of one finished (or failed) episode of command `cmd`.
fn episode_report(cmd: &RoundCommand, actor: u32, rec: &EpisodeRecord) -> ActorReport {
    ActorReport {
        seq: cmd.seq,
        kind: report_kind::EPISODE,
        actor,
        round: cmd.round,
        phase: cmd.phase,
        episode: rec.episode,
        length: rec.end.length,
        success: rec.end.success as u32,
        clipped: rec.end.clipped,
        episode_return: rec.end.episode_return,
        final_distance: rec.end.final_distance,
        error: rec.error.map_or(0, |k| k as u32),
        blocked: rec.end.blocked as u32,
        ..Default::default()
    }
}

/// Publishes a command's rows in batches of `batch_floats` floats, all with one header.
struct RowBatches<'a, S: Service> {
    transitions: &'a Sender<S, [f32], BatchHeader>,
    header: BatchHeader,
    stride: usize,
    batch_floats: usize,
    sent: u64,
    error: Option<WireError>,
}

impl<S: Service> RowBatches<'_, S> {
    /// Sends `buf` once it holds a whole batch (or, with `force`, any rows) and empties
    /// it; false once a send failed (the error is kept).
    fn flush(&mut self, buf: &mut Vec<f32>, force: bool) -> bool {
        if self.error.is_some() {
            return false;
        }
        if buf.len() >= self.batch_floats || (force && !buf.is_empty()) {
            let n = buf.len() / self.stride;
            let header = BatchHeader {
                rows: n as u32,
                ..self.header
            };
            if let Err(e) = self.transitions.send(header, buf) {
                self.error = Some(e);
                return false;
            }
            self.sent += n as u64;
            buf.clear();
        }
        true
    }
}
