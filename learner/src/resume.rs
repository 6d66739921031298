//! Where an interrupted run goes on: after the last round its `log.csv` holds, from that
//! round's checkpoint and the dataset on disk. The one check of a run directory's
//! consistency, used by the learner when it resumes and by the launcher before it starts
//! anything.

use std::path::Path;

use imitate_config::Config;
use imitate_envs::EnvSpec;
use imitate_policy::Policy;

use crate::log::{self, RoundRecord};
use crate::paths::RunPaths;
use crate::{LearnerError, shards};

/// The state of a run after its last finished round.
#[derive(Debug)]
pub struct ResumePoint {
    /// Every finished round, as `log.csv` holds them (a torn last line left out).
    pub records: Vec<RoundRecord>,
    /// The last finished round's checkpoint.
    pub policy: Policy,
    /// The run's dataset folder; its rounds up to and including that round are the
    /// dataset (checked against log.csv from the manifest, read later one shard at a time).
    pub dataset: std::path::PathBuf,
    /// The trainer's state after that round, when the run has it (native backends): the
    /// resumed run then trains exactly as if it had not stopped.
    pub state: Option<imitate_policy::TrainerState>,
}

impl ResumePoint {
    /// The last finished round.
    pub fn last(&self) -> &RoundRecord {
        // `load` only builds a point with at least one round.
        &self.records[self.records.len() - 1]
    }

    /// Where the run in `run_dir` goes on: `None` when no round finished (it starts
    /// over). A run that finished every round is an error ([`LearnerError::AlreadyFinished`]),
    /// and so is anything that does not agree: a log line that does not parse, a round
    /// missing, a checkpoint of another version, a dataset of another size.
    pub fn load(
        run_dir: &Path,
        config: &Config,
        spec: &EnvSpec,
    ) -> Result<Option<Self>, LearnerError> {
        let records = read_log(run_dir)?;
        let Some(last) = records.last().copied() else {
            return Ok(None);
        };
        if last.round >= config.plan().last_round {
            return Err(LearnerError::AlreadyFinished {
                rounds: last.round,
                dir: run_dir.to_owned(),
            });
        }
        let resume = |message: String| LearnerError::Resume { message };
        let paths = RunPaths::new(run_dir);
        let ckpt = paths.checkpoint(last.round);
        let policy = Policy::load(&ckpt, Some(spec.id))
            .map_err(|e| resume(format!("{}: {e}", ckpt.display())))?;
        if policy.meta.weights_version != last.weights_version {
            return Err(resume(format!(
                "{} holds weights version {}, log.csv says {}",
                ckpt.display(),
                policy.meta.weights_version,
                last.weights_version
            )));
        }
        let dataset = paths.dataset();
        if config.plan().labelled() {
            check_dataset(&dataset, spec, last)?;
        }
        let state_path = paths.state(last.round);
        let state = if state_path.exists() {
            let s = imitate_policy::TrainerState::load(&state_path)
                .map_err(|e| resume(format!("{}: {e}", state_path.display())))?;
            if s.round != last.round {
                return Err(resume(format!(
                    "{} is the state of round {}, not {}",
                    state_path.display(),
                    s.round,
                    last.round
                )));
            }
            Some(s)
        } else {
            None
        };
        Ok(Some(Self {
            records,
            policy,
            dataset,
            state,
        }))
    }
}

/// The labelled rows on disk are exactly the finished rounds' (`last` and before).
fn check_dataset(dataset: &Path, spec: &EnvSpec, last: RoundRecord) -> Result<(), LearnerError> {
    let resume = |message: String| LearnerError::Resume { message };
    let (_, manifest) = shards::open(dataset, spec.id, spec.obs_dim, spec.act_dim)?;
    if let Some(s) = manifest
        .shards
        .iter()
        .find(|s| s.rounds().contains(&last.round) && s.round != last.round)
    {
        return Err(resume(format!(
            "{} holds rounds {:?}, past the last finished round {}",
            s.file,
            s.rounds(),
            last.round
        )));
    }
    let stored: usize = manifest
        .shards
        .iter()
        .filter(|s| s.round <= last.round)
        .map(|s| s.rows)
        .sum();
    if stored != last.samples {
        return Err(resume(format!(
            "the dataset holds {} rows up to round {}, log.csv says {}",
            stored, last.round, last.samples
        )));
    }
    Ok(())
}

/// Refuses to start a new run over a directory that already holds finished rounds.
pub fn refuse_finished_rounds(run_dir: &Path) -> Result<(), LearnerError> {
    let records = read_log(run_dir)?;
    if records.is_empty() {
        return Ok(());
    }
    Err(LearnerError::Resume {
        message: format!(
            "{} already holds {} finished round(s); `imitate resume {}` goes on with it",
            run_dir.display(),
            records.len(),
            run_dir.display()
        ),
    })
}

fn read_log(run_dir: &Path) -> Result<Vec<RoundRecord>, LearnerError> {
    log::read(&RunPaths::new(run_dir).log()).map_err(|e| LearnerError::Resume {
        message: e.to_string(),
    })
}
