//! The `imitate actor` role: follow the learner's commands until `STOP`.
//!
//! A command's episodes are claimed, not assigned: the actor asks the learner for blocks
//! (`CLAIM` reports) as its env slots need them, runs the blocks it is granted, and ends
//! each with an end-of-block marker and a `DONE` report. Which actor runs which block does
//! not change the data: an episode's seed and RNG streams come from its index alone.
//! Weights are swapped only between commands, so every row of a phase was produced by one
//! known weights version.

use std::time::Duration;

use imitate_config::{Config, RolloutActions, RowsTo, RunPlan};
use imitate_expert::Oracle;
use imitate_policy::ActMode;
use imitate_protocol::messages::{
    ActorReport, BatchHeader, Grant, RoundCommand, TransitionLayout, WeightsHeader, batch_kind,
    phase, report_kind,
};
use imitate_protocol::{Receiver, Role, Sender, Service, StopCause, WaitOutcome, Wire, WireError};
use tracing::{debug, info, warn};

use crate::rollout::{EpisodeRecord, Feed, Rollout, RolloutError, RolloutSettings};
use crate::weights::{HeldPolicy, WeightsError};

/// The actor's side of `transitions` for `plan`'s reader (the labellers, or the learner
/// itself on-policy), batches of up to `max_floats` floats.
pub fn rows_sender<S: Service>(
    wire: &Wire<S>,
    plan: &RunPlan,
    max_floats: usize,
) -> Result<Sender<S, [f32], BatchHeader>, WireError> {
    match plan.rows_to() {
        RowsTo::Labellers => wire.transitions_sender(max_floats),
        RowsTo::Learner => wire.on_policy_sender(max_floats),
    }
}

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
    /// Rows published: steps, and after each collected episode that ended its
    /// final-observation row.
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
    grants: Receiver<S, Grant, ()>,
    weights: Receiver<S, [u8], WeightsHeader>,
    transitions: Sender<S, [f32], BatchHeader>,
    reports: Sender<S, ActorReport, ()>,
    batch_rows: usize,
    /// Env slots: episodes run at once.
    slots: u32,
    /// Episodes it keeps claimed ahead: `actor.claim_ahead` waves of its slots.
    ahead: u32,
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
        grants: wire.grants_receiver()?,
        weights: wire.weights_receiver()?,
        transitions: rows_sender(wire, &config.plan(), config.actor.batch_rows * stride)?,
        reports: wire.reports_sender()?,
        batch_rows: config.actor.batch_rows,
        slots: config.actor.envs_per_actor as u32,
        ahead: (config.actor.envs_per_actor * config.actor.claim_ahead) as u32,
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
        let mut work: Option<Work> = None;
        // Grants that came before their command.
        let mut early: Vec<Grant> = Vec::new();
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
                        (last_seq, pending, work) = (cmd.seq, None, None);
                        continue;
                    }
                    _ if !needs_policy || self.held.version() >= cmd.weights_version => {
                        (last_seq, pending) = (cmd.seq, None);
                        self.summary.commands += 1;
                        take_grants(&self.grants, self.me(), None, &mut early)?;
                        work = Some(Work::new(cmd, self.slots, &mut early));
                    }
                    // Wait for the weights this command needs; the old one is over.
                    _ => work = None,
                }
            }
            let me = self.me();
            take_grants(&self.grants, me, work.as_mut(), &mut early)?;
            early.retain(|g| g.seq > last_seq || pending.is_some_and(|p| g.seq >= p.seq));
            if let Some(w) = &mut work {
                top_up(&self.reports, me, self.ahead, w)?;
                if w.unstarted() > 0 {
                    self.run_claims(w, &mut early)?;
                    continue;
                }
            }
            if self.wire.wait(Duration::from_millis(200)) == WaitOutcome::Stop {
                return Err(self.wire.stopped().into());
            }
        }
    }

    fn me(&self) -> Me {
        Me {
            index: self.index,
            incarnation: self.wire.incarnation(),
            weights_us: self.held.broadcast_us(),
        }
    }

    fn report(&self, cmd: &RoundCommand, kind: u32, rows: u64) -> Result<(), WireError> {
        self.reports.send(self.me().report(cmd, kind, rows, 0))?;
        Ok(())
    }

    /// Runs the claimed blocks of `work` (taking and asking for more as it goes) until
    /// none is left to start: each block's rows in batches of their own, one report per
    /// episode, then the block's end-of-block marker and its `DONE`.
    fn run_claims(&mut self, work: &mut Work, early: &mut Vec<Grant>) -> Result<(), ActorError> {
        let index = self.index;
        let cmd = work.cmd;
        let settings = rollout_settings(&cmd, self.rollout_actions);
        let stride = self.rollout.layout().stride();
        let mut feed = ClaimFeed {
            wire: self.wire,
            transitions: &self.transitions,
            reports: &self.reports,
            grants: &self.grants,
            me: self.me(),
            header: BatchHeader {
                kind: batch_kind::ROWS,
                actor: index,
                round: cmd.round,
                incarnation: self.wire.incarnation(),
                weights_version: if cmd.beta >= 1.0 {
                    0
                } else {
                    self.held.version()
                },
                ..Default::default()
            },
            layout: self.rollout.layout(),
            stride,
            batch_floats: stride * self.batch_rows,
            ahead: self.ahead,
            markers: matches!(cmd.phase, phase::COLLECT | phase::ROLLOUT),
            work,
            early,
            error: None,
            polls: 0,
            stopping: false,
            done: ActorSummary::default(),
        };
        let finished = self
            .rollout
            .run_from(&mut feed, settings, self.held.policy_mut(), self.expert)
            .map_err(|source| ActorError::Rollout {
                actor: index,
                source,
            })?;
        let (done, error, stopping) = (feed.done, feed.error, feed.stopping);
        let s = &mut self.summary;
        s.episodes += done.episodes;
        s.failed_episodes += done.failed_episodes;
        s.rows += done.rows;
        s.env_steps += done.env_steps;
        if let Some(e) = error {
            return Err(e.into());
        }
        if !finished || stopping {
            return Err(self.wire.stopped().into());
        }
        debug!(
            actor = index,
            seq = cmd.seq,
            phase = phase::name(cmd.phase),
            episodes = done.episodes,
            rows = done.rows,
            "claims done"
        );
        Ok(())
    }
}

/// Who is reporting: the actor's index and node, and its weights' broadcast latency.
#[derive(Debug, Clone, Copy)]
struct Me {
    index: u32,
    incarnation: u64,
    weights_us: u32,
}

impl Me {
    fn report(&self, cmd: &RoundCommand, kind: u32, rows: u64, claim: u32) -> ActorReport {
        ActorReport {
            seq: cmd.seq,
            rows,
            incarnation: self.incarnation,
            kind,
            actor: self.index,
            round: cmd.round,
            phase: cmd.phase,
            weights_us: self.weights_us,
            claim,
            ..Default::default()
        }
    }
}

/// One granted block this actor runs.
struct Claimed {
    grant: Grant,
    /// The next episode to start, and the end of the episodes still to start (moved to
    /// `next` when the claim is cancelled).
    next: u32,
    last: u32,
    ended: u32,
    rows: Vec<f32>,
    sent: u64,
    cancelled: bool,
}

impl Claimed {
    fn holds(&self, episode: u32) -> bool {
        (self.grant.first_episode..self.grant.first_episode + self.grant.episodes)
            .contains(&episode)
    }

    /// Every started episode ended and none is left to start.
    fn finished(&self) -> bool {
        self.next == self.last && self.ended == self.next - self.grant.first_episode
    }
}

/// The command an actor serves, its claims, and how many claims it asked for that the
/// learner has not answered yet.
struct Work {
    cmd: RoundCommand,
    claims: Vec<Claimed>,
    asked: u32,
}

impl Work {
    /// The work of `cmd`, with the grants that came before it (`early`); the learner
    /// grants every actor it knows [`RoundCommand::pre_grants`] blocks with the command,
    /// so they count as asked for.
    fn new(cmd: RoundCommand, slots: u32, early: &mut Vec<Grant>) -> Self {
        let mut work = Self {
            cmd,
            claims: Vec::new(),
            asked: cmd.pre_grants(slots),
        };
        // This command's grants are taken; a later command's wait for it; older ones go.
        for g in std::mem::take(early) {
            match g.seq.cmp(&cmd.seq) {
                std::cmp::Ordering::Equal => work.take(g),
                std::cmp::Ordering::Greater => early.push(g),
                std::cmp::Ordering::Less => {}
            }
        }
        work
    }

    /// Takes a grant of this command (a grant of no episodes cancels a claim: another
    /// actor did that block).
    fn take(&mut self, g: Grant) {
        if g.episodes == 0 {
            if let Some(c) = self.claims.iter_mut().find(|c| c.grant.claim == g.claim) {
                debug!(claim = g.claim, "claim cancelled");
                c.cancelled = true;
                c.last = c.next;
                c.rows.clear();
            }
            return;
        }
        self.asked = self.asked.saturating_sub(1);
        self.claims.push(Claimed {
            grant: g,
            next: g.first_episode,
            last: g.first_episode + g.episodes,
            ended: 0,
            rows: Vec::new(),
            sent: 0,
            cancelled: false,
        });
    }

    fn unstarted(&self) -> u32 {
        self.claims.iter().map(|c| c.last - c.next).sum()
    }
}

/// Takes the grants addressed to this actor: those of `work`'s command, and those of a
/// later command (it may come after its grants) into `early`.
fn take_grants<S: Service>(
    grants: &Receiver<S, Grant, ()>,
    me: Me,
    mut work: Option<&mut Work>,
    early: &mut Vec<Grant>,
) -> Result<(), WireError> {
    grants.drain(|g| {
        if g.incarnation != me.incarnation {
            return;
        }
        match work.as_deref_mut() {
            Some(w) if g.seq == w.cmd.seq => w.take(g),
            Some(w) if g.seq < w.cmd.seq => {}
            _ => early.push(g),
        }
    })?;
    Ok(())
}

/// Asks for blocks until the episodes granted but not started, and those asked for, are
/// `ahead` (every slot once more, or `actor.claim_ahead` times): the next blocks are
/// there before the slots free up.
fn top_up<S: Service>(
    reports: &Sender<S, ActorReport, ()>,
    me: Me,
    ahead: u32,
    work: &mut Work,
) -> Result<(), WireError> {
    let block = work.cmd.block.max(1);
    while work.unstarted() + work.asked * block < ahead && work.asked < MAX_ASKED {
        reports.send(me.report(&work.cmd, report_kind::CLAIM, 0, 0))?;
        work.asked += 1;
    }
    Ok(())
}

/// Most unanswered claims an actor holds (the learner answers when it has a block).
const MAX_ASKED: u32 = 64;

/// A rollout's episodes from an actor's claims: rows sorted into their claim's batches,
/// reports and markers sent as blocks finish, grants taken as they come.
struct ClaimFeed<'a, S: Service> {
    wire: &'a Wire<S>,
    transitions: &'a Sender<S, [f32], BatchHeader>,
    reports: &'a Sender<S, ActorReport, ()>,
    grants: &'a Receiver<S, Grant, ()>,
    me: Me,
    header: BatchHeader,
    layout: TransitionLayout,
    stride: usize,
    batch_floats: usize,
    /// Episodes kept claimed ahead ([`top_up`]).
    ahead: u32,
    /// Whether blocks end with an end-of-block marker on `transitions` (collection).
    markers: bool,
    work: &'a mut Work,
    early: &'a mut Vec<Grant>,
    error: Option<WireError>,
    polls: u32,
    stopping: bool,
    done: ActorSummary,
}

impl<S: Service> ClaimFeed<'_, S> {
    fn send(&mut self, header: BatchHeader, data: &[f32]) {
        if self.error.is_none()
            && let Err(e) = self.transitions.send(header, data)
        {
            self.error = Some(e);
        }
    }

    /// Publishes claim `i`'s buffered rows (all of them with `force`, else whole batches).
    fn flush(&mut self, i: usize, force: bool) {
        let c = &self.work.claims[i];
        if c.rows.is_empty() || (!force && c.rows.len() < self.batch_floats) {
            return;
        }
        let mut rows = std::mem::take(&mut self.work.claims[i].rows);
        let c = &self.work.claims[i];
        let header = BatchHeader {
            rows: (rows.len() / self.stride) as u32,
            claim: c.grant.claim,
            block: c.grant.block,
            ..self.header
        };
        self.send(header, &rows);
        self.work.claims[i].sent += header.rows as u64;
        rows.clear();
        self.work.claims[i].rows = rows;
    }

    /// Ends every finished claim: its last rows, its marker, its `DONE`.
    fn finish_claims(&mut self) {
        let mut i = 0;
        while i < self.work.claims.len() {
            if !self.work.claims[i].finished() {
                i += 1;
                continue;
            }
            if !self.work.claims[i].cancelled {
                self.flush(i, true);
                let c = &self.work.claims[i];
                let (claim, block, sent) = (c.grant.claim, c.grant.block, c.sent);
                if self.markers {
                    let marker = BatchHeader {
                        kind: batch_kind::END_OF_BLOCK,
                        claim,
                        block,
                        total_rows: sent,
                        ..self.header
                    };
                    self.send(marker, &[]);
                }
                let report = self
                    .me
                    .report(&self.work.cmd, report_kind::DONE, sent, claim);
                if self.error.is_none()
                    && let Err(e) = self.reports.send(report)
                {
                    self.error = Some(e);
                }
                self.done.rows += sent;
            }
            self.work.claims.remove(i);
        }
    }
}

impl<S: Service> Feed for ClaimFeed<'_, S> {
    fn next_episode(&mut self) -> Option<u32> {
        let c = self.work.claims.iter_mut().find(|c| c.next < c.last)?;
        c.next += 1;
        Some(c.next - 1)
    }

    fn ended(&mut self, rec: EpisodeRecord) {
        let Some(c) = self.work.claims.iter_mut().find(|c| c.holds(rec.episode)) else {
            return;
        };
        c.ended += 1;
        if c.cancelled {
            return;
        }
        let claim = c.grant.claim;
        self.done.episodes += 1;
        self.done.env_steps += rec.end.length as u64;
        if let Some(kind) = rec.error {
            self.done.failed_episodes += 1;
            warn!(
                actor = self.me.index,
                episode = rec.episode,
                ?kind,
                "episode failed"
            );
        }
        // Quietly: the block's DONE, sent after it, wakes the learner.
        let report = episode_report(&self.work.cmd, self.me, claim, &rec);
        if self.error.is_none()
            && let Err(e) = self.reports.send_quietly(report)
        {
            self.error = Some(e);
        }
    }

    fn step(&mut self, rows: &mut Vec<f32>) -> bool {
        for row in rows.chunks_exact(self.stride) {
            let j = self.layout.episode(row);
            if let Some(c) = self.work.claims.iter_mut().find(|c| c.holds(j))
                && !c.cancelled
            {
                c.rows.extend_from_slice(row);
            }
        }
        rows.clear();
        for i in 0..self.work.claims.len() {
            self.flush(i, false);
        }
        self.finish_claims();
        if self.error.is_none() {
            let fed = take_grants(self.grants, self.me, Some(self.work), self.early)
                .and_then(|()| top_up(self.reports, self.me, self.ahead, self.work));
            if let Err(e) = fed {
                self.error = Some(e);
            }
        }
        // The stop check may be a syscall: once per 32 steps.
        self.polls += 1;
        if self.polls.is_multiple_of(32) && self.wire.stop_requested() {
            self.stopping = true;
        }
        self.error.is_none() && !self.stopping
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
        final_obs: collect,
    }
}

/// The report of one finished (or failed) episode of claim `claim` of command `cmd`.
fn episode_report(cmd: &RoundCommand, me: Me, claim: u32, rec: &EpisodeRecord) -> ActorReport {
    ActorReport {
        kind: report_kind::EPISODE,
        episode: rec.episode,
        length: rec.end.length,
        success: rec.end.success as u32,
        clipped: rec.end.clipped,
        episode_return: rec.end.episode_return,
        final_distance: rec.end.final_distance,
        error: rec.error.map_or(0, |k| k as u32),
        blocked: rec.end.blocked as u32,
        ..me.report(cmd, report_kind::EPISODE, 0, claim)
    }
}
