//! The `imitate learner` role: synchronous DAgger rounds, as in the paper.
//!
//! Round 0 collects expert demonstrations (beta = 1). Each round then: aggregate the
//! round's labelled rows, train, publish new weights, evaluate them. Rounds 1..R first
//! roll out the newest policy (beta from the schedule) and have every visited state
//! labelled. A round's collection is complete when every actor's end-of-round marker has
//! come through the expert (so every row it sent is stored or counted as dropped) and
//! every actor has reported it done.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

use imitate_config::Config;
use imitate_envs::{EnvSpec, EvalSummary};
use imitate_policy::{Normaliser, Policy, PolicyMeta, Trainer};
use imitate_protocol::messages::{
    ActorReport, BatchHeader, LabelledLayout, RoundCommand, WeightsHeader, batch_kind, phase,
    report_kind,
};
use imitate_protocol::seeds::{command_seed, eval_seed, splitmix};
use imitate_protocol::{Receiver, Sender, WaitOutcome, Wire, WireError};
use tracing::{info, warn};

use crate::dataset::{Dataset, RoundRows, RowAccounting};
use crate::log::{RoundRecord, RunLog};
use crate::shards::{self, ShardError, ShardWriter};

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Train(#[from] imitate_policy::TrainError),
    #[error(transparent)]
    Checkpoint(#[from] imitate_policy::CheckpointError),
    #[error("learner: cannot write {what} in the run directory: {source}")]
    Io {
        what: &'static str,
        source: std::io::Error,
    },
    #[error(
        "learner: round {round} has no training rows ({rows} rows in all): every episode fell \
         in the validation split; lower train.validation_fraction or collect more episodes"
    )]
    NothingToTrain { round: u32, rows: usize },
    #[error("learner: dataset: {0}")]
    Dataset(#[from] ShardError),
    #[error("learner: cannot resume: {message}")]
    Resume { message: String },
    #[error(
        "learner: nothing to resume: {dir} finished all its rounds (last: {rounds}); start a \
         new run"
    )]
    AlreadyFinished {
        rounds: u32,
        dir: std::path::PathBuf,
    },
    #[error("learner: stopped by a signal during round {round} ({stage})")]
    Stopped { round: u32, stage: &'static str },
    #[error(
        "learner: no {missing} after {seconds} s; is every role running? (see the logs folder)"
    )]
    PeersMissing { missing: String, seconds: u64 },
}

/// The run's result, returned at the end.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub rounds: Vec<RoundRecord>,
    pub rows: RowAccounting,
    pub wall_seconds: f64,
    pub final_eval: EvalSummary,
}

/// What the learner tells its caller while it works (the binary prints it).
pub enum Progress<'a> {
    Status(&'a str),
    Round(&'a RoundRecord),
}

/// How long the learner waits for all roles to connect.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);

struct Ports {
    labelled: Receiver<[f32], BatchHeader>,
    reports: Receiver<ActorReport, ()>,
    weights: Sender<[u8], WeightsHeader>,
    control: Sender<RoundCommand, ()>,
}

/// The policy metadata a config implies.
pub fn policy_meta(config: &Config, spec: &EnvSpec) -> PolicyMeta {
    PolicyMeta {
        format_version: imitate_policy::FORMAT_VERSION,
        env_id: spec.id.to_owned(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        kind: config.policy.kind,
        hidden: config.policy.hidden.clone(),
        activation: config.policy.activation,
        min_log_std: config.policy.min_log_std,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        weights_version: 0,
        round: 0,
        bins: match config.policy.kind {
            imitate_config::PolicyKind::Autoregressive => config.policy.bins,
            _ => 0,
        },
        diffusion: (config.policy.kind == imitate_config::PolicyKind::Diffusion)
            .then(|| imitate_policy::DiffusionMeta::from_config(&config.policy)),
    }
}

struct Learner<'a> {
    wire: &'a Wire,
    config: &'a Config,
    spec: EnvSpec,
    ports: Ports,
    seq: u64,
    actors: u32,
    rows: RowAccounting,
}

impl Learner<'_> {
    fn command(
        &mut self,
        phase: u32,
        round: u32,
        beta: f32,
        episodes: u32,
        version: u64,
        seed: u64,
    ) -> Result<u64, WireError> {
        self.seq += 1;
        self.ports.control.send(RoundCommand {
            seq: self.seq,
            weights_version: version,
            seed,
            phase,
            round,
            beta,
            episodes,
            actors: self.actors,
            _reserved: 0,
        })?;
        Ok(self.seq)
    }

    /// Sleeps until something arrives; a signal ends the run.
    fn wait(&self, round: u32, stage: &'static str) -> Result<(), LearnerError> {
        // Late subscribers get the newest command and weights (history 1) on connect.
        self.ports.control.update_connections();
        self.ports.weights.update_connections();
        match self.wire.wait(Duration::from_millis(200)) {
            WaitOutcome::Stop => {
                // Tell every peer, in case the signal reached only this process.
                let _ = self.ports.control.send(RoundCommand {
                    seq: self.seq + 1,
                    phase: phase::STOP,
                    round,
                    ..Default::default()
                });
                Err(LearnerError::Stopped { round, stage })
            }
            _ => Ok(()),
        }
    }

    /// Waits for the labeller's and every actor's hello.
    fn connect(&mut self, progress: &mut dyn FnMut(Progress)) -> Result<(), LearnerError> {
        let start = Instant::now();
        let seq = self.command(phase::IDLE, 0, 0.0, 0, 0, 0)?;
        let mut actors = BTreeSet::new();
        let mut labeller = false;
        let mut last_note = Instant::now();
        loop {
            self.ports.reports.drain(|r| {
                if r.kind == report_kind::HELLO && r.seq == seq {
                    actors.insert(r.actor);
                }
            })?;
            self.ports
                .labelled
                .drain(|h, _| labeller |= h.kind == batch_kind::HELLO)?;
            if labeller && actors.len() as u32 >= self.actors {
                progress(Progress::Status(&format!(
                    "connected: expert and {} actor(s) in {:.2} s",
                    actors.len(),
                    start.elapsed().as_secs_f64()
                )));
                return Ok(());
            }
            if start.elapsed() > CONNECT_TIMEOUT {
                let mut missing = Vec::new();
                if !labeller {
                    missing.push("expert".to_owned());
                }
                for a in 0..self.actors {
                    if !actors.contains(&a) {
                        missing.push(format!("actor {a}"));
                    }
                }
                return Err(LearnerError::PeersMissing {
                    missing: missing.join(", "),
                    seconds: CONNECT_TIMEOUT.as_secs(),
                });
            }
            if last_note.elapsed() > Duration::from_secs(5) {
                last_note = Instant::now();
                progress(Progress::Status(&format!(
                    "waiting for peers: expert {}, actors {}/{}",
                    if labeller { "up" } else { "not yet" },
                    actors.len(),
                    self.actors
                )));
            }
            // Re-announce so a peer that connected after the first command answers too.
            self.ports.control.update_connections();
            self.wait(0, "connecting")?;
        }
    }

    /// Runs one COLLECT command and returns its rows and the rollout return mean.
    fn collect(
        &mut self,
        round: u32,
        beta: f32,
        episodes: u32,
        version: u64,
    ) -> Result<(RoundRows, f64), LearnerError> {
        let seed = command_seed(self.config.run.seed, round, phase::COLLECT);
        let seq = self.command(phase::COLLECT, round, beta, episodes, version, seed)?;
        let layout = LabelledLayout {
            obs_dim: self.spec.obs_dim,
            act_dim: self.spec.act_dim,
        };
        let mut rows = RoundRows::default();
        let mut ended = BTreeSet::new();
        let mut done = BTreeSet::new();
        let mut returns = Vec::new();
        let mut acc = self.rows;
        while ended.len() < self.actors as usize || done.len() < self.actors as usize {
            let n = self.ports.labelled.drain(|h, data| {
                if h.round != round {
                    acc.dropped_stale += h.rows as u64;
                    return;
                }
                match h.kind {
                    batch_kind::ROWS => {
                        for row in data.chunks_exact(layout.stride()) {
                            rows.push(
                                layout.episode(row),
                                layout.step(row),
                                layout.obs(row),
                                layout.label(row),
                            );
                        }
                        acc.labelled += h.rows as u64;
                    }
                    batch_kind::END_OF_ROUND => {
                        acc.dropped_by_expert += h.dropped;
                        ended.insert(h.actor);
                    }
                    _ => {}
                }
            })?;
            let m = self.ports.reports.drain(|r| {
                if r.seq != seq {
                    return;
                }
                match r.kind {
                    report_kind::EPISODE if r.error == 0 => returns.push(r.episode_return as f64),
                    report_kind::DONE => {
                        acc.produced += r.rows;
                        done.insert(r.actor);
                    }
                    _ => {}
                }
            })?;
            if n + m == 0 {
                self.wait(round, "collecting")?;
            }
        }
        acc.stored += rows.len() as u64;
        self.rows = acc;
        let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
        Ok((rows, mean))
    }

    /// Runs one EVALUATE command with the weights of `version`.
    fn evaluate(&mut self, round: u32, version: u64) -> Result<EvalSummary, LearnerError> {
        let episodes = self.config.eval.episodes;
        let seq = self.command(
            phase::EVALUATE,
            round,
            0.0,
            episodes,
            version,
            eval_seed(self.config.run.seed),
        )?;
        let mut results = Vec::new();
        let mut failed = 0;
        let mut done = BTreeSet::new();
        while done.len() < self.actors as usize {
            let m = self.ports.reports.drain(|r| {
                if r.seq != seq {
                    return;
                }
                match r.kind {
                    report_kind::EPISODE if r.error == 0 => {
                        results.push((r.episode_return, r.final_distance, r.blocked != 0))
                    }
                    report_kind::EPISODE => failed += 1,
                    report_kind::DONE => {
                        done.insert(r.actor);
                    }
                    _ => {}
                }
            })?;
            // Labelled rows never arrive during evaluation; drain to keep the expert moving.
            let n = self.ports.labelled.drain(|h, _| {
                if h.kind == batch_kind::ROWS {
                    self.rows.dropped_stale += h.rows as u64;
                }
            })?;
            if m + n == 0 {
                self.wait(round, "evaluating")?;
            }
        }
        Ok(EvalSummary::new(&self.spec, &results, failed))
    }
}

/// Runs a whole experiment as the learner of `wire`'s run, writing into `run_dir`; with
/// `resume`, goes on after the last round its log.csv holds (without, a directory that
/// already holds rounds is refused).
pub fn run(
    wire: &Wire,
    config: &Config,
    spec: &EnvSpec,
    run_dir: &Path,
    resume: bool,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary, LearnerError> {
    let start = Instant::now();
    let meta = policy_meta(config, spec);
    let seed = splitmix(config.run.seed ^ 0x7EA1);
    let mut trainer = match &config.train.init_from {
        Some(path) => {
            let p = Policy::load(path, Some(spec.id))?;
            progress(Progress::Status(&format!(
                "learner: starting from {} (weights version {}, round {})",
                path.display(),
                p.meta.weights_version,
                p.meta.round
            )));
            Trainer::from_policy(meta.clone(), p, config.train.lr, seed, config.train.backend)?
        }
        None => Trainer::with_backend(
            meta.clone(),
            config.policy.init_log_std,
            config.train.lr,
            seed,
            config.train.backend,
        )?,
    };
    trainer.set_ema_decay(config.policy.ema_decay);
    let probe = trainer.export(0, 0)?.to_safetensors();
    let ports = Ports {
        labelled: wire.labelled_receiver()?,
        reports: wire.reports_receiver()?,
        weights: wire.weights_sender(probe.len() * 2)?,
        control: wire.control_sender()?,
    };
    let io = |what: &'static str| move |source| LearnerError::Io { what, source };
    // `resume`: go on after the last round in log.csv (the round that was interrupted, if
    // any, is done again: its rows come from the same seeds). Everything is checked
    // before any file of the run is rewritten.
    let log_path = run_dir.join("log.csv");
    let previous = crate::log::read(&log_path).map_err(|e| LearnerError::Resume {
        message: e.to_string(),
    })?;
    let rounds = config.algorithm.dagger_rounds();
    let mut data = Dataset::new(spec.obs_dim, spec.act_dim);
    let dataset_dir = run_dir.join("dataset");
    let mut resumed_from = None;
    if let Some(last) = previous.last().copied() {
        if !resume {
            return Err(LearnerError::Resume {
                message: format!(
                    "{} already holds {} finished round(s); `imitate resume {}` goes on with it",
                    run_dir.display(),
                    previous.len(),
                    run_dir.display()
                ),
            });
        }
        if last.round >= rounds {
            return Err(LearnerError::AlreadyFinished {
                rounds: last.round,
                dir: run_dir.to_owned(),
            });
        }
        let ckpt = run_dir
            .join("checkpoints")
            .join(format!("round-{:03}.safetensors", last.round));
        let policy = Policy::load(&ckpt, Some(spec.id)).map_err(|e| LearnerError::Resume {
            message: format!("{}: {e}", ckpt.display()),
        })?;
        if policy.meta.weights_version != last.weights_version {
            return Err(LearnerError::Resume {
                message: format!(
                    "{} holds weights version {}, log.csv says {}",
                    ckpt.display(),
                    policy.meta.weights_version,
                    last.weights_version
                ),
            });
        }
        trainer.set_weights_from(&policy)?;
        for (round, rows) in shards::load_rounds(&dataset_dir, spec.id, spec.obs_dim, spec.act_dim)?
        {
            if round <= last.round {
                data.append_round(round, &rows);
            }
        }
        if data.len() != last.samples {
            return Err(LearnerError::Resume {
                message: format!(
                    "the dataset holds {} rows up to round {}, log.csv says {}",
                    data.len(),
                    last.round,
                    last.samples
                ),
            });
        }
        resumed_from = Some(last);
    }
    let (mut log, mut shards) = match resumed_from {
        Some(last) => (
            RunLog::reopen(&log_path, previous).map_err(io("log.csv"))?,
            ShardWriter::reopen(
                &dataset_dir,
                spec.id,
                spec.obs_dim,
                spec.act_dim,
                last.round,
            )?,
        ),
        None => (
            RunLog::create(&log_path).map_err(io("log.csv"))?,
            ShardWriter::create(&dataset_dir, spec.id, spec.obs_dim, spec.act_dim)?,
        ),
    };
    let curve_title = format!(
        "{}: {} on {}, {} policy",
        config.run.name,
        match config.algorithm.kind {
            imitate_config::AlgorithmKind::Bc => "BC",
            imitate_config::AlgorithmKind::Dagger => "DAgger",
        },
        config.env.id,
        config.policy.kind.as_str()
    );
    std::fs::create_dir_all(run_dir.join("checkpoints")).map_err(io("checkpoints/"))?;
    let mut l = Learner {
        wire,
        config,
        spec: spec.clone(),
        ports,
        seq: 0,
        actors: config.run.actors as u32,
        rows: RowAccounting::default(),
    };
    progress(Progress::Status(&format!(
        "learner: {} on {}, {} parameters, waiting for the expert and {} actor(s)",
        meta.describe(),
        spec.id,
        meta.parameter_count(),
        l.actors
    )));
    let mut summary = RunSummary::default();
    let mut version = 0u64;
    let mut first_round = 0;
    let mut wall_before = 0.0;
    if let Some(last) = resumed_from {
        l.rows = last.rows;
        version = last.weights_version;
        first_round = last.round + 1;
        wall_before = last.wall_seconds;
        summary.rounds = log.records().to_vec();
        progress(Progress::Status(&format!(
            "learner: resuming after round {} ({} rows, weights version {version})",
            last.round,
            data.len()
        )));
    }
    l.connect(progress)?;
    if first_round > 0 {
        // Actors acting in the next round need the weights it starts from.
        let bytes = trainer.export(version, first_round - 1)?.to_safetensors();
        l.ports.weights.send(
            WeightsHeader {
                version,
                round: first_round - 1,
                bytes: bytes.len() as u32,
            },
            &bytes,
        )?;
    }
    for round in first_round..=rounds {
        let beta = config.algorithm.beta(round);
        let episodes = if round == 0 {
            config.algorithm.expert_episodes
        } else {
            config.algorithm.episodes_per_round
        };
        let t0 = Instant::now();
        let (rows, rollout_return) = match (&config.algorithm.dataset, round) {
            (Some(dir), 0) => {
                let rows = shards::load(dir, spec.id, spec.obs_dim, spec.act_dim)?;
                progress(Progress::Status(&format!(
                    "learner: round 0 trains on {} rows loaded from {}",
                    rows.len(),
                    dir.display()
                )));
                l.rows.loaded += rows.len() as u64;
                l.rows.stored += rows.len() as u64;
                (rows, f64::NAN)
            }
            _ => l.collect(round, beta, episodes, version)?,
        };
        let collect_seconds = t0.elapsed().as_secs_f64();
        data.append_round(round, &rows);
        shards.append(round, &rows)?;
        if round == 0 && !trainer.initialised_from_checkpoint() {
            // Fixed after the demonstrations, so warm-started weights keep their meaning
            // (a checkpoint's weights keep the normaliser they were trained with).
            trainer.set_normaliser(Normaliser::fit(&data.obs, spec.obs_dim));
        } else if !config.algorithm.warm_start {
            trainer.reinitialise()?;
        }

        let t1 = Instant::now();
        let (train_set, val_set) = data.split(config.train.validation_fraction);
        if train_set.is_empty() {
            return Err(LearnerError::NothingToTrain {
                round,
                rows: data.len(),
            });
        }
        let (obs, act) =
            trainer.prepare_dataset(&train_set.obs, &train_set.actions, &train_set.keys);
        let mut loss = f32::NAN;
        let mut trained = 0;
        let chunk = 100.min(config.train.steps_per_round.max(1));
        while trained < config.train.steps_per_round {
            let steps = chunk.min(config.train.steps_per_round - trained);
            loss = trainer
                .train(&obs, &act, steps, config.train.batch_size)?
                .loss;
            trained += steps;
            if wire.stop_requested() {
                let _ = l.command(phase::STOP, round, 0.0, 0, version, 0);
                return Err(LearnerError::Stopped {
                    round,
                    stage: "training",
                });
            }
        }
        let train_seconds = t1.elapsed().as_secs_f64();
        let validation_loss = if val_set.is_empty() {
            f32::NAN
        } else {
            let (vo, va) = trainer.prepare_dataset(&val_set.obs, &val_set.actions, &val_set.keys);
            trainer.evaluate_loss(&vo, &va)?
        };

        version += 1;
        let policy: Policy = trainer.export(version, round)?;
        let bytes = policy.to_safetensors();
        l.ports.weights.send(
            WeightsHeader {
                version,
                round,
                bytes: bytes.len() as u32,
            },
            &bytes,
        )?;
        policy.save(
            &run_dir
                .join("checkpoints")
                .join(format!("round-{round:03}.safetensors")),
        )?;

        let t2 = Instant::now();
        let eval = l.evaluate(round, version)?;
        let eval_seconds = t2.elapsed().as_secs_f64();
        let rec = RoundRecord {
            round,
            beta,
            samples: data.len(),
            wall_seconds: wall_before + start.elapsed().as_secs_f64(),
            collect_seconds,
            train_seconds,
            eval_seconds,
            train_loss: loss,
            validation_loss,
            train_samples_per_second: (config.train.steps_per_round as f64
                * config.train.batch_size as f64)
                / train_seconds.max(1e-9),
            rollout_return,
            eval,
            rows: l.rows,
            weights_version: version,
        };
        log.append(&rec).map_err(io("log.csv"))?;
        log.draw_curve(&run_dir.join("curve.svg"), &curve_title)
            .map_err(io("curve.svg"))?;
        // The latest policy, once its round is complete (checkpoints/ has every round).
        policy.save(&run_dir.join("policy.safetensors"))?;
        if l.rows.unaccounted() != 0 {
            warn!(rows = ?l.rows, "row accounting does not balance");
        }
        info!(?rec, "round done");
        progress(Progress::Round(&rec));
        summary.rounds.push(rec);
    }
    l.command(phase::STOP, rounds, 0.0, 0, version, 0)?;
    summary.rows = l.rows;
    summary.wall_seconds = start.elapsed().as_secs_f64();
    summary.final_eval = summary.rounds.last().map(|r| r.eval).unwrap_or_default();
    Ok(summary)
}
