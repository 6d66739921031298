//! The learner's files in a run directory: `log.csv`, `curve.png` and `curve.svg`, `checkpoints/`,
//! `policy.safetensors`, `dataset/` and `tensorboard/`. A round is complete once its `log.csv` line is
//! written, after its shard, checkpoint and evaluation.

use std::path::Path;

use imitate_config::{AlgorithmKind, Config};
use imitate_envs::EnvSpec;
use imitate_policy::Policy;

use crate::LearnerError;
use crate::dataset::RoundRows;
use crate::log::{RoundRecord, RunLog};
use crate::paths::RunPaths;
use crate::resume::ResumePoint;
use crate::shards::ShardWriter;

/// The open files of a run being written.
pub struct RunFiles {
    paths: RunPaths,
    log: RunLog,
    shards: ShardWriter,
    curve_title: String,
    /// How the run learns (what its curve is drawn against).
    learning: imitate_config::Learning,
    /// `train.keep_checkpoints` (0: all).
    keep_checkpoints: u32,
    /// The run's last round, and when the curve was last drawn (it is redrawn at most
    /// once a second, and after the last round, so a run of many short rounds does not
    /// spend O(rounds) per round drawing it).
    last_round: u32,
    curve_drawn: Option<std::time::Instant>,
    /// `tensorboard/`'s event file (`run.tensorboard`); dropped after a write fails (a
    /// warning: log.csv holds it all).
    board: Option<crate::tensorboard::RunBoard>,
}

fn io(what: &'static str) -> impl FnOnce(std::io::Error) -> LearnerError {
    move |source| LearnerError::Io { what, source }
}

impl RunFiles {
    /// Creates the files of a new run, or reopens those of `resumed` (the log and the
    /// dataset keep exactly its finished rounds).
    pub fn open(
        dir: &Path,
        config: &Config,
        spec: &EnvSpec,
        resumed: Option<&ResumePoint>,
    ) -> Result<Self, LearnerError> {
        let paths = RunPaths::new(dir);
        let (log_path, dataset) = (paths.log(), paths.dataset());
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
        std::fs::create_dir_all(paths.checkpoints()).map_err(io("checkpoints/"))?;
        let algorithm = match config.algorithm.kind {
            AlgorithmKind::Bc => "BC",
            AlgorithmKind::Dagger => "DAgger",
            AlgorithmKind::Ppo => "PPO",
        };
        let board = config.run.tensorboard.then(|| {
            let by_env_steps = config.plan().learning == imitate_config::Learning::OnPolicy;
            crate::tensorboard::RunBoard::open(dir, &config.to_toml(), by_env_steps)
                .map_err(|e| tracing::warn!("tensorboard/: cannot write its event file: {e}"))
                .ok()
        });
        Ok(Self {
            board: board.flatten(),
            paths,
            log,
            shards,
            keep_checkpoints: config.train.keep_checkpoints,
            last_round: config.plan().last_round,
            curve_drawn: None,
            learning: config.plan().learning,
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

    /// Saves the policy trained after `round` under `checkpoints/`, and with it the
    /// trainer's state (where the backend has one to give).
    pub fn checkpoint(
        &self,
        round: u32,
        policy: &Policy,
        state: Option<&imitate_policy::TrainerState>,
    ) -> Result<(), LearnerError> {
        policy.save(&self.paths.checkpoint(round))?;
        if let Some(s) = state {
            s.save(&self.paths.state(round))?;
        }
        Ok(())
    }

    /// Completes a round: its `log.csv` line, the curve (redrawn at most once a second and
    /// after the last round), and `policy.safetensors` (the latest policy, once its round
    /// is logged); then, the round being finished, the dataset's shards are compacted and
    /// old checkpoints pruned.
    pub fn finish_round(&mut self, rec: &RoundRecord, policy: &Policy) -> Result<(), LearnerError> {
        self.log.append(rec).map_err(io("log.csv"))?;
        if let Some(board) = &mut self.board
            && let Err(e) = board.round(rec)
        {
            tracing::warn!(
                "{}: cannot write round {}: {e}; no more TensorBoard events for this run",
                board.path().display(),
                rec.round
            );
            self.board = None;
        }
        let due = self
            .curve_drawn
            .is_none_or(|t| t.elapsed() >= std::time::Duration::from_secs(1));
        if due || rec.round >= self.last_round {
            // A picture that cannot be drawn costs the run nothing: log.csv holds it all.
            if let Err(e) = crate::curve::write(
                &self.paths.dir,
                &self.curve_title,
                self.log.records(),
                self.learning,
            ) {
                tracing::warn!("the learning curve: {e}");
            }
            self.curve_drawn = Some(std::time::Instant::now());
        }
        policy.save(&self.paths.policy())?;
        self.shards.compact()?;
        self.prune_checkpoints()?;
        // A resume needs the state of the last finished round only; the round before it
        // stays too, for a crash between this round's state and its log line.
        if let Some(old) = rec.round.checked_sub(2) {
            match std::fs::remove_file(self.paths.state(old)) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io("checkpoints/")(e)),
            }
        }
        Ok(())
    }

    /// Removes the checkpoints of finished rounds that are neither among the last
    /// `keep_checkpoints` nor the best by evaluation (success rate, then return). The last
    /// finished round's is always kept: a resume starts from it.
    fn prune_checkpoints(&self) -> Result<(), LearnerError> {
        let records = self.log.records();
        let k = self.keep_checkpoints as usize;
        if k == 0 || records.len() <= k {
            return Ok(());
        }
        // Success rate, then return; NaN (every evaluation episode failed) ranks lowest. On
        // a tie the earlier round stays the best, so the kept checkpoint does not churn.
        let key = |v: f64| if v.is_nan() { f64::NEG_INFINITY } else { v };
        let best = |rs: &[RoundRecord]| {
            rs.iter()
                .rev()
                .max_by(|a, b| {
                    key(a.eval.success_rate)
                        .total_cmp(&key(b.eval.success_rate))
                        .then(key(a.eval.return_mean).total_cmp(&key(b.eval.return_mean)))
                })
                .map(|r| r.round)
        };
        let now_best = best(records);
        let kept = &records[records.len() - k..];
        // What this round can have made redundant: the round that just left the window, and
        // the best before this round, if it no longer is.
        let candidates = [
            Some(records[records.len() - k - 1].round),
            best(&records[..records.len() - 1]),
        ];
        for round in candidates.into_iter().flatten() {
            if Some(round) == now_best || kept.iter().any(|r| r.round == round) {
                continue;
            }
            let path = self.paths.checkpoint(round);
            match std::fs::remove_file(&path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io("checkpoints/")(e)),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh run directory with `train.keep_checkpoints = keep`, its files, and a policy
    /// to save as every round's checkpoint.
    struct Fixture {
        dir: std::path::PathBuf,
        files: RunFiles,
        policy: Policy,
    }

    impl Fixture {
        fn new(name: &str, keep: u32) -> Self {
            let dir = std::env::temp_dir()
                .join(format!("imitate-runfiles-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            let text = format!("[env]\nid = \"reacher\"\n[train]\nkeep_checkpoints = {keep}\n");
            let config = Config::parse(&text, Path::new("t.toml")).unwrap();
            let spec = imitate_envs::spec("reacher").unwrap();
            let meta = crate::inputs::policy_meta(&config, &spec);
            let policy = imitate_policy::Trainer::new(meta, -0.5, 1e-3, 0)
                .unwrap()
                .export(1, 0)
                .unwrap();
            let files = RunFiles::open(&dir, &config, &spec, None).unwrap();
            Self { dir, files, policy }
        }

        /// Checkpoints and logs `round` with these evaluation figures.
        fn round(&mut self, round: u32, success: f64, return_mean: f64) {
            self.files.checkpoint(round, &self.policy, None).unwrap();
            let mut rec = RoundRecord {
                round,
                ..Default::default()
            };
            rec.eval.success_rate = success;
            rec.eval.return_mean = return_mean;
            self.files.finish_round(&rec, &self.policy).unwrap();
        }

        fn kept(&self) -> Vec<u32> {
            (0..10)
                .filter(|&r| RunPaths::new(&self.dir).checkpoint(r).exists())
                .collect()
        }
    }

    impl Drop for Fixture {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    /// Retention keeps the last `keep_checkpoints` and the best by evaluation; the best
    /// moving on frees the old best.
    #[test]
    fn checkpoints_kept_are_the_last_k_and_the_best() {
        let mut f = Fixture::new("best", 2);
        for (round, success) in [0.1, 0.9, 0.2, 0.3, 0.4, 0.5].into_iter().enumerate() {
            f.round(round as u32, success, 0.0);
        }
        assert_eq!(f.kept(), vec![1, 4, 5]);
        f.round(6, 0.95, 0.0);
        assert_eq!(f.kept(), vec![5, 6]);
        assert!(f.dir.join("policy.safetensors").exists());
    }

    /// A round whose evaluation failed entirely (return NaN) never displaces the best, and
    /// on a tie the earlier best stays.
    #[test]
    fn a_failed_evaluation_never_becomes_the_best_checkpoint() {
        let mut f = Fixture::new("nan", 1);
        for (round, (success, ret)) in [(0.5, -3.0), (0.5, f64::NAN), (0.5, -3.0), (0.2, -1.0)]
            .into_iter()
            .enumerate()
        {
            f.round(round as u32, success, ret);
        }
        assert_eq!(f.kept(), vec![0, 3]);
    }
}
