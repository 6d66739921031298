//! `imitate bench`: the figures users feel, each beside its reference and goal.
//!
//! Every figure is the median of repeated measurements. Ratios compare with a reference
//! measured in the same run (PyTorch, when importable); a peer that did not run here is
//! printed as "quoted: source", with no ratio and no verdict relative to it.
//! Benchmarks print and write files; they never fail on a time.
//!
//! This library runs inside the `imitate` binary (`imitate bench`): multi-process figures
//! re-execute it, as `imitate bench-peer` processes and as real `imitate run`s. It uses the
//! product's own pieces: the actor's [`imitate_actor::Rollout`] and weight swap
//! ([`imitate_actor::HeldPolicy`]), the learner's `log.csv` reader, and
//! [`Namespace::scratch`] for every namespace of its own.

use imitate_protocol::exe::SelfExe;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use imitate_config::{Activation, PolicyKind};
use imitate_learner::RoundRecord;
use imitate_policy::{ActMode, Policy, PolicyMeta, Trainer};
use imitate_protocol::messages::{BatchHeader, WeightsHeader, batch_kind, report_kind};
use imitate_protocol::{Namespace, Role, Schema, Shutdown, WaitOutcome, Wire, ipc};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use bridge::*;
use e2e::*;
use env::*;
use faults::*;
use learner::*;
use ppo::*;
pub use python::PythonPeers;
use python::*;
use scaling::*;
pub use wire::peer;
use wire::*;

/// A benchmark's progress note (a figure as it is measured) on stderr, above the
/// progress bar when one is drawn.
macro_rules! note {
    ($($t:tt)*) => {
        crate::note_line(&format!($($t)*))
    };
}

/// The bar over the groups of a `bench` run (drawn only on a terminal).
static BAR: std::sync::Mutex<Option<imitate_viz::Progress>> = std::sync::Mutex::new(None);

fn note_line(line: &str) {
    match BAR.lock().ok().as_deref() {
        Some(Some(bar)) => bar.eprintln(line),
        _ => eprintln!("{line}"),
    }
}

#[cfg(feature = "hosts")]
mod bridge;
/// `imitate bench bridge` in a build without hosts (cargo feature `hosts`): nothing to run.
#[cfg(not(feature = "hosts"))]
mod bridge {
    pub(crate) fn bridge_figures(
        _: &super::Settings,
        _: &mut Vec<super::Figure>,
    ) -> anyhow::Result<()> {
        note!(
            "bridge: skipped: this build of imitate has no runs across hosts (rebuild with \
             `--features hosts`)"
        );
        Ok(())
    }
}
mod e2e;
mod env;
mod faults;
mod learner;
pub mod netns;
mod ppo;
mod python;
mod scaling;
mod wire;

/// A benchmark's connection to its own namespace, as a process of it (stops on Ctrl-C).
fn connect(ns: &Namespace, schema: Schema, role: Role) -> anyhow::Result<Wire<ipc::Service>> {
    Ok(Wire::connect(ns, schema, role, Shutdown::on_signals())?)
}

/// One line of the table.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub group: &'static str,
    pub figure: String,
    pub unit: &'static str,
    pub measured: f64,
    /// The figure it is compared with, and where that comes from.
    pub reference: Option<f64>,
    pub reference_note: String,
    pub goal: String,
    /// measured / reference (or reference / measured for latencies, so > 1 is better).
    pub ratio: Option<f64>,
    pub goal_met: Option<bool>,
    /// The budget it was measured on: "full", "quick", or "smoke" (a figure of a smoke
    /// run measures nothing and has no verdict).
    pub budget: &'static str,
}

pub struct Settings {
    pub quick: bool,
    /// The smallest budgets (implies `quick`): proves every benchmark runs end to end (the
    /// test suite's check); its figures measure nothing and the outputs say so.
    pub smoke: bool,
    pub out: PathBuf,
    /// The Python that runs `bench/python/peers.py` (a venv made by
    /// `bench/python/setup.sh`, or its `bin/python`); `None`: peers are quoted.
    pub python: Option<PathBuf>,
    /// The peers' figures, measured once per bench run when first needed.
    peers: std::cell::OnceCell<Option<PythonPeers>>,
}

impl Settings {
    pub fn new(quick: bool, out: PathBuf, python: Option<PathBuf>) -> Self {
        Self {
            quick,
            smoke: false,
            out,
            python,
            peers: std::cell::OnceCell::new(),
        }
    }

    /// The Python peers' figures, measured in this bench run (once), if a Python was given
    /// and the script ran.
    fn peers(&self) -> Option<&PythonPeers> {
        self.peers
            .get_or_init(|| {
                let python = self.python.as_ref()?;
                match PythonPeers::measure(python, self.quick) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        note!("python peers: {e:#}; their figures are quoted");
                        None
                    }
                }
            })
            .as_ref()
    }
}

impl Settings {
    /// The smallest budgets (see [`Settings::smoke`]).
    pub fn smoke(mut self) -> Self {
        self.smoke = true;
        self.quick = true;
        self
    }

    /// `smoke`, `quick` or `full`, by the run's budget.
    fn pick<T>(&self, smoke: T, quick: T, full: T) -> T {
        if self.smoke {
            smoke
        } else if self.quick {
            quick
        } else {
            full
        }
    }

    fn repeats(&self) -> usize {
        self.pick(1, 3, 5)
    }

    fn seconds(&self) -> f64 {
        self.pick(0.05, 0.2, 1.0)
    }

    /// The budget's name, as [`Figure::budget`] records it.
    fn budget(&self) -> &'static str {
        self.pick("smoke", "quick", "full")
    }

    /// What `bench` was run with, as its command line says it.
    fn flags(&self) -> &'static str {
        self.pick(" --smoke", " --quick", "")
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[xs.len() / 2]
}

fn percentile(xs: &[f64], p: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Runs `f` (which returns a rate) `n` times; the median.
fn repeat(n: usize, mut f: impl FnMut() -> anyhow::Result<f64>) -> anyhow::Result<f64> {
    let mut xs = Vec::with_capacity(n);
    for _ in 0..n {
        xs.push(f()?);
    }
    Ok(median(xs))
}

/// The benchmark MLP of the issue: obs 11 -> 256 -> 256 -> 2, tanh, Gaussian.
fn bench_meta(hidden: Vec<usize>) -> PolicyMeta {
    PolicyMeta {
        format_version: imitate_policy::FORMAT_VERSION,
        env_id: "reacher".into(),
        obs_dim: 11,
        act_dim: 2,
        kind: PolicyKind::Gaussian,
        hidden,
        activation: Activation::Tanh,
        min_log_std: -5.0,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        weights_version: 0,
        round: 0,
        bins: 0,
        diffusion: None,
    }
}

/// A reacher-sized policy as the default config trains it.
fn reacher_policy() -> anyhow::Result<Policy> {
    let mut meta = bench_meta(vec![64, 64]);
    meta.obs_dim = imitate_envs::reacher::OBS_DIM;
    Ok(Trainer::new(meta, -0.5, 1e-3, 1)?.export(1, 0)?)
}

/// Spawns `imitate bench-peer` processes and waits for them.
/// Child processes that are killed and reaped when this goes out of scope.
struct KillOnDrop(Vec<std::process::Child>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn peers(kind: &str, n: usize, extra: &[String]) -> anyhow::Result<Vec<std::process::Child>> {
    let exe = SelfExe::current()?;
    (0..n)
        .map(|i| {
            exe.command()
                .args(["bench-peer", kind, "--index", &i.to_string()])
                .args(extra)
                .env("RAYON_NUM_THREADS", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .context("cannot start a bench peer")
        })
        .collect()
}

/// A round as a watched run reported it: its log.csv record, and when (seconds since the
/// bench started the command, both moments on this machine's clock) the learner reported
/// it in events.jsonl.
struct Watched {
    record: RoundRecord,
    arrived: f64,
}

impl std::ops::Deref for Watched {
    type Target = RoundRecord;
    fn deref(&self) -> &RoundRecord {
        &self.record
    }
}

/// Runs `imitate run CONFIG` as the run `bench` in a fresh `out` folder, reading its
/// output as it comes: each round with the moment it was reported, the whole command's
/// wall time, and with `sample_cpu` the CPU seconds of each role process (sampled every
/// 20 ms from /proc: the sampling takes CPU of its own, so only the runs whose figure is
/// the CPU split pay for it).
fn run_and_watch(
    config: &Path,
    out: &Path,
    sample_cpu: bool,
) -> anyhow::Result<(Vec<Watched>, f64, std::collections::BTreeMap<String, f64>)> {
    let _ = std::fs::remove_dir_all(out.join("bench"));
    std::fs::create_dir_all(out)?;
    let (start, started_at) = (Instant::now(), unix_now());
    let mut child = SelfExe::current()?
        .command()
        .arg("run")
        .arg(config)
        .args(["--name", "bench", "--out"])
        .arg(out)
        .stdout(Stdio::null())
        .spawn()?;
    let pid = child.id();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sampler = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut cpu = std::collections::BTreeMap::new();
            while sample_cpu && !stop.load(std::sync::atomic::Ordering::Relaxed) {
                for (role, seconds) in role_cpu(pid) {
                    cpu.insert(role, seconds);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            cpu
        })
    };
    let log = out.join("bench").join("log.csv");
    let status = child.wait()?;
    let seconds = start.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let cpu = sampler.join().unwrap_or_default();
    anyhow::ensure!(
        status.success(),
        "the benchmark run of {} failed ({status})",
        config.display()
    );
    let records = imitate_learner::log::read(&log)
        .with_context(|| format!("cannot read {}", log.display()))?;
    anyhow::ensure!(!records.is_empty(), "{} holds no round", log.display());
    // Each round's moment from the learner's own report of it.
    let arrivals: Vec<f64> = run_events(&out.join("bench"))?
        .iter()
        .filter(|e| e["event"] == "round")
        .filter_map(|e| Some(e["t"].as_f64()? - started_at))
        .collect();
    anyhow::ensure!(
        records.len() == arrivals.len(),
        "{} rounds logged, {} reported",
        records.len(),
        arrivals.len()
    );
    let rounds = records
        .into_iter()
        .zip(arrivals)
        .map(|(record, arrived)| Watched { record, arrived })
        .collect();
    Ok((rounds, seconds, cpu))
}

/// CPU seconds (user + system) of each child process of `parent`, named by its role
/// (`learner`, `expert`, `actor-1`, ...), from /proc.
fn role_cpu(parent: u32) -> Vec<(String, f64)> {
    roles_of(parent)
        .into_iter()
        .map(|(_, role, cpu)| (role, cpu))
        .collect()
}

/// Each child process of `parent`: its pid, its role, its CPU seconds (from /proc).
fn roles_of(parent: u32) -> Vec<(u32, String, f64)> {
    let tick = 100.0; // USER_HZ on Linux
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // Fields after the command name, which is in parentheses and may hold spaces.
        let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
            continue;
        };
        let f: Vec<&str> = rest.split_whitespace().collect();
        if f.len() < 13 || f[1].parse::<u32>().ok() != Some(parent) {
            continue;
        }
        let ticks: f64 = f[11].parse::<f64>().unwrap_or(0.0) + f[12].parse::<f64>().unwrap_or(0.0);
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let index = args
            .iter()
            .position(|a| a == "--index")
            .and_then(|i| args.get(i + 1))
            .and_then(|i| i.parse::<u32>().ok())
            .unwrap_or_default();
        // Named as the roles name their nodes (actor-1, expert, expert-1).
        let role = match args.get(1).map(String::as_str) {
            Some("actor") => imitate_protocol::Role::Actor(index).name(),
            Some("expert") => imitate_protocol::Role::Labeller(index).name(),
            Some(r) => r.to_owned(),
            None => continue,
        };
        out.push((pid, role, ticks / tick));
    }
    out
}

impl Figure {
    fn new(
        group: &'static str,
        figure: impl Into<String>,
        unit: &'static str,
        measured: f64,
    ) -> Self {
        Self {
            group,
            figure: figure.into(),
            unit,
            measured,
            reference: None,
            reference_note: String::new(),
            goal: String::new(),
            ratio: None,
            goal_met: None,
            budget: "full",
        }
    }

    /// A peer's figure that was not measured in this run: printed as "quoted: source",
    /// with no ratio (nor any goal relative to it).
    fn quoted(mut self, reference: f64, source: &str) -> Self {
        self.reference = Some(reference);
        self.reference_note = format!("quoted: {source}");
        self
    }

    /// The reference and the ratio to it (> 1 is better).
    fn against(mut self, reference: f64, note: impl Into<String>, ratio: f64) -> Self {
        self.reference = Some(reference);
        self.reference_note = note.into();
        self.ratio = Some(ratio);
        self
    }

    fn goal(mut self, goal: impl Into<String>, met: bool) -> Self {
        self.goal = goal.into();
        self.goal_met = Some(met);
        self
    }
}

/// The benchmark groups, in the order `all` runs them.
const GROUPS: [(&str, Group); 11] = [
    ("env", env_figures),
    ("learner", learner_figures),
    ("wire", wire_figures),
    ("weights", weights_figures),
    ("scaling", scaling_figures),
    ("faults", fault_figures),
    ("labellers", labeller_figures),
    ("e2e", e2e_figures),
    ("ppo", ppo_figures),
    ("bridge", bridge_figures),
    ("python", python_figures),
];

type Group = fn(&Settings, &mut Vec<Figure>) -> anyhow::Result<()>;

/// Runs the selected groups (`all`, or one name of [`GROUPS`]) and writes `bench.json`
/// and `bench.md` under `settings.out`.
pub fn run(which: &str, settings: &Settings) -> anyhow::Result<Vec<Figure>> {
    let names: Vec<&str> = GROUPS.iter().map(|(n, _)| *n).collect();
    anyhow::ensure!(
        which == "all" || names.contains(&which),
        "unknown benchmark group `{which}`: all, {}",
        names.join(", ")
    );
    let mut figs = Vec::new();
    let chosen: Vec<_> = GROUPS
        .iter()
        .filter(|(name, _)| which == "all" || which == *name)
        .collect();
    /// Takes the bar down however the groups end (a failed benchmark included).
    struct Clear;
    impl Drop for Clear {
        fn drop(&mut self) {
            if let Ok(mut bar) = BAR.lock() {
                *bar = None;
            }
        }
    }
    let _clear = Clear;
    if let Ok(mut bar) = BAR.lock() {
        *bar = Some(imitate_viz::Progress::on_terminal());
    }
    let progress = |done: usize, name: &str| {
        if let Ok(mut bar) = BAR.lock()
            && let Some(b) = bar.as_mut()
        {
            b.update("bench", done as u64, chosen.len() as u64, name);
        }
    };
    for (k, (name, group)) in chosen.iter().enumerate() {
        progress(k, name);
        group(settings, &mut figs)?;
    }
    drop(_clear);
    for f in &mut figs {
        f.budget = settings.budget();
        if settings.smoke {
            // Budgets this small time nothing: no goal is met or missed by them.
            f.goal_met = None;
        }
    }
    write_outputs(&figs, settings)?;
    Ok(figs)
}

/// The pid of the child of `parent` that plays `role` (`actor-1`, `expert`, `learner`).
fn role_pid(parent: u32, role: &str) -> Option<u32> {
    roles_of(parent)
        .into_iter()
        .find(|(_, r, _)| r == role)
        .map(|(pid, _, _)| pid)
}

/// Seconds since the Unix epoch (the clock of `events.jsonl`).
fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The events a run's learner reported (`events.jsonl`, see `imitate_launch::roles::Events`):
/// one JSON object each, a torn last line left out.
fn run_events(run_dir: &Path) -> anyhow::Result<Vec<serde_json::Value>> {
    let path = run_dir.join("events.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// When peer `name` had `change` (joined, left, died, replaced) at or after `after`
/// (Unix seconds), and in which round, from a run's events.
fn peer_event(
    events: &[serde_json::Value],
    name: &str,
    change: &str,
    after: f64,
) -> Option<(f64, u32)> {
    events.iter().find_map(|e| {
        let t = e["t"].as_f64()?;
        (e["event"] == "peer" && e["name"] == name && e["change"] == change && t >= after)
            .then(|| Some((t, e["round"].as_u64()? as u32)))
            .flatten()
    })
}

/// The line that heads a smoke run's tables.
const SMOKE_NOTE: &str = "**A --smoke run: these figures measure nothing.**\n\n";

fn write_outputs(figs: &[Figure], settings: &Settings) -> anyhow::Result<()> {
    std::fs::create_dir_all(&settings.out)?;
    std::fs::write(
        settings.out.join("bench.json"),
        serde_json::to_string_pretty(figs)?,
    )?;
    let smoke = if settings.smoke { SMOKE_NOTE } else { "" };
    std::fs::write(
        settings.out.join("bench.md"),
        format!("{smoke}{}", markdown_table(figs)),
    )?;
    Ok(())
}

fn num(x: f64) -> String {
    if !x.is_finite() {
        "n/a".into()
    } else if x.abs() >= 1000.0 {
        format!("{x:.0}")
    } else if x.abs() >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.3}")
    }
}

pub fn markdown_table(figs: &[Figure]) -> String {
    let mut s = String::from(
        "| figure | unit | measured | reference | goal | ratio | goal met |\n|---|---|---|---|---|---|---|\n",
    );
    for f in figs {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            f.figure,
            f.unit,
            num(f.measured),
            f.reference
                .map(|r| format!("{} ({})", num(r), f.reference_note))
                .unwrap_or_default(),
            f.goal,
            f.ratio.map(|r| format!("{r:.2}")).unwrap_or_default(),
            match f.goal_met {
                Some(true) => "yes",
                Some(false) => "no",
                None => "",
            }
        ));
    }
    s
}

pub fn print(figs: &[Figure]) {
    println!(
        "{:<72} {:>10} {:>12} {:>12} {:>7}  goal",
        "figure", "unit", "measured", "reference", "ratio"
    );
    for f in figs {
        println!(
            "{:<72} {:>10} {:>12} {:>12} {:>7}  {}{}",
            f.figure,
            f.unit,
            num(f.measured),
            f.reference.map(num).unwrap_or_default(),
            f.ratio.map(|r| format!("{r:.2}")).unwrap_or_default(),
            f.goal,
            match f.goal_met {
                Some(true) => " [met]",
                Some(false) => " [not met]",
                None => "",
            }
        );
    }
}

/// `imitate bench WHICH`: runs the groups, prints the table, writes `bench.json` and
/// `bench.md` under `out` and, with `markdown`, the table with the machine's load there.
pub fn run_and_report(
    which: &str,
    settings: Settings,
    markdown: Option<PathBuf>,
) -> anyhow::Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called before any thread exists (the benchmarks start none before this),
        // so nothing can read the environment concurrently. One thread is what the roles
        // use; candle's pool must see it before it starts.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let figs = run(which, &settings)?;
    let out = &settings.out;
    print(&figs);
    if settings.smoke {
        println!(
            "\n--smoke: every benchmark ran, on the smallest budgets; these figures measure \
             nothing (use --quick or no flag for figures)"
        );
    }
    let peers = match (settings.peers.get(), &settings.python) {
        (Some(Some(p)), _) => format!(
            "Python peers measured in this run: {}.{}",
            p.describe(),
            if p.skipped.is_empty() {
                String::new()
            } else {
                format!(
                    " Skipped: {}.",
                    p.skipped
                        .iter()
                        .map(|(k, v)| format!("{k} ({v})"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            }
        ),
        (None, Some(_)) => "No group of this run needed peers.py; the python group measures \
                            its peers (MuJoCo through Gymnasium) beside the package in \
                            bench/python/package.py, in this run."
            .into(),
        _ => "No Python peers in this run: their figures are quoted (no ratio, no verdict); \
              `bench/python/setup.sh VENV` then `--python VENV` measures them."
            .into(),
    };
    println!("\n{peers}");
    println!("written: {0}/bench.json, {0}/bench.md", out.display());
    if let Some(path) = markdown {
        let smoke = if settings.smoke { SMOKE_NOTE } else { "" };
        let text = format!(
            "# Benchmarks\n\n{smoke}Generated by `imitate bench {which}{}{}` on {} cores ({}); load average before the run: {}.\n{peers}\n\n{}",
            settings.flags(),
            if settings.python.is_some() {
                " --python VENV"
            } else {
                ""
            },
            std::thread::available_parallelism().map_or(0, |n| n.get()),
            cpu_model(),
            load.split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" "),
            markdown_table(&figs)
        );
        std::fs::write(&path, text)?;
        println!("written: {}", path.display());
    }
    Ok(())
}

/// The CPU's model name, as /proc/cpuinfo gives it.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("model name"))
                .map(|v| v.trim_start_matches([' ', '\t', ':']).trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}
