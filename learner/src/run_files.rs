//! The learner's files in a run directory: `log.csv`, `curve.svg`, `checkpoints/`,
//! `policy.safetensors` and `dataset/`. A round is complete once its `log.csv` line is
//! written, after its shard, checkpoint and evaluation.

use std::path::{Path, PathBuf};

use imitate_config::{AlgorithmKind, Config};
use imitate_envs::EnvSpec;
use imitate_policy::Policy;

use crate::LearnerError;
use crate::dataset::RoundRows;
use crate::log::{RoundRecord, RunLog};
use crate::resume::ResumePoint;
use crate::shards::ShardWriter;

/// The open files of a run being written.
pub struct RunFiles {
    dir: PathBuf,
    log: RunLog,
    shards: ShardWriter,
    curve_title: String,
}

fn io(what: &'static str) -> impl FnOnce(std::io::Error) -> LearnerError {
    move |source| LearnerError::Io { what, source }
}

impl RunFiles {
    pub fn log_path(run_dir: &Path) -> PathBuf {
        run_dir.join("log.csv")
    }

    pub fn dataset_dir(run_dir: &Path) -> PathBuf {
        run_dir.join("dataset")
    }

    /// The checkpoint written after `round`.
    pub fn checkpoint_path(run_dir: &Path, round: u32) -> PathBuf {
        run_dir
            .join("checkpoints")
            .join(format!("round-{round:03}.safetensors"))
    }

    /// Creates the files of a new run, or reopens those of `resumed` (the log and the
    /// dataset keep exactly its finished rounds).
    pub fn open(
        dir: &Path,
        config: &Config,
        spec: &EnvSpec,
        resumed: Option<&ResumePoint>,
    ) -> Result<Self, LearnerError> {
        let (log_path, dataset) = (Self::log_path(dir), Self::dataset_dir(dir));
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let (log, shards) = match resumed {
            Some(point) => (
                RunLog::reopen(&log_path, point.records.clone()).map_err(io("log.csv"))?,
                ShardWriter::reopen(&dataset, spec.id, od, ad, point.last().round)?,
            ),
            None => (
                RunLog::create(&log_path).map_err(io("log.csv"))?,
                ShardWriter::create(&dataset, spec.id, od, ad)?,
            ),
        };
        std::fs::create_dir_all(dir.join("checkpoints")).map_err(io("checkpoints/"))?;
        let algorithm = match config.algorithm.kind {
            AlgorithmKind::Bc => "BC",
            AlgorithmKind::Dagger => "DAgger",
        };
        Ok(Self {
            dir: dir.to_owned(),
            log,
            shards,
            curve_title: format!(
                "{}: {algorithm} on {}, {} policy",
                config.run.name,
                config.env.id,
                config.policy.kind.as_str()
            ),
        })
    }

    /// The finished rounds so far.
    pub fn records(&self) -> &[RoundRecord] {
        self.log.records()
    }

    /// Stores one round's rows (sorted) as its dataset shard.
    pub fn store_rows(&mut self, round: u32, rows: &RoundRows) -> Result<(), LearnerError> {
        Ok(self.shards.append(round, rows)?)
    }

    /// Saves the policy trained after `round` under `checkpoints/`.
    pub fn checkpoint(&self, round: u32, policy: &Policy) -> Result<(), LearnerError> {
        Ok(policy.save(&Self::checkpoint_path(&self.dir, round))?)
    }

    /// Completes a round: its `log.csv` line, the redrawn curve, and `policy.safetensors`
    /// (the latest policy, once its round is logged).
    pub fn finish_round(&mut self, rec: &RoundRecord, policy: &Policy) -> Result<(), LearnerError> {
        self.log.append(rec).map_err(io("log.csv"))?;
        crate::curve::write(
            &self.dir.join("curve.svg"),
            &self.curve_title,
            self.log.records(),
        )
        .map_err(io("curve.svg"))?;
        Ok(policy.save(&self.dir.join("policy.safetensors"))?)
    }
}
