//! Headers, fixed messages and row layouts. Everything here is `#[repr(C)]` plain data
//! that travels through shared memory without serialisation.
//!
//! Rows are `f32` slices. Integer fields of a row (flags, episode, step) are stored as
//! the bit patterns of `u32`s (`f32::from_bits`), never as converted numbers, so they
//! survive exactly; nothing does arithmetic on them in float form.

use iceoryx2::prelude::ZeroCopySend;

/// What a batch on `transitions` or `labelled` is.
pub mod batch_kind {
    /// `rows` rows of claim `claim` follow.
    pub const ROWS: u32 = 0;
    /// The source has sent every row of claim `claim`; `total_rows` and `dropped` count
    /// them.
    pub const END_OF_BLOCK: u32 = 1;
    /// The source is connected and ready (no rows). A labeller's hello names its
    /// partition in `actor` and its node in `incarnation`.
    pub const HELLO: u32 = 2;
}

/// Header of a batch of rows.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.BatchHeader.v2")]
pub struct BatchHeader {
    /// One of [`batch_kind`].
    pub kind: u32,
    /// The actor index the rows came from (labelled rows keep it).
    pub actor: u32,
    pub round: u32,
    /// Rows in this batch.
    pub rows: u32,
    /// The claim ([`Grant::claim`]) the rows were produced for (0: none).
    pub claim: u32,
    /// The block of episodes that claim covers (labellers partition rows by it).
    pub block: u32,
    /// The sending node's incarnation ([`crate::Wire::incarnation`]).
    pub incarnation: u64,
    /// Version of the weights that acted (0: none, the expert acted).
    pub weights_version: u64,
    /// For `END_OF_BLOCK`: rows the source sent for the claim.
    pub total_rows: u64,
    /// For `END_OF_BLOCK` from a labeller: rows of the claim it dropped.
    pub dropped: u64,
}

/// Header of a weights message; the payload is a whole safetensors checkpoint.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.WeightsHeader.v2")]
pub struct WeightsHeader {
    pub version: u64,
    pub round: u32,
    pub bytes: u32,
    /// [`monotonic_ns`] when the learner sent it (0: not stamped): actors measure the
    /// broadcast's latency against it.
    pub published_ns: u64,
}

/// Nanoseconds on the host's monotonic clock (`CLOCK_MONOTONIC`, one clock for every
/// process of the host), for latencies measured from one process to another; 0 where the
/// clock cannot be read.
pub fn monotonic_ns() -> u64 {
    use iceoryx2_bb_posix::clock::{ClockType, Time};
    Time::now_with_clock(ClockType::Monotonic).map_or(0, |t| {
        t.seconds() * 1_000_000_000 + u64::from(t.nanoseconds())
    })
}

/// Microseconds from `since_ns` ([`monotonic_ns`]) to now, saturating at
/// [`UNKNOWN_US`] - 1; [`UNKNOWN_US`] when `since_ns` is 0 (not stamped).
pub fn micros_since(since_ns: u64) -> u32 {
    if since_ns == 0 {
        return UNKNOWN_US;
    }
    let us = monotonic_ns().saturating_sub(since_ns) / 1000;
    us.min(u64::from(UNKNOWN_US - 1)) as u32
}

/// A latency in microseconds that was not measured.
pub const UNKNOWN_US: u32 = u32::MAX;

/// What the learner asks for.
pub mod phase {
    /// Nothing to do yet.
    pub const IDLE: u32 = 0;
    /// Collect `episodes` episodes (claimed by the actors in blocks), label every
    /// visited state.
    pub const COLLECT: u32 = 1;
    /// Run `episodes` evaluation episodes with the deterministic policy.
    pub const EVALUATE: u32 = 2;
    /// The run is over: exit cleanly.
    pub const STOP: u32 = 3;
    /// On-policy collection (PPO): `episodes` episodes with actions sampled from the
    /// policy, each row carrying the action's log-probability, a truncated episode
    /// followed by a [`super::row_flags::FINAL_OBS`] row; the rows go to the learner
    /// directly (no expert labels them).
    pub const ROLLOUT: u32 = 4;

    pub fn name(p: u32) -> &'static str {
        match p {
            IDLE => "idle",
            COLLECT => "collect",
            EVALUATE => "evaluate",
            STOP => "stop",
            ROLLOUT => "rollout",
            _ => "unknown",
        }
    }
}

/// The learner's current instruction; `seq` grows with every new command.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.RoundCommand.v2")]
pub struct RoundCommand {
    pub seq: u64,
    /// Weights every actor must hold before acting with the policy (0: expert only).
    pub weights_version: u64,
    /// Seed for this command's episodes (episode `j` uses a seed derived from it and `j`).
    pub seed: u64,
    /// One of [`phase`].
    pub phase: u32,
    pub round: u32,
    /// Probability of executing the expert's action (DAgger's beta).
    pub beta: f32,
    /// Episodes in all, handed out in blocks of `block` episodes: actors claim blocks
    /// (a [`report_kind::CLAIM`]) and the learner grants them ([`Grant`]).
    pub episodes: u32,
    pub block: u32,
    pub _reserved: u32,
}

impl RoundCommand {
    /// Blocks of this command.
    pub fn blocks(&self) -> u32 {
        self.episodes.div_ceil(self.block.max(1))
    }

    /// Claims the learner makes for each actor it knows when it sends the command (and
    /// for an actor that says hello while it runs), so no actor waits for the answer to
    /// its first claim: enough blocks to fill `slots` env slots once. An actor counts them
    /// as claims it has made.
    pub fn pre_grants(&self, slots: u32) -> u32 {
        slots.div_ceil(self.block.max(1))
    }

    /// The episodes of block `b`.
    pub fn block_episodes(&self, b: u32) -> std::ops::Range<u32> {
        let n = self.block.max(1);
        (b * n).min(self.episodes)..((b + 1) * n).min(self.episodes)
    }
}

/// The learner's answer to a claim: block `block` of command `seq`, for the actor of
/// node `incarnation`, under claim id `claim` (unique in the run). A grant of no
/// episodes (`episodes == 0`) cancels claim `claim`: the block was done by another
/// actor, so its rows are no longer wanted.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.Grant.v1")]
pub struct Grant {
    pub seq: u64,
    pub incarnation: u64,
    pub claim: u32,
    pub block: u32,
    pub first_episode: u32,
    pub episodes: u32,
}

/// What an [`ActorReport`] says.
pub mod report_kind {
    /// The actor is connected and ready.
    pub const HELLO: u32 = 0;
    /// One episode of claim `claim` ended.
    pub const EPISODE: u32 = 1;
    /// The actor finished claim `claim` of command `seq` (`rows` rows published), and
    /// asks for another block.
    pub const DONE: u32 = 2;
    /// The actor is leaving (after `STOP`, or on a signal); its unfinished claims go
    /// back to the learner.
    pub const BYE: u32 = 3;
    /// The actor asks for a block of command `seq`.
    pub const CLAIM: u32 = 4;
}

/// Episode statistics and status from actors.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.ActorReport.v3")]
pub struct ActorReport {
    /// The command this report answers.
    pub seq: u64,
    /// For `DONE` after `COLLECT`: rows published.
    pub rows: u64,
    /// The actor's node ([`crate::Wire::incarnation`]): a restarted actor is another one.
    pub incarnation: u64,
    /// One of [`report_kind`].
    pub kind: u32,
    pub actor: u32,
    pub round: u32,
    pub phase: u32,
    pub episode: u32,
    pub length: u32,
    /// 1 when the final distance was within the env's success radius.
    pub success: u32,
    /// Action components clipped in the episode.
    pub clipped: u32,
    pub episode_return: f32,
    pub final_distance: f32,
    /// For `EPISODE`: 0, or why it stopped early (1 non-finite action, 2 non-finite state,
    /// 3 other env error).
    pub error: u32,
    /// For `EPISODE`: 1 when the episode ended blocked (the env's `info.blocked`: against
    /// an obstacle, or for pointmaze-fork between the routes).
    pub blocked: u32,
    /// Microseconds from the learner sending the weights this actor holds to the actor
    /// holding them ([`UNKNOWN_US`]: none held, or not stamped).
    pub weights_us: u32,
    /// For `EPISODE` and `DONE`: the claim the episode belongs to.
    pub claim: u32,
}

/// Flags of a transition row.
pub mod row_flags {
    pub const TERMINATED: u32 = 1;
    pub const TRUNCATED: u32 = 2;
    /// The executed action was the expert's (beta mixing).
    pub const EXPERT_ACTED: u32 = 4;
    /// Not a step: the observation an episode ended in (its step is the episode's
    /// length). [`super::phase::ROLLOUT`] sends one after a truncated episode (for
    /// bootstrapping its value), [`super::phase::COLLECT`] after every episode that ended
    /// (terminated or truncated; not one an env error stopped), for the dataset's
    /// episodes (Minari's observations are one longer than its actions).
    pub const FINAL_OBS: u32 = 8;
}

/// Layout of a transition row: obs, executed action, reward, flags, episode, step, and
/// the log-probability of the action (on-policy rollouts; NaN otherwise).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransitionLayout {
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl TransitionLayout {
    pub fn stride(&self) -> usize {
        self.obs_dim + self.act_dim + 5
    }

    /// The log-probability column (written after [`TransitionLayout::write`]).
    pub fn logp(&self, row: &[f32]) -> f32 {
        row[self.obs_dim + self.act_dim + 4]
    }

    pub fn set_logp(&self, row: &mut [f32], logp: f32) {
        row[self.obs_dim + self.act_dim + 4] = logp;
    }

    #[allow(clippy::too_many_arguments)]
    pub fn write(
        &self,
        row: &mut [f32],
        obs: &[f32],
        action: &[f32],
        reward: f32,
        flags: u32,
        episode: u32,
        step: u32,
    ) {
        let (o, a) = (self.obs_dim, self.act_dim);
        row[..o].copy_from_slice(obs);
        row[o..o + a].copy_from_slice(action);
        row[o + a] = reward;
        row[o + a + 1] = f32::from_bits(flags);
        row[o + a + 2] = f32::from_bits(episode);
        row[o + a + 3] = f32::from_bits(step);
        row[o + a + 4] = f32::NAN;
    }

    pub fn obs<'a>(&self, row: &'a [f32]) -> &'a [f32] {
        &row[..self.obs_dim]
    }

    pub fn action<'a>(&self, row: &'a [f32]) -> &'a [f32] {
        &row[self.obs_dim..self.obs_dim + self.act_dim]
    }

    pub fn reward(&self, row: &[f32]) -> f32 {
        row[self.obs_dim + self.act_dim]
    }

    pub fn flags(&self, row: &[f32]) -> u32 {
        row[self.obs_dim + self.act_dim + 1].to_bits()
    }

    pub fn episode(&self, row: &[f32]) -> u32 {
        row[self.obs_dim + self.act_dim + 2].to_bits()
    }

    pub fn step(&self, row: &[f32]) -> u32 {
        row[self.obs_dim + self.act_dim + 3].to_bits()
    }
}

/// Layout of a labelled row: obs, expert action, the step's reward and [`row_flags`] (as
/// the actor sent them), episode, step. A [`row_flags::FINAL_OBS`] row is not a step: it
/// holds the observation its episode ended in, passed through unlabelled (label zeros).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LabelledLayout {
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl LabelledLayout {
    pub fn stride(&self) -> usize {
        self.obs_dim + self.act_dim + 4
    }

    #[allow(clippy::too_many_arguments)]
    pub fn write(
        &self,
        row: &mut [f32],
        obs: &[f32],
        label: &[f32],
        reward: f32,
        flags: u32,
        episode: u32,
        step: u32,
    ) {
        let (o, a) = (self.obs_dim, self.act_dim);
        row[..o].copy_from_slice(obs);
        row[o..o + a].copy_from_slice(label);
        row[o + a] = reward;
        row[o + a + 1] = f32::from_bits(flags);
        row[o + a + 2] = f32::from_bits(episode);
        row[o + a + 3] = f32::from_bits(step);
    }

    pub fn obs<'a>(&self, row: &'a [f32]) -> &'a [f32] {
        &row[..self.obs_dim]
    }

    pub fn label<'a>(&self, row: &'a [f32]) -> &'a [f32] {
        &row[self.obs_dim..self.obs_dim + self.act_dim]
    }

    pub fn reward(&self, row: &[f32]) -> f32 {
        row[self.obs_dim + self.act_dim]
    }

    pub fn flags(&self, row: &[f32]) -> u32 {
        row[self.obs_dim + self.act_dim + 1].to_bits()
    }

    pub fn episode(&self, row: &[f32]) -> u32 {
        row[self.obs_dim + self.act_dim + 2].to_bits()
    }

    pub fn step(&self, row: &[f32]) -> u32 {
        row[self.obs_dim + self.act_dim + 3].to_bits()
    }
}

/// Most nodes one vouch names (every actor of a run, and the other roles).
pub const MAX_VOUCHED: usize = crate::MAX_ACTORS + 16;

/// One remote node a bridge vouches for: its incarnation and its node name.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.Vouched.v1")]
pub struct Vouched {
    pub incarnation: u64,
    /// The node name, UTF-8, zero-padded.
    pub name: [u8; 24],
}

impl Vouched {
    pub fn new(incarnation: u64, name: &str) -> Self {
        let mut n = [0u8; 24];
        let b = name.as_bytes();
        let len = b.len().min(24);
        n[..len].copy_from_slice(&b[..len]);
        Self {
            incarnation,
            name: n,
        }
    }

    pub fn name(&self) -> &str {
        let len = self.name.iter().position(|&b| b == 0).unwrap_or(24);
        std::str::from_utf8(&self.name[..len]).unwrap_or("")
    }
}

/// What a host's bridge publishes on `peers`: the live nodes of the other hosts of the
/// run. While the bridge's own node lives, [`crate::Wire::live_incarnations`] and
/// [`crate::Wire::live_peers`] count these nodes as live; once it is gone, none of them.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("imitate.Vouch.v1")]
pub struct Vouch {
    pub count: u32,
    pub _reserved: u32,
    pub entries: [Vouched; MAX_VOUCHED],
}

impl Default for Vouch {
    fn default() -> Self {
        Self {
            count: 0,
            _reserved: 0,
            entries: [Vouched::default(); MAX_VOUCHED],
        }
    }
}

impl Vouch {
    /// At most [`MAX_VOUCHED`] of `nodes` (the rest are left out: a run has no more).
    pub fn of(nodes: impl IntoIterator<Item = Vouched>) -> Self {
        let mut v = Self::default();
        for n in nodes.into_iter().take(MAX_VOUCHED) {
            v.entries[v.count as usize] = n;
            v.count += 1;
        }
        v
    }

    pub fn nodes(&self) -> &[Vouched] {
        &self.entries[..(self.count as usize).min(MAX_VOUCHED)]
    }
}

/// A message that crosses between hosts as its own bytes (`#[repr(C)]`, no padding,
/// every bit pattern a valid value), so the bridge needs no serialisation.
///
/// # Safety
/// Implement only for `#[repr(C)]` types of integer and float fields without padding.
pub unsafe trait Plain: Copy + Default + 'static {}

// SAFETY: each is #[repr(C)] of u32/u64/f32 fields whose sizes add up to the type's size
// (checked below), so there is no padding and every bit pattern is valid.
unsafe impl Plain for BatchHeader {}
unsafe impl Plain for WeightsHeader {}
unsafe impl Plain for RoundCommand {}
unsafe impl Plain for Grant {}
unsafe impl Plain for ActorReport {}

const _: () = {
    assert!(std::mem::size_of::<BatchHeader>() == 6 * 4 + 4 * 8);
    assert!(std::mem::size_of::<WeightsHeader>() == 8 + 4 + 4 + 8);
    assert!(std::mem::size_of::<RoundCommand>() == 3 * 8 + 6 * 4);
    assert!(std::mem::size_of::<Grant>() == 2 * 8 + 4 * 4);
    assert!(std::mem::size_of::<ActorReport>() == 3 * 8 + 14 * 4);
};

/// The bytes of `v`, as they lie in memory.
pub fn plain_bytes<T: Plain>(v: &T) -> &[u8] {
    // SAFETY: T is Plain: no padding, so every byte is initialised.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// A `T` read from the front of `bytes`; `None` when `bytes` is too short.
pub fn plain_from<T: Plain>(bytes: &[u8]) -> Option<T> {
    if bytes.len() < std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: long enough (checked); T is Plain, so any bytes are a valid T; unaligned read.
    Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) })
}

/// Why a batch of rows is refused rather than kept or forwarded (it may come from another
/// host, past a bridge: nothing in it is trusted).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BadBatch {
    /// The payload does not hold the rows the header counts.
    Length { rows: u32, numbers: usize },
    /// A row has a NaN or infinity where the layout holds only finite numbers (its
    /// observation and its action or label).
    NotFinite { row: usize },
}

impl std::fmt::Display for BadBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BadBatch::Length { rows, numbers } => write!(
                f,
                "its header counts {rows} rows but its payload holds {numbers} numbers"
            ),
            BadBatch::NotFinite { row } => write!(f, "its row {row} is not finite"),
        }
    }
}

/// Whether `data` is `rows` rows of `stride` numbers whose first `finite` are finite.
pub fn check_rows(rows: u32, data: &[f32], stride: usize, finite: usize) -> Result<(), BadBatch> {
    if stride == 0 || (rows as usize).checked_mul(stride) != Some(data.len()) {
        return Err(BadBatch::Length {
            rows,
            numbers: data.len(),
        });
    }
    let finite = finite.min(stride);
    match data
        .chunks_exact(stride)
        .position(|r| r[..finite].iter().any(|v| !v.is_finite()))
    {
        Some(row) => Err(BadBatch::NotFinite { row }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows from another host are checked against the layout before anything slices
    /// them: a header's count that the payload does not hold (however large), a stride of
    /// zero, a NaN or infinity in the checked part of a row (not in the rest).
    #[test]
    fn rows_are_checked_against_their_header_and_layout() {
        let rows = [1.0, 2.0, f32::NAN, 3.0, 4.0, f32::NAN];
        assert_eq!(check_rows(2, &rows, 3, 2), Ok(()));
        assert_eq!(check_rows(0, &[], 3, 2), Ok(()));
        let length = |rows, numbers| Err(BadBatch::Length { rows, numbers });
        assert_eq!(check_rows(3, &rows, 3, 2), length(3, 6));
        assert_eq!(check_rows(u32::MAX, &rows, 3, 2), length(u32::MAX, 6));
        assert_eq!(check_rows(1, &rows[..4], 3, 2), length(1, 4));
        assert_eq!(check_rows(2, &rows, 0, 0), length(2, 6));
        assert_eq!(
            check_rows(2, &rows, 3, 3),
            Err(BadBatch::NotFinite { row: 0 })
        );
        let inf = [1.0, 2.0, 0.0, f32::INFINITY, 4.0, 0.0];
        assert_eq!(
            check_rows(2, &inf, 3, 2),
            Err(BadBatch::NotFinite { row: 1 })
        );
    }

    #[test]
    fn integer_fields_survive_exactly() {
        let l = TransitionLayout {
            obs_dim: 2,
            act_dim: 1,
        };
        let mut row = vec![0.0; l.stride()];
        // Bit patterns that are NaN or subnormal as floats must still come back unchanged.
        let (flags, episode, step) = (row_flags::TRUNCATED, 0x7fc0_0001, 3);
        l.write(&mut row, &[1.0, 2.0], &[0.5], -1.5, flags, episode, step);
        assert_eq!(l.obs(&row), &[1.0, 2.0]);
        assert_eq!(l.action(&row), &[0.5]);
        assert_eq!(l.reward(&row), -1.5);
        assert!(l.logp(&row).is_nan());
        l.set_logp(&mut row, -0.25);
        assert_eq!(l.logp(&row), -0.25);
        assert_eq!(
            (l.flags(&row), l.episode(&row), l.step(&row)),
            (flags, episode, step)
        );
    }

    #[test]
    fn plain_messages_cross_as_their_bytes() {
        let r = ActorReport {
            seq: 7,
            incarnation: 0xdead_beef_0123_4567,
            kind: report_kind::DONE,
            episode_return: -1.25,
            claim: 9,
            ..Default::default()
        };
        let bytes = plain_bytes(&r).to_vec();
        assert_eq!(bytes.len(), std::mem::size_of::<ActorReport>());
        assert_eq!(plain_from::<ActorReport>(&bytes), Some(r));
        assert_eq!(plain_from::<ActorReport>(&bytes[1..]), None);
        let v = Vouch::of([Vouched::new(3, "actor-100"), Vouched::new(4, "learner")]);
        assert_eq!(v.nodes().len(), 2);
        assert_eq!(v.nodes()[0].name(), "actor-100");
        assert_eq!(
            Vouched::new(1, "a-name-longer-than-24-bytes!").name().len(),
            24
        );
    }
}
