//! The `imitate expert` role: label every transition with the oracle's action.
//!
//! Rows are relabelled in arrival order and forwarded in batches of the same size; the
//! end-of-round marker of each actor is forwarded after that actor's rows (one publisher
//! is delivered in order), carrying how many of its rows were dropped and why.

use std::collections::HashMap;
use std::time::Duration;

use imitate_protocol::messages::{
    BatchHeader, LabelledLayout, TransitionLayout, batch_kind, phase,
};
use imitate_protocol::{WaitOutcome, Wire, WireError};
use tracing::{info, warn};

use crate::{ExpertError, episode_key, oracle_for};

#[derive(Debug, thiserror::Error)]
pub enum LabellerError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Expert(#[from] ExpertError),
}

/// Row counts of a labeller's life.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LabellerSummary {
    pub received: u64,
    pub labelled: u64,
    /// Rows whose observation was not finite.
    pub dropped_non_finite_obs: u64,
    /// Rows whose expert label was not finite.
    pub dropped_non_finite_label: u64,
    pub stopped_by_signal: bool,
}

/// Labels until the learner says stop or a signal arrives.
pub fn run(
    wire: &Wire,
    env_id: &str,
    obs_dim: usize,
    act_dim: usize,
    max_batch_rows: usize,
) -> Result<LabellerSummary, LabellerError> {
    let oracle = oracle_for(env_id)?;
    let tl = TransitionLayout { obs_dim, act_dim };
    let ll = LabelledLayout { obs_dim, act_dim };
    let transitions = wire.transitions_receiver()?;
    let control = wire.control_receiver()?;
    let labelled = wire.labelled_sender(max_batch_rows * ll.stride())?;
    let mut out: Vec<f32> = Vec::with_capacity(max_batch_rows * ll.stride());
    let mut label = vec![0.0f32; act_dim];
    let mut dropped: HashMap<(u32, u32), u64> = HashMap::new();
    let mut summary = LabellerSummary::default();
    let mut last_seq = 0;
    info!(env = env_id, "labeller ready");

    loop {
        let mut stop = false;
        let mut hello = false;
        control.drain(|c| {
            if c.seq > last_seq {
                last_seq = c.seq;
                stop |= c.phase == phase::STOP;
                hello |= c.phase == phase::IDLE;
            }
        })?;
        if hello {
            labelled.send(
                BatchHeader {
                    kind: batch_kind::HELLO,
                    ..Default::default()
                },
                &[],
            )?;
        }
        let mut send_error = None;
        let batches = transitions.drain(|h, rows| {
            if send_error.is_some() {
                return;
            }
            let result = match h.kind {
                batch_kind::ROWS => {
                    out.clear();
                    for row in rows.chunks_exact(tl.stride()) {
                        summary.received += 1;
                        let obs = tl.obs(row);
                        if !obs.iter().all(|x| x.is_finite()) {
                            summary.dropped_non_finite_obs += 1;
                            *dropped.entry((h.actor, h.round)).or_default() += 1;
                            continue;
                        }
                        oracle.act(obs, episode_key(h.round, tl.episode(row)), &mut label);
                        if !label.iter().all(|x| x.is_finite()) {
                            summary.dropped_non_finite_label += 1;
                            *dropped.entry((h.actor, h.round)).or_default() += 1;
                            continue;
                        }
                        let at = out.len();
                        out.resize(at + ll.stride(), 0.0);
                        ll.write(&mut out[at..], obs, &label, tl.episode(row), tl.step(row));
                    }
                    let n = out.len() / ll.stride();
                    summary.labelled += n as u64;
                    labelled.send(
                        BatchHeader {
                            rows: n as u32,
                            ..*h
                        },
                        &out,
                    )
                }
                batch_kind::END_OF_ROUND => {
                    let d = dropped.remove(&(h.actor, h.round)).unwrap_or(0);
                    if d > 0 {
                        warn!(
                            actor = h.actor,
                            round = h.round,
                            dropped = d,
                            "rows dropped"
                        );
                    }
                    labelled.send(BatchHeader { dropped: d, ..*h }, &[])
                }
                _ => Ok(0),
            };
            if let Err(e) = result {
                send_error = Some(e);
            }
        })?;
        // A send that failed because a signal arrived is a stop, not an error.
        let signalled = wire.stop_requested();
        if let Some(e) = send_error
            && !signalled
        {
            return Err(e.into());
        }
        if stop {
            info!(?summary, "stop requested by the learner");
            return Ok(summary);
        }
        if signalled || (batches == 0 && wire.wait(Duration::from_millis(200)) == WaitOutcome::Stop)
        {
            summary.stopped_by_signal = true;
            info!(?summary, "stopping on signal");
            return Ok(summary);
        }
    }
}
