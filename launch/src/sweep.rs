//! `imitate sweep`: runs the grid of [`imitate_experiments::sweep`] (each point a whole
//! run, its own `imitate run` process with its own roles and namespace), one after another
//! or K at a time on the [`crate::supervisor`], then writes `sweep.csv` and `sweep.png`.
//! Started again on the same folder, a sweep skips the runs that finished, resumes those
//! that were interrupted and starts the rest.

use imitate_protocol::exe::SelfExe;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use imitate_config::Config;
use imitate_experiments::sweep::{
    Axis, Grid, Point, State, SweepArgs, definition, grid_of, label, last_row, prepare_folder,
    state, write_results,
};

use crate::supervisor::{Action, Exit, GRACE, Host, Phase, Report, Rules, Stop, Supervisor};

/// `imitate sweep`.
pub fn sweep(args: &SweepArgs) -> anyhow::Result<ExitCode> {
    // Everything is checked before anything starts.
    let text = std::fs::read_to_string(args.config)
        .with_context(|| format!("cannot read config {}", args.config.display()))?;
    let base_config = Config::parse(&text, args.config)?;
    let Grid {
        axes,
        seeds,
        points,
        configs,
    } = grid_of(args, &base_config)?;
    let parallel = args.parallel.clamp(1, 64);
    let out = match args.out {
        Some(o) => o.to_owned(),
        None => PathBuf::from("sweeps").join(&base_config.run.name),
    };
    let definition = definition(args.config, &text, &axes, &seeds);
    prepare_folder(&out, &definition)?;
    // One sweep at a time on a folder: a second would take the first's live runs for
    // interrupted ones.
    let _lock = crate::rundir::lock_folder(&out, "another imitate sweep")?;
    let exe = SelfExe::current().context("cannot find this executable")?;
    let total = points.len();
    say!("{}", describe(args, &out, &axes, &seeds, parallel));
    // The runs that finished before are kept; the others are queued.
    let (finished, queue): (Vec<usize>, Vec<usize>) = (0..points.len()).partition(|&i| {
        let dir = out.join("runs").join(&points[i].name);
        matches!(state(&dir, &configs[i]), State::Finished)
    });
    let done = finished.len();
    if done > 0 {
        say!("{done} run(s) finished before: kept");
    }
    let mut runs = Runs {
        exe,
        out: &out,
        points: &points,
        configs: &configs,
        axes: &axes,
        actors: args.actors,
        metric: args.metric,
        queue: queue.into_iter(),
        parallel,
        started: BTreeMap::new(),
        done,
        total,
        failed: Vec::new(),
        bar: imitate_viz::Progress::on_terminal(),
    };
    let report = runs.supervise()?;
    let (mut bar, done, failed) = (runs.bar, runs.done, runs.failed);
    bar.clear();
    let rows = write_results(&out, &axes, &points, args.metric)?;
    if report.interrupted {
        say!(
            "sweep interrupted: {done} of {total} run(s) finished; the same command goes on \
             where it stopped"
        );
        return Ok(ExitCode::from(crate::roles::EXIT_SIGNALLED));
    }
    if rows > 0 {
        say!(
            "sweep finished: {rows} of {total} run(s) in {}, {}",
            out.join("sweep.csv").display(),
            out.join("sweep.png").display()
        );
    } else {
        say!("sweep finished: no run finished");
    }
    if !failed.is_empty() {
        bail!(
            "{} run(s) failed: {} (their logs are in {})",
            failed.len(),
            failed.join(", "),
            out.join("logs").display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// `sweep CONFIG -> OUT (N run(s): FIELD in A|B over seed(s) [..]; K at a time)`.
fn describe(args: &SweepArgs, out: &Path, axes: &[Axis], seeds: &[u64], parallel: usize) -> String {
    let fields: Vec<String> = axes
        .iter()
        .map(|a| {
            let values: Vec<&str> = a.values.iter().map(|v| v.0.as_str()).collect();
            format!("{} in {}", a.field, values.join("|"))
        })
        .collect();
    let total: usize = seeds.len() * axes.iter().map(|a| a.values.len()).product::<usize>();
    format!(
        "sweep {} -> {} ({} run(s): {} over seed(s) {:?}; {} at a time)",
        args.config.display(),
        out.display(),
        total,
        fields.join(", "),
        seeds,
        parallel
    )
}

/// A sweep's children: its runs (by grid index), `parallel` at a time from the queue.
/// One that fails, or cannot start, is reported and costs the others nothing.
struct Runs<'a> {
    exe: SelfExe,
    out: &'a Path,
    points: &'a [Point],
    configs: &'a [Config],
    axes: &'a [Axis],
    actors: Option<usize>,
    metric: &'a str,
    queue: std::vec::IntoIter<usize>,
    parallel: usize,
    started: BTreeMap<usize, Instant>,
    done: usize,
    total: usize,
    failed: Vec<String>,
    bar: imitate_viz::Progress,
}

impl Runs<'_> {
    /// Runs the queue to its end (or a signal), `parallel` at a time.
    fn supervise(&mut self) -> anyhow::Result<Report> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("cannot start the async runtime")?;
        rt.block_on(async {
            let sup = Supervisor::new(Rules {
                restarts: 0,
                // Each run's launcher stops its roles within its own grace period.
                grace: 3 * GRACE,
                tick: Duration::from_millis(100),
                children: "the runs in progress",
            })?;
            sup.run(self).await
        })
    }
}

impl Host for Runs<'_> {
    type Kind = usize;

    fn name(&self, i: usize) -> String {
        self.points[i].name.clone()
    }

    fn spawn(&mut self, i: usize) -> anyhow::Result<tokio::process::Child> {
        let child = start(
            &self.exe,
            self.out,
            &self.points[i],
            &self.configs[i],
            self.actors,
        )?;
        self.started.insert(i, Instant::now());
        Ok(child)
    }

    fn judge(&mut self, i: usize, status: ExitStatus, phase: Phase) -> Exit {
        let p = &self.points[i];
        let (done, total) = (&mut self.done, self.total);
        let label = label(self.axes, p);
        let seconds = self
            .started
            .get(&i)
            .map_or(0.0, |t| t.elapsed().as_secs_f64());
        if status.success() {
            *done += 1;
            let metric = self.metric;
            let brief = last_row(&self.out.join("runs").join(&p.name))
                .map(|r| {
                    format!(
                        "{metric} {}, return {}",
                        r.get(metric).map_or("?", String::as_str),
                        r.get("test_return_mean").map_or("?", String::as_str)
                    )
                })
                .unwrap_or_else(|e| format!("{e:#}"));
            self.bar.println(&format!(
                "[{done}/{total}] {label}: {brief} ({seconds:.1} s)"
            ));
        } else if !phase.stopping {
            let log = self.out.join("logs").join(format!("{}.log", p.name));
            self.bar.println(&format!(
                "[{done}/{total}] {label}: FAILED ({status}); see {}",
                log.display()
            ));
            self.failed.push(p.name.clone());
        }
        Exit::Expected
    }

    /// Starts runs from the queue until `parallel` run.
    fn tick(&mut self, kept: &[usize]) -> Vec<Action<usize>> {
        self.bar
            .update("sweep", self.done as u64, self.total as u64, "runs");
        let free = self.parallel.saturating_sub(kept.len());
        self.queue.by_ref().take(free).map(Action::Start).collect()
    }

    fn pending(&self) -> bool {
        self.queue.len() > 0
    }

    fn start_failed(&mut self, i: usize, e: anyhow::Error) -> Option<Stop> {
        let (done, total) = (self.done, self.total);
        let label = label(self.axes, &self.points[i]);
        self.bar
            .println(&format!("[{done}/{total}] {label}: cannot start: {e:#}"));
        self.failed.push(self.points[i].name.clone());
        None
    }
}

/// Starts (or resumes) one run as its own `imitate` process, its output in `logs/`.
fn start(
    exe: &SelfExe,
    out: &Path,
    p: &Point,
    config: &Config,
    actors: Option<usize>,
) -> anyhow::Result<tokio::process::Child> {
    let dir = out.join("runs").join(&p.name);
    let config_path = out.join("configs").join(format!("{}.toml", p.name));
    imitate_durable::write_atomically(&config_path, config.to_toml().as_bytes())
        .with_context(|| format!("cannot write {}", config_path.display()))?;
    let mut cmd = tokio::process::Command::from(exe.command());
    match state(&dir, config) {
        State::Partial => {
            cmd.arg("resume").arg(&dir);
        }
        State::Finished => bail!("{} has finished already", dir.display()),
        State::Fresh => {
            if dir.exists() {
                std::fs::remove_dir_all(&dir)
                    .with_context(|| format!("cannot remove the unusable {}", dir.display()))?;
            }
            cmd.arg("run")
                .arg(&config_path)
                .arg("--out")
                .arg(out.join("runs"))
                .arg("--name")
                .arg(&p.name);
        }
    }
    if let Some(n) = actors {
        cmd.arg("--actors").arg(n.to_string());
    }
    let log_path = out.join("logs").join(format!("{}.log", p.name));
    let log = crate::rundir::RunDir::open_log(&log_path)?;
    let err = log.try_clone().context("cannot share the log file")?;
    cmd.stdin(Stdio::null()).stdout(log).stderr(err);
    // Its own process group: Ctrl-C reaches the sweep alone, which asks each run to stop
    // once (a launcher that got the terminal's SIGINT and then the sweep's SIGTERM would
    // take the second as "interrupted again" and kill its roles).
    cmd.process_group(0);
    crate::supervisor::exit_with_parent(cmd.as_std_mut());
    cmd.kill_on_drop(true)
        .spawn()
        .with_context(|| format!("cannot start the run {} ({exe})", p.name))
}
