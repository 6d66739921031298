//! DAgger and BC, as in the paper: synchronous rounds of labelled rows.
//!
//! Round 0 collects expert demonstrations (beta = 1), or loads `algorithm.dataset`. Each
//! round then: aggregate the round's labelled rows, train, publish new weights, evaluate
//! them. Rounds 1..R first roll out the newest policy (beta from the schedule) and have
//! every visited state labelled. A round's collection is complete when every actor's
//! end-of-round marker has come through the expert (so every row it sent is stored or
//! counted as dropped) and every actor has reported it done. BC is DAgger with no round
//! after round 0.

use std::time::Instant;

use imitate_config::Config;
use imitate_envs::EnvSpec;
use imitate_policy::{Normaliser, Policy, PolicyMeta, Strided, Trainer};
use imitate_protocol::Service;
use imitate_protocol::messages::{phase, row_flags};
use imitate_protocol::seeds::{command_seed, trainer_seed};
use tracing::warn;

use crate::LearnerError;
use crate::algorithm::{Algorithm, RoundContext};
use crate::dataset::{Dataset, RoundRows};
use crate::inputs::policy_meta;
use crate::log::RoundRecord;
use crate::resume::ResumePoint;
use crate::service::{Progress, RoundService};
use crate::shards;

/// Held-out rows a round's validation loss is computed on, at most (an even stride
/// through all of them).
pub const VALIDATION_ROWS: usize = 1 << 16;

/// A DAgger (or BC) run's model and dataset.
pub(crate) struct Dagger<'a> {
    config: &'a Config,
    spec: &'a EnvSpec,
    trainer: Trainer,
    data: Dataset,
    /// Weights version of the newest policy (0: none trained yet).
    version: u64,
}

/// Rows of one COLLECT command and the mean return of its episodes.
struct Collected {
    rows: RoundRows,
    rollout_return: f64,
}

/// What training after a round gave.
struct Training {
    loss: f32,
    validation_loss: f32,
    seconds: f64,
}

impl<'a> Dagger<'a> {
    /// The model the run trains: fresh, or from `train.init_from`'s checkpoint.
    pub(crate) fn build(
        config: &'a Config,
        spec: &'a EnvSpec,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Self, LearnerError> {
        let meta = policy_meta(config, spec);
        let seed = trainer_seed(config.run.seed);
        let t = &config.train;
        let mut trainer = match &t.init_from {
            Some(path) => {
                let p = Policy::load(path, Some(&meta.env_id))?;
                progress(Progress::Status(&format!(
                    "learner: starting from {} (weights version {}, round {})",
                    path.display(),
                    p.meta.weights_version,
                    p.meta.round
                )));
                Trainer::from_policy(meta.clone(), p, t.lr, seed, t.backend)?
            }
            None => Trainer::with_backend(
                meta.clone(),
                config.policy.init_log_std,
                t.lr,
                seed,
                t.backend,
            )?,
        };
        trainer.set_ema_decay(config.policy.ema_decay);
        trainer.set_threads(t.threads)?;
        Ok(Self {
            config,
            spec,
            data: Dataset::new(&trainer, t.validation_fraction),
            trainer,
            version: 0,
        })
    }

    /// The round's rows: collected by the actors (beta from the schedule, round 0 the
    /// expert's demonstrations), or for round 0 of a run with `algorithm.dataset`, loaded.
    fn gather<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
        beta: f32,
    ) -> Result<Collected, LearnerError> {
        let a = &self.config.algorithm;
        if let (Some(dir), 0) = (&a.dataset, round) {
            let rows = shards::load(dir, self.spec.id, self.spec.obs_dim, self.spec.act_dim)?;
            (ctx.progress)(Progress::Status(&format!(
                "learner: round 0 trains on {} rows loaded from {}",
                rows.len(),
                dir.display()
            )));
            ctx.svc.rows.loaded += rows.len() as u64;
            ctx.svc.rows.stored += rows.len() as u64;
            return Ok(Collected {
                rows,
                rollout_return: f64::NAN,
            });
        }
        let episodes = if round == 0 {
            a.expert_episodes
        } else {
            a.episodes_per_round
        };
        let seed = command_seed(self.config.run.seed, round, phase::COLLECT);
        collect(ctx, (round, beta, episodes), self.version, seed)
    }

    /// Adds the round's rows to the dataset and its shard; fits the normaliser after the
    /// demonstrations, or starts the model afresh each round without `warm_start`.
    fn aggregate<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
        rows: &RoundRows,
    ) -> Result<(), LearnerError> {
        if round == 0 && !self.trainer.initialised_from_checkpoint() {
            // Fixed after the demonstrations, so warm-started weights keep their meaning
            // (a checkpoint's weights keep the normaliser they were trained with), and
            // every row is prepared once, with it.
            self.trainer
                .set_normaliser(Normaliser::fit(&rows.obs, self.spec.obs_dim));
        } else if !self.config.algorithm.warm_start {
            self.trainer.reinitialise()?;
        }
        self.data.append_round(round, rows, &self.trainer);
        ctx.files.store_rows(round, rows)?;
        Ok(())
    }

    /// `train.steps_per_round` steps on the dataset (in chunks, a stop checked between
    /// them), then the validation loss.
    fn train<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<Training, LearnerError> {
        ctx.svc.at = (round, "training");
        let t = &self.config.train;
        let start = Instant::now();
        if self.data.train.is_empty() {
            return Err(LearnerError::NothingToTrain {
                round,
                rows: self.data.len(),
            });
        }
        let mut loss = f32::NAN;
        let mut trained = 0;
        // Chunks of at most 100 steps and about 100k samples (a few tenths of a second),
        // so a stop is seen promptly whatever the batch size.
        let chunk = (100_000 / t.batch_size.max(1)).clamp(1, 100) as u32;
        let chunk = chunk.min(t.steps_per_round.max(1));
        let phase = format!("round {round} training");
        while trained < t.steps_per_round {
            let steps = chunk.min(t.steps_per_round - trained);
            loss = self
                .trainer
                .train_on(&self.data.train, steps, t.batch_size)?
                .loss;
            trained += steps;
            (ctx.progress)(Progress::Work {
                phase: &phase,
                done: u64::from(trained),
                total: u64::from(t.steps_per_round),
                unit: "steps",
            });
            if let Some(cause) = ctx.svc.wire.shutdown().cause() {
                return Err(ctx.svc.stopped(cause));
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        let validation_loss = if self.data.validation.is_empty() {
            f32::NAN
        } else {
            // A bounded, even sample of the held-out rows: the round's cost must not grow
            // with everything stored.
            let sample = Strided::new(&self.data.validation, VALIDATION_ROWS);
            self.trainer.evaluate_loss_on(&sample)?
        };
        Ok(Training {
            loss,
            validation_loss,
            seconds,
        })
    }

    /// The trained weights as version `v + 1`: broadcast to the actors (history 1, so a
    /// late one starts from them) and saved as the round's checkpoint, with the trainer's
    /// state.
    fn publish_and_checkpoint<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<Policy, LearnerError> {
        self.version += 1;
        let policy = self.trainer.export(self.version, round)?;
        ctx.svc.publish(&policy)?;
        let state = self.trainer.state(round);
        ctx.files.checkpoint(round, &policy, state.as_ref())?;
        Ok(policy)
    }
}

impl Algorithm for Dagger<'_> {
    fn meta(&self) -> &PolicyMeta {
        self.trainer.meta()
    }

    fn describe(&self) -> String {
        self.trainer.meta().describe()
    }

    fn version(&self) -> u64 {
        self.version
    }

    fn export(&self, version: u64, round: u32) -> Result<Policy, LearnerError> {
        Ok(self.trainer.export(version, round)?)
    }

    /// The checkpoint's weights, the trainer's state where it was saved, and the dataset
    /// of the finished rounds prepared with the checkpoint's normaliser, one shard at a
    /// time.
    fn resume(
        &mut self,
        point: &ResumePoint,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(), LearnerError> {
        self.trainer.set_weights_from(&point.policy)?;
        if let Some(state) = &point.state {
            self.trainer.restore(state)?;
        }
        let last = *point.last();
        self.version = last.weights_version;
        let (data, trainer, spec) = (&mut self.data, &self.trainer, self.spec);
        shards::visit_rounds(
            &point.dataset,
            spec.id,
            spec.obs_dim,
            spec.act_dim,
            |round, rows| {
                if round <= last.round {
                    data.append_round(round, &rows, trainer);
                }
            },
        )?;
        progress(Progress::Status(&format!(
            "learner: resuming after round {} ({} rows, weights version {}, {})",
            last.round,
            self.data.len(),
            self.version,
            if point.state.is_some() {
                "optimiser state restored: training goes on exactly"
            } else {
                "no optimiser state saved: fresh Adam moments and minibatch stream"
            }
        )));
        Ok(())
    }

    /// Gather the round's rows, aggregate them, train, publish and checkpoint the new
    /// weights, evaluate them, and log the round.
    fn round<S: Service>(
        &mut self,
        ctx: &mut RoundContext<'_, '_, S>,
        round: u32,
    ) -> Result<RoundRecord, LearnerError> {
        let beta = self.config.algorithm.beta(round);
        let t0 = Instant::now();
        let collected = self.gather(ctx, round, beta)?;
        let collect_seconds = t0.elapsed().as_secs_f64();
        self.aggregate(ctx, round, &collected.rows)?;
        let training = self.train(ctx, round)?;
        let policy = self.publish_and_checkpoint(ctx, round)?;
        let t2 = Instant::now();
        let c = self.config;
        let at = (round, self.version);
        let (eval, broadcast_us) = ctx.svc.evaluate(at, c, self.spec, &mut *ctx.progress)?;
        let rows = ctx.svc.rows;
        let rec = RoundRecord {
            round,
            beta,
            samples: self.data.len(),
            wall_seconds: ctx.wall_seconds(),
            collect_seconds,
            train_seconds: training.seconds,
            eval_seconds: t2.elapsed().as_secs_f64(),
            train_loss: training.loss,
            validation_loss: training.validation_loss,
            train_samples_per_second: (c.train.steps_per_round as f64 * c.train.batch_size as f64)
                / training.seconds.max(1e-9),
            rollout_return: collected.rollout_return,
            eval,
            rows,
            weights_version: self.version,
            broadcast_us,
            env_steps: rows.produced,
            ppo: Default::default(),
            peers_left: ctx.svc.peers_left(),
            resumes: ctx.svc.resumes,
        };
        ctx.files.finish_round(&rec, &policy)?;
        if rows.unaccounted() != 0 {
            warn!(?rows, "row accounting does not balance");
        }
        Ok(rec)
    }
}

/// Runs one COLLECT command (`(round, beta, episodes)`, seeded `seed`). Rows must carry
/// the weights version the command named (0 where only the expert acts); others are
/// counted as stale and left out.
fn collect<S: Service>(
    ctx: &mut RoundContext<'_, '_, S>,
    (round, beta, episodes): (u32, f32, u32),
    version: u64,
    seed: u64,
) -> Result<Collected, LearnerError> {
    let svc: &mut RoundService<S> = ctx.svc;
    svc.at = (round, "collecting");
    let layout = svc.labelled_layout();
    let mut rows = RoundRows::default();
    let mut returns = Vec::new();
    let cmd = svc.command(phase::COLLECT, round, beta, episodes, version, seed)?;
    svc.gather(cmd, &mut *ctx.progress, |a, acc| {
        // Each episode that ended (no env error) sent one final-observation row after its
        // steps: it is kept with the round's rows but is not a row (a step) itself.
        let mut finals = 0;
        for row in a.rows.chunks_exact(layout.stride()) {
            let (episode, flags) = (layout.episode(row), layout.flags(row));
            if flags & row_flags::FINAL_OBS != 0 {
                rows.push_final(episode, layout.obs(row));
                finals += 1;
                continue;
            }
            rows.push_step(
                episode,
                layout.step(row),
                layout.obs(row),
                layout.label(row),
                layout.reward(row),
                flags,
            );
        }
        let ended = a.reports.iter().filter(|r| r.error == 0).count() as u64;
        returns.extend(
            a.reports
                .iter()
                .filter(|r| r.error == 0)
                .map(|r| r.episode_return as f64),
        );
        acc.labelled += a.row_count - finals;
        // The final rows not kept arrived stale (the expert never drops one: an episode
        // whose state is not finite ends on an env error, with no final row).
        acc.dropped_stale += a.stale.saturating_sub(ended.saturating_sub(finals));
        acc.dropped_by_expert += a.marker.map_or(0, |m| m.dropped);
        acc.produced += a.done.map_or(0, |d| d.rows.saturating_sub(ended));
    })?;
    rows.sort();
    svc.rows.stored += rows.len() as u64;
    Ok(Collected {
        rollout_return: returns.iter().sum::<f64>() / returns.len().max(1) as f64,
        rows,
    })
}
