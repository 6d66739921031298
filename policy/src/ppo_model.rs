//! PPO's learner-side model: the Gaussian policy and a value network, each on the native
//! step with its own Adam, trained on one rollout at a time with the clipped surrogate
//! (plus an optional behaviour-cloning term on demonstrations) and the clipped value loss.
//!
//! Conventions (CleanRL's `ppo_continuous_action.py` where it has one): orthogonal
//! initialisation (hidden layers gain sqrt(2), policy head 0.01, value head 1, biases 0)
//! for fresh networks; advantages normalised per minibatch; minibatches are a fresh
//! permutation of the rollout each epoch; actions and log-probabilities in the policy's
//! unit action space (the network's output space, `[-1, 1]` per dimension), where the
//! actors computed them; running observation normalisation clipped to
//! `±clip_observations` (CleanRL's 10); `target_kl` ends the update's epochs for both
//! networks; the value loss reported without `vf_coef`, as CleanRL logs it.
//!
//! Differences, each on purpose: each network's gradient is clipped to `max_grad_norm` on
//! its own (CleanRL clips the two together; they share one optimiser there); the
//! normaliser's statistics are frozen for a rollout and its update, and advance after it
//! (CleanRL's wrapper advances with every step), so the actors and the learner see the
//! same inputs; `target_kl` is checked on the whole rollout after each epoch (CleanRL
//! checks the last minibatch's estimate).

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::meta::{ActionScale, MAX_LOG_STD, Normaliser, PolicyMeta, gaussian_log_prob};
use crate::mlp::{Dense, Policy};
use crate::native::{Loss, NativeMlp, PPO_TARGET_EXTRA};
use crate::state::{NetState, TrainerState};
use crate::train::TrainError;

/// PPO's optimisation settings (the `[ppo]` config section's, resolved).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PpoSettings {
    pub epochs: u32,
    pub minibatches: u32,
    pub clip: f32,
    /// 0: the plain squared error.
    pub value_clip: f32,
    pub vf_coef: f32,
    pub entropy: f32,
    /// 0: no clipping.
    pub max_grad_norm: f32,
    pub adam_eps: f32,
    /// Initial learning rate.
    pub lr: f32,
    /// Weight of the joint behaviour-cloning loss (0: none).
    pub bc_weight: f32,
    /// Stop an update's epochs (both networks') once the approximate KL to the rollout's
    /// policy passes it.
    pub target_kl: Option<f32>,
    /// Running normalisation clips whitened observations to `±` this (0: no clip).
    pub clip_observations: f32,
}

impl PpoSettings {
    /// The settings of a config's `[ppo]` section, with the run's learning rate
    /// (`train.lr`) and joint-loss weight (`algorithm.bc_weight`).
    pub fn from_config(p: &imitate_config::PpoSection, lr: f32, bc_weight: f32) -> Self {
        Self {
            epochs: p.epochs,
            minibatches: p.minibatches,
            clip: p.clip,
            value_clip: p.value_clip,
            vf_coef: p.vf_coef,
            entropy: p.entropy,
            max_grad_norm: p.max_grad_norm,
            adam_eps: p.adam_eps,
            lr,
            bc_weight,
            target_kl: p.target_kl,
            clip_observations: p.clip_observations,
        }
    }
}

/// One rollout, rows in (episode, step) order, ready for [`PpoModel::update`].
#[derive(Debug, Clone, Copy)]
pub struct UpdateBatch<'a> {
    /// Raw observations `[n * obs_dim]`.
    pub obs: &'a [f32],
    /// Executed actions in env units `[n * act_dim]` (before the env's clipping).
    pub actions: &'a [f32],
    /// Log-probabilities of the actions (unit space) under the policy that acted.
    pub logp: &'a [f32],
    pub advantages: &'a [f32],
    pub returns: &'a [f32],
    /// The value network's values of `obs` when the rollout was gathered.
    pub values: &'a [f32],
}

/// What one update did (means over its minibatch steps, or over the rollout after it).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    /// Mean surrogate loss (BC term included) over the update's minibatch steps.
    pub policy_loss: f32,
    /// Mean value loss (`0.5 (V - R)^2`, clipped, without `vf_coef`) over the update's
    /// minibatch steps.
    pub value_loss: f32,
    /// The policy's entropy after the update (per action, nats).
    pub entropy: f32,
    /// `mean((r - 1) - ln r)` over the rollout after the update (Schulman's estimator).
    pub approx_kl: f32,
    /// Fraction of the rollout's rows whose ratio left `[1 - clip, 1 + clip]`.
    pub clip_fraction: f32,
    /// `1 - Var(R - V) / Var(R)` of the values the rollout was gathered with.
    pub explained_variance: f32,
    /// Learning rate of this update.
    pub lr: f32,
    /// Epochs the policy trained (fewer than configured when `target_kl` stopped it; 0 in
    /// a value warm-up).
    pub policy_epochs: u32,
    /// Epochs the value network trained (as the policy's, or all of them in a warm-up).
    pub value_epochs: u32,
}

/// The policy and value networks, the observation normaliser and the optimisers.
pub struct PpoModel {
    meta: PolicyMeta,
    normaliser: Normaliser,
    /// Running observation statistics (None: the normaliser is fixed).
    running: Option<RunningMoments>,
    scale: ActionScale,
    policy: NativeMlp,
    value: NativeMlp,
    settings: PpoSettings,
    rng: ChaCha8Rng,
    /// Demonstrations of the joint loss: raw observations and unit actions; normalised
    /// anew for every update, with the normaliser its rollout's rows are (`demo_x`).
    demos: Option<(Vec<f32>, Vec<f32>)>,
    demo_x: Vec<f32>,
    xb: Vec<f32>,
    yb: Vec<f32>,
    vb: Vec<f32>,
    norm: Vec<f32>,
    /// [`PpoModel::set_threads`]: the policy and value steps of a minibatch run on two
    /// threads of this pool.
    pool: Option<rayon::ThreadPool>,
}

impl PpoModel {
    /// Fresh networks, orthogonally initialised; the log-std starts at `init_log_std`.
    /// `running_norm`: normalise observations by running statistics of the rollouts.
    pub fn new(
        meta: PolicyMeta,
        value_hidden: &[usize],
        init_log_std: f32,
        running_norm: bool,
        settings: PpoSettings,
        seed: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let policy_layers = orthogonal_layers(&meta.layer_dims(), 0.01, &mut rng);
        let log_std = vec![init_log_std.clamp(meta.min_log_std, MAX_LOG_STD); meta.act_dim];
        let od = meta.obs_dim;
        let clip = running_norm.then_some(settings.clip_observations);
        Self::assemble(
            meta,
            Normaliser::identity(od).with_clip(clip),
            running_norm,
            policy_layers,
            log_std,
            value_hidden,
            settings,
            rng,
        )
    }

    /// Fine-tuning: the policy's weights, log-std (or `log_std` for every dimension) and
    /// normaliser from a checkpoint (its normaliser stays fixed: the weights were trained
    /// on those inputs), a fresh value network.
    pub fn from_policy(
        meta: PolicyMeta,
        policy: &Policy,
        log_std: Option<f32>,
        value_hidden: &[usize],
        settings: PpoSettings,
        seed: u64,
    ) -> Result<Self, TrainError> {
        let differences = meta.architecture_differences(&policy.meta);
        if !differences.is_empty() {
            return Err(TrainError::Incompatible(differences.join("; ")));
        }
        let rng = ChaCha8Rng::seed_from_u64(seed);
        let log_std = policy
            .log_std
            .iter()
            .map(|&v| log_std.unwrap_or(v).clamp(meta.min_log_std, MAX_LOG_STD))
            .collect();
        Ok(Self::assemble(
            meta,
            policy.normaliser.clone(),
            false,
            policy.layers.clone(),
            log_std,
            value_hidden,
            settings,
            rng,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        meta: PolicyMeta,
        normaliser: Normaliser,
        running_norm: bool,
        policy_layers: Vec<Dense>,
        log_std: Vec<f32>,
        value_hidden: &[usize],
        settings: PpoSettings,
        mut rng: ChaCha8Rng,
    ) -> Self {
        let mut dims = vec![meta.obs_dim];
        dims.extend_from_slice(value_hidden);
        dims.push(1);
        let value_layers = orthogonal_layers(&dims, 1.0, &mut rng);
        let surrogate = Loss::PpoClip {
            clip: settings.clip,
            entropy: settings.entropy,
        };
        let mut policy = NativeMlp::new(&meta, surrogate, &policy_layers, &log_std);
        let value_loss = Loss::ValueClip {
            clip: settings.value_clip,
            coef: settings.vf_coef,
        };
        let mut value = NativeMlp::new(&meta, value_loss, &value_layers, &[]);
        let max_norm = (settings.max_grad_norm > 0.0).then_some(settings.max_grad_norm);
        policy.set_optimiser(settings.adam_eps, max_norm);
        value.set_optimiser(settings.adam_eps, max_norm);
        Self {
            scale: ActionScale::new(&meta.action_low, &meta.action_high),
            running: running_norm.then(|| RunningMoments::new(meta.obs_dim)),
            meta,
            normaliser,
            policy,
            value,
            settings,
            rng,
            demos: None,
            demo_x: Vec::new(),
            xb: Vec::new(),
            yb: Vec::new(),
            vb: Vec::new(),
            norm: Vec::new(),
            pool: None,
        }
    }

    /// With 2 or more threads, each minibatch steps the policy and the value network at
    /// once, on two threads (the same arithmetic as on one: the networks share nothing).
    pub fn set_threads(&mut self, threads: usize) -> Result<(), TrainError> {
        self.pool = match threads {
            0 | 1 => None,
            _ => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(2)
                    .thread_name(|i| format!("imitate-ppo-{i}"))
                    .build()
                    .map_err(|e| TrainError::Threads(e.to_string()))?,
            ),
        };
        Ok(())
    }

    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The demonstrations of the joint BC loss (raw observations, env-unit actions). Each
    /// update normalises them with the normaliser its rollout was gathered with, so with
    /// running normalisation the BC term sees the inputs the policy acts on.
    pub fn set_demonstrations(&mut self, obs: &[f32], actions: &[f32]) {
        let mut a = actions.to_vec();
        self.scale.to_unit(&mut a);
        self.demos = Some((obs.to_vec(), a));
    }

    /// The demonstrations normalised with the normaliser as it is now, into `demo_x`.
    fn normalise_demonstrations(&mut self) {
        if let Some((obs, _)) = &self.demos {
            self.demo_x.resize(obs.len(), 0.0);
            self.normaliser.apply(obs, &mut self.demo_x);
        }
    }

    /// The joint loss's BC term (the mean NLL of the demonstration rows `rows`, without
    /// `bc_weight`) as the next update would compute it: the same rows through the same
    /// normalisation and loss. None without demonstrations.
    pub fn demonstration_nll(&mut self, rows: &[usize]) -> Option<f32> {
        self.normalise_demonstrations();
        let (_, da) = self.demos.as_ref()?;
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        self.xb.clear();
        self.yb.clear();
        let w = 1.0 / rows.len().max(1) as f32;
        for &j in rows {
            push_demonstration(&mut self.xb, &mut self.yb, &self.demo_x, da, j, od, ad, w);
        }
        // The loss of a batch of BC rows alone is their weighted NLL less the entropy bonus.
        let loss = self.policy.loss(&self.xb, &self.yb, rows.len());
        Some(loss + self.settings.entropy * self.entropy())
    }

    /// The policy's entropy (per action, nats) as its log-std is now.
    fn entropy(&self) -> f32 {
        let ls = &self.policy.params[self.policy.layout.log_std_at..];
        let half_ln_2pi_e = 0.5 * (2.0 * std::f32::consts::PI * std::f32::consts::E).ln();
        ls.iter()
            .map(|l| l.clamp(self.meta.min_log_std, MAX_LOG_STD) + half_ln_2pi_e)
            .sum::<f32>()
    }

    /// The value network's values of raw observations `obs` (`[n * obs_dim]`) into `out`.
    pub fn values(&mut self, obs: &[f32], out: &mut Vec<f32>) {
        let n = obs.len() / self.meta.obs_dim.max(1);
        self.norm.resize(obs.len(), 0.0);
        self.normaliser.apply(obs, &mut self.norm);
        out.clear();
        for chunk in (0..n).step_by(VALUE_CHUNK) {
            let rows = VALUE_CHUNK.min(n - chunk);
            let od = self.meta.obs_dim;
            let x = &self.norm[chunk * od..(chunk + rows) * od];
            out.extend_from_slice(self.value.forward(x, rows));
        }
    }

    /// One PPO update on a rollout: `epochs` passes of `minibatches` minibatches, each a
    /// step of both networks, at learning rate `lr_fraction` x the initial one. Then, with
    /// running normalisation, the rollout's observations join the statistics the next
    /// checkpoint's normaliser is made from.
    pub fn update(
        &mut self,
        r: &UpdateBatch<'_>,
        lr_fraction: f32,
    ) -> Result<PpoStats, TrainError> {
        self.update_parts(r, lr_fraction, true)
    }

    /// [`PpoModel::update`], with `train_policy = false` stepping the value network alone
    /// (a critic warm-up: the policy, and the normaliser, stay as they are).
    pub fn update_parts(
        &mut self,
        r: &UpdateBatch<'_>,
        lr_fraction: f32,
        train_policy: bool,
    ) -> Result<PpoStats, TrainError> {
        let n = r.logp.len();
        if n == 0 {
            return Err(TrainError::EmptyDataset);
        }
        let lr = self.settings.lr * lr_fraction.clamp(0.0, 1.0);
        let (x, a) = self.update_inputs(r, train_policy);
        let parts = (self.settings.minibatches as usize).clamp(1, n);
        let orders = self.epoch_orders(n);
        let (losses, policy_epochs, value_epochs) =
            self.run_epochs(r, (&x, &a), &orders, parts, lr, train_policy);
        let (policy_loss, value_loss) = losses;
        let (approx_kl, clip_fraction) = ratio_stats(
            &mut self.policy,
            &self.meta,
            self.settings.clip,
            &x,
            &a,
            r.logp,
        );
        if let (true, Some(m)) = (train_policy, &mut self.running) {
            m.add(r.obs);
            self.normaliser = m
                .normaliser()
                .with_clip(Some(self.settings.clip_observations));
        }
        let steps = |epochs: u32| (epochs as usize * parts).max(1) as f64;
        Ok(PpoStats {
            policy_loss: if train_policy {
                (policy_loss / steps(policy_epochs)) as f32
            } else {
                f32::NAN
            },
            value_loss: (value_loss / steps(value_epochs)) as f32,
            policy_epochs,
            value_epochs,
            entropy: self.entropy(),
            approx_kl,
            clip_fraction,
            explained_variance: explained_variance(r.returns, r.values),
            lr,
        })
    }

    /// The update's epochs over `orders` (each in `parts` minibatches), the value network
    /// always and the policy when `train_policy`, until `target_kl` stops them: the summed
    /// (policy, value) losses and the epochs each network ran.
    fn run_epochs(
        &mut self,
        r: &UpdateBatch<'_>,
        (x, a): (&[f32], &[f32]),
        orders: &[Vec<usize>],
        parts: usize,
        lr: f32,
        train_policy: bool,
    ) -> ((f64, f64), u32, u32) {
        let (n, od) = (r.logp.len(), self.meta.obs_dim);
        // Each epoch's minibatches: `parts` contiguous ranges of its permutation.
        let slices: Vec<(usize, usize)> = (0..parts)
            .map(|p| (p * n / parts, (p + 1) * n / parts))
            .collect();
        let demos = self
            .demos
            .as_ref()
            .map(|(_, da)| (self.demo_x.as_slice(), da.as_slice()));
        let mut policy_pass = PolicyPass {
            net: &mut self.policy,
            settings: &self.settings,
            demos,
            rng: &mut self.rng,
            xb: &mut self.xb,
            yb: &mut self.yb,
            od,
            ad: self.meta.act_dim,
        };
        let mut value_pass = ValuePass {
            net: &mut self.value,
            xb: &mut self.norm,
            yb: &mut self.vb,
            od,
            coef: self.settings.vf_coef,
        };
        let (meta, pool) = (&self.meta, &self.pool);
        let (mut policy_loss, mut value_loss) = (0.0f64, 0.0f64);
        let (mut policy_epochs, mut value_epochs) = (0u32, 0u32);
        for o in orders {
            let mut run_policy = || {
                if !train_policy {
                    return 0.0;
                }
                slices
                    .iter()
                    .map(|&(lo, hi)| policy_pass.step(r, x, a, &o[lo..hi], lr) as f64)
                    .sum::<f64>()
            };
            let mut run_value = || {
                slices
                    .iter()
                    .map(|&(lo, hi)| value_pass.step(r, x, &o[lo..hi], lr) as f64)
                    .sum::<f64>()
            };
            let (p, v) = match pool {
                Some(pool) => pool.join(run_policy, run_value),
                None => (run_policy(), run_value()),
            };
            policy_loss += p;
            value_loss += v;
            value_epochs += 1;
            if !train_policy {
                continue;
            }
            policy_epochs += 1;
            // CleanRL's `target_kl`: no further epoch, for either network, once the policy
            // has moved this far.
            if let Some(target) = self.settings.target_kl {
                let clip = self.settings.clip;
                let (kl, _) = ratio_stats(policy_pass.net, meta, clip, x, a, r.logp);
                if kl > target {
                    break;
                }
            }
        }
        ((policy_loss, value_loss), policy_epochs, value_epochs)
    }

    /// An update's inputs as the acting policy saw them (through the normaliser) and its
    /// actions in the policy's unit space; the demonstrations, when the policy trains,
    /// through the same normaliser.
    fn update_inputs(&mut self, r: &UpdateBatch<'_>, train_policy: bool) -> (Vec<f32>, Vec<f32>) {
        let mut x = vec![0.0; r.logp.len() * self.meta.obs_dim];
        self.normaliser.apply(r.obs, &mut x);
        let mut a = r.actions.to_vec();
        self.scale.to_unit(&mut a);
        if train_policy {
            self.normalise_demonstrations();
        }
        (x, a)
    }

    /// Every epoch's permutation of `n` rows, drawn first: the two networks then walk the
    /// same minibatches independently (on two threads with `set_threads`), joined once
    /// per epoch.
    fn epoch_orders(&mut self, n: usize) -> Vec<Vec<usize>> {
        let mut order: Vec<usize> = (0..n).collect();
        (0..self.settings.epochs)
            .map(|_| {
                order.shuffle(&mut self.rng);
                order.clone()
            })
            .collect()
    }

    /// `log p(a) - logp` of every row of a rollout (raw observations, env-unit actions,
    /// the actors' log-probabilities) under the policy as it is now: all zero before an
    /// update, when the actors acted with this policy's weights.
    pub fn log_ratios(&mut self, obs: &[f32], actions: &[f32], logp: &[f32]) -> Vec<f32> {
        let mut x = vec![0.0; obs.len()];
        self.normaliser.apply(obs, &mut x);
        let mut a = actions.to_vec();
        self.scale.to_unit(&mut a);
        let mut out = Vec::new();
        let mut all = Vec::with_capacity(logp.len());
        for chunk in (0..logp.len()).step_by(VALUE_CHUNK) {
            let range = chunk..VALUE_CHUNK.min(logp.len() - chunk) + chunk;
            log_ratios_into(&mut self.policy, &self.meta, &x, &a, logp, range, &mut out);
            all.extend_from_slice(&out);
        }
        all
    }

    /// Everything the next update needs after round `round`, beyond the checkpoint's
    /// normaliser: both networks with their Adam moments and steps, the minibatch RNG's
    /// position and the running observation moments (`ppo.running`: count, means,
    /// variances). [`PpoModel::restore`] takes it back.
    pub fn state(&self, round: u32) -> TrainerState {
        let mut extras = std::collections::BTreeMap::new();
        if let Some(m) = &self.running {
            let mut v = vec![m.count];
            v.extend_from_slice(&m.mean);
            v.extend_from_slice(&m.var);
            extras.insert(RUNNING.to_owned(), v);
        }
        let (rng_seed, rng_stream, rng_word_pos) = TrainerState::rng_of(&self.rng);
        TrainerState {
            round,
            architecture: self.architecture(),
            nets: vec![self.policy.state(), self.value.state()],
            ema: None,
            rng_seed,
            rng_stream,
            rng_word_pos,
            extras,
        }
    }

    /// Goes on from `state` and the normaliser of the same round's checkpoint, as if the
    /// model had never stopped: the next update is the one it would have made.
    pub fn restore(
        &mut self,
        state: &TrainerState,
        normaliser: &Normaliser,
    ) -> Result<(), TrainError> {
        let ours = self.architecture();
        if state.architecture != ours {
            return Err(TrainError::Incompatible(format!(
                "PPO state is for {}, this model is {ours}",
                state.architecture
            )));
        }
        let od = self.meta.obs_dim;
        let running = state.extras.get(RUNNING);
        let fits = state.nets.len() == 2
            && normaliser.mean.len() == od
            && match (&self.running, running) {
                (Some(_), Some(v)) => v.len() == 1 + 2 * od,
                (None, None) => true,
                _ => false,
            };
        let sizes = |net: &NativeMlp, s: &NetState| {
            [s.params.len(), s.m.len(), s.v.len()] == [net.params.len(); 3]
        };
        if !(fits && sizes(&self.policy, &state.nets[0]) && sizes(&self.value, &state.nets[1])) {
            return Err(TrainError::Incompatible(
                "PPO state does not fit this model's networks or normalisation".into(),
            ));
        }
        self.policy.restore(&state.nets[0]);
        self.value.restore(&state.nets[1]);
        if let (Some(m), Some(v)) = (&mut self.running, running) {
            m.count = v[0];
            m.mean.copy_from_slice(&v[1..1 + od]);
            m.var.copy_from_slice(&v[1 + od..]);
        }
        self.normaliser = normaliser.clone();
        self.rng = state.rng();
        Ok(())
    }

    /// The policy's architecture and the value network's widths: what a state fits.
    fn architecture(&self) -> String {
        format!(
            "{} value {:?}",
            self.meta.architecture(),
            self.value.layout.dims()
        )
    }

    /// The policy as a checkpoint actors can act with.
    pub fn export(&self, version: u64, round: u32) -> Policy {
        let (layers, log_std) = self.policy.export();
        let mut meta = self.meta.clone();
        meta.weights_version = version;
        meta.round = round;
        Policy::from_parts(meta, self.normaliser.clone(), layers, Vec::new(), log_std)
    }
}

/// The policy's side of an update: minibatches of the surrogate (and the BC term).
struct PolicyPass<'a> {
    net: &'a mut NativeMlp,
    settings: &'a PpoSettings,
    /// The demonstrations' normalised observations and unit actions.
    demos: Option<(&'a [f32], &'a [f32])>,
    rng: &'a mut ChaCha8Rng,
    xb: &'a mut Vec<f32>,
    yb: &'a mut Vec<f32>,
    od: usize,
    ad: usize,
}

impl PolicyPass<'_> {
    /// One step on the rollout rows `rows` (normalised inputs `x`, unit actions `a`):
    /// their advantages normalised over the minibatch, plus as many demonstrations
    /// (drawn with replacement) with the joint loss. Returns the loss.
    fn step(&mut self, r: &UpdateBatch<'_>, x: &[f32], a: &[f32], rows: &[usize], lr: f32) -> f32 {
        let (od, ad) = (self.od, self.ad);
        let m = rows.len();
        let (mut mean, mut sq) = (0.0f64, 0.0f64);
        for &i in rows {
            mean += r.advantages[i] as f64;
        }
        mean /= m as f64;
        for &i in rows {
            sq += (r.advantages[i] as f64 - mean).powi(2);
        }
        // The unbiased standard deviation, as torch's `std()` gives it.
        let std = (sq / (m.max(2) - 1) as f64).sqrt() + 1e-8;
        let demos = match self.demos {
            Some((_, da)) if self.settings.bc_weight > 0.0 => da.len() / ad.max(1),
            _ => 0,
        };
        let bc_rows = if demos > 0 { m } else { 0 };
        self.xb.clear();
        self.yb.clear();
        let w_ppo = 1.0 / m as f32;
        for &i in rows {
            self.xb.extend_from_slice(&x[i * od..(i + 1) * od]);
            self.yb.extend_from_slice(&a[i * ad..(i + 1) * ad]);
            let adv = ((r.advantages[i] as f64 - mean) / std) as f32;
            self.yb.extend_from_slice(&[r.logp[i], adv, w_ppo, 0.0]);
        }
        if let (true, Some((dx, da))) = (bc_rows > 0, self.demos) {
            use rand::Rng;
            let w_bc = self.settings.bc_weight / bc_rows as f32;
            for _ in 0..bc_rows {
                let j = self.rng.random_range(0..demos);
                push_demonstration(self.xb, self.yb, dx, da, j, od, ad, w_bc);
            }
        }
        let total = m + bc_rows;
        debug_assert_eq!(self.yb.len(), total * (ad + PPO_TARGET_EXTRA));
        self.net.step(self.xb, self.yb, total, lr)
    }
}

/// Demonstration `j` (its normalised observation in `dx`, unit action in `da`) as a BC
/// row of the joint loss with weight `w`.
#[allow(clippy::too_many_arguments)]
fn push_demonstration(
    xb: &mut Vec<f32>,
    yb: &mut Vec<f32>,
    dx: &[f32],
    da: &[f32],
    j: usize,
    od: usize,
    ad: usize,
    w: f32,
) {
    xb.extend_from_slice(&dx[j * od..(j + 1) * od]);
    yb.extend_from_slice(&da[j * ad..(j + 1) * ad]);
    yb.extend_from_slice(&[0.0, 0.0, w, 1.0]);
}

/// The value network's side of an update: minibatches of the (clipped) value loss.
struct ValuePass<'a> {
    net: &'a mut NativeMlp,
    xb: &'a mut Vec<f32>,
    yb: &'a mut Vec<f32>,
    od: usize,
    /// `vf_coef`, which the loss the network steps on carries and the reported one not.
    coef: f32,
}

impl ValuePass<'_> {
    /// One step on the rollout rows `rows`; returns their value loss without `vf_coef`.
    fn step(&mut self, r: &UpdateBatch<'_>, x: &[f32], rows: &[usize], lr: f32) -> f32 {
        let od = self.od;
        self.xb.clear();
        self.yb.clear();
        for &i in rows {
            self.xb.extend_from_slice(&x[i * od..(i + 1) * od]);
            self.yb.extend_from_slice(&[r.returns[i], r.values[i]]);
        }
        let loss = self.net.step(self.xb, self.yb, rows.len(), lr);
        if self.coef > 0.0 {
            loss / self.coef
        } else {
            loss
        }
    }
}

/// Approximate KL (`mean((r - 1) - ln r)`) and clip fraction of `policy` against the
/// rollout's log-probabilities `old`, on its normalised inputs `x` and unit actions `a`.
fn ratio_stats(
    policy: &mut NativeMlp,
    meta: &PolicyMeta,
    clip: f32,
    x: &[f32],
    a: &[f32],
    old: &[f32],
) -> (f32, f32) {
    let n = old.len();
    let (mut kl, mut clipped) = (0.0f64, 0usize);
    let mut log_ratios = Vec::new();
    for chunk in (0..n).step_by(VALUE_CHUNK) {
        let rows = VALUE_CHUNK.min(n - chunk);
        log_ratios_into(
            policy,
            meta,
            x,
            a,
            old,
            chunk..chunk + rows,
            &mut log_ratios,
        );
        for &log_ratio in &log_ratios {
            let log_ratio = log_ratio as f64;
            kl += log_ratio.exp() - 1.0 - log_ratio;
            if (log_ratio.exp() - 1.0).abs() > clip as f64 {
                clipped += 1;
            }
        }
    }
    ((kl / n as f64) as f32, clipped as f32 / n as f32)
}

/// `log p(a_i) - old_i` of the rows `range` under `policy` (normalised inputs `x`, unit
/// actions `a`) into `out`, scored as the actors score them ([`gaussian_log_prob`]).
fn log_ratios_into(
    policy: &mut NativeMlp,
    meta: &PolicyMeta,
    x: &[f32],
    a: &[f32],
    old: &[f32],
    range: std::ops::Range<usize>,
    out: &mut Vec<f32>,
) {
    let (od, ad) = (meta.obs_dim, meta.act_dim);
    let ls: Vec<f32> = policy.params[policy.layout.log_std_at..]
        .iter()
        .map(|l| l.clamp(meta.min_log_std, MAX_LOG_STD))
        .collect();
    let rows = range.len();
    let mu = policy.forward(&x[range.start * od..range.end * od], rows);
    out.clear();
    for (r, i) in range.enumerate() {
        let unit = a[i * ad..(i + 1) * ad].iter().copied();
        let logp = gaussian_log_prob(unit, &mu[r * ad..(r + 1) * ad], ls.iter().copied());
        out.push(logp - old[i]);
    }
}

/// Rows per forward pass when computing values and ratios.
const VALUE_CHUNK: usize = 4096;

/// `1 - Var(returns - values) / Var(returns)`; NaN when the returns do not vary.
pub fn explained_variance(returns: &[f32], values: &[f32]) -> f32 {
    let n = returns.len().max(1) as f64;
    let var = |xs: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = xs.collect();
        let m = v.iter().sum::<f64>() / n;
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let vr = var(&mut returns.iter().map(|&r| r as f64));
    if vr == 0.0 {
        return f32::NAN;
    }
    let vd = var(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64));
    (1.0 - vd / vr) as f32
}

/// Orthogonally initialised layers of `dims` (hidden gain sqrt(2), the last `head_gain`),
/// biases zero.
fn orthogonal_layers(dims: &[usize], head_gain: f32, rng: &mut ChaCha8Rng) -> Vec<Dense> {
    let last = dims.len().saturating_sub(2);
    dims.windows(2)
        .enumerate()
        .map(|(i, w)| {
            let gain = if i == last {
                head_gain
            } else {
                std::f32::consts::SQRT_2
            };
            Dense {
                weight: crate::init::orthogonal(w[1], w[0], gain, rng),
                bias: vec![0.0; w[1]],
                inputs: w[0],
                outputs: w[1],
            }
        })
        .collect()
}

/// The name of the running observation moments in a [`TrainerState`].
const RUNNING: &str = "ppo.running";

/// Running mean and variance over every row seen (Chan et al.'s parallel update, as
/// gymnasium's `RunningMeanStd`).
#[derive(Debug, Clone)]
struct RunningMoments {
    count: f64,
    mean: Vec<f64>,
    var: Vec<f64>,
}

impl RunningMoments {
    fn new(dim: usize) -> Self {
        Self {
            count: 0.0,
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
        }
    }

    fn add(&mut self, rows: &[f32]) {
        let dim = self.mean.len();
        let n = (rows.len() / dim.max(1)) as f64;
        if n == 0.0 {
            return;
        }
        let mut mean = vec![0.0f64; dim];
        for row in rows.chunks_exact(dim) {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += x as f64 / n;
            }
        }
        let mut var = vec![0.0f64; dim];
        for row in rows.chunks_exact(dim) {
            for ((v, &x), m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (x as f64 - m).powi(2) / n;
            }
        }
        let total = self.count + n;
        for j in 0..dim {
            let delta = mean[j] - self.mean[j];
            let m2 = self.var[j] * self.count + var[j] * n + delta * delta * self.count * n / total;
            self.mean[j] += delta * n / total;
            self.var[j] = m2 / total;
        }
        self.count = total;
    }

    fn normaliser(&self) -> Normaliser {
        Normaliser {
            mean: self.mean.iter().map(|&m| m as f32).collect(),
            std: self
                .var
                .iter()
                .map(|&v| ((v + 1e-8).sqrt() as f32).max(Normaliser::MIN_STD))
                .collect(),
            clip: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ActMode;
    use imitate_config::PolicyKind;
    use rand::Rng;

    fn settings(bc_weight: f32) -> PpoSettings {
        let mut s = PpoSettings::from_config(&Default::default(), 3e-3, bc_weight);
        s.minibatches = 4;
        s
    }

    /// The rollout `r` (obs, actions, log-probabilities, rewards) with these advantages,
    /// returns and values.
    fn batch<'a>(
        r: &'a [Vec<f32>],
        advantages: &'a [f32],
        returns: &'a [f32],
        values: &'a [f32],
    ) -> UpdateBatch<'a> {
        UpdateBatch {
            obs: &r[0],
            actions: &r[1],
            logp: &r[2],
            advantages,
            returns,
            values,
        }
    }

    /// A one-step task: reward `-|a - target(obs)|^2` in unit actions. Returns the mean
    /// reward of the policy's sampled actions over `n` fresh observations, and the rollout.
    fn rollout(model: &PpoModel, n: usize, rng: &mut ChaCha8Rng) -> (f32, Vec<Vec<f32>>) {
        let mut policy = model.export(1, 0);
        let (mut obs, mut act, mut logp, mut rew) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..n {
            let o: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut a = vec![0.0; 2];
            policy.act(&o, &mut a, ActMode::Deterministic, rng);
            logp.push(policy.add_noise_logp(0, &mut a, rng));
            let target = [0.5 * o[0], -0.4 * o[1] + 0.2];
            // Unit actions: the second dimension's range is [-2, 2].
            let r = -((a[0] - target[0]).powi(2) + (a[1] / 2.0 - target[1]).powi(2));
            obs.extend_from_slice(&o);
            act.extend_from_slice(&a);
            rew.push(r);
        }
        let mean = rew.iter().sum::<f32>() / n as f32;
        (mean, vec![obs, act, logp, rew])
    }

    /// A model rebuilt from the seed and restored from a saved state (through its bytes)
    /// and the checkpoint's normaliser makes the same next update as the model that never
    /// stopped: byte-identical weights, value network included, with running
    /// normalisation; a state of another value network is refused.
    #[test]
    fn a_restored_model_makes_the_update_the_running_one_makes() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let fresh = || PpoModel::new(meta.clone(), &[16], 0.0, true, settings(0.0), 3);
        let update = |m: &mut PpoModel, seed: u64| {
            let (_, r) = rollout(m, 200, &mut ChaCha8Rng::seed_from_u64(seed));
            let mut values = Vec::new();
            m.values(&r[0], &mut values);
            let adv: Vec<f32> = r[3].iter().zip(&values).map(|(r, v)| r - v).collect();
            m.update(&batch(&r, &adv, &r[3], &values), 0.7).unwrap();
        };
        let mut going = fresh();
        update(&mut going, 1);
        let bytes = going.state(1).to_safetensors();
        let checkpoint = going.export(2, 1);
        update(&mut going, 2);
        let mut back = fresh();
        let state = TrainerState::from_safetensors(&bytes).unwrap();
        back.restore(&state, &checkpoint.normaliser).unwrap();
        update(&mut back, 2);
        assert_eq!(
            going.export(3, 2).to_safetensors(),
            back.export(3, 2).to_safetensors()
        );
        let (mut v1, mut v2) = (Vec::new(), Vec::new());
        going.values(&[0.3, -0.2, 0.9], &mut v1);
        back.values(&[0.3, -0.2, 0.9], &mut v2);
        assert_eq!(v1[0].to_bits(), v2[0].to_bits());
        let mut other = PpoModel::new(meta.clone(), &[8], 0.0, true, settings(0.0), 3);
        let e = other.restore(&state, &checkpoint.normaliser).unwrap_err();
        assert!(e.to_string().contains("PPO state is for"), "{e}");
    }

    /// PPO improves the one-step task's reward well past what the initial policy gets
    /// (a sign error in the surrogate would make it worse).
    #[test]
    fn ppo_updates_raise_the_reward_of_a_one_step_task() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut model = PpoModel::new(meta, &[16], 0.0, true, settings(0.0), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (first, _) = rollout(&model, 2000, &mut rng);
        for _ in 0..40 {
            let (_, r) = rollout(&model, 256, &mut rng);
            let mut values = Vec::new();
            model.values(&r[0], &mut values);
            let adv: Vec<f32> = r[3].iter().zip(&values).map(|(r, v)| r - v).collect();
            let stats = model.update(&batch(&r, &adv, &r[3], &values), 1.0).unwrap();
            assert!(
                stats.approx_kl.is_finite() && stats.approx_kl >= 0.0,
                "{stats:?}"
            );
            assert!((0.0..=1.0).contains(&stats.clip_fraction), "{stats:?}");
        }
        let (last, _) = rollout(&model, 2000, &mut rng);
        assert!(last > 0.3 * first, "reward {first} -> {last}");
    }

    /// With the joint loss on demonstrations of the target and no advantage signal, the
    /// policy's mean moves to the demonstrations.
    #[test]
    fn the_joint_bc_term_pulls_the_policy_to_the_demonstrations() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut model = PpoModel::new(meta, &[16], 0.0, false, settings(1.0), 4);
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let (obs, act): (Vec<f32>, Vec<f32>) = {
            let o: Vec<f32> = (0..3 * 512).map(|_| rng.random_range(-1.0..1.0)).collect();
            let a = o
                .chunks_exact(3)
                .flat_map(|o| [0.5 * o[0], 2.0 * (-0.4 * o[1] + 0.2)])
                .collect();
            (o, a)
        };
        model.set_demonstrations(&obs, &act);
        let error = |m: &PpoModel| {
            let mut p = m.export(1, 0);
            let mut out = vec![0.0; act.len()];
            let mut r = ChaCha8Rng::seed_from_u64(0);
            p.act(&obs, &mut out, ActMode::Deterministic, &mut r);
            out.iter()
                .zip(&act)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f32>()
                / act.len() as f32
        };
        let before = error(&model);
        for _ in 0..30 {
            let (_, r) = rollout(&model, 128, &mut rng);
            let zeros = vec![0.0; 128];
            model
                .update(&batch(&r, &zeros, &zeros, &zeros), 1.0)
                .unwrap();
        }
        let after = error(&model);
        assert!(
            after < 0.2 * before,
            "demonstration error {before} -> {after}"
        );
    }

    /// A rollout of `n` rows whose observations sit around `offset` (so running
    /// statistics move far from the identity), with zero advantages.
    fn update_with(
        model: &mut PpoModel,
        n: usize,
        offset: f32,
        lr: f32,
        rng: &mut ChaCha8Rng,
    ) -> PpoStats {
        let (_, mut r) = rollout(model, n, rng);
        r[0].iter_mut().for_each(|o| *o = *o * 3.0 + offset);
        // The log-probabilities under the policy as it is (the rows' actions are its own
        // draws for other observations: any finite values serve a zero-advantage update).
        let logp: Vec<f32> = model
            .log_ratios(&r[0], &r[1], &vec![0.0; n])
            .into_iter()
            .collect();
        let zeros = vec![0.0; n];
        let mut values = Vec::new();
        model.values(&r[0], &mut values);
        model
            .update(
                &UpdateBatch {
                    obs: &r[0],
                    actions: &r[1],
                    logp: &logp,
                    advantages: &zeros,
                    returns: &r[3],
                    values: &values,
                },
                lr,
            )
            .unwrap()
    }

    /// The negative log-likelihood of `act` (env units) for `obs` under `p`, by hand: the
    /// exported policy's normaliser and mean, its clamped log-std, in unit actions.
    fn nll_by_hand(p: &mut Policy, obs: &[f32], act: &[f32]) -> f32 {
        let mut mean = vec![0.0; act.len()];
        p.act(
            obs,
            &mut mean,
            ActMode::Deterministic,
            &mut ChaCha8Rng::seed_from_u64(0),
        );
        let (c, h) = (
            p.action_scale().centre.clone(),
            p.action_scale().half.clone(),
        );
        let mut nll = 0.0f64;
        for j in 0..act.len() {
            let l = p.log_std()[j].clamp(p.meta.min_log_std, MAX_LOG_STD) as f64;
            let a = ((act[j] - c[j]) / h[j]) as f64;
            let m = ((mean[j] - c[j]) / h[j]) as f64;
            let z = (a - m) / l.exp();
            nll += 0.5 * z * z + l + 0.5 * (2.0 * std::f64::consts::PI).ln();
        }
        nll as f32
    }

    /// With running normalisation, the joint loss's BC term is computed on the
    /// demonstrations normalised as the update's rollout is: after several updates have
    /// moved the statistics, an update at learning rate 0 (so the policy stays put) on zero
    /// advantages reports exactly `bc_weight` x the demonstration's NLL under the current
    /// normaliser. (The demonstrations used to be normalised once, with the first update's
    /// identity normaliser.)
    #[test]
    fn the_joint_bc_term_sees_the_normaliser_of_its_update() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut model = PpoModel::new(meta, &[16], -0.5, true, settings(0.5), 5);
        let (demo_obs, demo_act) = ([4.0f32, -3.0, 6.0], [0.3f32, -1.2]);
        model.set_demonstrations(&demo_obs, &demo_act);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for k in 0..4 {
            update_with(&mut model, 256, 2.0 + k as f32, 1.0, &mut rng);
        }
        let normaliser = model.normaliser().clone();
        assert!(
            (normaliser.mean[0] - 3.0).abs() < 1.0 && normaliser.std[0] > 1.3,
            "the statistics moved: {normaliser:?}"
        );
        let want = 0.5 * nll_by_hand(&mut model.export(1, 0), &demo_obs, &demo_act);
        let stats = update_with(&mut model, 256, 6.0, 0.0, &mut rng);
        assert!(
            (stats.policy_loss - want).abs() <= 1e-4 * want.abs().max(1.0),
            "BC term {} against {want} by hand",
            stats.policy_loss
        );
    }

    /// The reported value loss is `0.5 (V - R)^2` averaged, without `vf_coef` (at
    /// learning rate 0 the values do not move, so it is known by hand).
    #[test]
    fn the_reported_value_loss_leaves_out_vf_coef() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut model = PpoModel::new(meta, &[16], 0.0, false, settings(0.0), 6);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let (_, r) = rollout(&model, 64, &mut rng);
        let mut values = Vec::new();
        model.values(&r[0], &mut values);
        let want = r[3]
            .iter()
            .zip(&values)
            .map(|(ret, v)| 0.5 * ((v - ret) as f64).powi(2))
            .sum::<f64>()
            / 64.0;
        let zeros = vec![0.0; 64];
        let stats = model
            .update(&batch(&r, &zeros, &r[3], &values), 0.0)
            .unwrap();
        assert!(
            (stats.value_loss as f64 - want).abs() < 1e-5 * want.max(1e-3),
            "{} against {want}",
            stats.value_loss
        );
    }

    /// `target_kl` ends the update's epochs for the value network too: a tiny target stops
    /// both after the first epoch, leaving both networks exactly as a one-epoch update.
    #[test]
    fn target_kl_stops_the_policy_and_the_value_network_together() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut stopped = settings(0.0);
        stopped.target_kl = Some(1e-12);
        let mut one = settings(0.0);
        one.epochs = 1;
        let mut a = PpoModel::new(meta.clone(), &[16], 0.0, false, stopped, 7);
        let mut b = PpoModel::new(meta, &[16], 0.0, false, one, 7);
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let (_, r) = rollout(&a, 128, &mut rng);
        let mut values = Vec::new();
        a.values(&r[0], &mut values);
        let adv: Vec<f32> = r[3].iter().zip(&values).map(|(r, v)| r - v).collect();
        let batch = batch(&r, &adv, &r[3], &values);
        let sa = a.update(&batch, 1.0).unwrap();
        let sb = b.update(&batch, 1.0).unwrap();
        assert_eq!((sa.policy_epochs, sa.value_epochs), (1, 1), "{sa:?}");
        assert_eq!((sb.policy_epochs, sb.value_epochs), (1, 1));
        let (mut va, mut vb) = (Vec::new(), Vec::new());
        a.values(&r[0], &mut va);
        b.values(&r[0], &mut vb);
        assert_eq!(
            va, vb,
            "the value network trained on after the policy stopped"
        );
        assert_eq!(a.export(1, 0).parameters(), b.export(1, 0).parameters());
    }

    /// Each minibatch's advantages are normalised over that minibatch (mean 0 and, with
    /// torch's unbiased estimator, standard deviation 1), not over the rollout.
    #[test]
    fn advantages_are_normalised_per_minibatch() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut model = PpoModel::new(meta, &[16], 0.0, false, settings(0.0), 8);
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let (_, r) = rollout(&model, 40, &mut rng);
        let adv: Vec<f32> = (0..40).map(|i| (i * i) as f32 * 0.1 - 3.0).collect();
        let zeros = vec![0.0; 40];
        let batch = batch(&r, &adv, &zeros, &zeros);
        let (od, ad) = (3, 2);
        let mut x = vec![0.0; 40 * od];
        model.normaliser.apply(&r[0], &mut x);
        let a = r[1].clone();
        let rows = [3usize, 17, 25, 39, 8];
        let mut pass = PolicyPass {
            net: &mut model.policy,
            settings: &model.settings,
            demos: None,
            rng: &mut model.rng,
            xb: &mut model.xb,
            yb: &mut model.yb,
            od,
            ad,
        };
        pass.step(&batch, &x, &a, &rows, 0.0);
        let picked: Vec<f64> = rows.iter().map(|&i| adv[i] as f64).collect();
        let mean = picked.iter().sum::<f64>() / 5.0;
        let std = (picked.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
        for (k, row) in model.yb.chunks_exact(ad + PPO_TARGET_EXTRA).enumerate() {
            let want = ((picked[k] - mean) / (std + 1e-8)) as f32;
            assert!(
                (row[ad + 1] - want).abs() < 1e-6,
                "row {k}: {} vs {want}",
                row[ad + 1]
            );
        }
    }

    /// Running normalisation clips whitened observations to `±clip_observations`, in the
    /// learner and in the exported policy alike (saved with it).
    #[test]
    fn running_normalisation_clips_whitened_observations() {
        let meta = crate::train::tests::meta(PolicyKind::Gaussian);
        let mut model = PpoModel::new(meta, &[16], 0.0, true, settings(0.0), 9);
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        update_with(&mut model, 256, 0.0, 1.0, &mut rng);
        let n = model.normaliser().clone();
        assert_eq!(n.clip, Some(10.0));
        let far = [1e4f32, -1e4, 0.0];
        let mut out = [0.0f32; 3];
        n.apply(&far, &mut out);
        assert_eq!(&out[..2], &[10.0, -10.0]);
        let bytes = model.export(1, 0).to_safetensors();
        let back = Policy::from_safetensors(&bytes, None).unwrap();
        assert_eq!(back.normaliser, n);
        let mut fixed = settings(0.0);
        fixed.clip_observations = 0.0;
        let unclipped = PpoModel::new(
            crate::train::tests::meta(PolicyKind::Gaussian),
            &[16],
            0.0,
            true,
            fixed,
            9,
        );
        assert_eq!(unclipped.normaliser().clip, None);
    }

    #[test]
    fn running_moments_match_the_whole_data() {
        let data: Vec<f32> = (0..60)
            .map(|i| ((i * 37) % 11) as f32 * 0.3 - 1.0)
            .collect();
        let mut m = RunningMoments::new(3);
        m.count = 0.0;
        m.add(&data[..18]);
        m.add(&data[18..]);
        let whole = Normaliser::fit(&data, 3);
        let got = m.normaliser();
        for j in 0..3 {
            assert!((got.mean[j] - whole.mean[j]).abs() < 1e-5);
            assert!((got.std[j] - whole.std[j]).abs() < 1e-4);
        }
    }

    #[test]
    fn explained_variance_is_one_for_exact_values_and_zero_for_the_mean() {
        let r = [1.0f32, 2.0, 4.0, -1.0];
        assert!((explained_variance(&r, &r) - 1.0).abs() < 1e-6);
        let mean = [1.5f32; 4];
        assert!(explained_variance(&r, &mean).abs() < 1e-6);
        assert!(explained_variance(&[2.0; 3], &[0.0; 3]).is_nan());
    }
}
