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

/// A hash of a tuple of words: SplitMix64 applied after each word is folded in, so the
/// order matters and no two short tuples of small numbers meet (XOR-folding them did:
/// `a ^ b` is symmetric and cancels).
pub fn combine(words: &[u64]) -> u64 {
    words
        .iter()
        .fold(0x243F_6A88_85A3_08D3, |h, &w| splitmix(h.wrapping_add(w)))
}

/// What a seed is for (the first word of its tuple), so seeds of different uses never meet.
/// Every seed of a run is derived here, from a domain and the numbers it depends on;
/// nothing derives one by hand (an XOR with a constant maps one use's seeds onto another's
/// whenever the inputs differ by that constant).
mod domain {
    pub const EPISODE: u64 = 1;
    pub const COMMAND: u64 = 2;
    pub const EVAL: u64 = 3;
    pub const TRAINER: u64 = 4;
    pub const PPO_MODEL: u64 = 5;
    pub const EPISODE_ACTIONS: u64 = 6;
    pub const ROUTE: u64 = 7;
    /// Every domain, for the test that they never meet.
    #[cfg(test)]
    pub const ALL: [u64; 7] = [
        EPISODE,
        COMMAND,
        EVAL,
        TRAINER,
        PPO_MODEL,
        EPISODE_ACTIONS,
        ROUTE,
    ];
}

/// Seed of episode `j` of a command whose seed is `base`.
pub fn episode_seed(base: u64, j: u32) -> u64 {
    combine(&[domain::EPISODE, base, j as u64])
}

/// Seed of a command of `phase` in `round` of a run with master seed `run_seed`.
pub fn command_seed(run_seed: u64, round: u32, phase: u32) -> u64 {
    combine(&[domain::COMMAND, run_seed, round as u64, phase as u64])
}

/// Seed of the evaluation episodes: the same set every round, so rounds are comparable.
pub fn eval_seed(run_seed: u64) -> u64 {
    combine(&[domain::EVAL, run_seed])
}

/// Seed of the supervised trainer of a run (BC and DAgger): its initial weights and its
/// minibatch draws.
pub fn trainer_seed(run_seed: u64) -> u64 {
    combine(&[domain::TRAINER, run_seed])
}

/// Seed of a PPO run's model: its initial weights (policy and value network) and its
/// minibatch permutations.
pub fn ppo_seed(run_seed: u64) -> u64 {
    combine(&[domain::PPO_MODEL, run_seed])
}

/// Seed of the RNG an actor draws an episode's actions from (exploration noise, sampled
/// actions, beta's coin, a diffusion policy's sampler), given the episode's seed `episode`
/// (which the env's reset draws from itself).
pub fn episode_actions_seed(episode: u64) -> u64 {
    combine(&[domain::EPISODE_ACTIONS, episode])
}

/// The coin an expert that picks one of several equally good routes per episode throws,
/// from the episode's key ([`episode_key`]).
pub fn route_coin(key: u64) -> u64 {
    combine(&[domain::ROUTE, key])
}

/// The key of episode `episode` of DAgger round `round`, as actors and labellers both
/// compute it: an expert that makes one random choice per episode (the fork maze's route)
/// derives it from this key, so the actor executing the expert and the labeller
/// relabelling the same state agree.
pub fn episode_key(round: u32, episode: u32) -> u64 {
    ((round as u64) << 32) | episode as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    /// No two domains give the same value for any input of a wide range, and each
    /// derivation is the one of its domain: the streams of different uses never meet.
    #[test]
    fn every_domain_gives_its_own_stream() {
        type Derivation = (u64, fn(u64) -> u64);
        let derived: [Derivation; 5] = [
            (domain::EVAL, eval_seed),
            (domain::TRAINER, trainer_seed),
            (domain::PPO_MODEL, ppo_seed),
            (domain::EPISODE_ACTIONS, episode_actions_seed),
            (domain::ROUTE, route_coin),
        ];
        for (d, f) in derived {
            assert_eq!(f(12345), combine(&[d, 12345]), "domain {d}");
        }
        let mut seen: HashMap<u64, (u64, u64)> = HashMap::new();
        for &d in &domain::ALL {
            for x in 0..20_000u64 {
                if let Some(other) = seen.insert(combine(&[d, x]), (d, x)) {
                    panic!("domain {d} input {x} meets {other:?}");
                }
            }
        }
        // The hand-made derivations this replaced did meet: `s ^ 0x7EA1` is another
        // run's `s' ^ 0x9907` whenever s' = s ^ 0x7EA1 ^ 0x9907.
        let s = 7u64;
        assert_eq!(s ^ 0x7EA1, (s ^ 0x7EA1 ^ 0x9907) ^ 0x9907);
        assert_ne!(trainer_seed(s), ppo_seed(s ^ 0x7EA1 ^ 0x9907));
    }

    /// Every (run seed, round, episode) of a wide range gets its own episode seed, for
    /// collection and evaluation alike: no run replays another's episodes.
    #[test]
    fn no_two_episodes_of_a_wide_range_share_a_seed() {
        let mut seen: HashMap<u64, (u64, u32, u32, u32)> = HashMap::new();
        for run in 0..48u64 {
            let mut add = |seed: u64, what: (u64, u32, u32, u32)| {
                if let Some(other) = seen.insert(seed, what) {
                    panic!("{what:?} and {other:?} share episode seed {seed:#x}");
                }
            };
            for round in 0..24u32 {
                let c = command_seed(run, round, crate::messages::phase::COLLECT);
                for j in 0..300u32 {
                    add(episode_seed(c, j), (run, round, j, 1));
                }
            }
            let e = eval_seed(run);
            for j in 0..300u32 {
                add(episode_seed(e, j), (run, 0, j, 2));
            }
        }
    }
}
