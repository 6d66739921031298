//! PPO: synchronous on-policy rounds over the same wire.
//!
//! Round 0 evaluates the initial policy (fresh, or `train.init_from`'s checkpoint). Each
//! round `r >= 1` then: the actors roll out `episodes_per_round` whole episodes with the
//! newest weights (`ROLLOUT`: sampled actions, each row with its log-probability, a
//! truncated episode followed by its final observation); the learner drops and counts
//! rows stamped with another weights version, computes values, scales rewards, computes
//! GAE (truncations bootstrap from the final observation's value, see
//! [`crate::advantage`]), runs one PPO update ([`imitate_policy::ppo_model::PpoModel`]),
//! publishes and checkpoints the new weights, evaluates them and logs the round. Episode
//! `j` of a round is seeded from the run seed, the round and `j` alone and runs on actor
//! `j % N`, so a run's data depend on its seed, not on the actor count.
//!
//! Every round's checkpoint comes with the model's whole state (both networks and their
//! Adam moments, the minibatch RNG, the running observation moments) and the reward
//! scaler's statistics, so a resumed run makes exactly the updates it would have made.

use std::time::Instant;

use imitate_config::Config;
use imitate_envs::EnvSpec;
use imitate_policy::ppo_model::{PpoModel, PpoSettings, UpdateBatch};
use imitate_policy::{Policy, PolicyMeta, TrainerState};
use imitate_protocol::Service;
use imitate_protocol::messages::{TransitionLayout, phase, row_flags};
use imitate_protocol::seeds::{command_seed, ppo_seed};

use crate::LearnerError;
use crate::advantage::{Step, gae};
use crate::algorithm::{Algorithm, RoundContext};
use crate::inputs::policy_meta;
use crate::log::{PpoColumns, RoundRecord};
use crate::resume::ResumePoint;
use crate::service::Progress;

/// The PPO settings of `config`.
pub fn settings(config: &Config) -> PpoSettings {
    PpoSettings::from_config(
        &config.ppo,
        config.train.lr as f32,
        config.algorithm.bc_weight,
    )
}

/// A PPO run's model and reward statistics.
pub(crate) struct Ppo<'a> {
    config: &'a Config,
    spec: &'a EnvSpec,
    model: PpoModel,
    version: u64,
    rewards: RewardScaler,
    layout: TransitionLayout,
}

/// One round's on-policy rows and what its episodes reported.
struct Gathered {
    /// Whole rows, sorted by (episode, step).
    rows: Vec<f32>,
    returns: Vec<f64>,
    successes: usize,
    episodes: usize,
}

/// The name of the reward scaler's statistics in a [`TrainerState`].
const REWARDS: &str = "ppo.rewards";

impl<'a> Ppo<'a> {
    /// The model: fresh, or the policy of `train.init_from` with a fresh value network;
    /// with `algorithm.bc_weight`, the demonstrations of `algorithm.bc_dataset`.
    pub(crate) fn build(
        config: &'a Config,
        spec: &'a EnvSpec,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Self, LearnerError> {
        let meta = policy_meta(config, spec);
        let seed = ppo_seed(config.run.seed);
        let (s, p) = (settings(config), &config.ppo);
        let mut model = match &config.train.init_from {
            Some(path) => {
                let policy = Policy::load(path, Some(spec.id))?;
                let log_std = match p.init_log_std {
                    Some(l) => format!("log-std set to {l}"),
                    None => "its log-std".into(),
                };
                progress(Progress::Status(&format!(
                    "learner: fine-tuning {} ({log_std}, its normaliser; a fresh value network)",
                    path.display()
                )));
                PpoModel::from_policy(meta, &policy, p.init_log_std, &p.value_hidden, s, seed)?
            }
            None => PpoModel::new(
                meta,
                &p.value_hidden,
                config.policy.init_log_std,
                p.normalise_observations,
                s,
                seed,
            ),
        };
        if let (true, Some(dir)) = (
            config.algorithm.bc_weight > 0.0,
            &config.algorithm.bc_dataset,
        ) {
            let rows = crate::shards::load(dir, spec.id, spec.obs_dim, spec.act_dim)?;
            progress(Progress::Status(&format!(
                "learner: joint loss {} x BC on {} demonstration rows from {}",
                config.algorithm.bc_weight,
                rows.len(),
                dir.display()
            )));
            model.set_demonstrations(&rows.obs, &rows.actions);
        }
        model.set_threads(config.train.threads)?;
        Ok(Self {
            config,
            spec,
            model,
            version: 0,
            rewards: RewardScaler::new(config.ppo.gamma),
            layout: TransitionLayout {
                obs_dim: spec.obs_dim,
                act_dim: spec.act_dim,
            },
        })
    }

    /// Round 0: the initial policy, published, checkpointed and evaluated as it is.
    fn initial<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
    ) -> Result<RoundRecord, LearnerError> {
        let t0 = Instant::now();
        self.version = 1;
        let policy = self.publish_and_checkpoint(ctx, 0)?;
        self.evaluate_and_log(ctx, 0, t0, &policy, None)
    }

    /// A rollout round: roll out, update, publish and checkpoint, evaluate, log.
    fn update<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<RoundRecord, LearnerError> {
        let t0 = Instant::now();
        let episodes = self.config.algorithm.episodes_per_round;
        let g = self.gather(ctx, round, episodes)?;
        let collect_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let batch = self.prepare(&g.rows);
        check_batch(&batch, round)?;
        let fraction = lr_fraction(
            round,
            self.config.algorithm.rounds,
            self.config.ppo.anneal_lr,
        );
        let warming = round <= self.config.ppo.value_warmup;
        let stats = self
            .model
            .update_parts(&batch.update_batch(), fraction, !warming)?;
        let train_seconds = t1.elapsed().as_secs_f64();
        self.version += 1;
        let policy = self.publish_and_checkpoint(ctx, round)?;
        let steps = batch.logp.len() as u64;
        let n = g.returns.len().max(1) as f64;
        let mean = g.returns.iter().sum::<f64>() / n;
        let std = (g.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        let ppo = PpoColumns {
            rollout_return_std: std,
            rollout_success: g.successes as f64 / g.episodes.max(1) as f64,
            policy_loss: stats.policy_loss,
            value_loss: stats.value_loss,
            entropy: stats.entropy,
            approx_kl: stats.approx_kl,
            clip_fraction: stats.clip_fraction,
            explained_variance: stats.explained_variance,
            // Set with the round's log line, over the round's whole wall time.
            steps_per_second: f64::NAN,
        };
        let parts = RoundParts {
            collect_seconds,
            train_seconds,
            rollout_return: mean,
            steps,
            ppo,
        };
        self.evaluate_and_log(ctx, round, t0, &policy, Some(parts))
    }

    /// The policy as weights version `self.version`: broadcast, and saved as the round's
    /// checkpoint with everything the next update needs.
    fn publish_and_checkpoint<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<Policy, LearnerError> {
        let policy = self.model.export(self.version, round);
        ctx.svc.publish(&policy)?;
        let mut state = self.model.state(round);
        let r = &self.rewards;
        state
            .extras
            .insert(REWARDS.into(), vec![r.count, r.mean, r.m2]);
        ctx.files.checkpoint(round, &policy, Some(&state))?;
        Ok(policy)
    }

    /// Evaluates the weights just published and logs the round.
    fn evaluate_and_log<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
        t0: Instant,
        policy: &Policy,
        parts: Option<RoundParts>,
    ) -> Result<RoundRecord, LearnerError> {
        let t2 = Instant::now();
        let c = self.config;
        let at = (round, self.version);
        let (eval, broadcast_us) = ctx.svc.evaluate(at, c, self.spec, &mut *ctx.progress)?;
        let eval_seconds = t2.elapsed().as_secs_f64();
        let before = ctx.files.records().last().map_or(0, |r| r.env_steps);
        let mut rec = RoundRecord {
            round,
            beta: 0.0,
            samples: 0,
            wall_seconds: ctx.wall_seconds(),
            collect_seconds: 0.0,
            train_seconds: 0.0,
            eval_seconds,
            train_loss: f32::NAN,
            validation_loss: f32::NAN,
            train_samples_per_second: f64::NAN,
            rollout_return: f64::NAN,
            eval,
            rows: ctx.svc.rows,
            weights_version: self.version,
            broadcast_us,
            env_steps: before,
            ppo: PpoColumns::default(),
            peers_left: ctx.svc.peers_left(),
            resumes: ctx.svc.resumes,
        };
        if let Some(p) = parts {
            let steps_per_update = (c.ppo.epochs * c.ppo.minibatches) as f64;
            rec.samples = p.steps as usize;
            rec.collect_seconds = p.collect_seconds;
            rec.train_seconds = p.train_seconds;
            rec.train_loss = p.ppo.policy_loss;
            rec.train_samples_per_second = steps_per_update * p.steps as f64
                / c.ppo.minibatches.max(1) as f64
                / p.train_seconds.max(1e-9);
            rec.rollout_return = p.rollout_return;
            rec.env_steps = before + p.steps;
            rec.ppo = p.ppo;
        }
        let seconds = t0.elapsed().as_secs_f64().max(1e-9);
        rec.ppo.steps_per_second = (rec.env_steps - before) as f64 / seconds;
        ctx.files.finish_round(&rec, policy)?;
        Ok(rec)
    }

    /// Sends `ROLLOUT` and gathers its rows: every block's kept attempt (its end-of-block
    /// marker and `DONE`). Rows of another weights version are counted stale and left out.
    fn gather<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
        episodes: u32,
    ) -> Result<Gathered, LearnerError> {
        let peers = &mut *ctx.svc;
        peers.at = (round, "rolling out");
        let seed = command_seed(self.config.run.seed, round, phase::ROLLOUT);
        let version = self.version;
        let stride = self.layout.stride();
        let mut rows = Vec::new();
        let (mut returns, mut successes, mut reported) = (Vec::new(), 0, 0);
        let cmd = peers.command(phase::ROLLOUT, round, 0.0, episodes, version, seed)?;
        peers.gather(cmd, &mut *ctx.progress, |a, acc| {
            rows.extend_from_slice(&a.rows);
            for r in &a.reports {
                reported += 1;
                if r.error == 0 {
                    returns.push((r.episode, r.episode_return as f64));
                    successes += r.success as usize;
                }
            }
            acc.dropped_stale += a.stale;
            acc.produced += a.done.map_or(0, |d| d.rows);
        })?;
        // In episode order, so sums over them do not depend on who ran what.
        returns.sort_by_key(|(j, _)| *j);
        let returns: Vec<f64> = returns.into_iter().map(|(_, r)| r).collect();
        peers.rows.stored += (rows.len() / stride) as u64;
        Ok(Gathered {
            rows: sort_rows(rows, self.layout),
            returns,
            successes,
            episodes: reported,
        })
    }

    /// Values, scaled rewards, GAE and returns of a round's sorted rows.
    fn prepare(&mut self, rows: &[f32]) -> Batch {
        let p = &self.config.ppo;
        let scaler = p
            .scale_rewards
            .then_some((&mut self.rewards, p.clip_rewards));
        let model = &mut self.model;
        prepare(rows, self.layout, model, scaler, p.gamma, p.gae_lambda)
    }
}

impl Algorithm for Ppo<'_> {
    fn meta(&self) -> &PolicyMeta {
        self.model.meta()
    }

    fn describe(&self) -> String {
        format!("PPO, {}", self.model.meta().describe())
    }

    fn version(&self) -> u64 {
        self.version
    }

    fn export(&self, version: u64, round: u32) -> Result<Policy, LearnerError> {
        Ok(self.model.export(version, round))
    }

    /// The model's state and the reward statistics saved with the last finished round's
    /// checkpoint, and that checkpoint's normaliser.
    fn resume(
        &mut self,
        point: &ResumePoint,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(), LearnerError> {
        let last = point.last();
        let missing = |what: &str| LearnerError::Resume {
            message: format!(
                "round {r}'s checkpoint has no {what} (checkpoints/round-{r:03}.trainer.\
                 safetensors: a PPO run of an imitate that did not save it cannot go on \
                 exactly); start a new run, e.g. with --init-from this run's policy.safetensors",
                r = last.round
            ),
        };
        let state: &TrainerState = point.state.as_ref().ok_or_else(|| missing("PPO state"))?;
        self.model.restore(state, &point.policy.normaliser)?;
        if self.config.ppo.scale_rewards {
            let r = state.extras.get(REWARDS).ok_or_else(|| missing(REWARDS))?;
            let [count, mean, m2] = r[..] else {
                return Err(missing("reward statistics of three numbers"));
            };
            (self.rewards.count, self.rewards.mean, self.rewards.m2) = (count, mean, m2);
        }
        self.version = last.weights_version;
        progress(Progress::Status(&format!(
            "learner: resuming PPO after round {} (weights version {}; networks, optimisers, \
             normaliser and reward statistics restored: training goes on exactly)",
            last.round, self.version
        )));
        Ok(())
    }

    fn round<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<RoundRecord, LearnerError> {
        match round {
            0 => self.initial(ctx),
            _ => self.update(ctx, round),
        }
    }
}

/// A rollout the update can train on: some rows, every log-probability, advantage and
/// return finite. Actors stop an episode at a non-finite action or state; anything else
/// is a bug to report, not to train on.
fn check_batch(batch: &Batch, round: u32) -> Result<(), LearnerError> {
    if batch.logp.is_empty() {
        return Err(LearnerError::Rollout {
            round,
            message: "the rollout brought no rows of this weights version to train on".into(),
        });
    }
    let bad = (0..batch.logp.len()).find(|&i| {
        !(batch.logp[i].is_finite()
            && batch.advantages[i].is_finite()
            && batch.returns[i].is_finite())
    });
    match bad {
        None => Ok(()),
        Some(i) => Err(LearnerError::Rollout {
            round,
            message: format!(
                "row {i} of the rollout has a non-finite log-probability, advantage or \
                 return (log-probability {}, advantage {}, return {})",
                batch.logp[i], batch.advantages[i], batch.returns[i]
            ),
        }),
    }
}

/// Values, scaled rewards (with `scaler` and its clip), GAE and returns of a round's rows
/// sorted by (episode, step). A truncated step bootstraps from the value of the
/// `FINAL_OBS` row after it; a step that ends its episode without a flag (an env error) or
/// a truncation without its final observation bootstraps from its own value.
fn prepare(
    rows: &[f32],
    l: TransitionLayout,
    model: &mut PpoModel,
    scaler: Option<(&mut RewardScaler, f32)>,
    gamma: f32,
    lambda: f32,
) -> Batch {
    let (ad, stride) = (l.act_dim, l.stride());
    let mut b = Batch::default();
    // Final observations (flat) and the index of the step row each follows.
    let (mut final_obs, mut final_at) = (Vec::new(), Vec::new());
    let mut rewards = Vec::new();
    let mut flags = Vec::new();
    let mut episodes = Vec::new();
    for row in rows.chunks_exact(stride) {
        let f = l.flags(row);
        if f & row_flags::FINAL_OBS != 0 {
            if let Some(last) = b.logp.len().checked_sub(1)
                && episodes.last() == Some(&l.episode(row))
            {
                final_obs.extend_from_slice(l.obs(row));
                final_at.push(last);
            }
            continue;
        }
        b.obs.extend_from_slice(l.obs(row));
        b.actions.extend_from_slice(l.action(row));
        b.logp.push(l.logp(row));
        rewards.push(l.reward(row));
        flags.push(f);
        episodes.push(l.episode(row));
    }
    debug_assert_eq!(b.actions.len(), b.logp.len() * ad);
    let n = b.logp.len();
    model.values(&b.obs, &mut b.values);
    let mut final_values = Vec::new();
    model.values(&final_obs, &mut final_values);
    let mut next_value = vec![f32::NAN; n];
    for (&i, &v) in final_at.iter().zip(&final_values) {
        next_value[i] = v;
    }
    if let Some((scaler, clip)) = scaler {
        scaler.scale(&mut rewards, &episodes, clip);
    }
    let steps: Vec<Step> = (0..n)
        .map(|i| {
            let same_next = i + 1 < n && episodes[i + 1] == episodes[i];
            let terminated = flags[i] & row_flags::TERMINATED != 0;
            // An episode that stopped without an end (an env error) is cut like a
            // truncation that bootstraps from its own last value.
            let truncated = flags[i] & row_flags::TRUNCATED != 0 || !same_next;
            let next = if same_next {
                b.values[i + 1]
            } else if next_value[i].is_finite() {
                next_value[i]
            } else {
                b.values[i]
            };
            Step {
                reward: rewards[i],
                value: b.values[i],
                next_value: next,
                terminated,
                truncated,
            }
        })
        .collect();
    (b.advantages, b.returns) = gae(&steps, gamma, lambda);
    b
}

/// The fraction of `train.lr` update `round` (1-based) of `rounds` trains at: CleanRL's
/// linear annealing, `1 - (round - 1) / rounds` (1 for the first update, `1 / rounds` for
/// the last), or 1 without annealing.
fn lr_fraction(round: u32, rounds: u32, anneal: bool) -> f32 {
    if anneal {
        1.0 - round.saturating_sub(1) as f32 / rounds.max(1) as f32
    } else {
        1.0
    }
}

/// What a rollout round adds to its log line.
struct RoundParts {
    collect_seconds: f64,
    train_seconds: f64,
    rollout_return: f64,
    steps: u64,
    ppo: PpoColumns,
}

/// A round's training rows (the final-observation rows left out).
#[derive(Default)]
struct Batch {
    obs: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
}

impl Batch {
    fn update_batch(&self) -> UpdateBatch<'_> {
        UpdateBatch {
            obs: &self.obs,
            actions: &self.actions,
            logp: &self.logp,
            advantages: &self.advantages,
            returns: &self.returns,
            values: &self.values,
        }
    }
}

/// Rows sorted by (episode, step): a stable sort of row indices, then one gather.
fn sort_rows(rows: Vec<f32>, l: TransitionLayout) -> Vec<f32> {
    let stride = l.stride();
    let mut order: Vec<usize> = (0..rows.len() / stride).collect();
    let key = |i: usize| {
        let r = &rows[i * stride..(i + 1) * stride];
        (l.episode(r), l.step(r))
    };
    if order.windows(2).all(|w| key(w[0]) <= key(w[1])) {
        return rows;
    }
    order.sort_by_key(|&i| key(i));
    let mut out = Vec::with_capacity(rows.len());
    for i in order {
        out.extend_from_slice(&rows[i * stride..(i + 1) * stride]);
    }
    out
}

/// Reward scaling (gymnasium's `NormalizeReward`, as CleanRL uses it): rewards divided by
/// the running standard deviation of the discounted return, accumulated per episode in
/// step order over every rollout so far, then clipped (CleanRL's `TransformReward`).
/// One difference: the statistics take a whole rollout before its rewards are scaled
/// (CleanRL's wrapper updates with every step).
struct RewardScaler {
    gamma: f64,
    count: f64,
    mean: f64,
    m2: f64,
}

impl RewardScaler {
    fn new(gamma: f32) -> Self {
        Self {
            gamma: gamma as f64,
            count: 0.0,
            mean: 0.0,
            m2: 0.0,
        }
    }

    /// Updates the statistics with this rollout's discounted returns, then scales
    /// `rewards` (rows in (episode, step) order, `episodes` their episode ids) and clips
    /// them to `±clip` (0: no clip).
    fn scale(&mut self, rewards: &mut [f32], episodes: &[u32], clip: f32) {
        let mut g = 0.0f64;
        for (i, &r) in rewards.iter().enumerate() {
            if i == 0 || episodes[i] != episodes[i - 1] {
                g = 0.0;
            }
            g = g * self.gamma + r as f64;
            self.count += 1.0;
            let delta = g - self.mean;
            self.mean += delta / self.count;
            self.m2 += delta * (g - self.mean);
        }
        let var = if self.count > 1.0 {
            self.m2 / self.count
        } else {
            1.0
        };
        let inv = 1.0 / (var + 1e-8).sqrt();
        let clip = if clip > 0.0 { clip } else { f32::INFINITY };
        for r in rewards.iter_mut() {
            *r = ((*r as f64 * inv) as f32).clamp(-clip, clip);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rewards are divided by the standard deviation of the discounted returns, which
    /// restart with every episode: every row checked.
    #[test]
    fn rewards_scale_by_the_discounted_returns_spread() {
        let mut s = RewardScaler::new(0.5);
        let mut r = [1.0f32, 1.0, 2.0, 0.0];
        // Episode 0: g = 1, 1.5; episode 1: g = 2, 1.
        s.scale(&mut r, &[0, 0, 1, 1], 0.0);
        let g = [1.0f64, 1.5, 2.0, 1.0];
        let m = g.iter().sum::<f64>() / 4.0;
        let var = g.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 4.0;
        let inv = 1.0 / (var + 1e-8).sqrt();
        for (got, raw) in r.iter().zip([1.0f64, 1.0, 2.0, 0.0]) {
            assert!((*got as f64 - raw * inv).abs() < 1e-5, "{r:?}");
        }
        // The statistics go on over the next rollout (Welford over all six returns).
        let mut r2 = [3.0f32, -1.0];
        s.scale(&mut r2, &[2, 2], 0.0);
        let g = [1.0f64, 1.5, 2.0, 1.0, 3.0, 0.5];
        let m = g.iter().sum::<f64>() / 6.0;
        let var = g.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 6.0;
        let inv = 1.0 / (var + 1e-8).sqrt();
        assert!((r2[0] as f64 - 3.0 * inv).abs() < 1e-5, "{r2:?}");
        assert!((r2[1] as f64 + inv).abs() < 1e-5, "{r2:?}");
    }

    /// Scaled rewards are clipped to the configured bound (CleanRL's 10): one reward of
    /// 1 among 199 zeros has a return spread of about 0.07, so it scales to about 14.
    #[test]
    fn scaled_rewards_are_clipped() {
        let episodes: Vec<u32> = (0..200).collect();
        let raw: Vec<f32> = (0..200).map(|i| if i == 7 { 1.0 } else { 0.0 }).collect();
        let mut clipped = raw.clone();
        RewardScaler::new(0.0).scale(&mut clipped, &episodes, 10.0);
        let mut free = raw.clone();
        RewardScaler::new(0.0).scale(&mut free, &episodes, 0.0);
        assert!(free[7] > 14.0 && free[7] < 14.2, "{}", free[7]);
        assert_eq!(clipped[7], 10.0);
        assert!(clipped.iter().enumerate().all(|(i, v)| i == 7 || *v == 0.0));
    }

    /// CleanRL's annealing: `1 - (update - 1) / updates`.
    #[test]
    fn the_learning_rate_anneals_linearly_to_one_step_above_zero() {
        let f: Vec<f32> = (1..=4).map(|r| lr_fraction(r, 4, true)).collect();
        assert_eq!(f, [1.0, 0.75, 0.5, 0.25]);
        assert_eq!(lr_fraction(3, 4, false), 1.0);
    }

    /// Hand-built rollouts through `prepare`: a truncated episode bootstraps from its final
    /// observation's value; a terminated one from nothing; one that stops without a flag
    /// (an env error) and a truncation whose final observation never came both bootstrap
    /// from their own last value; final-observation rows are not training rows.
    #[test]
    fn prepare_bootstraps_truncations_from_the_final_observation() {
        use imitate_policy::ppo_model::PpoModel;
        let l = TransitionLayout {
            obs_dim: 3,
            act_dim: 2,
        };
        let config = Config::parse(
            "[env]\nid = \"reacher\"\n[algorithm]\nkind = \"ppo\"\n[policy]\nhidden = [8]\n",
            std::path::Path::new("t.toml"),
        )
        .unwrap();
        let spec = imitate_envs::spec("reacher").unwrap();
        let mut meta = crate::inputs::policy_meta(&config, &spec);
        // Three observations, two actions: small enough to write the rows by hand.
        meta.obs_dim = 3;
        let settings = super::settings(&config);
        let mut model = PpoModel::new(meta, &[8], 0.0, false, settings, 1);
        // (episode, step, flags, obs seed): the rows as the learner sorts them.
        let spec = [
            (0u32, 0u32, 0u32, 1.0f32),
            (0, 1, row_flags::TRUNCATED, 2.0),
            (0, 2, row_flags::FINAL_OBS, 3.0),
            (1, 0, 0, 4.0),
            (1, 1, row_flags::TERMINATED, 5.0),
            (2, 0, 0, 6.0),
            (2, 1, 0, 7.0),
            (3, 0, row_flags::TRUNCATED, 8.0),
        ];
        let mut rows = Vec::new();
        for &(e, st, f, o) in &spec {
            let mut row = vec![0.0; l.stride()];
            let obs = [o * 0.1, -o * 0.2, o * 0.05];
            l.write(&mut row, &obs, &[0.1, -0.1], o, f, e, st);
            l.set_logp(&mut row, -1.0);
            rows.extend(row);
        }
        let (gamma, lambda) = (0.9f32, 0.8f32);
        let b = prepare(&rows, l, &mut model, None, gamma, lambda);
        assert_eq!(
            b.logp.len(),
            7,
            "the final observation is not a training row"
        );
        let value = |m: &mut PpoModel, o: f32| {
            let mut v = Vec::new();
            m.values(&[o * 0.1, -o * 0.2, o * 0.05], &mut v);
            v[0]
        };
        let v: Vec<f32> = [1.0, 2.0, 4.0, 5.0, 6.0, 7.0, 8.0]
            .iter()
            .map(|&o| value(&mut model, o))
            .collect();
        let v_final = value(&mut model, 3.0);
        let r = [1.0f32, 2.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        // Per step: (next value used, whether the recursion carries on from the next step).
        let next = [
            (v[1], true),
            (v_final, false),
            (v[3], true),
            (0.0, false),
            (v[5], true),
            (v[5], false),
            (v[6], false),
        ];
        let mut want = [0.0f32; 7];
        let mut carry = 0.0f32;
        for t in (0..7).rev() {
            let (nv, goes_on) = next[t];
            let delta = r[t] + gamma * nv - v[t];
            let c = if goes_on { carry } else { 0.0 };
            carry = delta + gamma * lambda * c;
            want[t] = carry;
        }
        for t in 0..7 {
            assert!(
                (b.advantages[t] - want[t]).abs() < 1e-5,
                "step {t}: {} vs {}",
                b.advantages[t],
                want[t]
            );
            assert!((b.returns[t] - (want[t] + v[t])).abs() < 1e-5);
        }
    }

    #[test]
    fn rows_sort_by_episode_then_step() {
        let l = TransitionLayout {
            obs_dim: 1,
            act_dim: 1,
        };
        let mut rows = Vec::new();
        for (e, s) in [(1u32, 0u32), (0, 1), (0, 0), (1, 1)] {
            let mut row = vec![0.0; l.stride()];
            l.write(&mut row, &[e as f32], &[s as f32], 0.0, 0, e, s);
            rows.extend(row);
        }
        let sorted = sort_rows(rows, l);
        let keys: Vec<(u32, u32)> = sorted
            .chunks_exact(l.stride())
            .map(|r| (l.episode(r), l.step(r)))
            .collect();
        assert_eq!(keys, [(0, 0), (0, 1), (1, 0), (1, 1)]);
    }
}
