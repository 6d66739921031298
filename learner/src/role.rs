//! The `imitate learner` role: synchronous DAgger rounds, as in the paper.
//!
//! Round 0 collects expert demonstrations (beta = 1). Each round then: aggregate the
//! round's labelled rows, train, publish new weights, evaluate them. Rounds 1..R first
//! roll out the newest policy (beta from the schedule) and have every visited state
//! labelled. A round's collection is complete when every actor's end-of-round marker has
//! come through the expert (so every row it sent is stored or counted as dropped) and
//! every actor has reported it done.
//!
//! [`run`] is a short loop over named phases: build the trainer, find the resume point,
//! open the run's files, connect, then per round [`Dagger::round`]: gather the rows,
//! aggregate them, train, publish and checkpoint, evaluate, log.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

use imitate_config::{AlgorithmKind, Config};
use imitate_envs::{EnvSpec, EvalSummary};
use imitate_policy::{Normaliser, Policy, PolicyMeta, Trainer};
use imitate_protocol::messages::{
    ActorReport, BatchHeader, Grant, LabelledLayout, RoundCommand, TransitionLayout, UNKNOWN_US,
    WeightsHeader, batch_kind, monotonic_ns, phase, report_kind,
};
use imitate_protocol::seeds::{command_seed, eval_seed, trainer_seed};
use imitate_protocol::{Receiver, Sender, Service, StopCause, WaitOutcome, Wire, WireError};
use tracing::{info, warn};

use crate::claims::{Attempt, Book, PEER_TIMEOUT, Roster, labeller_name};
use crate::dataset::{Dataset, RoundRows, RowAccounting};
use imitate_policy::Strided;

/// Held-out rows a round's validation loss is computed on, at most (an even stride
/// through all of them).
pub const VALIDATION_ROWS: usize = 1 << 16;
use crate::inputs::policy_meta;
use crate::log::RoundRecord;
use crate::resume::{ResumePoint, refuse_finished_rounds};
use crate::run_files::RunFiles;
use crate::shards::{self, ShardError};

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
    #[error(
        "learner: no {missing} after {seconds} s; is every role running? (see the logs folder)"
    )]
    PeersMissing { missing: String, seconds: u64 },
}

/// The run's result, returned at the end.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub rounds: Vec<RoundRecord>,
    pub rows: RowAccounting,
    pub wall_seconds: f64,
    pub final_eval: EvalSummary,
}

/// What the learner tells its caller while it works (the binary prints it).
pub enum Progress<'a> {
    Status(&'a str),
    Round(&'a RoundRecord),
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
    if config.algorithm.kind == AlgorithmKind::Ppo {
        return crate::ppo::run(wire, config, spec, run_dir, resume, progress);
    }
    let start = Instant::now();
    // The launcher checks these before it starts anything; a learner started by hand too.
    crate::inputs::check_inputs(config, spec)?;
    let meta = policy_meta(config, spec);
    let trainer = build_trainer(config, &meta, progress)?;
    // Everything is checked before any file of the run is rewritten.
    let resumed = if resume {
        ResumePoint::load(run_dir, config, spec)?
    } else {
        refuse_finished_rounds(run_dir)?;
        None
    };
    let files = RunFiles::open(run_dir, config, spec, resumed.as_ref())?;
    let probe = trainer.export(0, 0)?.to_safetensors().len();
    let peers = Peers::open(wire, config, spec, probe)?;
    progress(Progress::Status(&format!(
        "learner: {} on {}, {} parameters, waiting for the expert and {} actor(s)",
        meta.describe(),
        spec.id,
        meta.parameter_count(),
        peers.actors
    )));
    let mut dagger = Dagger::new(
        peers, config, spec, trainer, files, start, resumed, progress,
    )?;
    let result = dagger.run_rounds();
    let rounds = config.algorithm.dagger_rounds();
    let version = dagger.version;
    dagger
        .peers
        .finish(result, rounds, version, &dagger.files, start)
}

/// The model the run trains: fresh, or from `train.init_from`'s checkpoint.
fn build_trainer(
    config: &Config,
    meta: &PolicyMeta,
    progress: &mut dyn FnMut(Progress),
) -> Result<Trainer, LearnerError> {
    let seed = trainer_seed(config.run.seed);
    let t = &config.train;
    let mut trainer = match &t.init_from {
        Some(path) => {
            let p = Policy::load(path, Some(&meta.env_id))?;
            progress(Progress::Status(&format!(
                "learner: starting from {} (weights version {}, round {})",
                path.display(),
                p.meta.weights_version,
                p.meta.round
            )));
            Trainer::from_policy(meta.clone(), p, t.lr, seed, t.backend)?
        }
        None => Trainer::with_backend(
            meta.clone(),
            config.policy.init_log_std,
            t.lr,
            seed,
            t.backend,
        )?,
    };
    trainer.set_ema_decay(config.policy.ema_decay);
    trainer.set_threads(t.threads)?;
    Ok(trainer)
}

/// The learner's side of the wire: its ports, the commands it has sent, the peers it
/// waits on, and the row accounting of what arrived.
pub(crate) struct Peers<'a, S: Service> {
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
    /// Where the run is, for a stop's message.
    pub(crate) at: (u32, &'static str),
}

/// Rows of one COLLECT command and the mean return of its episodes.
struct Collected {
    rows: RoundRows,
    rollout_return: f64,
}

impl<'a, S: Service> Peers<'a, S> {
    pub(crate) fn open(
        wire: &'a Wire<S>,
        config: &Config,
        spec: &EnvSpec,
        weights_bytes: usize,
    ) -> Result<Self, LearnerError> {
        let on_policy = config.algorithm.kind == AlgorithmKind::Ppo;
        Ok(Self {
            labelled: wire.labelled_receiver()?,
            transitions: if on_policy {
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
            actors: config.run.actors as u32,
            roster: Roster::new(if on_policy {
                0
            } else {
                config.expert.processes as u32
            }),
            left_before: 0,
            resumes: 0,
            rows: RowAccounting::default(),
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

    /// Like [`Peers::wait`], but short: a command's gather also looks at the clock (peers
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

    /// Runs command `cmd` (just sent with [`Peers::command`]), whose episodes the actors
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
        let mut book = Book::new(cmd, labelled || direct, partitions, stride);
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
            let (left, _) = book.progress();
            if shown != Some(left) {
                shown = Some(left);
                let total = u64::from(cmd.blocks());
                progress(Progress::Work {
                    phase: &phase_name,
                    done: total.saturating_sub(u64::from(left)),
                    total,
                    unit: "blocks",
                });
            }
            let (roster, acc) = (&mut self.roster, &mut self.rows);
            let mut gone = Vec::new();
            let mut n = self.labelled.drain(|h, data| match h.kind {
                batch_kind::HELLO => gone.extend(roster.labeller(h, true)),
                _ if labelled => book.batch(h, data, stamped, acc),
                batch_kind::ROWS => acc.discarded += u64::from(h.rows),
                _ => {}
            })?;
            if let Some(t) = &self.transitions {
                n += t.drain(|h, data| book.batch(h, data, stamped, acc))?;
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
                progress(Progress::Status(&format!("learner: {e}")));
            }
            let short = roster.short(labelled);
            if let Some((missing, _)) = &short
                && !waiting
            {
                progress(Progress::Status(&format!(
                    "learner: waiting up to {} s for: {missing}",
                    PEER_TIMEOUT.as_secs()
                )));
            }
            waiting = short.is_some();
            if let Some((missing, since)) = short
                && since > PEER_TIMEOUT
            {
                let (left, running) = book.progress();
                return Err(LearnerError::PeersMissing {
                    missing: format!(
                        "{missing} during round {round} ({}; {left} block(s) of {} left, \
                         {running} running)",
                        self.at.1,
                        cmd.blocks()
                    ),
                    seconds: PEER_TIMEOUT.as_secs(),
                });
            }
            if n == 0 {
                self.wait_briefly()?;
            }
        }
        Ok(())
    }

    /// Runs one COLLECT command. Rows must carry the weights version the command named
    /// (0 where only the expert acts); others are counted as stale and left out.
    fn collect(
        &mut self,
        round: u32,
        beta: f32,
        episodes: u32,
        version: u64,
        run_seed: u64,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Collected, LearnerError> {
        self.at = (round, "collecting");
        let seed = command_seed(run_seed, round, phase::COLLECT);
        let layout = self.layout;
        let mut rows = RoundRows::default();
        let mut returns = Vec::new();
        let cmd = self.command(phase::COLLECT, round, beta, episodes, version, seed)?;
        self.gather(cmd, progress, |a, acc| {
            for row in a.rows.chunks_exact(layout.stride()) {
                rows.push(
                    layout.episode(row),
                    layout.step(row),
                    layout.obs(row),
                    layout.label(row),
                );
            }
            returns.extend(
                a.reports
                    .iter()
                    .filter(|r| r.error == 0)
                    .map(|r| r.episode_return as f64),
            );
            acc.labelled += a.row_count;
            acc.dropped_stale += a.stale;
            acc.dropped_by_expert += a.marker.map_or(0, |m| m.dropped);
            acc.produced += a.done.map_or(0, |d| d.rows);
        })?;
        rows.sort();
        self.rows.stored += rows.len() as u64;
        Ok(Collected {
            rollout_return: returns.iter().sum::<f64>() / returns.len().max(1) as f64,
            rows,
        })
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

/// A DAgger run in progress: the peers, the model, the dataset and the run's files.
struct Dagger<'a, 'p, S: Service> {
    peers: Peers<'a, S>,
    config: &'a Config,
    spec: &'a EnvSpec,
    trainer: Trainer,
    data: Dataset,
    files: RunFiles,
    /// Weights version of the newest policy (0: none trained yet).
    version: u64,
    first_round: u32,
    start: Instant,
    /// Logged wall time before this process started (a resumed run).
    wall_before: f64,
    progress: &'p mut dyn FnMut(Progress),
}

/// What training after a round gave.
struct Training {
    loss: f32,
    validation_loss: f32,
    seconds: f64,
}

impl<'a, 'p, S: Service> Dagger<'a, 'p, S> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        peers: Peers<'a, S>,
        config: &'a Config,
        spec: &'a EnvSpec,
        mut trainer: Trainer,
        files: RunFiles,
        start: Instant,
        resumed: Option<ResumePoint>,
        progress: &'p mut dyn FnMut(Progress),
    ) -> Result<Self, LearnerError> {
        if let Some(point) = &resumed {
            trainer.set_weights_from(&point.policy)?;
            if let Some(state) = &point.state {
                trainer.restore(state)?;
            }
        }
        let mut d = Self {
            peers,
            config,
            spec,
            data: Dataset::new(&trainer, config.train.validation_fraction),
            files,
            version: 0,
            first_round: 0,
            start,
            wall_before: 0.0,
            trainer,
            progress,
        };
        if let Some(point) = resumed {
            let last = *point.last();
            d.peers.rows = last.rows;
            d.peers.left_before = last.peers_left;
            d.peers.resumes = last.resumes + 1;
            d.version = last.weights_version;
            d.first_round = last.round + 1;
            d.wall_before = last.wall_seconds;
            // Prepared with the checkpoint's normaliser, one shard at a time.
            let (data, trainer) = (&mut d.data, &d.trainer);
            shards::visit_rounds(
                &point.dataset,
                spec.id,
                spec.obs_dim,
                spec.act_dim,
                |round, rows| {
                    if round <= last.round {
                        data.append_round(round, &rows, trainer);
                    }
                },
            )?;
            (d.progress)(Progress::Status(&format!(
                "learner: resuming after round {} ({} rows, weights version {}, {})",
                last.round,
                d.data.len(),
                d.version,
                if point.state.is_some() {
                    "optimiser state restored: training goes on exactly"
                } else {
                    "no optimiser state saved: fresh Adam moments and minibatch stream"
                }
            )));
        }
        Ok(d)
    }

    /// Connects, then runs every round left.
    fn run_rounds(&mut self) -> Result<(), LearnerError> {
        self.peers.connect(&mut *self.progress)?;
        if self.first_round > 0 {
            // Actors acting in the next round need the weights it starts from.
            let policy = self.trainer.export(self.version, self.first_round - 1)?;
            self.peers.publish(&policy)?;
        }
        for round in self.first_round..=self.config.algorithm.dagger_rounds() {
            let rec = self.round(round)?;
            info!(?rec, "round done");
            (self.progress)(Progress::Round(&rec));
        }
        Ok(())
    }

    /// One round: gather its rows, aggregate them, train, publish and checkpoint the new
    /// weights, evaluate them, and log the round (which completes it).
    fn round(&mut self, round: u32) -> Result<RoundRecord, LearnerError> {
        let beta = self.config.algorithm.beta(round);
        let t0 = Instant::now();
        let collected = self.gather(round, beta)?;
        let collect_seconds = t0.elapsed().as_secs_f64();
        self.aggregate(round, &collected.rows)?;
        let training = self.train(round)?;
        let policy = self.publish_and_checkpoint(round)?;
        let t2 = Instant::now();
        let c = self.config;
        let at = (round, self.version);
        let (eval, broadcast_us) = self.peers.evaluate(at, c, self.spec, &mut *self.progress)?;
        let rec = RoundRecord {
            round,
            beta,
            samples: self.data.len(),
            wall_seconds: self.wall_before + self.start.elapsed().as_secs_f64(),
            collect_seconds,
            train_seconds: training.seconds,
            eval_seconds: t2.elapsed().as_secs_f64(),
            train_loss: training.loss,
            validation_loss: training.validation_loss,
            train_samples_per_second: (c.train.steps_per_round as f64 * c.train.batch_size as f64)
                / training.seconds.max(1e-9),
            rollout_return: collected.rollout_return,
            eval,
            rows: self.peers.rows,
            weights_version: self.version,
            broadcast_us,
            env_steps: self.peers.rows.produced,
            ppo: Default::default(),
            peers_left: self.peers.peers_left(),
            resumes: self.peers.resumes,
        };
        self.files.finish_round(&rec, &policy)?;
        if self.peers.rows.unaccounted() != 0 {
            warn!(rows = ?self.peers.rows, "row accounting does not balance");
        }
        Ok(rec)
    }

    /// The round's rows: collected by the actors (beta from the schedule, round 0 the
    /// expert's demonstrations), or for round 0 of a run with `algorithm.dataset`, loaded.
    fn gather(&mut self, round: u32, beta: f32) -> Result<Collected, LearnerError> {
        let a = &self.config.algorithm;
        if let (Some(dir), 0) = (&a.dataset, round) {
            let rows = shards::load(dir, self.spec.id, self.spec.obs_dim, self.spec.act_dim)?;
            (self.progress)(Progress::Status(&format!(
                "learner: round 0 trains on {} rows loaded from {}",
                rows.len(),
                dir.display()
            )));
            self.peers.rows.loaded += rows.len() as u64;
            self.peers.rows.stored += rows.len() as u64;
            return Ok(Collected {
                rows,
                rollout_return: f64::NAN,
            });
        }
        let episodes = if round == 0 {
            a.expert_episodes
        } else {
            a.episodes_per_round
        };
        self.peers.collect(
            round,
            beta,
            episodes,
            self.version,
            self.config.run.seed,
            &mut *self.progress,
        )
    }

    /// Adds the round's rows to the dataset and its shard; fits the normaliser after the
    /// demonstrations, or starts the model afresh each round without `warm_start`.
    fn aggregate(&mut self, round: u32, rows: &RoundRows) -> Result<(), LearnerError> {
        if round == 0 && !self.trainer.initialised_from_checkpoint() {
            // Fixed after the demonstrations, so warm-started weights keep their meaning
            // (a checkpoint's weights keep the normaliser they were trained with), and
            // every row is prepared once, with it.
            self.trainer
                .set_normaliser(Normaliser::fit(&rows.obs, self.spec.obs_dim));
        } else if !self.config.algorithm.warm_start {
            self.trainer.reinitialise()?;
        }
        self.data.append_round(round, rows, &self.trainer);
        self.files.store_rows(round, rows)?;
        Ok(())
    }

    /// `train.steps_per_round` steps on the dataset (in chunks, a stop checked between
    /// them), then the validation loss.
    fn train(&mut self, round: u32) -> Result<Training, LearnerError> {
        self.peers.at = (round, "training");
        let t = &self.config.train;
        let start = Instant::now();
        if self.data.train.is_empty() {
            return Err(LearnerError::NothingToTrain {
                round,
                rows: self.data.len(),
            });
        }
        let mut loss = f32::NAN;
        let mut trained = 0;
        // Chunks of at most 100 steps and about 100k samples (a few tenths of a second),
        // so a stop is seen promptly whatever the batch size.
        let chunk = (100_000 / t.batch_size.max(1)).clamp(1, 100) as u32;
        let chunk = chunk.min(t.steps_per_round.max(1));
        let phase = format!("round {round} training");
        while trained < t.steps_per_round {
            let steps = chunk.min(t.steps_per_round - trained);
            loss = self
                .trainer
                .train_on(&self.data.train, steps, t.batch_size)?
                .loss;
            trained += steps;
            (self.progress)(Progress::Work {
                phase: &phase,
                done: u64::from(trained),
                total: u64::from(t.steps_per_round),
                unit: "steps",
            });
            if let Some(cause) = self.peers.wire.shutdown().cause() {
                return Err(self.peers.stopped(cause));
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        let validation_loss = if self.data.validation.is_empty() {
            f32::NAN
        } else {
            // A bounded, even sample of the held-out rows: the round's cost must not grow
            // with everything stored.
            let sample = Strided::new(&self.data.validation, VALIDATION_ROWS);
            self.trainer.evaluate_loss_on(&sample)?
        };
        Ok(Training {
            loss,
            validation_loss,
            seconds,
        })
    }

    /// The trained weights as version `v + 1`: broadcast to the actors (history 1, so a
    /// late one starts from them) and saved as the round's checkpoint.
    fn publish_and_checkpoint(&mut self, round: u32) -> Result<Policy, LearnerError> {
        self.version += 1;
        let policy = self.trainer.export(self.version, round)?;
        self.peers.publish(&policy)?;
        self.files
            .checkpoint(round, &policy, self.trainer.state(round).as_ref())?;
        Ok(policy)
    }
}
