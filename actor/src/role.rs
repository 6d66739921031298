//! The `imitate actor` role: follow the learner's commands until `STOP`.
//!
//! Each command runs to completion before the next is read, and weights are swapped only
//! between commands, so every row of a phase was produced by one known weights version.

use std::time::Duration;

use imitate_config::{Config, RolloutActions};
use imitate_policy::{ActMode, Policy};
use imitate_protocol::messages::{
    ActorReport, BatchHeader, RoundCommand, batch_kind, phase, report_kind,
};
use imitate_protocol::{WaitOutcome, Wire, WireError};
use tracing::{debug, info, warn};

use crate::rollout::{Rollout, RolloutError, RolloutSettings};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Env(#[from] imitate_envs::EnvError),
    #[error(transparent)]
    Expert(#[from] imitate_expert::ExpertError),
    #[error("actor {actor}: weights version {version} from the learner are unusable: {source}")]
    Weights {
        actor: u32,
        version: u64,
        source: imitate_policy::CheckpointError,
    },
    #[error("actor {actor}: {source}")]
    Rollout { actor: u32, source: RolloutError },
}

/// What an actor did, returned when it leaves.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActorSummary {
    pub commands: u32,
    pub episodes: u64,
    pub rows: u64,
    pub failed_episodes: u64,
    pub env_steps: u64,
    pub stopped_by_signal: bool,
}

/// Runs actor `index` until the learner says stop or a signal arrives.
pub fn run(wire: &Wire, config: &Config, index: u32) -> Result<ActorSummary, ActorError> {
    let mut rollout = Rollout::new(&config.env.id, config.actor.envs_per_actor)?;
    let expert = imitate_expert::oracle_for(&config.env.id)?;
    let stride = rollout.layout().stride();
    let batch_rows = config.actor.batch_rows;
    let control = wire.control_receiver()?;
    let weights = wire.weights_receiver()?;
    let transitions = wire.transitions_sender(batch_rows * stride)?;
    let reports = wire.reports_sender()?;
    let mut policy: Option<Policy> = None;
    let mut summary = ActorSummary::default();
    let mut last_seq = 0u64;
    let mut pending: Option<RoundCommand> = None;
    info!(actor = index, env = %config.env.id, k = config.actor.envs_per_actor, "actor ready");

    loop {
        // Newest weights first: a command may require them.
        let mut newest: Option<Vec<u8>> = None;
        let mut newest_version = 0;
        weights.drain(|h, bytes| {
            if h.version > newest_version {
                newest_version = h.version;
                newest = Some(bytes.to_vec());
            }
        })?;
        if let Some(bytes) = newest
            && policy
                .as_ref()
                .is_none_or(|p| p.meta.weights_version < newest_version)
        {
            let err = |source| ActorError::Weights {
                actor: index,
                version: newest_version,
                source,
            };
            match policy.as_mut() {
                // Same architecture every round: reuse the buffers.
                Some(p) => p.update_from_safetensors(&bytes).map_err(err)?,
                None => {
                    policy =
                        Some(Policy::from_safetensors(&bytes, Some(&config.env.id)).map_err(err)?)
                }
            }
            debug!(actor = index, version = newest_version, "weights updated");
        }
        control.drain(|c| {
            if c.seq > last_seq && pending.is_none_or(|p| c.seq > p.seq) {
                pending = Some(c);
            }
        })?;

        if let Some(cmd) = pending {
            let have = policy.as_ref().map_or(0, |p| p.meta.weights_version);
            let needs_policy = cmd.phase == phase::EVALUATE || cmd.beta < 1.0;
            if cmd.phase == phase::STOP {
                send_report(&reports, index, &cmd, report_kind::BYE, 0)?;
                info!(actor = index, "stop requested by the learner");
                return Ok(summary);
            }
            if cmd.phase == phase::IDLE {
                send_report(&reports, index, &cmd, report_kind::HELLO, 0)?;
                last_seq = cmd.seq;
                pending = None;
                continue;
            }
            if !needs_policy || have >= cmd.weights_version {
                pending = None;
                last_seq = cmd.seq;
                summary.commands += 1;
                let ok = run_command(
                    wire,
                    &cmd,
                    index,
                    &mut rollout,
                    policy.as_mut(),
                    expert.as_ref(),
                    &transitions,
                    &reports,
                    batch_rows,
                    config.algorithm.rollout_actions,
                    &mut summary,
                )?;
                if !ok {
                    summary.stopped_by_signal = true;
                    let _ = send_report(&reports, index, &cmd, report_kind::BYE, 0);
                    return Ok(summary);
                }
                continue;
            }
            // Wait for the weights this command needs.
        }

        if wire.wait(Duration::from_millis(200)) == WaitOutcome::Stop {
            summary.stopped_by_signal = true;
            let cmd = RoundCommand::default();
            let _ = send_report(&reports, index, &cmd, report_kind::BYE, 0);
            info!(actor = index, "stopping on signal");
            return Ok(summary);
        }
    }
}

fn send_report(
    reports: &imitate_protocol::Sender<ActorReport, ()>,
    actor: u32,
    cmd: &RoundCommand,
    kind: u32,
    rows: u64,
) -> Result<(), WireError> {
    reports.send(ActorReport {
        seq: cmd.seq,
        rows,
        kind,
        actor,
        round: cmd.round,
        phase: cmd.phase,
        ..Default::default()
    })?;
    Ok(())
}

/// Runs this actor's share of one COLLECT or EVALUATE command. Returns false on a signal.
#[allow(clippy::too_many_arguments)]
fn run_command(
    wire: &Wire,
    cmd: &RoundCommand,
    index: u32,
    rollout: &mut Rollout,
    policy: Option<&mut Policy>,
    expert: &dyn imitate_expert::Oracle,
    transitions: &imitate_protocol::Sender<[f32], BatchHeader>,
    reports: &imitate_protocol::Sender<ActorReport, ()>,
    batch_rows: usize,
    rollout_mode: RolloutActions,
    summary: &mut ActorSummary,
) -> Result<bool, ActorError> {
    let collect = cmd.phase == phase::COLLECT;
    let actors = cmd.actors.max(1);
    let mine: Vec<u32> = (0..cmd.episodes).filter(|j| j % actors == index).collect();
    let settings = RolloutSettings {
        seed: cmd.seed,
        beta: if collect { cmd.beta } else { 0.0 },
        mode: match (collect, rollout_mode) {
            (true, RolloutActions::Sample) => ActMode::Sample,
            _ => ActMode::Deterministic,
        },
        record_rows: collect,
        round: cmd.round,
    };
    let version = policy.as_ref().map_or(0, |p| p.meta.weights_version);
    let stride = rollout.layout().stride();
    let batch_floats = stride * batch_rows;
    let mut rows_sent = 0u64;
    let mut send_error: Option<WireError> = None;
    let mut polls = 0u32;
    let header = |rows: usize| BatchHeader {
        kind: batch_kind::ROWS,
        actor: index,
        round: cmd.round,
        rows: rows as u32,
        weights_version: if cmd.beta >= 1.0 { 0 } else { version },
        ..Default::default()
    };
    let mut flush = |buf: &mut Vec<f32>, force: bool| -> bool {
        if buf.len() >= batch_floats || (force && !buf.is_empty()) {
            let n = buf.len() / stride;
            if let Err(e) = transitions.send(header(n), buf) {
                send_error = Some(e);
                return false;
            }
            rows_sent += n as u64;
            buf.clear();
        }
        true
    };
    let mut report_error: Option<WireError> = None;
    let (mut episodes, mut failed, mut steps) = (0u64, 0u64, 0u64);
    let ok = rollout
        .run(
            &mine,
            settings,
            policy,
            Some(expert),
            |buf| {
                // The signal check is a syscall: once per batch-sized stretch of steps.
                polls += 1;
                flush(buf, false) && (!polls.is_multiple_of(32) || !wire.stop_requested())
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
                let r = reports.send(ActorReport {
                    seq: cmd.seq,
                    kind: report_kind::EPISODE,
                    actor: index,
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
                });
                if let Err(e) = r {
                    report_error.get_or_insert(e);
                }
            },
        )
        .map_err(|source| ActorError::Rollout {
            actor: index,
            source,
        })?;
    // Flush the tail in place: the buffer keeps its capacity for the next command.
    let flushed = ok && flush(&mut rollout.rows, true);
    rollout.rows.clear();
    if wire.stop_requested() {
        // Sends fail on purpose once a signal arrived: this is a stop, not an error.
        return Ok(false);
    }
    if let Some(e) = send_error.or(report_error) {
        return Err(e.into());
    }
    if !flushed {
        return Ok(false);
    }
    summary.episodes += episodes;
    summary.failed_episodes += failed;
    summary.rows += rows_sent;
    summary.env_steps += steps;
    if collect {
        transitions.send(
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
    send_report(reports, index, cmd, report_kind::DONE, rows_sent)?;
    debug!(
        actor = index,
        seq = cmd.seq,
        phase = phase::name(cmd.phase),
        episodes,
        rows_sent,
        "command done"
    );
    Ok(true)
}
