//! Claimed work, the learner's side: who is in the run ([`Roster`]) and which blocks of a
//! command are granted, done or free ([`Book`]).
//!
//! A command's episodes are cut into blocks of `block` episodes. Actors claim blocks as
//! their env slots need them; the learner grants free blocks, and when none is free and a
//! block has run much longer than the command's blocks usually take (a stopped or slow
//! actor), grants a backup copy of it to an idle actor. The first complete attempt of a
//! block is kept and every other is discarded (and cancelled), so a block done twice is
//! stored once. An actor that leaves or dies gives its unfinished blocks back; a labeller
//! that dies gives back every unfinished block of its partition (its rows in flight are
//! lost with it), and that partition is granted again once a labeller for it says hello.
//! Which actor ran a block never shows in the data: rows are sorted by (episode, step)
//! when the collection ends, and every episode's seed comes from its index.

use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

use imitate_protocol::messages::{
    ActorReport, BadBatch, BatchHeader, Grant, RoundCommand, batch_kind, check_rows,
};

use crate::dataset::RowAccounting;

/// How often the learner looks for peers whose node died.
pub const LIVENESS_PERIOD: Duration = Duration::from_millis(250);

/// How long the learner goes on without any actor, or without a labeller for one of its
/// partitions, before it gives up (hand-started roles that never came back).
pub const PEER_TIMEOUT: Duration = Duration::from_secs(60);

/// A backup of a block is granted once its attempt has run this many times the median
/// time of the command's finished blocks (and at least [`BACKUP_MIN`]).
const BACKUP_FACTOR: f64 = 3.0;
const BACKUP_MIN: Duration = Duration::from_millis(50);

/// A peer that left, found by [`Roster::check`] or said by a `BYE`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gone {
    Actor(u64),
    Labeller(u32),
}

/// A peer that came or went, as the learner tells its user (`actor-3 joined`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct PeerEvent {
    /// The peer's role name (`actor-3`, `expert-1`).
    pub name: String,
    pub change: PeerChange,
}

/// See [`PeerEvent`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PeerChange {
    Joined,
    Left,
    /// Its node is gone without a word.
    Died,
    /// A labeller of the same partition said hello: the old one is gone.
    Replaced,
}

impl PeerEvent {
    fn new(name: String, change: PeerChange) -> Self {
        Self { name, change }
    }
}

impl std::fmt::Display for PeerEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = match self.change {
            PeerChange::Joined => "joined",
            PeerChange::Left => "left",
            PeerChange::Died => "died",
            PeerChange::Replaced => "was replaced",
        };
        write!(f, "{} {what}", self.name)
    }
}

/// The roles of the run the learner knows, each by its node's incarnation.
#[derive(Debug)]
pub struct Roster {
    /// Live actors: incarnation -> index.
    pub actors: BTreeMap<u64, u32>,
    /// The labeller of each partition (none in a PPO run).
    pub labellers: Vec<Option<u64>>,
    /// Actors and labellers that left the run while it went on.
    pub left: u64,
    /// What the learner should tell its user (peers that came or went).
    pub events: Vec<PeerEvent>,
    checked: Instant,
    short_since: Option<Instant>,
    last_gone: Option<String>,
}

impl Roster {
    pub fn new(partitions: u32) -> Self {
        Self {
            actors: BTreeMap::new(),
            labellers: vec![None; partitions as usize],
            left: 0,
            events: Vec::new(),
            checked: Instant::now(),
            short_since: None,
            last_gone: None,
        }
    }

    /// An actor said hello (or claimed: a hello lost to a restart of the learner's
    /// subscription is no reason to refuse it work); true if it is new.
    pub fn actor(&mut self, index: u32, incarnation: u64, announce: bool) -> bool {
        let new = self.actors.insert(incarnation, index).is_none();
        if new && announce {
            self.events
                .push(PeerEvent::new(format!("actor-{index}"), PeerChange::Joined));
        }
        new
    }

    /// A labeller said hello; returns the partition's previous labeller if this one
    /// replaces it (that one is gone: its unfinished blocks must be given back).
    pub fn labeller(&mut self, h: &BatchHeader, announce: bool) -> Option<Gone> {
        let m = h.actor as usize;
        let slot = self.labellers.get_mut(m)?;
        let before = slot.replace(h.incarnation);
        match before {
            Some(old) if old != h.incarnation => {
                self.left += 1;
                self.events
                    .push(PeerEvent::new(labeller_name(h.actor), PeerChange::Replaced));
                Some(Gone::Labeller(h.actor))
            }
            None if announce => {
                self.events
                    .push(PeerEvent::new(labeller_name(h.actor), PeerChange::Joined));
                None
            }
            _ => None,
        }
    }

    /// An actor said it leaves.
    pub fn bye(&mut self, incarnation: u64) -> Option<Gone> {
        let index = self.actors.remove(&incarnation)?;
        self.left += 1;
        let name = format!("actor-{index}");
        self.events
            .push(PeerEvent::new(name.clone(), PeerChange::Left));
        self.last_gone = Some(name);
        Some(Gone::Actor(incarnation))
    }

    /// Every [`LIVENESS_PERIOD`]: the known peers whose node is no longer alive.
    pub fn check(&mut self, live: impl FnOnce() -> Vec<u64>) -> Vec<Gone> {
        if self.checked.elapsed() < LIVENESS_PERIOD {
            return Vec::new();
        }
        self.checked = Instant::now();
        let live = live();
        let mut gone = Vec::new();
        let dead: Vec<u64> = self
            .actors
            .keys()
            .copied()
            .filter(|i| !live.contains(i))
            .collect();
        for inc in dead {
            let index = self.actors.remove(&inc).unwrap_or_default();
            self.left += 1;
            let name = format!("actor-{index}");
            self.events
                .push(PeerEvent::new(name.clone(), PeerChange::Died));
            self.last_gone = Some(name);
            gone.push(Gone::Actor(inc));
        }
        for (m, slot) in self.labellers.iter_mut().enumerate() {
            if let Some(inc) = *slot
                && !live.contains(&inc)
            {
                *slot = None;
                self.left += 1;
                let name = labeller_name(m as u32);
                self.events
                    .push(PeerEvent::new(name.clone(), PeerChange::Died));
                self.last_gone = Some(name);
                gone.push(Gone::Labeller(m as u32));
            }
        }
        gone
    }

    /// What the run lacks to go on: no actor, or (when rows are labelled) a partition
    /// with no labeller. An error once that has lasted [`PEER_TIMEOUT`].
    pub fn short(&mut self, labelled: bool) -> Option<(String, Duration)> {
        let mut missing = Vec::new();
        if self.actors.is_empty() {
            missing.push("actor".to_owned());
        }
        if labelled {
            for (m, l) in self.labellers.iter().enumerate() {
                if l.is_none() {
                    missing.push(labeller_name(m as u32));
                }
            }
        }
        if missing.is_empty() {
            self.short_since = None;
            return None;
        }
        let since = *self.short_since.get_or_insert_with(Instant::now);
        let mut what = missing.join(", ");
        if let Some(g) = &self.last_gone {
            what.push_str(&format!(" (last to go: {g})"));
        }
        Some((what, since.elapsed()))
    }
}

/// The node name of labeller `m` (as [`imitate_protocol::Role::Labeller`] names it).
pub fn labeller_name(m: u32) -> String {
    imitate_protocol::Role::Labeller(m).name()
}

/// One actor's attempt at one block.
#[derive(Debug)]
pub struct Attempt {
    pub block: u32,
    pub incarnation: u64,
    started: Instant,
    /// Rows that arrived for it (labelled rows, or transition rows for PPO).
    pub rows: Vec<f32>,
    pub row_count: u64,
    /// Rows stamped with another weights version than the command named.
    pub stale: u64,
    /// Its episodes' reports.
    pub reports: Vec<ActorReport>,
    pub marker: Option<BatchHeader>,
    pub done: Option<ActorReport>,
    backed_up: bool,
}

/// The blocks of one command: free, granted, done.
#[derive(Debug)]
pub struct Book {
    pub cmd: RoundCommand,
    /// Whether an attempt is complete only with its end-of-block marker (rows come).
    markers: bool,
    /// Labeller partitions rows go through (0: none, the rows come directly).
    partitions: u32,
    free: VecDeque<u32>,
    done: Vec<bool>,
    remaining: u32,
    attempts: BTreeMap<u32, Attempt>,
    parked: VecDeque<u64>,
    durations: Vec<f64>,
    stride: usize,
    /// Leading numbers of every row that must be finite.
    finite: usize,
    /// Attempts dropped for a refused batch, to be cancelled at their actor.
    refused: Vec<Grant>,
    /// Refused batches of each block so far.
    refusals: BTreeMap<u32, u32>,
}

/// A refused batch ([`Book::batch`]): its block, how many of that block's batches were
/// refused so far, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refused {
    pub block: u32,
    pub times: u32,
    pub why: BadBatch,
}

impl Book {
    /// A book whose rows are `stride` numbers, the first `finite` of them finite.
    pub fn new(
        cmd: RoundCommand,
        markers: bool,
        partitions: u32,
        stride: usize,
        finite: usize,
    ) -> Self {
        assert!(finite <= stride && stride > 0);
        let blocks = cmd.blocks();
        Self {
            cmd,
            markers,
            partitions,
            free: (0..blocks).collect(),
            done: vec![false; blocks as usize],
            remaining: blocks,
            attempts: BTreeMap::new(),
            parked: VecDeque::new(),
            durations: Vec::new(),
            stride,
            finite,
            refused: Vec::new(),
            refusals: BTreeMap::new(),
        }
    }

    pub fn finished(&self) -> bool {
        self.remaining == 0
    }

    /// Blocks of the command still to be done, and attempts running.
    pub fn progress(&self) -> (u32, usize) {
        (self.remaining, self.attempts.len())
    }

    /// The actor of node `incarnation` asks for a block.
    pub fn claim(&mut self, incarnation: u64) {
        self.parked.push_back(incarnation);
    }

    /// A batch on `labelled` (or, for PPO, `transitions`): rows of a known attempt are
    /// kept with it (unless stamped with another weights version); rows of an attempt
    /// the book no longer has (given back, cancelled, another command's) are discarded.
    /// A batch of a known attempt whose payload is not its header's rows, or whose rows
    /// are not finite, drops that attempt (its block is done again, the attempt is
    /// cancelled at its actor by the next [`Book::complete`]) and is returned.
    pub fn batch(
        &mut self,
        h: &BatchHeader,
        data: &[f32],
        stamped: u64,
        acc: &mut RowAccounting,
    ) -> Option<Refused> {
        let Some(block) = self
            .attempts
            .get(&h.claim)
            .filter(|a| a.incarnation == h.incarnation)
            .map(|a| a.block)
        else {
            if h.kind == batch_kind::ROWS {
                acc.discarded += u64::from(h.rows);
            }
            return None;
        };
        if h.kind == batch_kind::ROWS
            && let Err(why) = check_rows(h.rows, data, self.stride, self.finite)
        {
            // The header's count is not trusted: the rows that came are what is discarded.
            acc.discarded += (data.len() / self.stride) as u64;
            self.drop_attempt(h.claim, acc);
            self.refused.push(Grant {
                seq: self.cmd.seq,
                incarnation: h.incarnation,
                claim: h.claim,
                block,
                first_episode: 0,
                episodes: 0,
            });
            let times = self.refusals.entry(block).or_default();
            *times += 1;
            return Some(Refused {
                block,
                times: *times,
                why,
            });
        }
        let a = self.attempts.get_mut(&h.claim)?;
        match h.kind {
            batch_kind::ROWS if h.weights_version != stamped => a.stale += u64::from(h.rows),
            batch_kind::ROWS => {
                a.rows.extend_from_slice(data);
                a.row_count += u64::from(h.rows);
            }
            batch_kind::END_OF_BLOCK => a.marker = Some(*h),
            _ => {}
        }
        None
    }

    /// An `EPISODE` or `DONE` report of this command.
    pub fn report(&mut self, r: &ActorReport) {
        let Some(a) = self
            .attempts
            .get_mut(&r.claim)
            .filter(|a| a.incarnation == r.incarnation)
        else {
            return;
        };
        match r.kind {
            imitate_protocol::messages::report_kind::DONE => a.done = Some(*r),
            _ => a.reports.push(*r),
        }
    }

    /// A peer is gone: an actor's attempts, or every attempt of a labeller's partition
    /// whose rows had not all come through, are dropped and their blocks freed again.
    pub fn lose(&mut self, gone: Gone, acc: &mut RowAccounting) {
        let partitions = self.partitions.max(1);
        let lost: Vec<u32> = self
            .attempts
            .iter()
            .filter(|(_, a)| match gone {
                Gone::Actor(inc) => a.incarnation == inc,
                Gone::Labeller(m) => {
                    self.partitions > 0 && a.block % partitions == m && a.marker.is_none()
                }
            })
            .map(|(&c, _)| c)
            .collect();
        for claim in lost {
            self.drop_attempt(claim, acc);
        }
        if let Gone::Actor(inc) = gone {
            self.parked.retain(|&p| p != inc);
        }
    }

    fn drop_attempt(&mut self, claim: u32, acc: &mut RowAccounting) {
        let Some(a) = self.attempts.remove(&claim) else {
            return;
        };
        acc.discarded += a.row_count + a.stale;
        let block = a.block;
        let others = self.attempts.values().any(|o| o.block == block);
        if !self.done[block as usize] && !others && !self.free.contains(&block) {
            // Back in block order: it goes out before any later block.
            let at = self.free.partition_point(|&b| b < block);
            self.free.insert(at, block);
        }
    }

    /// Attempts that are complete: the first of each block is returned (kept), any other
    /// is discarded; `cancel` receives the attempts made pointless by a kept one, and
    /// those dropped for a refused batch.
    pub fn complete(&mut self, acc: &mut RowAccounting, cancel: &mut Vec<Grant>) -> Vec<Attempt> {
        cancel.append(&mut self.refused);
        let ready: Vec<u32> = self
            .attempts
            .iter()
            .filter(|(_, a)| a.done.is_some() && (a.marker.is_some() || !self.markers))
            .map(|(&c, _)| c)
            .collect();
        let mut kept = Vec::new();
        for claim in ready {
            let Some(a) = self.attempts.remove(&claim) else {
                continue;
            };
            let b = a.block as usize;
            if self.done[b] {
                acc.discarded += a.row_count + a.stale;
                continue;
            }
            self.done[b] = true;
            self.remaining -= 1;
            self.durations.push(a.started.elapsed().as_secs_f64());
            let twins: Vec<u32> = self
                .attempts
                .iter()
                .filter(|(_, o)| o.block == a.block)
                .map(|(&c, _)| c)
                .collect();
            for c in twins {
                if let Some(o) = self.attempts.remove(&c) {
                    acc.discarded += o.row_count + o.stale;
                    cancel.push(Grant {
                        seq: self.cmd.seq,
                        incarnation: o.incarnation,
                        claim: c,
                        block: o.block,
                        first_episode: 0,
                        episodes: 0,
                    });
                }
            }
            kept.push(a);
        }
        kept
    }

    /// Grants for the parked claims that can have a block now: a free block whose
    /// partition has a labeller, else a backup of a block that runs too long. Claim ids
    /// come from `next_claim` (unique in the run).
    pub fn grants(&mut self, roster: &Roster, next_claim: &mut u32) -> Vec<Grant> {
        let mut out = Vec::new();
        let partitions = self.partitions;
        let labelled =
            |b: u32| partitions == 0 || roster.labellers[(b % partitions) as usize].is_some();
        let mut waiting = VecDeque::new();
        while let Some(inc) = self.parked.pop_front() {
            if !roster.actors.contains_key(&inc) {
                continue;
            }
            let free = self.free.iter().position(|&b| labelled(b));
            let block = match free {
                Some(i) => self.free.remove(i),
                None => self.backup_for(inc, &labelled),
            };
            let Some(block) = block else {
                waiting.push_back(inc);
                continue;
            };
            *next_claim += 1;
            let claim = *next_claim;
            let episodes = self.cmd.block_episodes(block);
            self.attempts.insert(
                claim,
                Attempt {
                    block,
                    incarnation: inc,
                    started: Instant::now(),
                    rows: Vec::new(),
                    row_count: 0,
                    stale: 0,
                    reports: Vec::new(),
                    marker: None,
                    done: None,
                    backed_up: free.is_none(),
                },
            );
            out.push(Grant {
                seq: self.cmd.seq,
                incarnation: inc,
                claim,
                block,
                first_episode: episodes.start,
                episodes: episodes.end - episodes.start,
            });
        }
        self.parked = waiting;
        out
    }

    /// A block to back up for the actor `inc`: the longest-running unfinished attempt of
    /// another actor, once it has run [`BACKUP_FACTOR`] times the median block.
    fn backup_for(&mut self, inc: u64, labelled: &impl Fn(u32) -> bool) -> Option<u32> {
        if self.durations.is_empty() {
            return None;
        }
        let mut d = self.durations.clone();
        d.sort_by(f64::total_cmp);
        let limit = Duration::from_secs_f64(d[d.len() / 2] * BACKUP_FACTOR).max(BACKUP_MIN);
        let (&claim, _) = self
            .attempts
            .iter()
            .filter(|(_, a)| {
                !a.backed_up
                    && a.incarnation != inc
                    && a.done.is_none()
                    && labelled(a.block)
                    && a.started.elapsed() > limit
            })
            .min_by_key(|(_, a)| a.started)?;
        let a = self.attempts.get_mut(&claim)?;
        a.backed_up = true;
        Some(a.block)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use imitate_protocol::messages::{phase, report_kind};

    fn command(episodes: u32, block: u32) -> RoundCommand {
        RoundCommand {
            seq: 7,
            phase: phase::COLLECT,
            episodes,
            block,
            ..Default::default()
        }
    }

    fn roster(actors: &[u64], partitions: u32) -> Roster {
        let mut r = Roster::new(partitions);
        for (i, &a) in actors.iter().enumerate() {
            r.actor(i as u32, a, false);
        }
        for m in 0..partitions {
            r.labeller(
                &BatchHeader {
                    kind: batch_kind::HELLO,
                    actor: m,
                    incarnation: 100 + u64::from(m),
                    ..Default::default()
                },
                false,
            );
        }
        r
    }

    /// The header of `rows` rows of grant `g`.
    fn rows_of(g: &Grant, rows: u32) -> BatchHeader {
        BatchHeader {
            kind: batch_kind::ROWS,
            claim: g.claim,
            block: g.block,
            incarnation: g.incarnation,
            rows,
            ..Default::default()
        }
    }

    fn finish(book: &mut Book, g: &Grant, rows: u32) {
        let h = rows_of(g, rows);
        let mut acc = RowAccounting::default();
        book.batch(&h, &vec![1.0; rows as usize], 0, &mut acc);
        book.batch(
            &BatchHeader {
                kind: batch_kind::END_OF_BLOCK,
                rows: 0,
                ..h
            },
            &[],
            0,
            &mut acc,
        );
        book.report(&ActorReport {
            seq: 7,
            kind: report_kind::DONE,
            claim: g.claim,
            incarnation: g.incarnation,
            rows: u64::from(rows),
            ..Default::default()
        });
    }

    #[test]
    fn blocks_cover_the_episodes_once() {
        let cmd = command(10, 4);
        assert_eq!(cmd.blocks(), 3);
        let all: Vec<u32> = (0..3).flat_map(|b| cmd.block_episodes(b)).collect();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
    }

    #[test]
    fn a_dead_actors_blocks_go_to_the_others_and_its_rows_are_discarded() {
        let r = roster(&[1, 2], 1);
        let mut book = Book::new(command(8, 2), true, 1, 1, 1);
        let mut next = 0;
        book.claim(1);
        book.claim(1);
        book.claim(2);
        let g = book.grants(&r, &mut next);
        assert_eq!(g.iter().map(|g| g.block).collect::<Vec<_>>(), [0, 1, 2]);
        let mut acc = RowAccounting::default();
        // Actor 1 sends part of block 0, then dies.
        book.batch(
            &BatchHeader {
                kind: batch_kind::ROWS,
                claim: g[0].claim,
                incarnation: 1,
                rows: 3,
                ..Default::default()
            },
            &[0.0; 3],
            0,
            &mut acc,
        );
        book.lose(Gone::Actor(1), &mut acc);
        assert_eq!(acc.discarded, 3);
        // Its blocks are free again, oldest first, ahead of block 3.
        book.claim(2);
        book.claim(2);
        book.claim(2);
        let again = book.grants(&r, &mut next);
        assert_eq!(again.iter().map(|g| g.block).collect::<Vec<_>>(), [0, 1, 3]);
        let mut cancel = Vec::new();
        for g in g[2..].iter().chain(&again) {
            finish(&mut book, g, 2);
        }
        let kept = book.complete(&mut acc, &mut cancel);
        assert_eq!(kept.len(), 4);
        assert!(book.finished() && cancel.is_empty());
        // Rows of the dead attempt that arrive late are discarded too.
        book.batch(
            &BatchHeader {
                kind: batch_kind::ROWS,
                claim: g[1].claim,
                incarnation: 1,
                rows: 2,
                ..Default::default()
            },
            &[0.0; 2],
            0,
            &mut acc,
        );
        assert_eq!(acc.discarded, 5);
    }

    /// A batch from another host is not trusted: a header counting more rows than its
    /// payload holds (which sliced past the payload's end and panicked the learner) or a
    /// NaN in a row drops the attempt, whose block is granted again, and is reported.
    #[test]
    fn a_malformed_or_non_finite_batch_is_refused_and_its_block_done_again() {
        let r = roster(&[1, 2], 0);
        // Rows of 3 numbers, the first 2 finite (the third may be NaN, as a transition
        // row's log-probability slot).
        let mut book = Book::new(command(4, 2), true, 0, 3, 2);
        let (mut next, mut acc) = (0, RowAccounting::default());
        let blocks = |g: &[Grant]| g.iter().map(|g| g.block).collect::<Vec<_>>();
        for a in [1, 2] {
            book.claim(a);
        }
        let g = book.grants(&r, &mut next);
        assert_eq!(blocks(&g), [0, 1]);
        let rows = rows_of;
        // One good row of block 0 first: it is discarded with its attempt.
        assert_eq!(
            book.batch(&rows(&g[0], 1), &[1.0, 2.0, f32::NAN], 0, &mut acc),
            None
        );
        let length = BadBatch::Length {
            rows: u32::MAX,
            numbers: 1,
        };
        let refused = |block, times, why| Some(Refused { block, times, why });
        assert_eq!(
            book.batch(&rows(&g[0], u32::MAX), &[1.0], 0, &mut acc),
            refused(0, 1, length)
        );
        assert_eq!(acc.discarded, 1, "the header's count is not trusted");
        let nan = [1.0, 2.0, 0.0, 1.0, f32::NAN, 0.0];
        let not_finite = BadBatch::NotFinite { row: 1 };
        assert_eq!(
            book.batch(&rows(&g[1], 2), &nan, 0, &mut acc),
            refused(1, 1, not_finite)
        );
        assert_eq!(acc.discarded, 3);
        // Both attempts are cancelled at their actors; their later rows are discarded,
        // unchecked.
        let mut cancel = Vec::new();
        assert!(book.complete(&mut acc, &mut cancel).is_empty());
        let cancelled: Vec<(u32, u64, u32)> = cancel
            .iter()
            .map(|c| (c.claim, c.incarnation, c.episodes))
            .collect();
        assert_eq!(cancelled, [(g[0].claim, 1, 0), (g[1].claim, 2, 0)]);
        assert_eq!(book.batch(&rows(&g[0], 7), &[], 0, &mut acc), None);
        assert_eq!(acc.discarded, 10);
        for a in [2, 2] {
            book.claim(a);
        }
        let again = book.grants(&r, &mut next);
        assert_eq!(blocks(&again), [0, 1]);
        // The same block refused again: counted per block.
        assert_eq!(
            book.batch(&rows(&again[0], 1), &[], 0, &mut acc),
            refused(
                0,
                2,
                BadBatch::Length {
                    rows: 1,
                    numbers: 0
                }
            )
        );
        assert_eq!(
            BadBatch::Length {
                rows: 5,
                numbers: 2
            }
            .to_string(),
            "its header counts 5 rows but its payload holds 2 numbers"
        );
    }

    #[test]
    fn a_block_done_twice_is_kept_once_and_its_twin_cancelled() {
        let r = roster(&[1, 2], 0);
        let mut book = Book::new(command(4, 2), true, 0, 1, 1);
        let mut next = 0;
        book.claim(1);
        book.claim(1);
        let first = book.grants(&r, &mut next);
        let mut acc = RowAccounting::default();
        let mut cancel = Vec::new();
        finish(&mut book, &first[0], 5);
        assert_eq!(book.complete(&mut acc, &mut cancel).len(), 1);
        // Block 1's attempt hangs: after 3x the median it is backed up by actor 2.
        book.claim(2);
        assert!(
            book.grants(&r, &mut next).is_empty(),
            "too early for a backup"
        );
        std::thread::sleep(BACKUP_MIN + Duration::from_millis(20));
        let backup = book.grants(&r, &mut next);
        assert_eq!((backup.len(), backup[0].block), (1, 1));
        finish(&mut book, &backup[0], 5);
        let kept = book.complete(&mut acc, &mut cancel);
        assert_eq!(kept.len(), 1);
        assert!(book.finished());
        assert_eq!(cancel.len(), 1);
        assert_eq!((cancel[0].claim, cancel[0].episodes), (first[1].claim, 0));
    }

    #[test]
    fn a_labellers_partition_waits_for_its_labeller() {
        let mut r = roster(&[1], 2);
        let mut book = Book::new(command(4, 1), true, 2, 1, 1);
        let mut next = 0;
        let mut acc = RowAccounting::default();
        let gone = r.check(|| vec![1, 100]);
        assert!(gone.is_empty(), "checked too soon after creation");
        r.checked -= LIVENESS_PERIOD;
        let gone = r.check(|| vec![1, 100]);
        assert_eq!(gone, [Gone::Labeller(1)]);
        book.lose(gone[0], &mut acc);
        for _ in 0..4 {
            book.claim(1);
        }
        let g = book.grants(&r, &mut next);
        assert_eq!(g.iter().map(|g| g.block).collect::<Vec<_>>(), [0, 2]);
        assert!(r.short(true).is_some());
        // A new expert-1 says hello: blocks 1 and 3 go out.
        r.labeller(
            &BatchHeader {
                kind: batch_kind::HELLO,
                actor: 1,
                incarnation: 300,
                ..Default::default()
            },
            true,
        );
        let g = book.grants(&r, &mut next);
        assert_eq!(g.iter().map(|g| g.block).collect::<Vec<_>>(), [1, 3]);
        assert!(r.short(true).is_none());
    }
}
