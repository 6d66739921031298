//! Running episodes: K env slots, one batched policy call per step, beta mixing with
//! the expert, and one RNG per episode so results do not depend on slot or process.

use imitate_envs::{EnvError, VecEnv};
use imitate_expert::Oracle;
use imitate_policy::{ActMode, DiffusionMeta, Policy};
use imitate_protocol::messages::{TransitionLayout, row_flags};
use imitate_protocol::seeds::{episode_actions_seed, episode_key, episode_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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
    /// The expert this actor executes failed (a Python function that raised).
    #[error(transparent)]
    Expert(Box<imitate_expert::ExpertError>),
    /// A Python env's own code raised in `reset` or `step`: it would fail again, so the
    /// rollout stops (an actor then ends, and its blocks go to the others).
    #[error("episode {episode}: {source}")]
    Env { episode: u32, source: Box<EnvError> },
}

impl From<imitate_expert::ExpertError> for RolloutError {
    fn from(e: imitate_expert::ExpertError) -> Self {
        RolloutError::Expert(Box::new(e))
    }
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
    /// The DAgger round, for the expert's per-episode key
    /// ([`imitate_protocol::seeds::episode_key`]).
    pub round: u32,
    /// On-policy rows (PPO): each row carries the sampled action's log-probability, and a
    /// truncated episode's last row is followed by a
    /// [`row_flags::FINAL_OBS`] row holding the observation it ended in.
    pub on_policy: bool,
    /// Off-policy rows (collection): every episode that ended (terminated or truncated)
    /// is followed by a [`row_flags::FINAL_OBS`] row holding the observation it ended in,
    /// so the dataset keeps whole episodes (Minari's observations).
    pub final_obs: bool,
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

/// Where a [`Rollout`] gets its episodes and sends what they produce.
pub trait Feed {
    /// The next episode to start, if one is available now.
    fn next_episode(&mut self) -> Option<u32>;
    /// After every env step, with the rows written since the last call (take them, or
    /// leave them to accumulate); `false` aborts the rollout.
    fn step(&mut self, rows: &mut Vec<f32>) -> bool;
    /// An episode ended (or failed); its last rows are in the next [`Feed::step`]'s rows.
    fn ended(&mut self, record: EpisodeRecord);
    /// Whether [`Feed::watch`] wants to see every state (pictures); off by default, so
    /// rollouts that only collect pay nothing for it.
    fn watches(&self) -> bool {
        false
    }
    /// Slot `slot` of `envs`, running episode `episode`, was reset or stepped: its env's
    /// state can be read ([`VecEnv::scene`]). Called only when [`Feed::watches`].
    fn watch(&mut self, _slot: usize, _episode: u32, _envs: &VecEnv) {}
}

/// What a watcher of an [`EpisodeList`] is handed: the slot, its episode and the
/// envs, after every reset and step.
pub type Watcher<'a> = &'a mut dyn FnMut(usize, u32, &VecEnv);

/// A fixed list of episodes, for [`Rollout::run`] (or, watched, for
/// [`Rollout::run_from`]).
pub struct EpisodeList<'a, 'w, F, G> {
    episodes: std::slice::Iter<'a, u32>,
    on_step: F,
    on_episode: G,
    watch: Option<Watcher<'w>>,
}

impl<'a, 'w, F: FnMut(&mut Vec<f32>) -> bool, G: FnMut(EpisodeRecord)> EpisodeList<'a, 'w, F, G> {
    /// `episodes` in order; after each env step `on_step` gets the buffered rows (see
    /// [`Feed::step`]), each finished episode goes to `on_episode`.
    pub fn new(episodes: &'a [u32], on_step: F, on_episode: G) -> Self {
        Self {
            episodes: episodes.iter(),
            on_step,
            on_episode,
            watch: None,
        }
    }

    /// Also hands every reset and step of each slot to `watch` (for pictures).
    pub fn watched(mut self, watch: Watcher<'w>) -> Self {
        self.watch = Some(watch);
        self
    }
}

impl<F: FnMut(&mut Vec<f32>) -> bool, G: FnMut(EpisodeRecord)> Feed for EpisodeList<'_, '_, F, G> {
    fn next_episode(&mut self) -> Option<u32> {
        self.episodes.next().copied()
    }

    fn step(&mut self, rows: &mut Vec<f32>) -> bool {
        (self.on_step)(rows)
    }

    fn ended(&mut self, record: EpisodeRecord) {
        (self.on_episode)(record)
    }

    fn watches(&self) -> bool {
        self.watch.is_some()
    }

    fn watch(&mut self, slot: usize, episode: u32, envs: &VecEnv) {
        if let Some(w) = &mut self.watch {
            w(slot, episode, envs);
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
    /// Log-probability of each slot's sampled action this step (on-policy rollouts).
    logp: Vec<f32>,
    slot_episode: Vec<Option<u32>>,
    slot_rng: Vec<ChaCha8Rng>,
    /// Diffusion policies' per-slot observation stacks and plans (kept between runs so
    /// their buffers are reused).
    chunks: ChunkPlans,
    policy_rng: ChaCha8Rng,
    /// Rows written since the last flush, `[n * stride]`.
    pub rows: Vec<f32>,
}

/// A diffusion policy acts on a stack of its last `obs_horizon` observations and executes
/// `action_horizon` actions of each `pred_horizon`-long plan before planning again. This
/// holds that state for every slot; an executed expert action interrupts the plan.
#[derive(Debug, Default)]
struct ChunkPlans {
    obs_horizon: usize,
    pred_horizon: usize,
    action_horizon: usize,
    obs_dim: usize,
    act_dim: usize,
    /// `[k * obs_horizon * obs_dim]`, each slot's observations oldest first.
    history: Vec<f32>,
    /// `[k * pred_horizon * act_dim]`, each slot's current plan.
    plan: Vec<f32>,
    /// Actions of the plan executed so far, and how many may be.
    pos: Vec<usize>,
    len: Vec<usize>,
}

impl ChunkPlans {
    /// Shapes the buffers for `k` slots of a policy with these horizons.
    fn configure(&mut self, d: &DiffusionMeta, k: usize, obs_dim: usize, act_dim: usize) {
        self.obs_horizon = d.obs_horizon;
        self.pred_horizon = d.pred_horizon;
        self.action_horizon = d.action_horizon;
        self.obs_dim = obs_dim;
        self.act_dim = act_dim;
        self.history.resize(k * d.obs_horizon * obs_dim, 0.0);
        self.plan.resize(k * d.pred_horizon * act_dim, 0.0);
        self.pos.resize(k, 0);
        self.len.resize(k, 0);
    }

    fn history_mut(&mut self, slot: usize) -> &mut [f32] {
        let n = self.obs_horizon * self.obs_dim;
        &mut self.history[slot * n..(slot + 1) * n]
    }

    /// A new episode: its first observation stands for the history before it.
    fn start(&mut self, slot: usize, first_obs: &[f32]) {
        self.len[slot] = 0;
        for h in self.history_mut(slot).chunks_exact_mut(first_obs.len()) {
            h.copy_from_slice(first_obs);
        }
    }

    /// The expert acted: the next policy action plans afresh.
    fn interrupt(&mut self, slot: usize) {
        self.len[slot] = 0;
    }

    /// The slot's next action: the plan's next one, planning first (its noise from the
    /// episode's `rng`) when it is used up.
    fn next_action(
        &mut self,
        slot: usize,
        policy: &mut Policy,
        rng: &mut ChaCha8Rng,
        out: &mut [f32],
    ) {
        let (ho, hp, ad) = (
            self.obs_horizon * self.obs_dim,
            self.pred_horizon * self.act_dim,
            self.act_dim,
        );
        if self.pos[slot] >= self.len[slot] {
            policy.plan(
                &self.history[slot * ho..(slot + 1) * ho],
                &mut self.plan[slot * hp..(slot + 1) * hp],
                rng,
            );
            self.pos[slot] = 0;
            self.len[slot] = self.action_horizon;
        }
        let at = slot * hp + self.pos[slot] * ad;
        out.copy_from_slice(&self.plan[at..at + ad]);
        self.pos[slot] += 1;
    }

    /// After a step: the slot's new observation joins its stack.
    fn observe(&mut self, slot: usize, obs: &[f32]) {
        let od = self.obs_dim;
        let h = self.history_mut(slot);
        h.copy_within(od.., 0);
        let n = h.len();
        h[n - od..].copy_from_slice(obs);
    }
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
            logp: vec![f32::NAN; k],
            slot_episode: vec![None; k],
            slot_rng: (0..k).map(|_| ChaCha8Rng::seed_from_u64(0)).collect(),
            chunks: ChunkPlans::default(),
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

    /// Runs `episodes` to the end. After each env step `on_step(self_rows)` may flush the
    /// buffered rows (return `false` to abort, e.g. on a stop signal); each finished
    /// episode goes to `on_episode`. Returns `false` if aborted.
    pub fn run(
        &mut self,
        episodes: &[u32],
        settings: RolloutSettings,
        policy: Option<&mut Policy>,
        expert: Option<&dyn Oracle>,
        on_step: impl FnMut(&mut Vec<f32>) -> bool,
        on_episode: impl FnMut(EpisodeRecord),
    ) -> Result<bool, RolloutError> {
        let mut list = EpisodeList::new(episodes, on_step, on_episode);
        self.run_from(&mut list, settings, policy, expert)
    }

    /// Runs the episodes `feed` hands out, starting one in every free slot whenever the
    /// feed has one (it may have more later: an actor's claimed blocks arrive while it
    /// runs), until no slot is running and the feed has none. Returns `false` if the feed
    /// aborted.
    pub fn run_from(
        &mut self,
        feed: &mut dyn Feed,
        settings: RolloutSettings,
        mut policy: Option<&mut Policy>,
        expert: Option<&dyn Oracle>,
    ) -> Result<bool, RolloutError> {
        self.check(&settings, policy.as_deref(), expert)?;
        let (od, ad, k) = (self.layout.obs_dim, self.layout.act_dim, self.envs.len());
        // Diffusion policies plan chunks from observation stacks (unless only the expert acts).
        let chunking = policy
            .as_deref()
            .and_then(|p| p.meta.diffusion)
            .filter(|_| settings.beta < 1.0);
        if let Some(d) = &chunking {
            self.chunks.configure(d, k, od, ad);
        }
        let chunking = chunking.is_some();
        for slot in 0..k {
            self.start_next(slot, feed, &settings, chunking)?;
        }
        while self.envs.any_running() {
            self.choose_actions(&settings, policy.as_deref_mut(), expert, chunking)?;
            if settings.record_rows {
                self.prev_obs.copy_from_slice(self.envs.obs());
            }
            let error = match self.envs.step(&self.actions) {
                Some((slot, e)) if e.is_foreign() => {
                    let episode = self.slot_episode[slot].unwrap_or_default();
                    return Err(RolloutError::Env {
                        episode,
                        source: Box::new(e),
                    });
                }
                other => other,
            };
            let failed = error.map(|(slot, e)| (slot, ErrorKind::of(&e)));
            if feed.watches() {
                for slot in (0..k).filter(|&s| self.envs.outcome(s).is_some()) {
                    if let Some(j) = self.slot_episode[slot] {
                        feed.watch(slot, j, &self.envs);
                    }
                }
            }
            if chunking {
                for slot in (0..k).filter(|&s| self.envs.running(s)) {
                    self.chunks.observe(slot, self.envs.slot_obs(slot));
                }
            }
            if settings.record_rows {
                self.write_rows(settings.on_policy, settings.final_obs);
            }
            // Report every slot whose episode ended (or failed) this step. The VecEnv
            // returns only the first error of a step; any other slot that stopped without
            // an end is reported as an env error too.
            for slot in 0..k {
                let Some(j) = self.slot_episode[slot] else {
                    continue;
                };
                if self.envs.running(slot) {
                    continue;
                }
                feed.ended(self.episode_record(slot, j, failed));
                self.slot_episode[slot] = None;
            }
            if !feed.step(&mut self.rows) {
                return Ok(false);
            }
            // Every free slot takes the feed's next episode (which may have arrived
            // during the step).
            for slot in 0..k {
                if self.slot_episode[slot].is_none() {
                    self.start_next(slot, feed, &settings, chunking)?;
                }
            }
        }
        Ok(true)
    }

    /// Refuses settings this rollout cannot run: an expert or a policy that is missing, or
    /// a policy for other dimensions.
    fn check(
        &self,
        settings: &RolloutSettings,
        policy: Option<&Policy>,
        expert: Option<&dyn Oracle>,
    ) -> Result<(), RolloutError> {
        let (od, ad) = (self.layout.obs_dim, self.layout.act_dim);
        if settings.beta > 0.0 && expert.is_none() {
            return Err(RolloutError::NoExpert {
                beta: settings.beta,
            });
        }
        if settings.beta < 1.0 {
            match policy {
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
        Ok(())
    }

    /// Starts the feed's next episode in `slot`, or leaves the slot idle when it has none.
    /// Fails only if the env's reset does (a Python env that raised).
    fn start_next(
        &mut self,
        slot: usize,
        feed: &mut dyn Feed,
        settings: &RolloutSettings,
        chunking: bool,
    ) -> Result<(), RolloutError> {
        let Some(j) = feed.next_episode() else {
            self.slot_episode[slot] = None;
            return Ok(());
        };
        let seed = episode_seed(settings.seed, j);
        self.envs
            .reset_slot(slot, seed)
            .map_err(|e| RolloutError::Env {
                episode: j,
                source: Box::new(e),
            })?;
        self.slot_episode[slot] = Some(j);
        if feed.watches() {
            feed.watch(slot, j, &self.envs);
        }
        self.slot_rng[slot] = ChaCha8Rng::seed_from_u64(episode_actions_seed(seed));
        if chunking {
            self.chunks.start(slot, self.envs.slot_obs(slot));
        }
        Ok(())
    }

    /// Writes every running slot's action for this step into `self.actions`: the policy's
    /// (one batched call, or the slot's plan), or with probability beta the expert's, then
    /// per-slot exploration noise or sampling, each from the episode's own RNG. Fails
    /// only if the expert does.
    fn choose_actions(
        &mut self,
        settings: &RolloutSettings,
        mut policy: Option<&mut Policy>,
        expert: Option<&dyn Oracle>,
        chunking: bool,
    ) -> Result<(), RolloutError> {
        let ad = self.layout.act_dim;
        if settings.beta < 1.0
            && !chunking
            && let Some(p) = policy.as_deref_mut()
        {
            p.act(
                self.envs.obs(),
                &mut self.actions,
                ActMode::Deterministic,
                &mut self.policy_rng,
            );
        }
        for slot in 0..self.envs.len() {
            if !self.envs.running(slot) {
                continue;
            }
            let j = self.slot_episode[slot].unwrap_or_default();
            let rng = &mut self.slot_rng[slot];
            let use_expert = settings.beta >= 1.0 || rng.random::<f32>() < settings.beta;
            let row = &mut self.actions[slot * ad..(slot + 1) * ad];
            if use_expert {
                if chunking {
                    self.chunks.interrupt(slot);
                }
                if let Some(e) = expert {
                    e.try_act(
                        self.envs.slot_obs(slot),
                        episode_key(settings.round, j),
                        row,
                    )?;
                }
            } else if let (true, Some(p)) = (chunking, policy.as_deref_mut()) {
                self.chunks.next_action(slot, p, rng, row);
            } else if settings.mode == ActMode::Sample
                && let Some(p) = policy.as_deref_mut()
            {
                if settings.on_policy {
                    self.logp[slot] = p.add_noise_logp(slot, row, rng);
                } else if p.samples_per_row() {
                    // Sequential sampling per dimension, from this episode's own RNG.
                    p.act(self.envs.slot_obs(slot), row, ActMode::Sample, rng);
                } else {
                    p.add_noise(row, rng);
                }
            }
            self.expert_acted[slot] = use_expert;
        }
        Ok(())
    }

    /// Appends a transition row for every slot that stepped (on-policy: with its
    /// log-probability, and after a truncated episode's last row its final observation;
    /// with `final_obs`, after every ended episode's last row its final observation).
    fn write_rows(&mut self, on_policy: bool, final_obs: bool) {
        let (od, ad, stride) = (
            self.layout.obs_dim,
            self.layout.act_dim,
            self.layout.stride(),
        );
        for slot in 0..self.envs.len() {
            let (Some(out), Some(j)) = (self.envs.outcome(slot), self.slot_episode[slot]) else {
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
            if on_policy {
                self.layout.set_logp(&mut self.rows[at..], self.logp[slot]);
            }
            let final_row = if on_policy {
                out.truncated && !out.terminated
            } else {
                final_obs && (out.truncated || out.terminated)
            };
            if final_row {
                let at = self.rows.len();
                self.rows.resize(at + stride, 0.0);
                self.layout.write(
                    &mut self.rows[at..],
                    self.envs.slot_obs(slot),
                    &self.actions[slot * ad..(slot + 1) * ad],
                    0.0,
                    row_flags::FINAL_OBS,
                    j,
                    self.envs.episode_step(slot),
                );
            }
        }
    }

    /// How episode `j` in `slot` ended: its end, or the error that stopped it.
    fn episode_record(
        &self,
        slot: usize,
        j: u32,
        failed: Option<(usize, ErrorKind)>,
    ) -> EpisodeRecord {
        match self.envs.episode_end(slot) {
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
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `episodes` of reacher on `k` slots; rows and episode records.
    fn run_with(
        k: usize,
        episodes: &[u32],
        settings: RolloutSettings,
        mut policy: Option<Policy>,
    ) -> (Vec<f32>, Vec<EpisodeRecord>) {
        let mut r = Rollout::new("reacher", k).unwrap();
        let oracle = imitate_expert::oracle_for("reacher").unwrap();
        let mut rows = Vec::new();
        let mut eps = Vec::new();
        let done = r
            .run(
                episodes,
                settings,
                policy.as_mut(),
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

    fn run_expert(k: usize, episodes: &[u32]) -> (Vec<f32>, Vec<EpisodeRecord>) {
        let settings = RolloutSettings {
            seed: 42,
            beta: 1.0,
            mode: ActMode::Deterministic,
            record_rows: true,
            round: 0,
            on_policy: false,
            final_obs: false,
        };
        run_with(k, episodes, settings, None)
    }

    /// A PPO rollout's settings: the policy samples, no expert, rows with log-probabilities.
    fn on_policy() -> RolloutSettings {
        RolloutSettings {
            seed: 5,
            beta: 0.0,
            mode: ActMode::Sample,
            record_rows: true,
            round: 1,
            on_policy: true,
            final_obs: false,
        }
    }

    /// An untrained reacher policy of `kind` (what matters here is that it acts).
    fn policy(kind: imitate_config::PolicyKind) -> Policy {
        let meta = imitate_policy::PolicyMeta {
            format_version: imitate_policy::FORMAT_VERSION,
            env_id: "reacher".into(),
            obs_dim: 10,
            act_dim: 2,
            kind,
            hidden: vec![16],
            activation: imitate_config::Activation::Tanh,
            min_log_std: -5.0,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            weights_version: 1,
            round: 0,
            bins: if kind == imitate_config::PolicyKind::Autoregressive {
                5
            } else {
                0
            },
            diffusion: (kind == imitate_config::PolicyKind::Diffusion).then_some(
                imitate_policy::DiffusionMeta {
                    obs_horizon: 2,
                    pred_horizon: 4,
                    action_horizon: 3,
                    steps: 10,
                    sampler: imitate_config::Sampler::Ddpm,
                    sampler_steps: 10,
                    time_dim: 4,
                },
            ),
        };
        imitate_policy::Trainer::new(meta, -0.5, 1e-3, 3)
            .unwrap()
            .export(1, 0)
            .unwrap()
    }

    /// Rows as sortable bit patterns (slot interleaving differs with the slot count).
    fn row_set(rows: &[f32]) -> Vec<Vec<u32>> {
        let mut v: Vec<Vec<u32>> = rows
            .chunks(17)
            .map(|r| r.iter().map(|x| x.to_bits()).collect())
            .collect();
        v.sort();
        v
    }

    /// With the policy sampling, the expert mixed in at beta = 0.5 and, for diffusion,
    /// chunks planned per slot, every episode's rows are the same on 1 slot as on 3: each
    /// episode draws from its own RNG, whatever slot runs it.
    #[test]
    fn sampled_and_mixed_rollouts_do_not_depend_on_the_number_of_slots() {
        use imitate_config::PolicyKind;
        for kind in [
            PolicyKind::Gaussian,
            PolicyKind::Autoregressive,
            PolicyKind::Diffusion,
        ] {
            let settings = RolloutSettings {
                seed: 7,
                beta: 0.5,
                mode: ActMode::Sample,
                record_rows: true,
                round: 2,
                on_policy: false,
                final_obs: false,
            };
            let episodes = [0, 1, 2, 3, 4];
            let (rows1, mut eps1) = run_with(1, &episodes, settings, Some(policy(kind)));
            let (rows3, mut eps3) = run_with(3, &episodes, settings, Some(policy(kind)));
            eps1.sort_by_key(|e| e.episode);
            eps3.sort_by_key(|e| e.episode);
            assert_eq!(eps1, eps3, "{kind:?}");
            assert_eq!(rows1.len(), 5 * 50 * 17, "{kind:?}");
            assert_eq!(row_set(&rows1), row_set(&rows3), "{kind:?}");
        }
    }

    /// Collection with `final_obs`: every episode that ended, terminated (a maze reached)
    /// or truncated, is followed by one row holding the observation it ended in, and the
    /// other rows are exactly those of the same collection without them.
    #[test]
    fn collected_episodes_end_with_their_final_observation() {
        let layout = TransitionLayout {
            obs_dim: 6,
            act_dim: 2,
        };
        let collect = |final_obs: bool| {
            let mut r = Rollout::new("pointmaze-umaze", 3).unwrap();
            let oracle = imitate_expert::oracle_for("pointmaze-umaze").unwrap();
            let (mut rows, mut eps) = (Vec::new(), Vec::new());
            let settings = RolloutSettings {
                seed: 11,
                beta: 1.0,
                mode: ActMode::Deterministic,
                record_rows: true,
                round: 0,
                on_policy: false,
                final_obs,
            };
            let episodes: Vec<u32> = (0..6).collect();
            r.run(
                &episodes,
                settings,
                None,
                Some(oracle.as_ref()),
                |buf| {
                    rows.append(buf);
                    true
                },
                |rec| eps.push(rec),
            )
            .unwrap();
            (rows, eps)
        };
        let (with, eps) = collect(true);
        let (without, _) = collect(false);
        let rows: Vec<&[f32]> = with.chunks_exact(layout.stride()).collect();
        let finals: Vec<usize> = (0..rows.len())
            .filter(|&i| layout.flags(rows[i]) & row_flags::FINAL_OBS != 0)
            .collect();
        assert_eq!(finals.len(), eps.len());
        let ends = |mask| {
            finals
                .iter()
                .filter(|&&i| layout.flags(rows[i - 1]) & mask != 0)
                .count()
        };
        assert!(
            ends(row_flags::TERMINATED) > 0,
            "no maze episode reached its goal"
        );
        assert_eq!(
            ends(row_flags::TERMINATED | row_flags::TRUNCATED),
            eps.len()
        );
        for &i in &finals {
            let last = rows[i - 1];
            assert_eq!(layout.episode(last), layout.episode(rows[i]));
            assert_eq!(layout.step(last) + 1, layout.step(rows[i]));
            let rec = eps
                .iter()
                .find(|e| e.episode == layout.episode(last))
                .unwrap();
            assert_eq!(layout.step(rows[i]), rec.end.length);
            assert_ne!(layout.obs(last), layout.obs(rows[i]));
        }
        // By bits: the log-probability column is NaN off-policy.
        let steps: Vec<u32> = rows
            .iter()
            .enumerate()
            .filter(|(i, _)| !finals.contains(i))
            .flat_map(|(_, r)| r.iter().map(|v| v.to_bits()))
            .collect();
        let without: Vec<u32> = without.iter().map(|v| v.to_bits()).collect();
        assert!(steps == without, "the final rows changed the other rows");
    }

    /// On-policy rows carry the log-probability of their action under the acting
    /// Gaussian (recomputed here from the row in the policy's unit action space), and a
    /// truncated episode's last row is followed by its final observation.
    #[test]
    fn on_policy_rows_carry_log_probabilities_and_final_observations() {
        let settings = on_policy();
        let mut p = policy(imitate_config::PolicyKind::Gaussian);
        let (rows, eps) = run_with(3, &[0, 1, 2, 3, 4], settings, Some(p.clone()));
        let layout = TransitionLayout {
            obs_dim: 10,
            act_dim: 2,
        };
        let rows: Vec<&[f32]> = rows.chunks_exact(layout.stride()).collect();
        let finals: Vec<usize> = (0..rows.len())
            .filter(|&i| layout.flags(rows[i]) & row_flags::FINAL_OBS != 0)
            .collect();
        let truncated = rows
            .iter()
            .filter(|r| {
                layout.flags(r) & (row_flags::TRUNCATED | row_flags::TERMINATED)
                    == row_flags::TRUNCATED
            })
            .count();
        assert!(truncated > 0, "{eps:?}");
        assert_eq!(finals.len(), truncated);
        let steps: usize = eps.iter().map(|e| e.end.length as usize).sum();
        assert_eq!(rows.len(), steps + truncated);
        let (ls, half) = (p.log_std().to_vec(), p.action_scale().half.clone());
        let mut mean = [0.0f32; 2];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for (i, row) in rows.iter().enumerate() {
            if finals.contains(&i) {
                // Right after its episode's last step, which was truncated.
                let last = rows[i - 1];
                assert_eq!(layout.episode(last), layout.episode(row));
                assert_eq!(layout.step(last) + 1, layout.step(row));
                assert!(layout.flags(last) & row_flags::TRUNCATED != 0);
                assert_ne!(layout.obs(last), layout.obs(row));
                continue;
            }
            p.act(layout.obs(row), &mut mean, ActMode::Deterministic, &mut rng);
            let mut logp = 0.0f32;
            for j in 0..2 {
                let z = (layout.action(row)[j] - mean[j]) / (half[j] * ls[j].exp());
                logp -= 0.5 * z * z + ls[j] + 0.5 * (2.0 * std::f32::consts::PI).ln();
            }
            assert!(
                (logp - layout.logp(row)).abs() < 1e-3,
                "{logp} vs {}",
                layout.logp(row)
            );
        }
    }

    /// Actor/learner parity: the rows of a real on-policy rollout, scored by the learner's
    /// PPO model whose export acted (with and without running normalisation), give an
    /// update's first ratio of 1 on every row, to float rounding. Not to the bit: the
    /// actor's inference sums its dot products in another order than the learner's gemm
    /// (whose order itself changes below 64 rows), which moves a log-probability by an ulp
    /// or two (2.4e-7 measured here). A wrong space, scale, std or normaliser moves it by
    /// orders of magnitude more.
    #[test]
    fn the_learners_first_ratio_on_a_real_rollout_is_one() {
        use imitate_policy::ppo_model::{PpoModel, PpoSettings};
        let settings = PpoSettings::from_config(&Default::default(), 3e-4, 0.0);
        let layout = TransitionLayout {
            obs_dim: 10,
            act_dim: 2,
        };
        for running in [false, true] {
            let mut meta = policy(imitate_config::PolicyKind::Gaussian).meta;
            meta.hidden = vec![64, 64];
            let mut model = PpoModel::new(meta, &[16], -0.5, running, settings, 3);
            let rollout = on_policy();
            let episodes: Vec<u32> = (0..8).collect();
            let (rows, _) = run_with(3, &episodes, rollout, Some(model.export(1, 0)));
            let (mut obs, mut act, mut logp) = (Vec::new(), Vec::new(), Vec::new());
            for row in rows.chunks_exact(layout.stride()) {
                if layout.flags(row) & row_flags::FINAL_OBS != 0 {
                    continue;
                }
                obs.extend_from_slice(layout.obs(row));
                act.extend_from_slice(layout.action(row));
                logp.push(layout.logp(row));
            }
            assert_eq!(logp.len(), 8 * 50);
            let ratios = model.log_ratios(&obs, &act, &logp);
            let worst = ratios.iter().fold(0.0f32, |m, r| m.max(r.abs()));
            assert!(
                worst < 1e-5,
                "running normalisation {running}: |log ratio| up to {worst}"
            );
        }
    }

    /// With beta strictly between 0 and 1, about that fraction of steps executes the
    /// expert, and those rows hold exactly the expert's action for their observation.
    #[test]
    fn mixed_rows_mark_and_hold_the_experts_actions() {
        let settings = RolloutSettings {
            seed: 3,
            beta: 0.3,
            mode: ActMode::Sample,
            record_rows: true,
            round: 1,
            on_policy: false,
            final_obs: false,
        };
        let episodes: Vec<u32> = (0..20).collect();
        let (rows, _) = run_with(
            4,
            &episodes,
            settings,
            Some(policy(imitate_config::PolicyKind::Gaussian)),
        );
        let layout = TransitionLayout {
            obs_dim: 10,
            act_dim: 2,
        };
        let oracle = imitate_expert::oracle_for("reacher").unwrap();
        let (mut expert, mut total) = (0, 0);
        let mut label = [0.0f32; 2];
        for row in rows.chunks_exact(layout.stride()) {
            total += 1;
            if layout.flags(row) & row_flags::EXPERT_ACTED != 0 {
                expert += 1;
                oracle.act(
                    layout.obs(row),
                    episode_key(1, layout.episode(row)),
                    &mut label,
                );
                assert_eq!(
                    layout.action(row),
                    label,
                    "an expert-acted row with another action"
                );
            }
        }
        let share = expert as f64 / total as f64;
        assert!(
            (0.25..0.35).contains(&share),
            "{expert} of {total} rows expert-acted"
        );
    }

    #[test]
    fn results_do_not_depend_on_the_number_of_slots() {
        let (rows1, mut eps1) = run_expert(1, &[0, 1, 2, 3, 4]);
        let (rows3, mut eps3) = run_expert(3, &[0, 1, 2, 3, 4]);
        assert_eq!(rows1.len(), 5 * 50 * 17);
        eps1.sort_by_key(|e| e.episode);
        eps3.sort_by_key(|e| e.episode);
        assert_eq!(eps1, eps3);
        // Same multiset of rows (slot interleaving differs).
        let key = |rows: &[f32]| {
            let mut v: Vec<Vec<u32>> = rows
                .chunks(17)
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
        let mut policy = policy(imitate_config::PolicyKind::Deterministic);
        // A zero std turns every observation into +-inf, and the net's sums into NaN.
        policy.normaliser.std = vec![0.0; 10];
        let mut r = Rollout::new("reacher", 2).unwrap();
        let settings = RolloutSettings {
            seed: 1,
            beta: 0.0,
            mode: ActMode::Deterministic,
            record_rows: true,
            round: 1,
            on_policy: false,
            final_obs: false,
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
