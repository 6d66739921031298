//! Running episodes: K env slots, one batched policy call per step, beta mixing with
//! the expert, and one RNG per episode so results do not depend on slot or process.

use imitate_envs::{EnvError, VecEnv};
use imitate_expert::{Oracle, episode_key};
use imitate_policy::{ActMode, Policy};
use imitate_protocol::messages::{TransitionLayout, row_flags};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use imitate_protocol::seeds::episode_seed;

#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error("beta is {beta} but this process has no expert to execute")]
    NoExpert { beta: f32 },
    #[error("beta is {beta} but no policy weights have arrived yet")]
    NoPolicy { beta: f32 },
    #[error("policy is for obs {obs} / act {act}, the env has obs {env_obs} / act {env_act}")]
    Dims {
        obs: usize,
        act: usize,
        env_obs: usize,
        env_act: usize,
    },
}

/// How to run a set of episodes.
#[derive(Debug, Clone, Copy)]
pub struct RolloutSettings {
    /// Base seed; episode `j` resets with [`episode_seed`]`(seed, j)`.
    pub seed: u64,
    /// Probability of executing the expert's action at each step.
    pub beta: f32,
    /// Deterministic (evaluation) or sampled (exploration) policy actions.
    pub mode: ActMode,
    /// Write transition rows (collection) or only episode records (evaluation).
    pub record_rows: bool,
    /// The DAgger round, for the expert's per-episode key ([`imitate_expert::episode_key`]).
    pub round: u32,
}

/// One finished (or failed) episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeRecord {
    pub episode: u32,
    pub end: imitate_envs::EpisodeEnd,
    /// `Some` when the episode stopped on an env error (NaN action or state).
    pub error: Option<ErrorKind>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    NonFiniteAction = 1,
    NonFiniteState = 2,
    Other = 3,
}

impl ErrorKind {
    fn of(e: &EnvError) -> Self {
        match e {
            EnvError::NonFiniteAction { .. } => ErrorKind::NonFiniteAction,
            EnvError::NonFiniteState { .. } => ErrorKind::NonFiniteState,
            _ => ErrorKind::Other,
        }
    }
}

/// Reusable rollout state for one process: envs, buffers, per-slot RNGs.
pub struct Rollout {
    envs: VecEnv,
    layout: TransitionLayout,
    actions: Vec<f32>,
    prev_obs: Vec<f32>,
    expert_acted: Vec<bool>,
    slot_episode: Vec<Option<u32>>,
    slot_rng: Vec<ChaCha8Rng>,
    /// Diffusion policies: each slot's observation history (oldest first), its current
    /// plan, and how many of the plan's actions were executed / may be.
    history: Vec<f32>,
    plan: Vec<f32>,
    plan_pos: Vec<usize>,
    plan_len: Vec<usize>,
    policy_rng: ChaCha8Rng,
    /// Rows written since the last flush, `[n * stride]`.
    pub rows: Vec<f32>,
}

impl Rollout {
    pub fn new(env_id: &str, k: usize) -> Result<Self, EnvError> {
        let envs = VecEnv::new(env_id, k)?;
        let (od, ad) = (envs.spec().obs_dim, envs.spec().act_dim);
        Ok(Self {
            layout: TransitionLayout {
                obs_dim: od,
                act_dim: ad,
            },
            actions: vec![0.0; k * ad],
            prev_obs: vec![0.0; k * od],
            expert_acted: vec![false; k],
            slot_episode: vec![None; k],
            slot_rng: (0..k).map(|_| ChaCha8Rng::seed_from_u64(0)).collect(),
            history: Vec::new(),
            plan: Vec::new(),
            plan_pos: vec![0; k],
            plan_len: vec![0; k],
            policy_rng: ChaCha8Rng::seed_from_u64(0),
            rows: Vec::new(),
            envs,
        })
    }

    pub fn spec(&self) -> &imitate_envs::EnvSpec {
        self.envs.spec()
    }

    pub fn layout(&self) -> TransitionLayout {
        self.layout
    }

    /// Rows currently buffered.
    pub fn buffered_rows(&self) -> usize {
        self.rows.len() / self.layout.stride()
    }

    /// Runs `episodes` to the end. After each env step `on_step(self_rows)` may flush the
    /// buffered rows (return `false` to abort, e.g. on a stop signal); each finished
    /// episode goes to `on_episode`. Returns `false` if aborted.
    pub fn run(
        &mut self,
        episodes: &[u32],
        settings: RolloutSettings,
        mut policy: Option<&mut Policy>,
        expert: Option<&dyn Oracle>,
        mut on_step: impl FnMut(&mut Vec<f32>) -> bool,
        mut on_episode: impl FnMut(EpisodeRecord),
    ) -> Result<bool, RolloutError> {
        let spec = self.envs.spec().clone();
        let (od, ad, k) = (spec.obs_dim, spec.act_dim, self.envs.len());
        if settings.beta > 0.0 && expert.is_none() {
            return Err(RolloutError::NoExpert {
                beta: settings.beta,
            });
        }
        if settings.beta < 1.0 {
            match &policy {
                None => {
                    return Err(RolloutError::NoPolicy {
                        beta: settings.beta,
                    });
                }
                Some(p) if p.meta.obs_dim != od || p.meta.act_dim != ad => {
                    return Err(RolloutError::Dims {
                        obs: p.meta.obs_dim,
                        act: p.meta.act_dim,
                        env_obs: od,
                        env_act: ad,
                    });
                }
                _ => {}
            }
        }
        let mut next = 0;
        // Diffusion: observation stacks and action chunks, re-planned every `action_horizon`.
        let chunking = policy
            .as_deref()
            .and_then(|p| {
                p.meta
                    .diffusion
                    .map(|d| (d.obs_horizon, d.pred_horizon, d.action_horizon))
            })
            .filter(|_| settings.beta < 1.0);
        if let Some((ho, hp, _)) = chunking {
            self.history.resize(k * ho * od, 0.0);
            self.plan.resize(k * hp * ad, 0.0);
        }
        let start = |this: &mut Self, slot: usize, next: &mut usize| {
            this.plan_len[slot] = 0;
            if let Some(&j) = episodes.get(*next) {
                *next += 1;
                let seed = episode_seed(settings.seed, j);
                this.envs.reset_slot(slot, seed);
                this.slot_episode[slot] = Some(j);
                this.slot_rng[slot] = ChaCha8Rng::seed_from_u64(seed ^ 0xA5A5_5A5A);
                if let Some((ho, _, _)) = chunking {
                    // The first observation stands for the history before the episode.
                    let obs = this.envs.slot_obs(slot).to_vec();
                    for h in this.history[slot * ho * od..(slot + 1) * ho * od].chunks_exact_mut(od)
                    {
                        h.copy_from_slice(&obs);
                    }
                }
            } else {
                this.slot_episode[slot] = None;
            }
        };
        for slot in 0..k {
            start(self, slot, &mut next);
        }
        while self.envs.any_running() {
            // Policy actions for the whole batch in one call, then per-slot mixing and noise.
            if settings.beta < 1.0
                && chunking.is_none()
                && let Some(p) = policy.as_deref_mut()
            {
                p.act(
                    self.envs.obs(),
                    &mut self.actions,
                    ActMode::Deterministic,
                    &mut self.policy_rng,
                );
            }
            for slot in 0..k {
                if !self.envs.running(slot) {
                    continue;
                }
                let j = self.slot_episode[slot].unwrap_or_default();
                let rng = &mut self.slot_rng[slot];
                let use_expert = settings.beta >= 1.0 || rng.random::<f32>() < settings.beta;
                let row = &mut self.actions[slot * ad..(slot + 1) * ad];
                if use_expert {
                    // An executed expert action interrupts the plan.
                    self.plan_len[slot] = 0;
                    if let Some(e) = expert {
                        e.act(
                            self.envs.slot_obs(slot),
                            episode_key(settings.round, j),
                            row,
                        );
                    }
                } else if let (Some((ho, hp, ha)), Some(p)) = (chunking, policy.as_deref_mut()) {
                    if self.plan_pos[slot] >= self.plan_len[slot] {
                        p.plan(
                            &self.history[slot * ho * od..(slot + 1) * ho * od],
                            &mut self.plan[slot * hp * ad..(slot + 1) * hp * ad],
                            rng,
                        );
                        self.plan_pos[slot] = 0;
                        self.plan_len[slot] = ha;
                    }
                    let at = (slot * hp + self.plan_pos[slot]) * ad;
                    row.copy_from_slice(&self.plan[at..at + ad]);
                    self.plan_pos[slot] += 1;
                } else if settings.mode == ActMode::Sample
                    && let Some(p) = policy.as_deref_mut()
                {
                    if p.samples_per_row() {
                        // Sequential sampling per dimension, from this episode's own RNG.
                        p.act(self.envs.slot_obs(slot), row, ActMode::Sample, rng);
                    } else {
                        p.add_noise(row, rng);
                    }
                }
                self.expert_acted[slot] = use_expert;
            }
            if settings.record_rows {
                self.prev_obs.copy_from_slice(self.envs.obs());
            }
            let error = self.envs.step(&self.actions);
            let failed = error.map(|(slot, e)| (slot, ErrorKind::of(&e)));
            if let Some((ho, _, _)) = chunking {
                for slot in (0..k).filter(|&s| self.envs.running(s)) {
                    let h = &mut self.history[slot * ho * od..(slot + 1) * ho * od];
                    h.copy_within(od.., 0);
                    h[(ho - 1) * od..].copy_from_slice(self.envs.slot_obs(slot));
                }
            }
            if settings.record_rows {
                let stride = self.layout.stride();
                for slot in 0..k {
                    let (Some(out), Some(j)) = (self.envs.outcome(slot), self.slot_episode[slot])
                    else {
                        continue;
                    };
                    let mut flags = 0;
                    if out.terminated {
                        flags |= row_flags::TERMINATED;
                    }
                    if out.truncated {
                        flags |= row_flags::TRUNCATED;
                    }
                    if self.expert_acted[slot] {
                        flags |= row_flags::EXPERT_ACTED;
                    }
                    let at = self.rows.len();
                    self.rows.resize(at + stride, 0.0);
                    self.layout.write(
                        &mut self.rows[at..],
                        &self.prev_obs[slot * od..(slot + 1) * od],
                        &self.actions[slot * ad..(slot + 1) * ad],
                        out.reward,
                        flags,
                        j,
                        self.envs.episode_step(slot) - 1,
                    );
                }
            }
            // Report every slot whose episode ended (or failed) this step and start its
            // next episode. The VecEnv returns only the first error of a step; any other
            // slot that stopped without an end is reported as an env error too.
            for slot in 0..k {
                let Some(j) = self.slot_episode[slot] else {
                    continue;
                };
                if self.envs.running(slot) {
                    continue;
                }
                let record = match self.envs.episode_end(slot) {
                    Some(end) => EpisodeRecord {
                        episode: j,
                        end,
                        error: None,
                    },
                    None => EpisodeRecord {
                        episode: j,
                        end: imitate_envs::EpisodeEnd {
                            length: self.envs.episode_step(slot),
                            final_distance: f32::NAN,
                            ..Default::default()
                        },
                        error: Some(match failed {
                            Some((s, kind)) if s == slot => kind,
                            _ => ErrorKind::Other,
                        }),
                    },
                };
                on_episode(record);
                start(self, slot, &mut next);
            }
            if !on_step(&mut self.rows) {
                return Ok(false);
            }
        }
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_expert(k: usize, episodes: &[u32]) -> (Vec<f32>, Vec<EpisodeRecord>) {
        let mut r = Rollout::new("reacher", k).unwrap();
        let oracle = imitate_expert::oracle_for("reacher").unwrap();
        let mut rows = Vec::new();
        let mut eps = Vec::new();
        let settings = RolloutSettings {
            seed: 42,
            beta: 1.0,
            mode: ActMode::Deterministic,
            record_rows: true,
            round: 0,
        };
        let done = r
            .run(
                episodes,
                settings,
                None,
                Some(oracle.as_ref()),
                |buf| {
                    rows.append(buf);
                    true
                },
                |e| eps.push(e),
            )
            .unwrap();
        assert!(done);
        (rows, eps)
    }

    #[test]
    fn results_do_not_depend_on_the_number_of_slots() {
        let (rows1, mut eps1) = run_expert(1, &[0, 1, 2, 3, 4]);
        let (rows3, mut eps3) = run_expert(3, &[0, 1, 2, 3, 4]);
        assert_eq!(rows1.len(), 5 * 50 * 16);
        eps1.sort_by_key(|e| e.episode);
        eps3.sort_by_key(|e| e.episode);
        assert_eq!(eps1, eps3);
        // Same multiset of rows (slot interleaving differs).
        let key = |rows: &[f32]| {
            let mut v: Vec<Vec<u32>> = rows
                .chunks(16)
                .map(|r| r.iter().map(|x| x.to_bits()).collect())
                .collect();
            v.sort();
            v
        };
        assert_eq!(key(&rows1), key(&rows3));
        assert!(eps1.iter().all(|e| e.end.success && e.error.is_none()));
    }

    #[test]
    fn a_policy_that_outputs_nan_fails_episodes_and_writes_no_rows() {
        let meta = imitate_policy::PolicyMeta {
            format_version: imitate_policy::FORMAT_VERSION,
            env_id: "reacher".into(),
            obs_dim: 10,
            act_dim: 2,
            kind: imitate_config::PolicyKind::Deterministic,
            hidden: vec![8],
            activation: imitate_config::Activation::Tanh,
            min_log_std: -5.0,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            weights_version: 1,
            round: 0,
            bins: 0,
            diffusion: None,
        };
        let mut policy = imitate_policy::Trainer::new(meta, -0.5, 1e-3, 0)
            .unwrap()
            .export(1, 0)
            .unwrap();
        // A zero std turns every observation into +-inf, and the net's sums into NaN.
        policy.normaliser.std = vec![0.0; 10];
        let mut r = Rollout::new("reacher", 2).unwrap();
        let settings = RolloutSettings {
            seed: 1,
            beta: 0.0,
            mode: ActMode::Deterministic,
            record_rows: true,
            round: 1,
        };
        let mut rows = Vec::new();
        let mut eps = Vec::new();
        r.run(
            &[0, 1, 2],
            settings,
            Some(&mut policy),
            None,
            |buf| {
                rows.append(buf);
                true
            },
            |e| eps.push(e),
        )
        .unwrap();
        assert_eq!(eps.len(), 3);
        assert!(eps.iter().all(|e| e.error.is_some()), "{eps:?}");
        assert!(rows.is_empty(), "rows with NaN actions were recorded");
    }
}
