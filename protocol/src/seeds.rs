//! Seeds and keys shared by every process of a run: episode `j` of a command gets the
//! same seed whichever actor runs it, so the data of a run does not depend on the actor
//! count, and the same key wherever it is labelled.

/// SplitMix64: a well-mixed 64-bit value from any input.
pub fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of episode `j` of a command whose seed is `base`.
pub fn episode_seed(base: u64, j: u32) -> u64 {
    splitmix(base ^ splitmix(j as u64 + 1))
}

/// Seed of a command of `phase` in `round` of a run with master seed `run_seed`.
pub fn command_seed(run_seed: u64, round: u32, phase: u32) -> u64 {
    splitmix(run_seed ^ ((round as u64) << 8) ^ phase as u64)
}

/// Seed of the evaluation episodes: the same set every round, so rounds are comparable.
pub fn eval_seed(run_seed: u64) -> u64 {
    splitmix(run_seed ^ 0xE7A1_0000_0000_0000)
}

/// The key of episode `episode` of DAgger round `round`, as actors and labellers both
/// compute it: an expert that makes one random choice per episode (the fork maze's route)
/// derives it from this key, so the actor executing the expert and the labeller
/// relabelling the same state agree.
pub fn episode_key(round: u32, episode: u32) -> u64 {
    ((round as u64) << 32) | episode as u64
}
