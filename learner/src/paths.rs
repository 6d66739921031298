//! Where a run's learner files are, as one value: what [`crate::run_files`] writes and
//! [`crate::resume`] reads back.

use std::path::{Path, PathBuf};

/// The learner's paths inside a run directory.
#[derive(Debug, Clone)]
pub struct RunPaths {
    pub dir: PathBuf,
}

impl RunPaths {
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_owned(),
        }
    }

    /// `log.csv`, one line per finished round.
    pub fn log(&self) -> PathBuf {
        self.dir.join("log.csv")
    }

    /// `dataset/`, every round's labelled rows.
    pub fn dataset(&self) -> PathBuf {
        self.dir.join("dataset")
    }

    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.dir.join("checkpoints")
    }

    /// The checkpoint written after `round`.
    pub fn checkpoint(&self, round: u32) -> PathBuf {
        self.checkpoints()
            .join(format!("round-{round:03}.safetensors"))
    }

    /// The trainer's state after `round` ([`imitate_policy::TrainerState`]): what a
    /// resume needs to train on exactly as before the stop.
    pub fn state(&self, round: u32) -> PathBuf {
        self.checkpoints()
            .join(format!("round-{round:03}.trainer.safetensors"))
    }

    /// `policy.safetensors`, the latest logged round's policy.
    pub fn policy(&self) -> PathBuf {
        self.dir.join("policy.safetensors")
    }
}
