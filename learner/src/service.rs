//! The round service every algorithm runs its rounds on: the learner's ports on the
//! wire, the commands it sends (`COLLECT`, `ROLLOUT`, `EVALUATE`, `STOP`), the gathering
//! of a command's blocks from the actors (claims, grants, peers that come and go, row
//! accounting), evaluation and the broadcast of new weights. It knows nothing of how a
//! round's rows are learned from: that is [`crate::dagger`]'s and [`crate::ppo`]'s.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use imitate_config::Config;
use imitate_envs::{EnvSpec, EvalSummary};
use imitate_policy::Policy;
use imitate_protocol::messages::{
    ActorReport, BatchHeader, Grant, LabelledLayout, RoundCommand, TransitionLayout, UNKNOWN_US,
    WeightsHeader, batch_kind, monotonic_ns, phase, report_kind,
};
use imitate_protocol::seeds::eval_seed;
use imitate_protocol::{Receiver, Sender, Service, StopCause, WaitOutcome, Wire, WireError};
use tracing::{info, warn};

use crate::LearnerError;
use crate::claims::{Attempt, Book, PEER_TIMEOUT, Roster, labeller_name};
use crate::dataset::RowAccounting;
use crate::log::RoundRecord;
use crate::run_files::RunFiles;

/// The run's result, returned at the end.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub rounds: Vec<RoundRecord>,
    pub rows: RowAccounting,
    pub wall_seconds: f64,
    pub final_eval: EvalSummary,
}

/// What the learner tells its caller while it works (the binary prints it, and writes
/// all but the work to the run's `events.jsonl`).
pub enum Progress<'a> {
    Status(&'a str),
    Round(&'a RoundRecord),
    /// A peer came or went during `round` (the learner says `learner: <event>`).
    Peer {
        round: u32,
        event: &'a crate::claims::PeerEvent,
    },
    /// Work within a round: `done` of `total` units (blocks of episodes, gradient steps)
    /// of `phase` (e.g. "round 3 collecting"), for a progress bar.
    Work {
        phase: &'a str,
        done: u64,
        total: u64,
        unit: &'a str,
    },
}

/// How long the learner waits for all roles to connect.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);

/// Refused batches of one block after which the run stops: its rows are the same on every
/// attempt (an episode's seed and RNG streams come from its index), so a block whose rows
/// keep being refused would be redone forever.
const MAX_REFUSALS: u32 = 3;

/// The learner's side of the wire: its ports, the commands it has sent, the peers it
/// waits on, and the row accounting of what arrived.
pub(crate) struct RoundService<'a, S: Service> {
    pub(crate) wire: &'a Wire<S>,
    labelled: Receiver<S, [f32], BatchHeader>,
    /// The actors' rows, read directly (PPO: no labeller runs).
    pub(crate) transitions: Option<Receiver<S, [f32], BatchHeader>>,
    pub(crate) reports: Receiver<S, ActorReport, ()>,
    weights: Sender<S, [u8], WeightsHeader>,
    control: Sender<S, RoundCommand, ()>,
    grants: Sender<S, Grant, ()>,
    layout: LabelledLayout,
    transition_stride: usize,
    seq: u64,
    /// The run's `[actor]` section, for each command's block size.
    actor: imitate_config::ActorSection,
    next_claim: u32,
    /// Actors the run starts with (the learner waits for them before round 0).
    pub(crate) actors: u32,
    pub(crate) roster: Roster,
    /// Peers that left before this learner started (a resumed run's log), and the
    /// resumes so far.
    pub(crate) left_before: u64,
    pub(crate) resumes: u64,
    pub(crate) rows: RowAccounting,
    /// Batches refused so far (a payload that is not its header's rows, or rows that
    /// are not finite): each dropped its attempt, whose block was done again.
    pub(crate) refused_batches: u64,
    /// Where the run is, for a stop's message.
    pub(crate) at: (u32, &'static str),
}

impl<'a, S: Service> RoundService<'a, S> {
    pub(crate) fn open(
        wire: &'a Wire<S>,
        config: &Config,
        spec: &EnvSpec,
        weights_bytes: usize,
    ) -> Result<Self, LearnerError> {
        let plan = config.plan();
        Ok(Self {
            labelled: wire.labelled_receiver()?,
            transitions: if plan.on_policy() {
                Some(wire.transitions_receiver()?)
            } else {
                None
            },
            reports: wire.reports_receiver()?,
            weights: wire.weights_sender(weights_bytes * 2)?,
            control: wire.control_sender()?,
            grants: wire.grants_sender()?,
            layout: LabelledLayout {
                obs_dim: spec.obs_dim,
                act_dim: spec.act_dim,
            },
            transition_stride: TransitionLayout {
                obs_dim: spec.obs_dim,
                act_dim: spec.act_dim,
            }
            .stride(),
            wire,
            seq: 0,
            actor: config.actor.clone(),
            next_claim: 0,
            actors: plan.actors,
            roster: Roster::new(plan.labellers),
            left_before: 0,
            resumes: 0,
            rows: RowAccounting::default(),
            refused_batches: 0,
            at: (0, "starting"),
        })
    }

    /// Publishes the next command (history 1: a late subscriber gets it on connect).
    pub(crate) fn command(
        &mut self,
        phase: u32,
        round: u32,
        beta: f32,
        episodes: u32,
        version: u64,
        seed: u64,
    ) -> Result<RoundCommand, WireError> {
        self.seq += 1;
        let cmd = RoundCommand {
            seq: self.seq,
            weights_version: version,
            seed,
            phase,
            round,
            beta,
            episodes,
            block: self
                .actor
                .block(episodes, self.roster.actors.len().max(self.actors as usize)),
            _reserved: 0,
        };
        self.control.send(cmd)?;
        Ok(cmd)
    }

    pub(crate) fn publish(&self, policy: &Policy) -> Result<(), WireError> {
        let bytes = policy.to_safetensors();
        let header = WeightsHeader {
            version: policy.meta.weights_version,
            round: policy.meta.round,
            bytes: bytes.len() as u32,
            published_ns: monotonic_ns(),
        };
        self.weights.send(header, &bytes)?;
        Ok(())
    }

    /// The error that says the run stopped here, for `cause`.
    pub(crate) fn stopped(&self, cause: StopCause) -> LearnerError {
        LearnerError::Stopped {
            round: self.at.0,
            stage: self.at.1,
            cause,
        }
    }

    /// A wire error that only says the role must stop becomes the run's stop.
    pub(crate) fn explain(&self, e: LearnerError) -> LearnerError {
        match &e {
            LearnerError::Wire(w) => match w.stop_cause() {
                Some(cause) => self.stopped(cause.clone()),
                None => e,
            },
            _ => e,
        }
    }

    /// Sleeps until something arrives; a stop of this role (a signal, a watched peer
    /// gone) ends the run.
    pub(crate) fn wait(&self) -> Result<(), LearnerError> {
        self.wait_for(Duration::from_millis(200))
    }

    /// Actors and labellers that left the run so far (resumes included).
    pub(crate) fn peers_left(&self) -> u64 {
        self.left_before + self.roster.left
    }

    /// Goes on with the accounting of a run whose last finished round is `last`: its
    /// rows, the peers that had left, one resume more.
    pub(crate) fn resume_after(&mut self, last: &RoundRecord) {
        self.rows = last.rows;
        self.left_before = last.peers_left;
        self.resumes = last.resumes + 1;
    }

    /// The layout of the labellers' rows.
    pub(crate) fn labelled_layout(&self) -> LabelledLayout {
        self.layout
    }

    /// Like [`RoundService::wait`], but short: a command's gather also looks at the clock (peers
    /// gone, backups due) between wake-ups.
    fn wait_briefly(&self) -> Result<(), LearnerError> {
        self.wait_for(Duration::from_millis(50))
    }

    fn wait_for(&self, timeout: Duration) -> Result<(), LearnerError> {
        // Late subscribers get the newest command and weights (history 1) on connect.
        self.control.update_connections();
        self.weights.update_connections();
        match self.wire.wait(timeout) {
            WaitOutcome::Stop => {
                Err(self.stopped(self.wire.shutdown().cause().unwrap_or(StopCause::Requested)))
            }
            _ => Ok(()),
        }
    }

    /// The end of a run, finished or not: every peer is told to stop (nothing waits on a
    /// learner that is gone), then the run's error, or its summary from its files.
    pub(crate) fn finish(
        &mut self,
        result: Result<(), LearnerError>,
        rounds: u32,
        version: u64,
        files: &RunFiles,
        start: Instant,
    ) -> Result<RunSummary, LearnerError> {
        let _ = self.command(phase::STOP, rounds, 0.0, 0, version, 0);
        result.map_err(|e| self.explain(e))?;
        let rounds = files.records().to_vec();
        Ok(RunSummary {
            final_eval: rounds.last().map(|r| r.eval).unwrap_or_default(),
            rounds,
            rows: self.rows,
            wall_seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Waits for the labellers' and the run's actors' hellos (at most
    /// [`CONNECT_TIMEOUT`]); later arrivals join at their first claim.
    pub(crate) fn connect(
        &mut self,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(), LearnerError> {
        self.at = (0, "connecting");
        let start = Instant::now();
        self.command(phase::IDLE, 0, 0.0, 0, 0, 0)?;
        let mut last_note = Instant::now();
        loop {
            self.drain_hellos(false)?;
            let labellers = self.roster.labellers.iter().filter(|l| l.is_some()).count();
            let all_labellers = labellers == self.roster.labellers.len();
            let actors = self.roster.actors.len() as u32;
            if all_labellers && actors >= self.actors {
                progress(Progress::Status(&format!(
                    "connected: {}{} actor(s) in {:.2} s",
                    match labellers {
                        0 => String::new(),
                        1 => "expert and ".into(),
                        m => format!("{m} experts and "),
                    },
                    actors,
                    start.elapsed().as_secs_f64()
                )));
                return Ok(());
            }
            if start.elapsed() > CONNECT_TIMEOUT {
                let mut missing = Vec::new();
                for (m, l) in self.roster.labellers.iter().enumerate() {
                    if l.is_none() {
                        missing.push(labeller_name(m as u32));
                    }
                }
                let known: BTreeSet<u32> = self.roster.actors.values().copied().collect();
                for a in 0..self.actors {
                    if !known.contains(&a) {
                        missing.push(format!("actor {a}"));
                    }
                }
                return Err(LearnerError::PeersMissing {
                    missing: missing.join(", "),
                    seconds: CONNECT_TIMEOUT.as_secs(),
                });
            }
            // A peer that subscribed after the IDLE command was sent gets it now; peers
            // announce themselves when they start, which wakes this loop.
            self.control.deliver_history();
            if last_note.elapsed() > Duration::from_secs(5) {
                last_note = Instant::now();
                progress(Progress::Status(&format!(
                    "waiting for peers: experts {labellers}/{}, actors {actors}/{}",
                    self.roster.labellers.len(),
                    self.actors
                )));
            }
            self.wait()?;
        }
    }

    /// Reads hellos and byes while no command is open (labelled batches and reports of
    /// older commands are counted and dropped).
    fn drain_hellos(&mut self, announce: bool) -> Result<usize, LearnerError> {
        let (roster, acc) = (&mut self.roster, &mut self.rows);
        let mut n = self.labelled.drain(|h, _| match h.kind {
            batch_kind::HELLO => {
                roster.labeller(h, announce);
            }
            batch_kind::ROWS => acc.discarded += u64::from(h.rows),
            _ => {}
        })?;
        n += self.reports.drain(|r| match r.kind {
            report_kind::HELLO => {
                roster.actor(r.actor, r.incarnation, announce);
            }
            report_kind::BYE => {
                roster.bye(r.incarnation);
            }
            _ => {}
        })?;
        Ok(n)
    }

    /// Runs command `cmd` (just sent with [`RoundService::command`]), whose episodes the actors
    /// claim in blocks, until every block is done; `kept` sees the kept attempt of each block (rows, episode reports, `DONE`,
    /// marker). Peers may come and go meanwhile: a gone actor's or labeller's blocks are
    /// done by others; a run left without any actor, or without a labeller for some
    /// partition, for [`PEER_TIMEOUT`] fails naming who is missing.
    pub(crate) fn gather(
        &mut self,
        cmd: RoundCommand,
        progress: &mut dyn FnMut(Progress),
        mut kept: impl FnMut(Attempt, &mut RowAccounting),
    ) -> Result<(), LearnerError> {
        let (phase, round, beta, version) = (cmd.phase, cmd.round, cmd.beta, cmd.weights_version);
        // Rows come labelled (collection), directly (PPO rollouts) or not at all.
        let labelled = phase == phase::COLLECT;
        let direct = phase == phase::ROLLOUT;
        let stamped = if beta >= 1.0 && labelled { 0 } else { version };
        let mut book = self.book_for(cmd, labelled, direct);
        // Every known actor is granted a wave's worth of blocks with the command, without
        // waiting for its claims (it expects them: see the actor's `Work`); later blocks
        // are claimed as its slots free up.
        let pre = cmd.pre_grants(self.actor.envs_per_actor as u32);
        for &inc in self.roster.actors.keys() {
            (0..pre).for_each(|_| book.claim(inc));
        }
        let mut cancel = Vec::new();
        let mut waiting = false;
        let phase_name = format!("round {round} {}", self.at.1);
        let mut shown = None;
        while !book.finished() {
            report_work(&book, &phase_name, &mut shown, progress);
            let (roster, acc) = (&mut self.roster, &mut self.rows);
            let mut gone = Vec::new();
            let mut refused = Vec::new();
            let mut n = self.labelled.drain(|h, data| match h.kind {
                batch_kind::HELLO => gone.extend(roster.labeller(h, true)),
                _ if labelled => refused.extend(book.batch(h, data, stamped, acc).map(|b| (*h, b))),
                batch_kind::ROWS => acc.discarded += u64::from(h.rows),
                _ => {}
            })?;
            if let Some(t) = &self.transitions {
                n += t.drain(|h, data| {
                    refused.extend(book.batch(h, data, stamped, acc).map(|b| (*h, b)))
                })?;
            }
            for (h, r) in refused {
                self.refused_batches += 1;
                warn!(
                    round,
                    "refused a batch of actor-{} (claim {}, block {}): {}; its block is done \
                     again ({} batch(es) refused in this run)",
                    h.actor,
                    h.claim,
                    r.block,
                    r.why,
                    self.refused_batches
                );
                if r.times >= MAX_REFUSALS {
                    return Err(LearnerError::RefusedRows {
                        round,
                        block: r.block,
                        times: r.times,
                        why: r.why.to_string(),
                    });
                }
            }
            n += self.reports.drain(|r| match r.kind {
                // A new actor gets its first blocks as those known at the start did.
                report_kind::HELLO if roster.actor(r.actor, r.incarnation, true) => {
                    (0..pre).for_each(|_| book.claim(r.incarnation));
                }
                report_kind::BYE => gone.extend(roster.bye(r.incarnation)),
                report_kind::CLAIM if r.seq == cmd.seq => {
                    roster.actor(r.actor, r.incarnation, true);
                    book.claim(r.incarnation);
                }
                report_kind::EPISODE | report_kind::DONE if r.seq == cmd.seq => book.report(&r),
                _ => {}
            })?;
            gone.extend(roster.check(|| self.wire.live_incarnations()));
            for g in gone {
                book.lose(g, acc);
            }
            for a in book.complete(acc, &mut cancel) {
                kept(a, acc);
            }
            for g in cancel
                .drain(..)
                .chain(book.grants(roster, &mut self.next_claim))
            {
                self.grants.send(g)?;
            }
            for e in roster.events.drain(..) {
                info!(round, "{e}");
                progress(Progress::Peer { round, event: &e });
            }
            self.check_peers(labelled, &mut waiting, &book, progress)?;
            if n == 0 {
                self.wait_briefly()?;
            }
        }
        Ok(())
    }

    /// The book of command `cmd`'s blocks: rows come labelled (collection), directly (PPO
    /// rollouts) or not at all.
    fn book_for(&self, cmd: RoundCommand, labelled: bool, direct: bool) -> Book {
        let partitions = if labelled {
            self.roster.labellers.len() as u32
        } else {
            0
        };
        let stride = if direct {
            self.transition_stride
        } else {
            self.layout.stride()
        };
        // Observations and actions (or labels) are finite in every row a role sends: envs
        // check their observations, a policy's NaN writes no rows, the labeller drops a
        // non-finite label.
        let finite = self.layout.obs_dim + self.layout.act_dim;
        Book::new(cmd, labelled || direct, partitions, stride, finite)
    }

    /// Says once when the run is short of an actor (or, `labelled`, of a labeller for a
    /// partition), and fails once it has been for [`PEER_TIMEOUT`], naming who is missing
    /// and where the command stands.
    fn check_peers(
        &mut self,
        labelled: bool,
        waiting: &mut bool,
        book: &Book,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(), LearnerError> {
        let short = self.roster.short(labelled);
        if let Some((missing, _)) = &short
            && !*waiting
        {
            progress(Progress::Status(&format!(
                "learner: waiting up to {} s for: {missing}",
                PEER_TIMEOUT.as_secs()
            )));
        }
        *waiting = short.is_some();
        if let Some((missing, since)) = short
            && since > PEER_TIMEOUT
        {
            let (left, running) = book.progress();
            return Err(LearnerError::PeersMissing {
                missing: format!(
                    "{missing} during round {} ({}; {left} block(s) of {} left, {running} \
                     running)",
                    book.cmd.round,
                    self.at.1,
                    book.cmd.blocks()
                ),
                seconds: PEER_TIMEOUT.as_secs(),
            });
        }
        Ok(())
    }

    /// Runs one EVALUATE command with the weights of `version`. Also returns the
    /// broadcast latency of those weights: the slowest actor's microseconds from their
    /// publication to it holding them (NaN when an actor did not measure it).
    pub(crate) fn evaluate(
        &mut self,
        (round, version): (u32, u64),
        config: &Config,
        spec: &EnvSpec,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(EvalSummary, f64), LearnerError> {
        let (episodes, run_seed) = (config.eval.episodes, config.run.seed);
        self.at = (round, "evaluating");
        let mut results = Vec::new();
        let mut failed = 0;
        let mut broadcast_us = 0.0f64;
        let seed = eval_seed(run_seed);
        let cmd = self.command(phase::EVALUATE, round, 0.0, episodes, version, seed)?;
        self.gather(cmd, progress, |a, _| {
            for r in &a.reports {
                if r.error == 0 {
                    results.push((
                        r.episode,
                        imitate_envs::EpisodeResult {
                            episode_return: r.episode_return,
                            final_distance: r.final_distance,
                            success: r.success != 0,
                            blocked: r.blocked != 0,
                        },
                    ));
                } else {
                    failed += 1;
                }
            }
            broadcast_us = match a.done.map_or(UNKNOWN_US, |d| d.weights_us) {
                UNKNOWN_US => f64::NAN,
                us => broadcast_us.max(f64::from(us)),
            };
        })?;
        // In episode order, so the summary's sums do not depend on who ran what.
        results.sort_by_key(|(j, _)| *j);
        let results: Vec<_> = results.into_iter().map(|(_, r)| r).collect();
        Ok((EvalSummary::new(spec, &results, failed), broadcast_us))
    }
}

/// The blocks of `book` done, for the progress bar, when that changed since `shown`.
fn report_work(
    book: &Book,
    phase: &str,
    shown: &mut Option<u32>,
    progress: &mut dyn FnMut(Progress),
) {
    let (left, _) = book.progress();
    if *shown != Some(left) {
        *shown = Some(left);
        let total = u64::from(book.cmd.blocks());
        progress(Progress::Work {
            phase,
            done: total.saturating_sub(u64::from(left)),
            total,
            unit: "blocks",
        });
    }
}
