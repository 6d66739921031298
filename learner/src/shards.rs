//! `dataset/`: the aggregated rows on disk, one safetensors shard per round plus a
//! manifest, so a dataset outlives its run (read it from Python, or train another run on
//! it with `--dataset`).
//!
//! - `dataset/round-RRR.safetensors`: `obs` F32 `[rows, obs_dim]`, `actions` F32
//!   `[rows, act_dim]` (the expert's labels), `episode` U32 `[rows]`, `step` U32 `[rows]`,
//!   `reward` F32 `[rows]` (the executed action's; NaN where not recorded) and `flags` U32
//!   `[rows]` (`row_flags`: terminated, truncated, expert acted), rows sorted by (episode,
//!   step); `final_obs` F32 `[finals, obs_dim]` and `final_episode` U32 `[finals]`, the
//!   observation each ended episode ended in, by episode; metadata key `imitate` holds the
//!   [`ShardMeta`] JSON.
//! - `dataset/rounds-FFFFFF-LLLLLL.safetensors`: rounds F to L compacted into one shard,
//!   the same tensors plus `round` U32 `[rows]` and `final_round` U32 `[finals]`, rows
//!   sorted by (round, episode, step).
//!
//! Format 1 (datasets written before rewards, flags and final observations were kept)
//! has only the first four tensors (and `round`); it is read with rewards NaN, flags 0 and
//! no final observations.
//! - `dataset/manifest.json`: the [`Manifest`]: env, dims and the complete shards.
//!
//! Every file is written to a temporary name, fsynced and renamed, and the manifest only
//! names shards that are complete: a crash never leaves a torn shard in the dataset.
//!
//! Compaction keeps the number of files proportional to the data, not to the rounds: once
//! [`Compaction::fan_in`] shards at the end of the dataset have the same level (how many
//! merges made them) and together hold at most [`Compaction::max_bytes`], they are merged
//! into one shard of the next level (the new file first, then the manifest naming it, then
//! the old files removed). Each row is rewritten at most a few times (log base fan-in of
//! max_bytes over a round's bytes).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use imitate_durable::write_atomically;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::{SafeTensors, serialize};
use serde::{Deserialize, Serialize};

use crate::dataset::RoundRows;

pub const FORMAT: u32 = 2;
/// The oldest format this build reads.
pub const OLDEST_FORMAT: u32 = 1;
const META_KEY: &str = "imitate";
const MANIFEST: &str = "manifest.json";

#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{dir} holds no dataset (no {MANIFEST}); give a run directory or its dataset/ folder, \
         written by `imitate run`"
    )]
    NoManifest { dir: PathBuf },
    #[error("{path} is not a valid imitate dataset file: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error(
        "the dataset in {dir} was recorded on {found} (obs {found_obs}, act {found_act}); this \
         run is {expected} (obs {obs}, act {act})"
    )]
    Mismatch {
        dir: PathBuf,
        found: String,
        found_obs: usize,
        found_act: usize,
        expected: String,
        obs: usize,
        act: usize,
    },
}

/// What the manifest says about one shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    /// The (last) round the shard holds.
    pub round: u32,
    pub rows: usize,
    /// A compacted shard's first round (absent: it holds `round` alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_round: Option<u32>,
    /// How many merges made the shard (0: written by its round).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub level: u32,
    /// CRC-32 of the shard file's bytes, recorded when it was written and checked on
    /// every read: a byte changed anywhere in the file (its data included) is an error
    /// naming the file, never training data. Absent in datasets written before it was
    /// recorded (those are read unchecked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crc32: Option<u32>,
    /// Final observations the shard holds (format 2; absent: none).
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub finals: usize,
}

fn is_zero(v: &u32) -> bool {
    *v == 0
}

fn is_zero_usize(v: &usize) -> bool {
    *v == 0
}

impl ShardEntry {
    /// The rounds the shard holds.
    pub fn rounds(&self) -> std::ops::RangeInclusive<u32> {
        self.first_round.unwrap_or(self.round)..=self.round
    }
}

/// `dataset/manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub env_id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub shards: Vec<ShardEntry>,
}

/// The metadata inside each shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardMeta {
    pub format: u32,
    pub env_id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub round: u32,
    pub rows: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_round: Option<u32>,
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub finals: usize,
}

/// When shards are merged (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Compaction {
    pub fan_in: usize,
    pub max_bytes: usize,
}

impl Default for Compaction {
    fn default() -> Self {
        Self {
            fan_in: 8,
            max_bytes: 64 << 20,
        }
    }
}

/// The dataset folder of a run being written.
pub struct ShardWriter {
    dir: PathBuf,
    manifest: Manifest,
    compaction: Compaction,
}

impl ShardWriter {
    /// Creates `dir` (with an empty manifest).
    pub fn create(
        dir: &Path,
        env_id: &str,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, ShardError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let w = Self {
            dir: dir.to_owned(),
            compaction: Compaction::default(),
            manifest: Manifest {
                format: FORMAT,
                env_id: env_id.to_owned(),
                obs_dim,
                act_dim,
                shards: Vec::new(),
            },
        };
        w.write_manifest()?;
        Ok(w)
    }

    /// Reopens the dataset of an interrupted run, keeping the shards of rounds up to
    /// `last_round` (a later one belongs to a round that did not finish and is redone).
    pub fn reopen(
        dir: &Path,
        env_id: &str,
        obs_dim: usize,
        act_dim: usize,
        last_round: u32,
    ) -> Result<Self, ShardError> {
        let (dir, mut manifest) = open(dir, env_id, obs_dim, act_dim)?;
        // Shards say their own format: older ones stay readable beside new ones.
        manifest.format = FORMAT;
        if let Some(s) = manifest
            .shards
            .iter()
            .find(|s| s.rounds().contains(&last_round) && s.round != last_round)
        {
            // Only finished rounds are compacted, so this is not a crash's leftover.
            return Err(ShardError::Corrupt {
                path: dir.join(&s.file),
                message: format!(
                    "it holds rounds {:?}, past the last finished round {last_round}",
                    s.rounds()
                ),
            });
        }
        manifest.shards.retain(|s| s.round <= last_round);
        let w = Self {
            dir,
            manifest,
            compaction: Compaction::default(),
        };
        w.write_manifest()?;
        // Shards of unfinished rounds are not part of the dataset: remove them, so what is
        // on disk is what the manifest says.
        let listed: Vec<&str> = w.manifest.shards.iter().map(|s| s.file.as_str()).collect();
        for e in std::fs::read_dir(&w.dir).map_err(io(&w.dir))?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("round")
                && (name.ends_with(".safetensors") || name.ends_with(".tmp"))
                && !listed.contains(&name.as_str())
            {
                std::fs::remove_file(e.path()).map_err(io(&e.path()))?;
            }
        }
        Ok(w)
    }

    /// Sets when shards are merged.
    pub fn set_compaction(&mut self, c: Compaction) {
        self.compaction = c;
    }

    /// The shards the manifest names, in round order.
    pub fn shards(&self) -> &[ShardEntry] {
        &self.manifest.shards
    }

    /// Writes one round's rows as a shard, then the manifest. The rows must be sorted by
    /// (episode, step) ([`RoundRows::sort`]), as the shard stores them.
    pub fn append(&mut self, round: u32, rows: &RoundRows) -> Result<(), ShardError> {
        assert!(
            rows.is_sorted(),
            "a round's rows are sorted before they are stored"
        );
        let file = format!("round-{round:03}.safetensors");
        let crc32 = self.write_shard(&file, &[(round, rows)])?;
        self.manifest.shards.retain(|s| s.file != file);
        self.manifest.shards.push(ShardEntry {
            file,
            round,
            rows: rows.len(),
            first_round: None,
            level: 0,
            crc32: Some(crc32),
            finals: rows.final_episodes.len(),
        });
        self.write_manifest()
    }

    /// Merges shards at the end of the dataset while [`Compaction`]'s rule allows. Call it
    /// only once every round it may merge is finished (its log line written).
    pub fn compact(&mut self) -> Result<(), ShardError> {
        let Compaction { fan_in, max_bytes } = self.compaction;
        let row_bytes = (self.manifest.obs_dim + self.manifest.act_dim + 4) * 4;
        loop {
            let shards = &self.manifest.shards;
            if fan_in < 2 || shards.len() < fan_in {
                return Ok(());
            }
            let tail = &shards[shards.len() - fan_in..];
            let level = tail[0].level;
            let bytes: usize = tail.iter().map(|s| s.rows * row_bytes).sum();
            if tail.iter().any(|s| s.level != level) || bytes > max_bytes {
                return Ok(());
            }
            let mut rounds = Vec::new();
            for entry in tail {
                rounds.extend(read_shard(
                    &self.dir.join(&entry.file),
                    &self.manifest,
                    entry,
                )?);
            }
            let (first, last) = (*tail[0].rounds().start(), tail[fan_in - 1].round);
            let file = format!("rounds-{first:06}-{last:06}.safetensors");
            let parts: Vec<(u32, &RoundRows)> = rounds.iter().map(|(r, rows)| (*r, rows)).collect();
            let crc32 = self.write_shard(&file, &parts)?;
            let old: Vec<String> = tail.iter().map(|s| s.file.clone()).collect();
            let keep = self.manifest.shards.len() - fan_in;
            self.manifest.shards.truncate(keep);
            self.manifest.shards.push(ShardEntry {
                file,
                round: last,
                rows: rounds.iter().map(|(_, r)| r.len()).sum(),
                first_round: Some(first),
                level: level + 1,
                crc32: Some(crc32),
                finals: rounds.iter().map(|(_, r)| r.final_episodes.len()).sum(),
            });
            self.write_manifest()?;
            for f in old {
                let path = self.dir.join(f);
                std::fs::remove_file(&path).map_err(io(&path))?;
            }
        }
    }

    /// Writes `rounds` (each sorted by (episode, step), in round order) as one shard;
    /// returns the CRC-32 of its bytes.
    fn write_shard(&self, file: &str, rounds: &[(u32, &RoundRows)]) -> Result<u32, ShardError> {
        let m = &self.manifest;
        let (od, ad) = (m.obs_dim, m.act_dim);
        let n: usize = rounds.iter().map(|(_, r)| r.len()).sum();
        let finals: usize = rounds.iter().map(|(_, r)| r.final_episodes.len()).sum();
        let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let le_u32 =
            |v: &mut dyn Iterator<Item = u32>| v.flat_map(u32::to_le_bytes).collect::<Vec<u8>>();
        let all = |f: &dyn Fn(&RoundRows) -> &[f32]| {
            rounds
                .iter()
                .flat_map(|(_, r)| le(f(r)))
                .collect::<Vec<u8>>()
        };
        let obs = all(&|r| &r.obs);
        let act = all(&|r| &r.actions);
        let reward = all(&|r| &r.rewards);
        let final_obs = all(&|r| &r.final_obs);
        let episode = le_u32(&mut rounds.iter().flat_map(|(_, r)| r.keys.iter().map(|k| k.0)));
        let step = le_u32(&mut rounds.iter().flat_map(|(_, r)| r.keys.iter().map(|k| k.1)));
        let flags = le_u32(&mut rounds.iter().flat_map(|(_, r)| r.flags.iter().copied()));
        let final_episode = le_u32(
            &mut rounds
                .iter()
                .flat_map(|(_, r)| r.final_episodes.iter().copied()),
        );
        let round = le_u32(
            &mut rounds
                .iter()
                .flat_map(|(round, r)| std::iter::repeat_n(*round, r.len())),
        );
        let final_round = le_u32(
            &mut rounds
                .iter()
                .flat_map(|(round, r)| std::iter::repeat_n(*round, r.final_episodes.len())),
        );
        let (first, last) = (rounds[0].0, rounds[rounds.len() - 1].0);
        let compacted = rounds.len() > 1;
        let meta = ShardMeta {
            format: FORMAT,
            env_id: m.env_id.clone(),
            obs_dim: od,
            act_dim: ad,
            round: last,
            rows: n,
            first_round: compacted.then_some(first),
            finals,
        };
        let mut tensors = vec![
            ("obs", Dtype::F32, vec![n, od], &obs),
            ("actions", Dtype::F32, vec![n, ad], &act),
            ("episode", Dtype::U32, vec![n], &episode),
            ("step", Dtype::U32, vec![n], &step),
            ("reward", Dtype::F32, vec![n], &reward),
            ("flags", Dtype::U32, vec![n], &flags),
            ("final_obs", Dtype::F32, vec![finals, od], &final_obs),
            ("final_episode", Dtype::U32, vec![finals], &final_episode),
        ];
        if compacted {
            tensors.push(("round", Dtype::U32, vec![n], &round));
            tensors.push(("final_round", Dtype::U32, vec![finals], &final_round));
        }
        let views: Vec<(&str, TensorView<'_>)> = tensors
            .iter()
            .map(|(name, dtype, shape, bytes)| {
                // Shapes and byte lengths are built together above, so a view always fits.
                let view = TensorView::new(*dtype, shape.clone(), bytes)
                    .unwrap_or_else(|e| unreachable!("tensor view {name}: {e}"));
                (*name, view)
            })
            .collect();
        let info = HashMap::from([(
            META_KEY.to_owned(),
            serde_json::to_string(&meta).unwrap_or_default(),
        )]);
        let bytes = serialize(views, Some(info))
            .unwrap_or_else(|e| unreachable!("serialising a well-formed tensor set: {e}"));
        write_durably(&self.dir.join(file), &bytes)?;
        Ok(crc32fast::hash(&bytes))
    }

    fn write_manifest(&self) -> Result<(), ShardError> {
        let text = serde_json::to_string_pretty(&self.manifest).unwrap_or_default();
        write_durably(&self.dir.join(MANIFEST), text.as_bytes())
    }
}

fn write_durably(path: &Path, bytes: &[u8]) -> Result<(), ShardError> {
    write_atomically(path, bytes).map_err(io(path))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ShardError + '_ {
    move |source| ShardError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Where the manifest of `dir` is: `dir` itself or `dir/dataset`.
pub fn dataset_dir(dir: &Path) -> Result<PathBuf, ShardError> {
    for d in [dir.to_owned(), dir.join("dataset")] {
        if d.join(MANIFEST).is_file() {
            return Ok(d);
        }
    }
    Err(ShardError::NoManifest {
        dir: dir.to_owned(),
    })
}

/// Reads the manifest of `dir` (a run directory or its `dataset/`), whatever env it was
/// recorded on: the dataset folder and its manifest.
pub fn read_manifest(dir: &Path) -> Result<(PathBuf, Manifest), ShardError> {
    let d = dataset_dir(dir)?;
    let path = d.join(MANIFEST);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let m: Manifest = serde_json::from_str(&text).map_err(|e| ShardError::Corrupt {
        path: path.clone(),
        message: e.to_string(),
    })?;
    if !(OLDEST_FORMAT..=FORMAT).contains(&m.format) {
        return Err(ShardError::Corrupt {
            path,
            message: format!(
                "format {} (this build reads {OLDEST_FORMAT} to {FORMAT})",
                m.format
            ),
        });
    }
    // A shard is a file of the dataset folder: a name, never a path that leads elsewhere
    // (an absolute path or `..` would read any file a manifest names).
    if let Some(s) = m.shards.iter().find(|s| !is_plain_name(&s.file)) {
        return Err(ShardError::Corrupt {
            path,
            message: format!(
                "shard file {:?} is not a file name in the dataset folder",
                s.file
            ),
        });
    }
    // Counts that sum past any real dataset's: the sums callers take of them never wrap.
    let sum = |f: fn(&ShardEntry) -> usize| {
        m.shards
            .iter()
            .try_fold(0u64, |a, s| a.checked_add(f(s) as u64))
            .filter(|&t| t <= u64::from(u32::MAX) << 16)
    };
    if sum(|s| s.rows).is_none() || sum(|s| s.finals).is_none() {
        return Err(ShardError::Corrupt {
            path,
            message: "its shards' row counts add up past any dataset's".into(),
        });
    }
    Ok((d, m))
}

/// Whether `file` is one plain file name (no folder, no `..`, not absolute).
fn is_plain_name(file: &str) -> bool {
    let mut parts = Path::new(file).components();
    matches!(parts.next(), Some(std::path::Component::Normal(_)))
        && parts.next().is_none()
        && !file.contains('/')
}

/// Reads the manifest of `dir` (a run directory or its `dataset/`) and checks that it was
/// recorded on `env_id` with these dimensions.
pub fn open(
    dir: &Path,
    env_id: &str,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(PathBuf, Manifest), ShardError> {
    let (d, m) = read_manifest(dir)?;
    if m.env_id != env_id || m.obs_dim != obs_dim || m.act_dim != act_dim {
        return Err(ShardError::Mismatch {
            dir: d,
            found: m.env_id,
            found_obs: m.obs_dim,
            found_act: m.act_dim,
            expected: env_id.to_owned(),
            obs: obs_dim,
            act: act_dim,
        });
    }
    Ok((d, m))
}

/// Loads every shard the manifest names, in round order, as one set of rows whose
/// episodes are renumbered `0..` in (round, episode) order (so episodes of different
/// source rounds stay apart).
pub fn load(
    dir: &Path,
    env_id: &str,
    obs_dim: usize,
    act_dim: usize,
) -> Result<RoundRows, ShardError> {
    let mut out = RoundRows::default();
    let mut next_episode = 0u32;
    for (_, rows) in load_rounds(dir, env_id, obs_dim, act_dim)? {
        let mut renumber = HashMap::new();
        for (i, &(episode, step)) in rows.keys.iter().enumerate() {
            let e = *renumber.entry(episode).or_insert_with(|| {
                next_episode += 1;
                next_episode - 1
            });
            out.push_step(
                e,
                step,
                &rows.obs[i * obs_dim..(i + 1) * obs_dim],
                &rows.actions[i * act_dim..(i + 1) * act_dim],
                rows.rewards[i],
                rows.flags[i],
            );
        }
        for (i, &episode) in rows.final_episodes.iter().enumerate() {
            let e = *renumber.entry(episode).or_insert_with(|| {
                next_episode += 1;
                next_episode - 1
            });
            out.push_final(e, &rows.final_obs[i * obs_dim..(i + 1) * obs_dim]);
        }
    }
    out.sort();
    Ok(out)
}

/// Loads every shard the manifest names as `(round, rows)`, in round order, with the
/// episode numbers as recorded.
pub fn load_rounds(
    dir: &Path,
    env_id: &str,
    obs_dim: usize,
    act_dim: usize,
) -> Result<Vec<(u32, RoundRows)>, ShardError> {
    let mut out = Vec::new();
    visit_rounds(dir, env_id, obs_dim, act_dim, |round, rows| {
        out.push((round, rows))
    })?;
    Ok(out)
}

/// Reads the shards the manifest names one at a time, in round order, handing each
/// round's rows to `f`: memory for one shard, not the whole dataset.
pub fn visit_rounds(
    dir: &Path,
    env_id: &str,
    obs_dim: usize,
    act_dim: usize,
    mut f: impl FnMut(u32, RoundRows),
) -> Result<(), ShardError> {
    let (d, mut m) = open(dir, env_id, obs_dim, act_dim)?;
    m.shards.sort_by_key(|s| s.round);
    for entry in &m.shards {
        for (round, rows) in read_shard(&d.join(&entry.file), &m, entry)? {
            f(round, rows);
        }
    }
    Ok(())
}

/// The metadata of shard `bytes`, which must agree with the manifest `m` and its entry;
/// else why not.
fn shard_meta(bytes: &[u8], m: &Manifest, entry: &ShardEntry) -> Result<ShardMeta, String> {
    let (obs_dim, act_dim) = (m.obs_dim, m.act_dim);
    let (_, info) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let meta: ShardMeta = info
        .metadata()
        .as_ref()
        .and_then(|h| h.get(META_KEY))
        .ok_or_else(|| "no imitate metadata".to_owned())
        .and_then(|s| serde_json::from_str(s).map_err(|e| e.to_string()))?;
    if (
        &meta.env_id,
        meta.obs_dim,
        meta.act_dim,
        meta.rows,
        meta.round,
        meta.first_round,
        meta.finals,
    ) != (
        &m.env_id,
        obs_dim,
        act_dim,
        entry.rows,
        entry.round,
        entry.first_round,
        entry.finals,
    ) {
        return Err(format!(
            "holds {} rows of {} (obs {}, act {}, round {}); the manifest says {} rows of {} \
             (obs {obs_dim}, act {act_dim}, round {})",
            meta.rows,
            meta.env_id,
            meta.obs_dim,
            meta.act_dim,
            meta.round,
            entry.rows,
            m.env_id,
            entry.round
        ));
    }
    Ok(meta)
}

/// A shard's columns, as read.
struct ShardRows<'a> {
    obs: &'a [f32],
    act: &'a [f32],
    episode: &'a [u32],
    step: &'a [u32],
    round: &'a [u32],
    reward: &'a [f32],
    flags: &'a [u32],
    final_obs: &'a [f32],
    final_episode: &'a [u32],
    final_round: &'a [u32],
}

impl ShardRows<'_> {
    /// The rows grouped by round, which must be sorted by round and, within each of the
    /// entry's rounds, by (episode, step) (final observations by episode); else why not.
    fn by_round(
        &self,
        entry: &ShardEntry,
        (obs_dim, act_dim): (usize, usize),
    ) -> Result<Vec<(u32, RoundRows)>, String> {
        let mut out: Vec<(u32, RoundRows)> = Vec::new();
        for (i, &r) in self.round.iter().enumerate() {
            match out.last() {
                Some((last, _)) if *last == r => {}
                Some((last, _)) if *last > r => {
                    return Err("rows are not sorted by round".into());
                }
                _ => out.push((r, RoundRows::default())),
            }
            let rows = &mut out.last_mut().expect("a round just pushed").1;
            rows.push_step(
                self.episode[i],
                self.step[i],
                &self.obs[i * obs_dim..(i + 1) * obs_dim],
                &self.act[i * act_dim..(i + 1) * act_dim],
                self.reward[i],
                self.flags[i],
            );
        }
        for (i, &r) in self.final_round.iter().enumerate() {
            // (A round may hold final observations of episodes none of whose rows it kept.)
            let k = match out.binary_search_by_key(&r, |(round, _)| *round) {
                Ok(k) => k,
                Err(k) => {
                    out.insert(k, (r, RoundRows::default()));
                    k
                }
            };
            out[k].1.push_final(
                self.final_episode[i],
                &self.final_obs[i * obs_dim..(i + 1) * obs_dim],
            );
        }
        if out
            .iter()
            .any(|(r, rows)| !entry.rounds().contains(r) || !rows.is_sorted())
        {
            return Err(format!(
                "rows are not sorted by (episode, step) within rounds {:?}",
                entry.rounds()
            ));
        }
        Ok(out)
    }
}

/// One shard's rows as `(round, rows)` (several rounds for a compacted shard).
fn read_shard(
    path: &Path,
    m: &Manifest,
    entry: &ShardEntry,
) -> Result<Vec<(u32, RoundRows)>, ShardError> {
    let (obs_dim, act_dim) = (m.obs_dim, m.act_dim);
    let bytes = std::fs::read(path).map_err(io(path))?;
    let bad = |message: String| ShardError::Corrupt {
        path: path.to_owned(),
        message,
    };
    if let Some(want) = entry.crc32 {
        let got = crc32fast::hash(&bytes);
        if got != want {
            return Err(bad(format!(
                "its CRC-32 is {got:08x}, the manifest recorded {want:08x} when it was \
                 written: the file changed since (refused, not trained on)"
            )));
        }
    }
    let meta = shard_meta(&bytes, m, entry).map_err(bad)?;
    if !(OLDEST_FORMAT..=FORMAT).contains(&meta.format) {
        return Err(bad(format!(
            "format {} (this build reads {OLDEST_FORMAT} to {FORMAT})",
            meta.format
        )));
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let (n, finals) = (meta.rows, meta.finals);
    let get = |name: &str, dtype: Dtype, shape: &[usize]| {
        let t = st
            .tensor(name)
            .map_err(|_| bad(format!("no tensor {name}")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(bad(format!(
                "tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}",
                t.dtype(),
                t.shape()
            )));
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect::<Vec<[u8; 4]>>())
    };
    let f32s = |name: &str, shape: &[usize]| -> Result<Vec<f32>, ShardError> {
        Ok(get(name, Dtype::F32, shape)?
            .into_iter()
            .map(f32::from_le_bytes)
            .collect())
    };
    let u32s = |name: &str, shape: &[usize]| -> Result<Vec<u32>, ShardError> {
        Ok(get(name, Dtype::U32, shape)?
            .into_iter()
            .map(u32::from_le_bytes)
            .collect())
    };
    let obs = f32s("obs", &[n, obs_dim])?;
    let act = f32s("actions", &[n, act_dim])?;
    if !obs.iter().chain(&act).all(|v| v.is_finite()) {
        return Err(bad("non-finite observation or action".into()));
    }
    let episode = u32s("episode", &[n])?;
    let step = u32s("step", &[n])?;
    let compacted = meta.first_round.is_some();
    let round = match compacted {
        true => u32s("round", &[n])?,
        false => vec![meta.round; n],
    };
    let (reward, flags, final_obs, final_episode, final_round) = if meta.format >= 2 {
        let final_obs = f32s("final_obs", &[finals, obs_dim])?;
        if !final_obs.iter().all(|v| v.is_finite()) {
            return Err(bad("non-finite final observation".into()));
        }
        (
            f32s("reward", &[n])?,
            u32s("flags", &[n])?,
            final_obs,
            u32s("final_episode", &[finals])?,
            match compacted {
                true => u32s("final_round", &[finals])?,
                false => vec![meta.round; finals],
            },
        )
    } else {
        (
            vec![f32::NAN; n],
            vec![0; n],
            Vec::new(),
            Vec::new(),
            Vec::new(),
        )
    };
    let rows = ShardRows {
        obs: &obs,
        act: &act,
        episode: &episode,
        step: &step,
        round: &round,
        reward: &reward,
        flags: &flags,
        final_obs: &final_obs,
        final_episode: &final_episode,
        final_round: &final_round,
    };
    rows.by_round(entry, (obs_dim, act_dim)).map_err(bad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two episodes of two steps; episode 1 of an odd round has no final observation (an
    /// env error stopped it).
    fn rows(round: u32) -> RoundRows {
        let mut r = RoundRows::default();
        // Arrival order is any order; a round is sorted by (episode, step) once.
        for (e, s) in [(1, 0), (0, 1), (0, 0), (1, 1)] {
            let v = (round * 100 + e * 10 + s) as f32;
            r.push_step(e, s, &[v, -v, 0.5], &[v * 0.01], -v, s * 2);
        }
        if round.is_multiple_of(2) {
            r.push_final(1, &[round as f32, 1.0, 9.0]);
        }
        r.push_final(0, &[round as f32, 0.0, 9.0]);
        r.sort();
        r
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("imitate-shards-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn shards_round_trip_with_episodes_kept_apart() {
        let dir = temp("roundtrip");
        let mut w = ShardWriter::create(&dir.join("dataset"), "pointmaze-umaze", 3, 1).unwrap();
        w.append(0, &rows(0)).unwrap();
        w.append(1, &rows(1)).unwrap();
        // The run directory or its dataset/ folder both work.
        let back = load(&dir, "pointmaze-umaze", 3, 1).unwrap();
        assert_eq!(back.len(), 8);
        assert_eq!(
            back.keys,
            vec![
                (0, 0),
                (0, 1),
                (1, 0),
                (1, 1),
                (2, 0),
                (2, 1),
                (3, 0),
                (3, 1)
            ]
        );
        assert_eq!(&back.obs[..6], &[0.0, -0.0, 0.5, 1.0, -1.0, 0.5]);
        assert_eq!(back.actions[7], 111.0f32 * 0.01);
        // Rewards, flags and final observations come back with their rows' episodes.
        assert_eq!(back.rewards[7], -111.0);
        assert_eq!(back.flags[..2], [0, 2]);
        assert_eq!(back.final_episodes, vec![0, 1, 2]);
        assert_eq!(back.final_obs[3..6], [0.0, 1.0, 9.0]);
        assert_eq!(back.final_obs[6..9], [1.0, 0.0, 9.0]);
        assert!(!dir.join("dataset/manifest.tmp").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Reopening keeps the shards up to the last finished round and removes later ones.
    #[test]
    fn reopen_drops_shards_of_unfinished_rounds() {
        let dir = temp("reopen");
        let mut w = ShardWriter::create(&dir, "pointmaze-umaze", 3, 1).unwrap();
        for round in 0..3 {
            w.append(round, &rows(round)).unwrap();
        }
        let w = ShardWriter::reopen(&dir, "pointmaze-umaze", 3, 1, 1).unwrap();
        assert_eq!(w.manifest.shards.len(), 2);
        assert!(!dir.join("round-002.safetensors").exists());
        let back = load_rounds(&dir, "pointmaze-umaze", 3, 1).unwrap();
        assert_eq!(back.iter().map(|r| r.0).collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(back[1].1.obs[0], 100.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn wrong_env_missing_and_corrupt_datasets_are_clear_errors() {
        let dir = temp("errors");
        let e = load(&dir, "reacher", 3, 1).unwrap_err().to_string();
        assert!(e.contains("no manifest.json"), "{e}");
        let mut w = ShardWriter::create(&dir, "pointmaze-umaze", 3, 1).unwrap();
        w.append(0, &rows(0)).unwrap();
        let e = load(&dir, "reacher", 10, 2).unwrap_err().to_string();
        assert!(
            e.contains("pointmaze-umaze") && e.contains("reacher"),
            "{e}"
        );
        let shard = dir.join("round-000.safetensors");
        let bytes = std::fs::read(&shard).unwrap();
        // One bit flipped inside the tensor data (the last byte: an action's float) is
        // still a well-formed shard; the checksum catches it.
        let mut flipped = bytes.clone();
        *flipped.last_mut().unwrap() ^= 0x10;
        std::fs::write(&shard, &flipped).unwrap();
        let e = load(&dir, "pointmaze-umaze", 3, 1).unwrap_err().to_string();
        assert!(
            e.contains("round-000.safetensors") && e.contains("CRC-32"),
            "{e}"
        );
        std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
        let e = load(&dir, "pointmaze-umaze", 3, 1).unwrap_err().to_string();
        assert!(e.contains("round-000.safetensors"), "{e}");
        // Review finding 7: a manifest naming a file outside the dataset folder.
        std::fs::write(&shard, &bytes).unwrap();
        let good = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
        for outside in [
            "/etc/passwd",
            "../round-000.safetensors",
            "a/round-000.safetensors",
        ] {
            let bad = good.replace("round-000.safetensors", outside);
            std::fs::write(dir.join("manifest.json"), bad).unwrap();
            let e = load(&dir, "pointmaze-umaze", 3, 1).unwrap_err().to_string();
            assert!(e.contains("not a file name in the dataset folder"), "{e}");
        }
        let huge = good.replace("\"rows\": 4", &format!("\"rows\": {}", usize::MAX));
        assert_ne!(huge, good);
        std::fs::write(dir.join("manifest.json"), huge).unwrap();
        let e = load(&dir, "pointmaze-umaze", 3, 1).unwrap_err().to_string();
        assert!(e.contains("add up past"), "{e}");
        std::fs::write(dir.join("manifest.json"), "{").unwrap();
        let e = load(&dir, "pointmaze-umaze", 3, 1).unwrap_err().to_string();
        assert!(e.contains("manifest.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A dataset of format 1 (written before rewards, flags and final observations were
    /// kept) is read with rewards NaN, flags 0 and no final observations; resuming it
    /// writes format-2 shards beside the old one.
    #[test]
    fn a_format_1_dataset_is_still_read() {
        let dir = temp("format1");
        std::fs::create_dir_all(&dir).unwrap();
        let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (obs, act) = (le(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), le(&[0.5, -0.5]));
        let (episode, step) = (
            [0u32, 0]
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect::<Vec<u8>>(),
            [0u32, 1]
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect::<Vec<u8>>(),
        );
        let views = vec![
            (
                "obs",
                TensorView::new(Dtype::F32, vec![2, 3], &obs).unwrap(),
            ),
            (
                "actions",
                TensorView::new(Dtype::F32, vec![2, 1], &act).unwrap(),
            ),
            (
                "episode",
                TensorView::new(Dtype::U32, vec![2], &episode).unwrap(),
            ),
            ("step", TensorView::new(Dtype::U32, vec![2], &step).unwrap()),
        ];
        let meta =
            r#"{"format":1,"env_id":"pointmaze-umaze","obs_dim":3,"act_dim":1,"round":0,"rows":2}"#;
        let bytes = serialize(
            views,
            Some(HashMap::from([(META_KEY.to_owned(), meta.to_owned())])),
        )
        .unwrap();
        std::fs::write(dir.join("round-000.safetensors"), &bytes).unwrap();
        let manifest = format!(
            r#"{{"format":1,"env_id":"pointmaze-umaze","obs_dim":3,"act_dim":1,"shards":[{{"file":"round-000.safetensors","round":0,"rows":2,"crc32":{}}}]}}"#,
            crc32fast::hash(&bytes)
        );
        std::fs::write(dir.join(MANIFEST), manifest).unwrap();
        let back = load(&dir, "pointmaze-umaze", 3, 1).unwrap();
        assert_eq!(back.obs, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert!(back.rewards.iter().all(|r| r.is_nan()) && back.flags == [0, 0]);
        assert!(back.final_episodes.is_empty());
        let mut w = ShardWriter::reopen(&dir, "pointmaze-umaze", 3, 1, 0).unwrap();
        w.append(1, &rows(1)).unwrap();
        let rounds = load_rounds(&dir, "pointmaze-umaze", 3, 1).unwrap();
        assert_eq!(rounds[1].1, rows(1));
        assert!(rounds[0].1.final_episodes.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Compaction merges the shards at the end once `fan_in` of one level fit, keeps the
    /// rows and their rounds exactly, leaves only the files the manifest names, and a
    /// reopened dataset keeps compacted and single shards alike.
    #[test]
    fn compaction_keeps_every_row_in_fewer_files() {
        let dir = temp("compact");
        let mut w = ShardWriter::create(&dir, "pointmaze-umaze", 3, 1).unwrap();
        w.set_compaction(Compaction {
            fan_in: 2,
            max_bytes: 1 << 20,
        });
        for round in 0..7 {
            w.append(round, &rows(round)).unwrap();
            w.compact().unwrap();
        }
        // 7 = 4 + 2 + 1: one shard per binary digit.
        let levels: Vec<u32> = w.shards().iter().map(|s| s.level).collect();
        assert_eq!(levels, vec![2, 1, 0]);
        assert_eq!(w.shards()[0].file, "rounds-000000-000003.safetensors");
        let files = std::fs::read_dir(&dir).unwrap().count();
        assert_eq!(files, 4, "three shards and the manifest");
        let back = load_rounds(&dir, "pointmaze-umaze", 3, 1).unwrap();
        assert_eq!(
            back.iter().map(|r| r.0).collect::<Vec<_>>(),
            (0..7).collect::<Vec<_>>()
        );
        for (round, r) in &back {
            assert_eq!(*r, rows(*round));
        }
        let w = ShardWriter::reopen(&dir, "pointmaze-umaze", 3, 1, 6).unwrap();
        assert_eq!(w.shards().len(), 3);
        // A compacted shard past the last finished round is not silently cut.
        let e = ShardWriter::reopen(&dir, "pointmaze-umaze", 3, 1, 2)
            .err()
            .unwrap();
        assert!(e.to_string().contains("rounds-000000-000003"), "{e}");
        // Too big to merge: nothing changes.
        let dir2 = temp("compact-big");
        let mut w = ShardWriter::create(&dir2, "pointmaze-umaze", 3, 1).unwrap();
        w.set_compaction(Compaction {
            fan_in: 2,
            max_bytes: 10,
        });
        for round in 0..3 {
            w.append(round, &rows(round)).unwrap();
            w.compact().unwrap();
        }
        assert_eq!(w.shards().len(), 3);
        std::fs::remove_dir_all(&dir).unwrap();
        std::fs::remove_dir_all(&dir2).unwrap();
    }
}
