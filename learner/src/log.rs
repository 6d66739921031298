//! `log.csv`: one row per round, flushed as it is written so a crashed run keeps its log.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use imitate_envs::EvalSummary;

use crate::dataset::RowAccounting;

/// Everything a round reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RoundRecord {
    pub round: u32,
    pub beta: f32,
    /// Dataset size after this round's aggregation.
    pub samples: usize,
    /// Seconds since the run started.
    pub wall_seconds: f64,
    pub collect_seconds: f64,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    /// Mean training loss over the round's last 10 gradient steps (the learner trains in
    /// chunks of 100 and reports the tail of the last chunk).
    pub train_loss: f32,
    /// NaN when no validation split is configured.
    pub validation_loss: f32,
    pub train_samples_per_second: f64,
    /// Mean return of this round's collection episodes.
    pub rollout_return: f64,
    pub eval: EvalSummary,
    pub rows: RowAccounting,
    pub weights_version: u64,
}

pub const HEADER: &str = "round,beta,samples,wall_seconds,collect_seconds,train_seconds,eval_seconds,\
train_loss,validation_loss,train_samples_per_second,rollout_return,test_return_mean,test_return_std,\
test_return_success_mean,success_rate,success_rate_loose,final_distance_mean,final_distance_std,\
eval_episodes,eval_failed,eval_blocked_rate,rows_produced,rows_labelled,rows_stored,rows_dropped,\
rows_dropped_by_expert,rows_dropped_stale,weights_version,rows_loaded";

impl RoundRecord {
    pub fn csv(&self) -> String {
        let e = &self.eval;
        let r = &self.rows;
        format!(
            "{},{:.3},{},{:.3},{:.3},{:.3},{:.3},{:.6},{:.6},{:.0},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{:.5},{},{},{:.4},{},{},{},{},{},{},{},{}",
            self.round,
            self.beta,
            self.samples,
            self.wall_seconds,
            self.collect_seconds,
            self.train_seconds,
            self.eval_seconds,
            self.train_loss,
            self.validation_loss,
            self.train_samples_per_second,
            self.rollout_return,
            e.return_mean,
            e.return_std,
            e.success_return_mean,
            e.success_rate,
            e.loose_success_rate,
            e.final_distance_mean,
            e.final_distance_std,
            e.episodes,
            e.failed,
            e.blocked_rate,
            r.produced,
            r.labelled,
            r.stored,
            r.dropped(),
            r.dropped_by_expert,
            r.dropped_stale,
            self.weights_version,
            r.loaded
        )
    }
}

/// The open `log.csv` of a run, and the rounds so far for its `curve.svg`.
pub struct RunLog {
    out: BufWriter<File>,
    records: Vec<RoundRecord>,
}

impl RunLog {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let mut out = BufWriter::new(File::create(path)?);
        writeln!(out, "{HEADER}")?;
        out.flush()?;
        Ok(Self {
            out,
            records: Vec::new(),
        })
    }

    pub fn append(&mut self, rec: &RoundRecord) -> std::io::Result<()> {
        self.records.push(*rec);
        writeln!(self.out, "{}", rec.csv())?;
        self.out.flush()
    }

    /// Redraws the learning curve of the rounds so far into `path` (an SVG).
    pub fn draw_curve(&self, path: &Path, title: &str) -> std::io::Result<()> {
        crate::curve::write(path, title, &self.records)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_row_has_as_many_fields_as_the_header() {
        assert_eq!(
            RoundRecord::default().csv().split(',').count(),
            HEADER.split(',').count()
        );
    }
}
