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
    /// Dataset size after this round's aggregation (PPO: the rows this round's update
    /// trained on).
    pub samples: usize,
    /// Seconds since the run started (after a resume: the logged time of the last finished
    /// round plus the resumed run's own time; downtime and the redone round not counted).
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
    /// Microseconds from publishing this round's weights to the slowest actor holding them
    /// (NaN: not measured by every actor).
    pub broadcast_us: f64,
    /// Env steps the actors took in collection so far (every round's rows).
    pub env_steps: u64,
    /// PPO's update figures (NaN for BC and DAgger).
    pub ppo: PpoColumns,
    /// Actors and labellers that left the run or died while it went on, so far (each
    /// one's unfinished blocks were done again by others).
    pub peers_left: u64,
    /// Times the run was resumed so far (by `imitate resume`, or by its launcher after the
    /// learner died).
    pub resumes: u64,
}

/// What a PPO update reports in log.csv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PpoColumns {
    /// Standard deviation of the rollout's episode returns (the mean: `rollout_return`).
    pub rollout_return_std: f64,
    /// Fraction of the rollout's episodes that succeeded.
    pub rollout_success: f64,
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    pub approx_kl: f32,
    pub clip_fraction: f32,
    pub explained_variance: f32,
    /// Env steps of this round over the round's wall time (collection, update,
    /// publication and evaluation).
    pub steps_per_second: f64,
}

impl Default for PpoColumns {
    fn default() -> Self {
        Self {
            rollout_return_std: f64::NAN,
            rollout_success: f64::NAN,
            policy_loss: f32::NAN,
            value_loss: f32::NAN,
            entropy: f32::NAN,
            approx_kl: f32::NAN,
            clip_fraction: f32::NAN,
            explained_variance: f32::NAN,
            steps_per_second: f64::NAN,
        }
    }
}

pub const HEADER: &str = "round,beta,samples,wall_seconds,collect_seconds,train_seconds,eval_seconds,\
train_loss,validation_loss,train_samples_per_second,rollout_return,test_return_mean,test_return_std,\
test_return_success_mean,success_rate,success_rate_loose,final_distance_mean,final_distance_std,\
eval_episodes,eval_failed,eval_blocked_rate,rows_produced,rows_labelled,rows_stored,rows_dropped,\
rows_dropped_by_expert,rows_dropped_stale,weights_version,rows_loaded,broadcast_us,\
env_steps,rollout_return_std,rollout_success,policy_loss,value_loss,entropy,approx_kl,clip_fraction,\
explained_variance,steps_per_second,rows_discarded,peers_left,resumes";

impl RoundRecord {
    pub fn csv(&self) -> String {
        let e = &self.eval;
        let r = &self.rows;
        format!(
            "{},{:.3},{},{:.3},{:.6},{:.6},{:.6},{:.6},{:.6},{:.0},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{:.5},{},{},{:.4},{},{},{},{},{},{},{},{},{:.0},{},{:.4},{:.4},{:.6},{:.6},{:.5},{:.6},{:.5},{:.5},{:.0},{},{},{}",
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
            r.loaded,
            self.broadcast_us,
            self.env_steps,
            self.ppo.rollout_return_std,
            self.ppo.rollout_success,
            self.ppo.policy_loss,
            self.ppo.value_loss,
            self.ppo.entropy,
            self.ppo.approx_kl,
            self.ppo.clip_fraction,
            self.ppo.explained_variance,
            self.ppo.steps_per_second,
            r.discarded,
            self.peers_left,
            self.resumes
        )
    }

    /// Every column as log.csv writes it: `(name, text)` in [`HEADER`] order.
    pub fn fields(&self) -> Vec<(&'static str, String)> {
        HEADER
            .split(',')
            .zip(self.csv().split(',').map(str::to_owned))
            .collect()
    }

    /// The column `name` as log.csv writes it, read back as a number (NaN written as
    /// `NaN` reads as NaN); `None` for a column log.csv does not have.
    pub fn column(&self, name: &str) -> Option<f64> {
        let i = HEADER.split(',').position(|h| h == name)?;
        self.csv().split(',').nth(i)?.parse().ok()
    }
}

/// The open `log.csv` of a run, and the rounds so far for its curve.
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

    /// Appends a round's line and syncs it to disk: what follows a logged round (shard
    /// compaction, checkpoint pruning) is durable, so the line must be too, or a crash could
    /// leave files that only a lost line accounts for.
    pub fn append(&mut self, rec: &RoundRecord) -> std::io::Result<()> {
        self.records.push(*rec);
        writeln!(self.out, "{}", rec.csv())?;
        self.out.flush()?;
        self.out.get_ref().sync_data()
    }

    /// Reopens the `log.csv` of an interrupted run for appending, with `records`, its
    /// rounds as [`read`] gave them: the file is rewritten with exactly those (a torn last
    /// line is gone) and they are kept for the curve.
    pub fn reopen(path: &Path, records: Vec<RoundRecord>) -> std::io::Result<Self> {
        let mut text = format!("{HEADER}\n");
        for r in &records {
            text.push_str(&r.csv());
            text.push('\n');
        }
        imitate_durable::write_atomically(path, text.as_bytes())?;
        let out = BufWriter::new(std::fs::OpenOptions::new().append(true).open(path)?);
        Ok(Self { out, records })
    }

    /// The rounds written so far.
    pub fn records(&self) -> &[RoundRecord] {
        &self.records
    }
}

/// Reads the rounds of a `log.csv` written by [`RunLog`] (columns by name). A missing or
/// empty file has no rounds; a last line without its newline was torn by a crash and is
/// left out; any other line that does not parse, or rounds that do not run 0, 1, 2, ...
/// are an error naming the line (nothing is guessed).
pub fn read(path: &Path) -> std::io::Result<Vec<RoundRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let complete = match text.rfind('\n') {
        Some(end) => &text[..end],
        None => return Ok(Vec::new()),
    };
    let mut lines = complete.lines();
    let bad = |m: String| std::io::Error::new(std::io::ErrorKind::InvalidData, m);
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    if header != HEADER.split(',').collect::<Vec<_>>() {
        return Err(bad(format!(
            "{} has other columns than this build writes (another version of imitate?)",
            path.display()
        )));
    }
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let r = parse(&header, line).ok_or_else(|| {
            bad(format!(
                "{} line {}: not a round this build wrote: {line:?}",
                path.display(),
                i + 2
            ))
        })?;
        if r.round as usize != out.len() {
            return Err(bad(format!(
                "{} line {}: round {} where round {} was due",
                path.display(),
                i + 2,
                r.round,
                out.len()
            )));
        }
        out.push(r);
    }
    Ok(out)
}

fn parse(header: &[&str], line: &str) -> Option<RoundRecord> {
    let values: Vec<&str> = line.split(',').collect();
    if values.len() != header.len() {
        return None;
    }
    let get =
        |name: &str| -> Option<&str> { header.iter().position(|h| *h == name).map(|i| values[i]) };
    let f = |name: &str| get(name)?.parse::<f64>().ok();
    let u = |name: &str| get(name)?.parse::<u64>().ok();
    let mut r = RoundRecord {
        round: u("round")? as u32,
        beta: f("beta")? as f32,
        samples: u("samples")? as usize,
        wall_seconds: f("wall_seconds")?,
        collect_seconds: f("collect_seconds")?,
        train_seconds: f("train_seconds")?,
        eval_seconds: f("eval_seconds")?,
        train_loss: f("train_loss")? as f32,
        validation_loss: f("validation_loss")? as f32,
        train_samples_per_second: f("train_samples_per_second")?,
        rollout_return: f("rollout_return")?,
        weights_version: u("weights_version")?,
        broadcast_us: f("broadcast_us")?,
        env_steps: u("env_steps")?,
        ppo: PpoColumns {
            rollout_return_std: f("rollout_return_std")?,
            rollout_success: f("rollout_success")?,
            policy_loss: f("policy_loss")? as f32,
            value_loss: f("value_loss")? as f32,
            entropy: f("entropy")? as f32,
            approx_kl: f("approx_kl")? as f32,
            clip_fraction: f("clip_fraction")? as f32,
            explained_variance: f("explained_variance")? as f32,
            steps_per_second: f("steps_per_second")?,
        },
        peers_left: u("peers_left")?,
        resumes: u("resumes")?,
        ..Default::default()
    };
    let e = &mut r.eval;
    e.return_mean = f("test_return_mean")?;
    e.return_std = f("test_return_std")?;
    e.success_return_mean = f("test_return_success_mean")?;
    e.success_rate = f("success_rate")?;
    e.loose_success_rate = f("success_rate_loose")?;
    e.final_distance_mean = f("final_distance_mean")?;
    e.final_distance_std = f("final_distance_std")?;
    e.episodes = u("eval_episodes")? as usize;
    e.failed = u("eval_failed")? as usize;
    e.blocked_rate = f("eval_blocked_rate")?;
    let rows = &mut r.rows;
    rows.produced = u("rows_produced")?;
    rows.labelled = u("rows_labelled")?;
    rows.stored = u("rows_stored")?;
    rows.dropped_by_expert = u("rows_dropped_by_expert")?;
    rows.dropped_stale = u("rows_dropped_stale")?;
    rows.loaded = u("rows_loaded")?;
    rows.discarded = u("rows_discarded")?;
    Some(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What `append` writes, `read` gives back (to the printed precision), and a torn last
    /// line is left out by `read` and dropped from the file by `reopen`.
    #[test]
    fn the_log_reads_back_and_survives_a_torn_line() {
        let dir = std::env::temp_dir().join(format!("imitate-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("log.csv");
        let mut log = RunLog::create(&path).unwrap();
        for round in 0..3 {
            let mut r = RoundRecord {
                round,
                samples: 100 * (round as usize + 1),
                train_loss: -1.5,
                weights_version: round as u64 + 1,
                ..Default::default()
            };
            r.eval.success_rate = 0.25;
            r.rows.produced = 7;
            r.rows.loaded = 3;
            log.append(&r).unwrap();
        }
        drop(log);
        let mut text = std::fs::read_to_string(&path).unwrap();
        let whole = text.clone();
        text.push_str("3,0.000,400,1.2");
        std::fs::write(&path, &text).unwrap();
        let log = RunLog::reopen(&path, read(&path).unwrap()).unwrap();
        let back = log.records();
        assert_eq!(back.len(), 3);
        assert_eq!(
            (back[2].round, back[2].samples, back[2].weights_version),
            (2, 300, 3)
        );
        assert_eq!(
            (back[1].eval.success_rate, back[1].train_loss),
            (0.25, -1.5)
        );
        assert_eq!((back[0].rows.produced, back[0].rows.loaded), (7, 3));
        assert_eq!(read(&path).unwrap().len(), 3, "the torn line is gone");
        // A bad line in the middle, or a gap in the rounds, is an error, not a truncation.
        let lines: Vec<&str> = whole.lines().collect();
        let broken = format!("{}\n{}\nnot a round\n{}\n", lines[0], lines[1], lines[3]);
        std::fs::write(&path, broken).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("line 3"), "{e}");
        let gap = format!("{}\n{}\n{}\n", lines[0], lines[1], lines[3]);
        std::fs::write(&path, gap).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("round 2 where round 1 was due"), "{e}");
        std::fs::write(&path, "").unwrap();
        assert!(read(&path).unwrap().is_empty());
        assert!(read(&dir.join("missing.csv")).unwrap().is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn csv_row_has_as_many_fields_as_the_header() {
        assert_eq!(
            RoundRecord::default().csv().split(',').count(),
            HEADER.split(',').count()
        );
    }
}
