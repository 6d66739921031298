//! The `imitate expert` role: label every transition with the oracle's action.
//!
//! Rows are relabelled in arrival order and forwarded in batches of the same size; the
//! end-of-block marker of each claim is forwarded after that claim's rows (one publisher
//! is delivered in order), carrying how many of its rows were dropped and why. With
//! several labellers (`expert.processes = M`) labeller `m` takes the batches of blocks
//! `b` with `b % M == m` and leaves the others to its peers.

use std::collections::HashMap;
use std::time::Duration;

use imitate_protocol::messages::{
    BatchHeader, LabelledLayout, RoundCommand, TransitionLayout, batch_kind, check_rows, phase,
    row_flags,
};
use imitate_protocol::seeds::episode_key;
use imitate_protocol::{Receiver, Role, Sender, Service, StopCause, WaitOutcome, Wire, WireError};
use tracing::{info, warn};

use crate::Oracle;

#[derive(Debug, thiserror::Error)]
pub enum LabellerError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Expert(#[from] crate::ExpertError),
}

/// Row counts of a labeller's life.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabellerSummary {
    pub received: u64,
    pub labelled: u64,
    /// Rows whose observation was not finite.
    pub dropped_non_finite_obs: u64,
    /// Rows whose expert label was not finite.
    pub dropped_non_finite_label: u64,
    /// Why the labeller stopped before the learner's `STOP` (`None`: it was told to).
    pub stopped: Option<StopCause>,
}

/// The labeller's ports and what it keeps between batches.
struct Labeller<'a, S: Service> {
    wire: &'a Wire<S>,
    transitions: Receiver<S, [f32], BatchHeader>,
    control: Receiver<S, RoundCommand, ()>,
    labelled: Sender<S, [f32], BatchHeader>,
    relabel: Relabel<'a>,
    /// Rows dropped per claim until that claim's end-of-block marker.
    dropped: HashMap<u32, u64>,
    last_seq: u64,
    partition: Partition,
}

/// Which blocks a labeller labels: those with `block % of == index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Partition {
    pub index: u32,
    pub of: u32,
}

impl Partition {
    /// The only labeller of its run.
    pub const ALL: Partition = Partition { index: 0, of: 1 };

    pub fn owns(&self, block: u32) -> bool {
        block % self.of.max(1) == self.index
    }
}

/// Turns transition rows into labelled rows (the oracle, the layouts, scratch buffers).
struct Relabel<'a> {
    oracle: &'a dyn Oracle,
    tl: TransitionLayout,
    ll: LabelledLayout,
    out: Vec<f32>,
    /// The batch's finite observations, their episode keys, and their labels.
    obs: Vec<f32>,
    keys: Vec<u64>,
    labels: Vec<f32>,
    /// The label a final-observation row carries (zeros: it is not labelled).
    unlabelled: Vec<f32>,
    summary: LabellerSummary,
}

/// Labels with `oracle` until the learner says stop or the role must stop
/// ([`imitate_protocol::Shutdown`]); the summary says which.
pub fn run<S: Service>(
    wire: &Wire<S>,
    oracle: &dyn Oracle,
    obs_dim: usize,
    act_dim: usize,
    max_batch_rows: usize,
    partition: Partition,
) -> Result<LabellerSummary, LabellerError> {
    let ll = LabelledLayout { obs_dim, act_dim };
    let mut l = Labeller {
        wire,
        transitions: wire.transitions_receiver()?,
        control: wire.control_receiver()?,
        labelled: wire.labelled_sender(max_batch_rows * ll.stride())?,
        relabel: Relabel {
            oracle,
            tl: TransitionLayout { obs_dim, act_dim },
            ll,
            out: Vec::with_capacity(max_batch_rows * ll.stride()),
            obs: Vec::with_capacity(max_batch_rows * obs_dim),
            keys: Vec::with_capacity(max_batch_rows),
            labels: Vec::with_capacity(max_batch_rows * act_dim),
            unlabelled: vec![0.0; act_dim],
            summary: LabellerSummary::default(),
        },
        dropped: HashMap::new(),
        last_seq: 0,
        partition,
    };
    info!(?partition, "labeller ready");
    // Announced at once: a learner waiting for its peers wakes and counts this labeller.
    l.hello()?;
    let result = l.serve();
    let mut summary = l.relabel.summary;
    match result {
        Ok(()) => info!(?summary, "stop requested by the learner"),
        Err(LabellerError::Wire(e)) => match e.stop_cause() {
            Some(cause) => {
                info!(?summary, %cause, "stopping");
                summary.stopped = Some(cause.clone());
            }
            None => return Err(e.into()),
        },
        Err(e) => return Err(e),
    }
    Ok(summary)
}

impl<S: Service> Labeller<'_, S> {
    /// Until the learner's `STOP` (Ok), a stop of this role (`WireError::Stopped`) or an
    /// expert that failed.
    fn serve(&mut self) -> Result<(), LabellerError> {
        loop {
            let (mut stop, mut hello) = (false, false);
            let last_seq = &mut self.last_seq;
            self.control.drain(|c| {
                if c.seq > *last_seq {
                    *last_seq = c.seq;
                    stop |= c.phase == phase::STOP;
                    hello |= c.phase == phase::IDLE;
                }
            })?;
            if hello {
                // The learner is up: from now on its leaving stops this role too.
                self.wire.watch(Role::Learner);
                self.hello()?;
            }
            let batches = self.relabel_waiting()?;
            if stop {
                // A signal of our own that came with the learner's STOP is the cause.
                if self.wire.stop_requested() {
                    return Err(self.wire.stopped().into());
                }
                return Ok(());
            }
            if batches == 0 && self.wire.wait(Duration::from_millis(200)) == WaitOutcome::Stop {
                return Err(self.wire.stopped().into());
            }
        }
    }

    /// Says this labeller is subscribed and which partition it labels: the learner hands
    /// out that partition's blocks from then on.
    fn hello(&self) -> Result<usize, WireError> {
        let header = BatchHeader {
            kind: batch_kind::HELLO,
            actor: self.partition.index,
            incarnation: self.wire.incarnation(),
            ..Default::default()
        };
        self.labelled.send(header, &[])
    }

    /// Relabels and forwards every batch waiting now; returns how many there were.
    fn relabel_waiting(&mut self) -> Result<usize, LabellerError> {
        let mut send_error: Option<LabellerError> = None;
        let batches = self.transitions.drain(|h, rows| {
            if send_error.is_some() || !self.partition.owns(h.block) {
                return;
            }
            let stride = self.relabel.tl.stride();
            let result = match h.kind {
                // Not the rows its header counts (a joined host's, past its bridge): passed
                // on with none, so the learner refuses it and has the block done again.
                batch_kind::ROWS if check_rows(h.rows, rows, stride, 0).is_err() => {
                    warn!(
                        actor = h.actor,
                        claim = h.claim,
                        rows = h.rows,
                        numbers = rows.len(),
                        "a batch is not the rows its header counts: passed on without them"
                    );
                    self.labelled.send(*h, &[]).map_err(LabellerError::from)
                }
                batch_kind::ROWS => match self.relabel.batch(h.round, rows) {
                    Ok(dropped) => {
                        if dropped > 0 {
                            *self.dropped.entry(h.claim).or_default() += dropped;
                        }
                        let out = &self.relabel.out;
                        let rows = (out.len() / self.relabel.ll.stride()) as u32;
                        self.labelled
                            .send(BatchHeader { rows, ..*h }, out)
                            .map_err(LabellerError::from)
                    }
                    Err(e) => Err(e.into()),
                },
                batch_kind::END_OF_BLOCK => {
                    let d = self.dropped.remove(&h.claim).unwrap_or(0);
                    if d > 0 {
                        warn!(
                            actor = h.actor,
                            round = h.round,
                            block = h.block,
                            dropped = d,
                            "rows dropped"
                        );
                    }
                    self.labelled
                        .send(BatchHeader { dropped: d, ..*h }, &[])
                        .map_err(LabellerError::from)
                }
                _ => Ok(0),
            };
            if let Err(e) = result {
                send_error = Some(e);
            }
        })?;
        match send_error {
            Some(e) => Err(e),
            None => Ok(batches),
        }
    }
}

impl Relabel<'_> {
    /// Labels the transition rows of one batch of `round` into `self.out` (the expert
    /// labels the batch's finite observations in one call; a [`row_flags::FINAL_OBS`] row
    /// is passed through unlabelled); rows whose observation or label is not finite are
    /// left out and counted. Returns how many; an expert that failed (a Python function
    /// that raised) is an error.
    fn batch(&mut self, round: u32, rows: &[f32]) -> Result<u64, crate::ExpertError> {
        let (tl, ll) = (self.tl, self.ll);
        let s = &mut self.summary;
        self.out.clear();
        self.obs.clear();
        self.keys.clear();
        let (mut dropped, mut finals) = (0, 0);
        let is_final = |row: &[f32]| tl.flags(row) & row_flags::FINAL_OBS != 0;
        for row in rows.chunks_exact(tl.stride()) {
            s.received += 1;
            let obs = tl.obs(row);
            if !obs.iter().all(|x| x.is_finite()) {
                s.dropped_non_finite_obs += 1;
                dropped += 1;
                continue;
            }
            if is_final(row) {
                finals += 1;
            } else {
                self.obs.extend_from_slice(obs);
                self.keys.push(episode_key(round, tl.episode(row)));
            }
        }
        self.labels.resize(self.keys.len() * ll.act_dim, 0.0);
        if !self.keys.is_empty() {
            self.oracle
                .try_act_batch(&self.obs, &self.keys, &mut self.labels)?;
        }
        let mut labels = self.labels.chunks_exact(ll.act_dim);
        for row in rows.chunks_exact(tl.stride()) {
            let obs = tl.obs(row);
            if !obs.iter().all(|x| x.is_finite()) {
                continue;
            }
            let label = if is_final(row) {
                &self.unlabelled[..]
            } else {
                let Some(label) = labels.next() else { break };
                if !label.iter().all(|x| x.is_finite()) {
                    s.dropped_non_finite_label += 1;
                    dropped += 1;
                    continue;
                }
                label
            };
            let at = self.out.len();
            self.out.resize(at + ll.stride(), 0.0);
            ll.write(
                &mut self.out[at..],
                obs,
                label,
                tl.reward(row),
                tl.flags(row),
                tl.episode(row),
                tl.step(row),
            );
        }
        // Final-observation rows went through unlabelled: not counted as labelled.
        s.labelled += (rows.len() / tl.stride()) as u64 - dropped - finals;
        Ok(dropped)
    }
}
