//! K envs of one kind stepped together over flat, row-major buffers.

use crate::{Env, EnvError, EnvSpec, StepOutcome};

/// How an episode ended, reported when a slot finishes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeEnd {
    pub seed: u64,
    pub episode_return: f32,
    pub length: u32,
    pub final_distance: f32,
    pub success: bool,
    /// Action components clipped over the episode.
    pub clipped: u32,
    /// The last step's `info.blocked`.
    pub blocked: bool,
}

struct Slot {
    env: Box<dyn Env>,
    running: bool,
    seed: u64,
    ret: f32,
    len: u32,
    clipped: u32,
}

/// K envs with one observation buffer `[K * obs_dim]`. Slots are reset one by one (the
/// caller owns the seeds); `step` advances every running slot and reports the outcome and,
/// when a slot's episode ends, an [`EpisodeEnd`]. A finished slot keeps its final
/// observation until it is reset.
pub struct VecEnv {
    spec: EnvSpec,
    slots: Vec<Slot>,
    obs: Vec<f32>,
    outcomes: Vec<Option<StepOutcome>>,
    ends: Vec<Option<EpisodeEnd>>,
}

impl VecEnv {
    pub fn new(id: &str, k: usize) -> Result<Self, EnvError> {
        let spec = crate::spec(id)?;
        let slots = (0..k)
            .map(|_| {
                Ok(Slot {
                    env: crate::make(id)?,
                    running: false,
                    seed: 0,
                    ret: 0.0,
                    len: 0,
                    clipped: 0,
                })
            })
            .collect::<Result<Vec<_>, EnvError>>()?;
        Ok(Self {
            obs: vec![0.0; k * spec.obs_dim],
            outcomes: vec![None; k],
            ends: vec![None; k],
            spec,
            slots,
        })
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Current observations, `[K * obs_dim]`.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    pub fn slot_obs(&self, i: usize) -> &[f32] {
        let d = self.spec.obs_dim;
        &self.obs[i * d..(i + 1) * d]
    }

    pub fn running(&self, i: usize) -> bool {
        self.slots[i].running
    }

    pub fn any_running(&self) -> bool {
        self.slots.iter().any(|s| s.running)
    }

    /// Steps taken so far in slot `i`'s episode.
    pub fn episode_step(&self, i: usize) -> u32 {
        self.slots[i].len
    }

    /// Starts an episode in slot `i`; a failed reset (a Python env that raised) leaves it
    /// idle.
    pub fn reset_slot(&mut self, i: usize, seed: u64) -> Result<(), EnvError> {
        let d = self.spec.obs_dim;
        let slot = &mut self.slots[i];
        slot.running = false;
        let obs = &mut self.obs[i * d..(i + 1) * d];
        slot.env.try_reset(seed, obs)?;
        // A first observation that is not finite is an error, as a step's is (an env of
        // another crate or from Python may not check it).
        if !obs.iter().all(|x| x.is_finite()) {
            return Err(EnvError::NonFiniteReset { env: self.spec.id });
        }
        slot.running = true;
        slot.seed = seed;
        slot.ret = 0.0;
        slot.len = 0;
        slot.clipped = 0;
        Ok(())
    }

    /// Stops slot `i` without reporting an episode end (e.g. after an error).
    pub fn abandon_slot(&mut self, i: usize) {
        self.slots[i].running = false;
    }

    /// Advances every running slot with its row of `actions` (`[K * act_dim]`; rows of
    /// idle slots are ignored). Per-slot outcomes and episode ends are then read with
    /// [`VecEnv::outcome`] and [`VecEnv::episode_end`]. The first error stops that slot and
    /// is returned with its index; the other slots are still stepped.
    pub fn step(&mut self, actions: &[f32]) -> Option<(usize, EnvError)> {
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        let mut first_error = None;
        for (i, slot) in self.slots.iter_mut().enumerate() {
            self.outcomes[i] = None;
            self.ends[i] = None;
            if !slot.running {
                continue;
            }
            let obs = &mut self.obs[i * od..(i + 1) * od];
            match slot.env.step(&actions[i * ad..(i + 1) * ad], obs) {
                Ok(out) => {
                    slot.ret += out.reward;
                    slot.len += 1;
                    slot.clipped += out.info.clipped;
                    if out.done() {
                        slot.running = false;
                        self.ends[i] = Some(EpisodeEnd {
                            seed: slot.seed,
                            episode_return: slot.ret,
                            length: slot.len,
                            final_distance: out.info.distance,
                            success: out.info.success,
                            clipped: slot.clipped,
                            blocked: out.info.blocked,
                        });
                    }
                    self.outcomes[i] = Some(out);
                }
                Err(e) => {
                    slot.running = false;
                    if first_error.is_none() {
                        first_error = Some((i, e));
                    }
                }
            }
        }
        first_error
    }

    /// What slot `i`'s last step returned (`None` if it did not step).
    pub fn outcome(&self, i: usize) -> Option<StepOutcome> {
        self.outcomes[i]
    }

    /// What slot `i`'s env looks like now (its reset state, or after its last step).
    pub fn scene(&self, i: usize) -> crate::Scene {
        self.slots[i].env.scene()
    }

    /// The return of slot `i`'s episode so far.
    pub fn episode_return(&self, i: usize) -> f32 {
        self.slots[i].ret
    }

    /// How slot `i`'s episode ended, if it ended on the last step.
    pub fn episode_end(&self, i: usize) -> Option<EpisodeEnd> {
        self.ends[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vec_env_matches_single_envs() {
        let mut v = VecEnv::new("reacher", 3).unwrap();
        let mut singles: Vec<_> = (0..3).map(|_| crate::make("reacher").unwrap()).collect();
        let mut obs = vec![vec![0.0; 10]; 3];
        for i in 0..3 {
            v.reset_slot(i, 100 + i as u64).unwrap();
            singles[i].reset(100 + i as u64, &mut obs[i]);
        }
        let actions = [0.3, -0.2, 1.0, 1.0, -0.7, 0.1];
        let mut ends = 0;
        while v.any_running() {
            assert!(v.step(&actions).is_none());
            ends += (0..3).filter(|&i| v.episode_end(i).is_some()).count();
            for i in 0..3 {
                singles[i]
                    .step(&actions[i * 2..i * 2 + 2], &mut obs[i])
                    .unwrap();
                assert_eq!(v.slot_obs(i), &obs[i][..]);
            }
        }
        assert_eq!(ends, 3);
    }
}
